"""bench.performance.side_by_side: the tool the README's speed figures against another commit come from."""

import json
from pathlib import Path

import pytest

from bench.performance.side_by_side import TimedRun, main, summary

ROOT = Path(__file__).resolve().parents[1]


def test_the_summary_is_each_sides_median_and_the_median_of_the_rounds_ratios():
    runs = [TimedRun("base", 0, 10.0, 5.0, 0), TimedRun("this", 0, 30.0, 5.0, 0),
            TimedRun("base", 1, 20.0, 4.0, 0), TimedRun("this", 1, 20.0, 8.0, 0),
            TimedRun("base", 2, 10.0, 4.0, 0), TimedRun("this", 2, 15.0, 6.0, 0)]
    out = summary(runs)
    assert out["base"] == {"cpu_seconds": 10.0, "wall_seconds": 4.0}
    assert out["this"] == {"cpu_seconds": 20.0, "wall_seconds": 6.0}
    assert out["ratio"] == {"cpu_seconds": 1.5, "wall_seconds": 1.5}  # per round 3, 1, 1.5 and 1, 2, 1.5
    assert len(out["runs"]) == 6


def test_a_command_runs_alternately_in_both_checkouts(capsys):
    assert main(["--base", str(ROOT), "--this", str(ROOT), "--rounds", "1", "--args=--version"]) == 0
    captured = capsys.readouterr()
    out = json.loads(captured.out)
    assert [(run["side"], run["round"]) for run in out["runs"]] == [("base", 0), ("this", 0)]
    assert all(run["cpu_seconds"] > 0 and run["wall_seconds"] > 0 for run in out["runs"])
    assert "round 0 base: cpu" in captured.err and "round 0 this: cpu" in captured.err


def test_a_failing_run_and_a_folder_that_is_no_checkout_are_said(tmp_path, capsys):
    assert main(["--base", str(ROOT), "--this", str(ROOT), "--rounds", "1", "--args=no-such-command"]) == 1
    assert "the base run failed (exit 2)" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["--base", str(tmp_path), "--args=--version"])
    assert f"--base {tmp_path} is not a calbench checkout" in capsys.readouterr().err
