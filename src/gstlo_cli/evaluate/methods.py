"""The methods of the paper's comparisons behind one name each (Section V-A, Appendix C).

- ``gstlo``: the full method (``LearnerConfig()``);
- ``baseline1``: eq. 5 without pre_FR (``LearnerConfig(pre_fr=False)``), Section V-A, and
  without the proven states of ``learn.proven`` (not in the paper);
- ``gstlo-random-explore``: uniform random actions after the working node
  (``LearnerConfig(exploration="random")``), Fig. 12;
- ``gstlo-options``: one option per learned subgoal instead of the FF (Fig. 11),
  ``LearnerConfig(guidance="options")``, ``learn.options.SubgoalOptions``;
- ``baseline2``: Umili et al. (``learn.baseline2``), Section V-A;
- ``naive-ppo``: sb3-contrib recurrent PPO on the task reward (``learn.naive_ppo``), Fig. 8.

``evaluate.grounding.start_run`` / ``resume_run`` start or resume a run directory of any of
them: GSTLO variants as ``grounding.Session``, the baselines as ``baselines.BaselineSession``,
with the same directory layout.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from gstlo_cli.evaluate.rundir import RunDirError

METHODS = (
    "gstlo",
    "baseline1",
    "baseline2",
    "gstlo-options",
    "gstlo-random-explore",
    "naive-ppo",
)


#: Wall time per environment step relative to ``gstlo``, for scheduling a grid only (the
#: costlier runs go first, so that short ones fill the pool at the end). Measured on the quick
#: Letter grid (``results/q100b-letter``): Baseline-2's runs took 290 to 450 s, the others 40
#: to 100 s, for the same 100 k steps.
RELATIVE_COST = {"baseline2": 4.0}


def check_method(method: str) -> None:
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; choose from {', '.join(METHODS)}")


def default_config(method: str) -> Any:
    """The configuration object of ``method`` with the paper's defaults."""
    check_method(method)
    if method == "baseline2":
        from gstlo_cli.learn.baseline2 import Baseline2Config

        return Baseline2Config()
    if method == "naive-ppo":
        from gstlo_cli.learn.naive_ppo import NaivePPOConfig

        return NaivePPOConfig()
    from gstlo_cli.learn.config import LearnerConfig

    if method == "baseline1":
        # the paper's baseline: no proven states (learn.proven is this project's addition)
        return LearnerConfig(pre_fr=False, end_states=False, necessary_states=False)
    if method == "gstlo-random-explore":
        return LearnerConfig(exploration="random")
    if method == "gstlo-options":
        return LearnerConfig(guidance="options")
    return LearnerConfig()


#: The setting that makes each GSTLO variant the method it is (its value in ``default_config``).
DEFINING_FIELDS = {
    "baseline1": "pre_fr",
    "gstlo-random-explore": "exploration",
    "gstlo-options": "guidance",
}


def config_class(method: str) -> type:
    return type(default_config(method))


def config_from_file(method: str, path: Path) -> Any:
    """Hyperparameters from a user's ``.toml`` / ``.json`` file (``--config``) for ``method``.

    The file's values go over the *method's* defaults, so a file that sets only
    ``borrow_positives`` keeps ``baseline1`` without pre_FR (before 2026-12-16 they went over
    ``LearnerConfig()``, and ``--method baseline1 --config F`` ran the full method unless F said
    ``pre_fr = false``). A file that gives a method's defining setting (``DEFINING_FIELDS``)
    another value is refused with a ``ConfigError`` naming the file, the key and the method.
    """
    from gstlo_cli.learn.config import read_table

    return config_from_table(method, read_table(path), path)


def config_from_table(method: str, table: dict[str, Any], source: Path) -> Any:
    """``config_from_file`` for a table already read from ``source``."""
    from gstlo_cli.learn.config import ConfigError, merge_tables

    base = default_config(method)
    key = DEFINING_FIELDS.get(method)
    if key is not None and key in table and table[key] != getattr(base, key):
        raise ConfigError(
            key,
            f"{source} sets {key} = {table[key]!r}, but {method} is the method with {key} = "
            f"{getattr(base, key)!r}; leave the key out of the file or choose another method",
        )
    return type(base).from_dict(merge_tables(base.to_dict(), table))


def load_config(method: str, path: Path) -> Any:
    """The config of a run directory (``config.toml``) for ``method``."""
    cls = config_class(method)
    try:
        text = Path(path).read_text(encoding="utf-8")
    except FileNotFoundError:
        raise RunDirError(f"{path}: missing (learner config)") from None
    return cls.from_toml(text)
