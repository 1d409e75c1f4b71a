"""The Fig. 9 report: aggregation of zero-shot results per method and number of subgoals."""

from __future__ import annotations

from gstlo_cli.evaluate.generalisation import _aggregate, markdown, run_dirs


def test_aggregate_means_over_runs_and_counts_skips():
    rows = [
        {"panel": "p", "method": "gstlo", "run": "r1", "subgoals": 2, "success_rate": 1.0,
         "mean_shortest": 6.0},
        {"panel": "p", "method": "gstlo", "run": "r2", "subgoals": 2, "success_rate": 0.5,
         "mean_shortest": 8.0},
        {"panel": "p", "method": "gstlo", "run": "r3", "subgoals": 2, "skipped": "no symbol"},
        {"panel": "p", "method": "gstlo", "run": "r4", "skipped": "damaged run"},
    ]  # fmt: skip
    (row,) = _aggregate(rows)
    assert row["runs"] == 2 and row["skipped"] == 1
    assert row["success_mean"] == 0.75 and row["success_std"] == 0.25
    assert row["mean_shortest_length"] == 7.0
    assert "0.75 ± 0.25" in markdown([row])


def test_run_dirs_finds_finished_runs_only(tmp_path):
    done = tmp_path / "panel" / "gstlo" / "task0-seed0"
    done.mkdir(parents=True)
    (done / "summary.json").write_text("{}")
    (tmp_path / "panel" / "gstlo" / "task1-seed0").mkdir()
    assert run_dirs(tmp_path) == [("panel", "gstlo", done)]
