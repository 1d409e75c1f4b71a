"""Speed of the formula language (issue 2): parse + compile, the batched monitor, `gstlo fsm`.

Run: python bench/bench_tl.py   (prints JSON)
"""

from __future__ import annotations

import json
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from _machine import machine_info  # noqa: E402
from gstlo_cli.tl import BatchMonitor, compile_fsm, parse  # noqa: E402
from gstlo_cli.tl.sampler import sample_tasks  # noqa: E402

SYMBOLS = "abcdefg"


def bench_parse_compile(n: int = 5000) -> dict:
    texts = [str(t) for t in sample_tasks(SYMBOLS, n, 7, seed=0)]
    parse(texts[0])  # build the parser once
    start = time.perf_counter()
    for text in texts:
        compile_fsm(parse(text))
    elapsed = time.perf_counter() - start
    return {"formulas": n, "subgoals": 7, "seconds": elapsed, "per_second": n / elapsed}


def bench_monitor(batch: int = 256, steps: int = 2000, formulas: int = 20) -> dict:
    rng = np.random.default_rng(0)
    rates = []
    for task in sample_tasks(SYMBOLS, formulas, 7, seed=1):
        fsm = compile_fsm(task)
        monitor = BatchMonitor(fsm, batch, symbols=tuple(SYMBOLS))
        # sparse random labels: each state holds each symbol with probability 0.05
        labels = rng.random((steps, batch, len(SYMBOLS))) < 0.05
        monitor.reset(labels[0])
        start = time.perf_counter()
        for t in range(1, steps):
            monitor.step(labels[t])
        elapsed = time.perf_counter() - start
        rates.append(batch * (steps - 1) / elapsed)
    return {
        "batch": batch,
        "formulas": formulas,
        "state_steps_per_second_median": statistics.median(rates),
        "state_steps_per_second_min": min(rates),
    }


def bench_cli(repeats: int = 5) -> dict:
    exe = shutil.which("gstlo") or str(Path(sys.executable).with_name("gstlo"))
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        subprocess.run([exe, "fsm", "a;(b&c)"], check=True, capture_output=True)
        times.append(time.perf_counter() - start)
    return {"command": "gstlo fsm 'a;(b&c)'", "wall_seconds_median": statistics.median(times)}


def main() -> None:
    result = {
        "benchmark": "tl",
        "parse_compile": bench_parse_compile(),
        "batch_monitor": bench_monitor(),
        "cli": bench_cli(),
    }
    result["targets"] = {
        "parse_compile_at_least_5000_per_s": result["parse_compile"]["per_second"] >= 5000,
        "monitor_at_least_5e6_state_steps_per_s": result["batch_monitor"][
            "state_steps_per_second_median"
        ]
        >= 5e6,
        "gstlo_fsm_under_0.5_s": result["cli"]["wall_seconds_median"] < 0.5,
    }
    result["machine"] = machine_info()
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
