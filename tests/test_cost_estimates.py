"""Cost up front (bench.cli.estimates): the 'estimate:' line of table, the suite, diagnose and sweep, with its source
named; none with --quiet; the dry run of a finished sweep prices a fresh run from the stored seconds; the records do
not change with the estimate."""

from __future__ import annotations

import argparse
import math
import re
from pathlib import Path

import pandas as pd
import pytest

from bench.cli.estimates import THRESHOLD_VARIABLE, announce_diagnose, suite_note
from bench.cli.main import build_parser, main
from bench.cli.suite_estimate import announce_suite
from bench.data.datasets import synthetic_dataset
from bench.data.scenarios import select

LINE = re.compile(r"^estimate: about (\d+(?:\.\d+)?(?:e[-+]\d+)?) (s|min|h) on (\d+) worker\(s\) \((.+)\)$",
                  re.MULTILINE)
TIMING = {"seconds", "cached"}


@pytest.fixture(autouse=True)
def always(monkeypatch):
    """Every estimate is printed, however short (the default threshold is a minute)."""
    monkeypatch.setenv(THRESHOLD_VARIABLE, "0")


def estimate_of(stderr: str) -> tuple[float, str]:
    """The seconds and the source of the one estimate line in ``stderr``."""
    found = LINE.findall(stderr)
    assert len(found) == 1, stderr
    value, unit, workers, source = found[0]
    seconds = float(value) * {"s": 1, "min": 60, "h": 3600}[unit]
    assert math.isfinite(seconds) and seconds >= 0 and int(workers) >= 1
    return seconds, source


RUN = ["run", "--scenario", "synthetic", "--methods", "lm", "--cases", "1", "--case-size", "60", "--jobs", "1"]


def test_a_table_run_names_stored_timings_and_keeps_its_records(tmp_path, capsys):
    """Of the synthetic scenario the committed reference runs hold the timings; the records are the same without
    the estimate."""
    assert main([*RUN, "--out", str(tmp_path / "with")]) == 0
    seconds, source = estimate_of(capsys.readouterr().err)
    assert seconds > 0 and "stored timings" in source and "results/reference" in source
    assert main([*RUN, "--out", str(tmp_path / "without"), "--quiet"]) == 0
    assert not LINE.search(capsys.readouterr().err)
    with_, without = (pd.read_csv(tmp_path / name / "records.csv") for name in ("with", "without"))
    keep = [c for c in with_.columns if c not in TIMING]
    pd.testing.assert_frame_equal(with_[keep], without[keep])


def test_a_model_without_stored_timings_is_probed(tmp_path, capsys):
    assert main([*RUN, "--model", "cable+tool", "--out", str(tmp_path / "run")]) == 0
    seconds, source = estimate_of(capsys.readouterr().err)
    assert seconds > 0 and "from a probe of one case of 1 of 1 methods" in source and "lm " in source


def test_the_suite_sums_its_scenarios_stored_timings(capsys):
    args = build_parser().parse_args(["table", "--scenario", "synthetic,synthetic-low", "--jobs", "2"])
    found = announce_suite(args, select("synthetic,synthetic-low"))
    seconds, source = estimate_of(capsys.readouterr().err)
    assert set(found) == {"synthetic", "synthetic-low"} and all(s is not None and s > 0 for s in found.values())
    assert seconds == pytest.approx(sum(found.values()), rel=0.1, abs=1)  # type: ignore[arg-type]
    assert "stored timings of each scenario's committed reference run" in source
    assert suite_note(found, ["synthetic", "synthetic-low"], 0, 0.0).startswith(" [1/2; the suite ~")
    announce_suite(argparse.Namespace(**{**vars(args), "quiet": True}), select("synthetic"))
    assert not LINE.search(capsys.readouterr().err)


def test_diagnose_is_probed(capsys):
    dataset = synthetic_dataset(rows=200)
    args = build_parser().parse_args(["diagnose", "--folds", "2"])
    announce_diagnose(args, dataset, ("cable", "cable+tool"))
    seconds, source = estimate_of(capsys.readouterr().err)
    assert seconds > 0 and "from a probe: one fit of 2 of 2 candidate models" in source and "13 fits" in source
    announce_diagnose(argparse.Namespace(**{**vars(args), "no_estimate": True}), dataset, ("cable",))
    assert not LINE.search(capsys.readouterr().err)


TINY = """
name = "tiny"
data = ["synthetic"]
methods = ["lm"]
seeds = 2
case_size = [40]
"""


def test_the_dry_run_of_a_finished_sweep_prices_a_fresh_run_from_the_stored_seconds(tmp_path, capsys):
    sweep = tmp_path / "tiny.toml"
    sweep.write_text(TINY)
    out = tmp_path / "tiny"
    assert main(["sweep", str(sweep), "--out", str(out), "--jobs", "1", "--no-report", "--no-probe"]) == 0
    capsys.readouterr()
    assert main(["sweep", str(sweep), "--out", str(out), "--jobs", "1", "--dry-run"]) == 0
    text = capsys.readouterr().out
    assert "4 done, 0 to run" in text and "stored cells' own seconds (better than a probe" in text
    fresh = re.search(r"a fresh run of all 4 cells about (\d+) s on 1 worker", text)
    stored = re.search(r"cell time (\d+\.\d) s stored for 4 cells, (\d+\.\d) s for the grid; × (\d+\.\d+) wall", text)
    assert fresh and stored, text
    total = pd.read_parquet(out / "store" / "records.parquet")["seconds"].sum()
    assert float(stored.group(1)) == pytest.approx(total, abs=0.051)
    assert float(stored.group(2)) == float(stored.group(1))  # nothing left to guess: the grid is the stored cells
    assert float(fresh.group(1)) == pytest.approx(total * float(stored.group(3)), abs=0.6)


@pytest.mark.slow
def test_a_sweep_run_prints_a_probe_estimate_and_none_when_quiet(tmp_path, capsys):
    sweep = tmp_path / "tiny.toml"
    sweep.write_text(TINY.replace("seeds = 2", "seeds = 1"))
    assert main(["sweep", str(sweep), "--out", str(tmp_path / "a"), "--jobs", "1", "--no-report"]) == 0
    seconds, source = estimate_of(capsys.readouterr().err)
    assert seconds > 0 and "from a probe of one case of each method" in source
    assert main(["sweep", str(sweep), "--out", str(tmp_path / "b"), "--jobs", "1", "--no-report", "--quiet"]) == 0
    assert not LINE.search(capsys.readouterr().err)


def test_the_bars_show_the_remaining_time():
    from bench.cli.progress import BAR_FORMAT
    from bench.sweeps.runner import BAR_FORMAT as SWEEP_BAR

    assert "{remaining}" in BAR_FORMAT and SWEEP_BAR == BAR_FORMAT
    assert Path(__file__).parent.joinpath("..", "results", "reference").is_dir()
