"""Peak memory and time of writing and loading a trajectory buffer's checkpoint.

Fills a ``TrajectoryBuffer`` with ``--trajectories`` random trajectories of ``--length``
images of ``--size`` x ``--size`` x 3 (default: 280 of 201 images of 80 x 80, 1.0 GiB, about
half of one of a MiniHack run's buffers at ``--cell-px 8``), then, each in a fresh process,
saves it as ``gstlo ground`` saves a checkpoint (``tensor_tree`` of ``state_dict``, streamed by
``atomic_torch_save``) and loads it back (``load_checkpoint``, ``array_tree``,
``load_state_dict``). Prints JSON: the peak resident memory of each process (``getrusage``),
the seconds of each step, the checkpoint's size, and machine facts.

    .venv/bin/python bench/bench_checkpoint.py
    PYTHONPATH=<other checkout>/src .venv/bin/python bench/bench_checkpoint.py   # compare

Not a test.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _machine import machine_info  # noqa: E402


def _peak_gib() -> float:
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20


def _child(mode: str, path: str, n: int, length: int, size: int) -> dict:
    import numpy as np

    from gstlo_cli.evaluate.rundir import atomic_torch_save, load_checkpoint
    from gstlo_cli.learn.buffers import Trajectory, TrajectoryBuffer
    from gstlo_cli.learn.grounder import array_tree, tensor_tree

    if mode == "save":
        rng = np.random.default_rng(0)
        buf = TrajectoryBuffer(10**12)
        for e in range(n):
            obs = rng.integers(0, 255, (length, size, size, 3), dtype=np.uint8)
            buf.add(Trajectory(obs, np.zeros(length - 1, np.int64), True, 0, "v0", 0, e))
        before = _peak_gib()
        t = time.perf_counter()
        atomic_torch_save(Path(path), {"buffer": tensor_tree(buf.state_dict())})
        return {
            "peak_before_gib": round(before, 3),
            "peak_gib": round(_peak_gib(), 3),
            "seconds": round(time.perf_counter() - t, 3),
            "bytes": os.path.getsize(path),
        }
    t = time.perf_counter()
    buf = TrajectoryBuffer(1)
    buf.load_state_dict(array_tree(load_checkpoint(Path(path))["buffer"]))
    return {
        "peak_gib": round(_peak_gib(), 3),
        "seconds": round(time.perf_counter() - t, 3),
        "n_states": buf.n_states,
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--trajectories", type=int, default=280)
    p.add_argument("--length", type=int, default=201)
    p.add_argument("--size", type=int, default=80)
    p.add_argument("--child", choices=("save", "load"), help=argparse.SUPPRESS)
    p.add_argument("--path", help=argparse.SUPPRESS)
    args = p.parse_args()
    sizes = (args.trajectories, args.length, args.size)
    if args.child:
        print(json.dumps(_child(args.child, args.path, *sizes)))
        return
    import gstlo_cli

    report: dict = {
        "gstlo_cli": str(Path(gstlo_cli.__file__).resolve().parent),
        "images_gib": round(args.trajectories * args.length * args.size**2 * 3 / 2**30, 3),
    }
    with tempfile.TemporaryDirectory() as tmp:
        path = str(Path(tmp) / "checkpoint.pt")
        for mode in ("save", "load"):
            out = subprocess.run(
                [sys.executable, __file__, "--child", mode, "--path", path]
                + ["--trajectories", str(args.trajectories), "--length", str(args.length)]
                + ["--size", str(args.size)],
                check=True,
                capture_output=True,
                text=True,
            )
            report[mode] = json.loads(out.stdout)
    report["machine"] = machine_info()
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
