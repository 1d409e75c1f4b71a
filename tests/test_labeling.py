"""The labeling function: nearest important state above kappa, saved and loaded without the
learner."""

from __future__ import annotations

import numpy as np
import pytest

from gstlo_cli.ground.labeling import LabelingError, LabelingFunction
from gstlo_cli.learn.representation import Representation, RepresentationConfig


def _images(n, seed=0):
    rng = np.random.default_rng(seed)
    return rng.integers(0, 256, size=(n, 7, 7, 3), dtype=np.uint8)


@pytest.mark.parametrize("kind", ["infonce", "pixels"])
def test_labels_important_states_and_nothing_else(tmp_path, kind):
    rep = Representation((7, 7, 3), RepresentationConfig(kind=kind), seed=0)
    states = _images(3)
    fn = LabelingFunction(rep, rep.embed(states), {0: "a", 2: "c"}, kappa=0.999)
    assert fn(states) == ["a", None, "c"]  # state 1 is important but not named
    others = _images(4, seed=1)
    assert fn(others) == [None] * 4
    path = tmp_path / "labeling.pt"
    fn.save(path)
    loaded = LabelingFunction.load(path)
    assert loaded(states) == ["a", None, "c"]
    np.testing.assert_allclose(loaded.states(others), fn.states(others))


def test_damaged_or_foreign_files_give_clear_errors(tmp_path):
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(LabelingError, match="not a readable labeling"):
        LabelingFunction.load(bad)
    import torch

    torch.save({"format": "something else"}, bad)
    with pytest.raises(LabelingError, match="not a gstlo labeling"):
        LabelingFunction.load(bad)
    with pytest.raises(LabelingError, match="no such file"):
        LabelingFunction.load(tmp_path / "missing.pt")
