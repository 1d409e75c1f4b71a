"""Atomic writes of a run directory: a checkpoint is either the old file or the new one."""

from __future__ import annotations

import numpy as np
import pytest

from gstlo_cli.evaluate.rundir import RunDirError, atomic_torch_save, load_checkpoint
from gstlo_cli.learn.buffers import Trajectory, TrajectoryBuffer
from gstlo_cli.learn.grounder import array_tree, tensor_tree


def buffer_state(n: int) -> dict:
    buf = TrajectoryBuffer(1000)
    for e in range(n):
        obs = np.full((3, 2, 2, 3), e, dtype=np.uint8)
        buf.add(Trajectory(obs, np.zeros(2, np.int64), bool(e % 2), 0, "v0", 0, e))
    return tensor_tree(buf.state_dict())


def test_a_checkpoint_streams_to_disk_and_loads_without_code(tmp_path):
    path = tmp_path / "run" / "checkpoint.pt"
    atomic_torch_save(path, {"format": "x", "buffer": buffer_state(3)})
    state = load_checkpoint(path)  # weights_only: the packed buffer needs no pickled code
    back = TrajectoryBuffer(1)
    back.load_state_dict(array_tree(state["buffer"]))
    assert [int(t.obs[0, 0, 0, 0]) for t in back] == [0, 1, 2]
    assert sorted(p.name for p in path.parent.iterdir()) == ["checkpoint.pt"]


def test_a_failed_save_leaves_the_previous_checkpoint(tmp_path):
    path = tmp_path / "checkpoint.pt"
    atomic_torch_save(path, {"buffer": buffer_state(2)})
    with pytest.raises(Exception):  # noqa: B017, PT011 (whatever pickling raises)
        atomic_torch_save(path, {"buffer": buffer_state(4), "bad": lambda: None})
    back = TrajectoryBuffer(1)
    back.load_state_dict(array_tree(load_checkpoint(path)["buffer"]))
    assert len(back) == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["checkpoint.pt"]  # no half file
    with pytest.raises(RunDirError, match="no checkpoint"):
        load_checkpoint(tmp_path / "missing.pt")
