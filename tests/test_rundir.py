"""Atomic writes of a run directory: a checkpoint is either the old file or the new one."""

from __future__ import annotations

import json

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


def test_a_run_saves_its_time_limit_and_keeps_it_when_the_default_changes(tmp_path, monkeypatch):
    """``run.json`` holds the time limit the run started with (Room's default changed from 200
    to 400 steps on 2026-12-21): resuming builds the same environment whatever the default is
    now, a run saved before the change (no limit in its ``run.json``) resumes at the old
    default, and a limit given by hand is kept as given."""
    from gstlo_cli.envs import room
    from gstlo_cli.evaluate.grounding import GroundJob, read_json, resume_run, start_run
    from gstlo_cli.learn.config import LearnerConfig

    job = GroundJob(env="room", env_options={"size": 7, "letters": 3}, tasks=["a;b"], num_envs=2)
    session = start_run(job, LearnerConfig(), tmp_path / "run")
    session.close()
    saved = read_json(tmp_path / "run" / "run.json", "run description")
    assert saved["env_options"] == {"size": 7, "letters": 3, "max_steps": 162}
    monkeypatch.setattr(room, "default_max_steps", lambda size: 7)
    resumed = resume_run(tmp_path / "run")
    try:
        assert resumed.evaluator_env.unwrapped.max_steps == 162
        assert resumed.vec_envs[0].core.max_steps == 162  # what the learner steps
    finally:
        resumed.close()
    # a run.json of a run started before the change holds no limit: it ran at the old default
    path = tmp_path / "run" / "run.json"
    old = {**saved, "env_options": {"size": 7, "letters": 3}}
    path.write_text(json.dumps(old))
    resumed = resume_run(tmp_path / "run")
    try:
        assert resumed.evaluator_env.unwrapped.max_steps == 81
    finally:
        resumed.close()
    given = GroundJob(env="room", env_options={"size": 7, "max_steps": 33}, tasks=["a"], num_envs=2)
    start_run(given, LearnerConfig(), tmp_path / "given").close()
    assert read_json(tmp_path / "given" / "run.json", "x")["env_options"]["max_steps"] == 33


def test_a_minihack_run_saved_before_the_staircase_default_keeps_it_drawn(tmp_path, monkeypatch):
    """MiniHack draws the arrival staircase as floor since 2026-12-24 (``stairs = False``): a
    run started now saves that, and a ``run.json`` that holds nothing about it (a run started
    before) is read as drawn, so a resumed old run sees the images it learned on."""
    pytest.importorskip("nle")
    pytest.importorskip("minihack")
    from gstlo_cli.evaluate.grounding import GroundJob, read_json, start_run
    from gstlo_cli.learn.config import LearnerConfig

    monkeypatch.chdir(tmp_path)
    old = GroundJob(env="minihack", env_options={"max_steps": 200}, tasks=["apple"]).to_json()
    assert GroundJob.from_json(old).env_options == {"max_steps": 200, "stairs": True}
    given = GroundJob(env="minihack", env_options={"stairs": False}, tasks=["apple"]).to_json()
    assert GroundJob.from_json(given).env_options == {"stairs": False}
    room = GroundJob(env="room", env_options={"max_steps": 9}, tasks=["a"]).to_json()
    assert "stairs" not in GroundJob.from_json(room).env_options

    job = GroundJob(env="minihack", env_options={"max_steps": 10}, tasks=["apple"], num_envs=1)
    start_run(job, LearnerConfig(), tmp_path / "run").close()
    saved = read_json(tmp_path / "run" / "run.json", "run description")["env_options"]
    assert saved == {"max_steps": 10, "stairs": False}
