"""``calbench throughput`` timed with ``torch.utils.benchmark.Timer.blocked_autorange`` (issue 32, items 6 and 7).

The hand-written loop it replaced is kept here only, to check the Timer against it: both time the same cheap
workload and their medians must agree within :data:`AGREEMENT` (a generous factor: the test machine is shared, so
no tight wall-clock assertion). The spread fields the command now reports are checked present, finite and
non-negative, in :func:`measure_throughput`'s dict and in the JSON and the table the command writes."""

from __future__ import annotations

import functools
import json
import math
import statistics
import time

import pytest
import torch

from bench.cli.main import main
from bench.performance import throughput
from bench.performance.throughput import MIN_BLOCKS, measure_throughput, time_call

AGREEMENT = 3.0
"""The factor within which the two timers' medians of one workload must agree."""


def hand_written_timings(fn, repeats: int, min_seconds: float) -> list[float]:
    """The loop ``bench.performance.throughput`` used before the Timer (``_timings``), verbatim but for the
    return value: seconds per call of ``fn`` over ``repeats`` rounds of as many calls as fit in ``min_seconds``."""
    start = time.perf_counter()
    fn()
    once = max(time.perf_counter() - start, 1e-7)
    calls = max(1, int(min_seconds / once))
    per_call = []
    for _ in range(repeats):
        start = time.perf_counter()
        for _ in range(calls):
            fn()
        per_call.append((time.perf_counter() - start) / calls)
    return per_call


@pytest.mark.parametrize("workload", ["torch", "sleep"])
def test_the_timer_agrees_with_the_hand_written_loop(workload):
    """One cheap call timed both ways: a torch element-wise pass (the kind of call the kernels make) and a
    sleep (whose time the scheduler, not the CPU, sets)."""
    values = torch.rand(20_000, dtype=torch.float64)
    fn = (lambda: torch.cos(values)) if workload == "torch" else functools.partial(time.sleep, 0.001)
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        old = statistics.median(hand_written_timings(fn, repeats=9, min_seconds=0.01))
        new = time_call(fn, min_run_time=0.09).median
    finally:
        torch.set_num_threads(previous)
    assert 1 / AGREEMENT < new / old < AGREEMENT, (old, new)
    if workload == "sleep":
        assert new >= 0.001  # a sleep lasts at least as long as asked


def test_a_budget_shorter_than_a_block_still_gives_a_spread():
    """A budget below one block: :data:`MIN_BLOCKS` blocks all the same, each of the block size the Timer chose."""
    measurement = time_call(functools.partial(time.sleep, 0.002), min_run_time=0.001)
    assert len(measurement.times) >= MIN_BLOCKS
    assert measurement.median >= 0.002
    assert math.isfinite(measurement.iqr) and measurement.iqr >= 0


SPREADS = ("residual_seconds_iqr", "residual_relative_iqr", "ceiling_seconds_iqr", "ceiling_relative_iqr",
           "fraction_of_ceiling_relative_iqr", "jacobian_analytic_relative_iqr", "jacobian_autodiff_relative_iqr")


def test_every_speed_comes_with_its_spread():
    out = measure_throughput(20, 24, repeats=2, kernel="eager", threads=1, min_seconds=0.002)
    if math.isnan(out["ceiling_seconds"]):
        pytest.skip(out["ceiling_note"])
    for key in SPREADS:
        assert math.isfinite(out[key]) and out[key] >= 0, key
    assert out["residual_blocks"] >= MIN_BLOCKS and out["ceiling_blocks"] >= MIN_BLOCKS
    assert out["residual_seconds_best"] <= out["residual_seconds"]
    assert out["residual_relative_iqr"] == pytest.approx(out["residual_seconds_iqr"] / out["residual_seconds"])
    # the fraction is the ratio of the medians, its spread the two relative spreads in quadrature
    assert out["fraction_of_ceiling"] == pytest.approx(out["ceiling_seconds"] / out["residual_seconds"])
    assert out["fraction_of_ceiling_relative_iqr"] == pytest.approx(
        math.hypot(out["residual_relative_iqr"], out["ceiling_relative_iqr"]))


def test_the_command_writes_the_spreads(tmp_path, monkeypatch, capsys):
    """``calbench throughput --out``: the spreads in throughput.json (headline, parameterisations, scaling rows)
    and in the printed table; the timing budget shrunk so that the test is quick."""
    monkeypatch.setattr(throughput, "measure_throughput",
                        functools.partial(measure_throughput, repeats=1, min_seconds=0.001))
    assert main(["throughput", "--batch", "4", "--poses", "8", "--threads", "1", "--parameterisation", "dh",
                 "--kernel", "eager", "--out", str(tmp_path)]) == 0
    printed = capsys.readouterr().out
    assert "residual_iqr" in printed and "of_ceiling_iqr" in printed and "IQR" in printed
    doc = json.loads((tmp_path / "throughput.json").read_text())
    if math.isnan(doc["headline"]["ceiling_seconds"]):
        pytest.skip(doc["headline"]["ceiling_note"])
    for key in SPREADS:
        assert doc["headline"][key] >= 0, key
    assert doc["parameterisations"][0]["residual_relative_iqr"] >= 0
    (row,) = doc["scaling"]
    for key in ("residual_relative_iqr", "ceiling_relative_iqr", "fraction_of_ceiling_relative_iqr"):
        assert math.isfinite(row[key]) and row[key] >= 0, key
