"""The methods of the paper's comparisons behind one name each (Section V-A, Appendix C).

- ``gstlo``: the full method (``LearnerConfig()``);
- ``baseline1``: eq. 5 without pre_FR (``LearnerConfig(pre_fr=False)``), Section V-A;
- ``gstlo-random-explore``: uniform random actions after the working node
  (``LearnerConfig(exploration="random")``), Fig. 12;
- ``gstlo-options``: one option per learned subgoal instead of the FF (Fig. 11); needs the
  grounder to call ``learn.options.SubgoalOptions`` (see that module); until it does,
  asking for it raises a clear error;
- ``baseline2``: Umili et al. (``learn.baseline2``), Section V-A;
- ``naive-ppo``: sb3-contrib recurrent PPO on the task reward (``learn.naive_ppo``), Fig. 8.

``start_method_run`` / ``resume_method_run`` start or resume a run directory of any method:
GSTLO variants through ``evaluate.grounding.start_run`` / ``resume_run``, the baselines through
``evaluate.baselines.BaselineSession`` with the same directory layout. (Once
``grounding.start_run``/``resume_run`` dispatch on ``job.method`` themselves, these two become
plain calls of them.)
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from gstlo_cli.evaluate.baselines import BASELINE_METHODS, BaselineSession
from gstlo_cli.evaluate.grounding import GroundJob, resume_run, start_run
from gstlo_cli.evaluate.rundir import RunDirError, atomic_write_json, atomic_write_text, read_json

METHODS = (
    "gstlo",
    "baseline1",
    "baseline2",
    "gstlo-options",
    "gstlo-random-explore",
    "naive-ppo",
)


def _gstlo_supports_options() -> bool:
    from typing import get_args

    from gstlo_cli.learn.config import Guidance

    return "options" in get_args(Guidance)


def check_method(method: str) -> None:
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; choose from {', '.join(METHODS)}")
    if method == "gstlo-options" and not _gstlo_supports_options():
        raise ValueError(
            "method 'gstlo-options' needs the grounder's option guidance "
            "(LearnerConfig.guidance = 'options', see gstlo_cli.learn.options); "
            "this build of the learner does not have it yet"
        )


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
        return LearnerConfig(pre_fr=False)
    if method == "gstlo-random-explore":
        return LearnerConfig(exploration="random")
    if method == "gstlo-options":
        return LearnerConfig(guidance="options")  # type: ignore[arg-type]
    return LearnerConfig()


def config_class(method: str) -> type:
    return type(default_config(method))


def load_config(method: str, path: Path) -> Any:
    """The config of a run directory (``config.toml``) for ``method``."""
    cls = config_class(method)
    try:
        text = Path(path).read_text(encoding="utf-8")
    except FileNotFoundError:
        raise RunDirError(f"{path}: missing (learner config)") from None
    return cls.from_toml(text)


def start_method_run(job: GroundJob, config: Any, root: Path) -> Any:
    """A new run directory of ``job.method`` and its session (refusing a non-empty directory)."""
    check_method(job.method)
    if job.method not in BASELINE_METHODS:
        return start_run(job, config, root)
    root = Path(root)
    if root.exists() and any(root.iterdir()):
        raise RunDirError(f"{root}: the run directory exists and is not empty (use --resume)")
    root.mkdir(parents=True, exist_ok=True)
    atomic_write_json(root / "run.json", job.to_json())
    atomic_write_text(root / "config.toml", config.to_toml())
    return BaselineSession(job, config, root)


def resume_method_run(root: Path) -> Any:
    """The session of an existing run directory of any method, from its last checkpoint."""
    from gstlo_cli.evaluate.rundir import read_jsonl

    root = Path(root)
    if not root.is_dir():
        raise RunDirError(f"{root}: no such run directory")
    job = GroundJob.from_json(read_json(root / "run.json", "run description"))
    if job.method not in BASELINE_METHODS:
        return resume_run(root)
    session = BaselineSession(job, load_config(job.method, root / "config.toml"), root)
    if session.paths.checkpoint.exists():
        session.load_checkpoint()
    steps = session.grounder.env_steps
    kept = [r for r in read_jsonl(session.paths.metrics) if r.get("env_steps", 0) <= steps]
    atomic_write_text(session.paths.metrics, "".join(json.dumps(r) + "\n" for r in kept))
    return session
