"""The box study (issue 30, item 5): the reference optimum in the box ×10, without bounds and on the identifiable
subset beside the case's own; the widened box of ``--box-scale``; the report's "The box" section and its flag."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pandas as pd
import pytest
import torch

from bench.cli.main import main
from bench.data.datasets import Simulator, synthetic_dataset
from bench.experiment.cells import before_cell, setup_case
from bench.experiment.protocol import Protocol, make_cases
from bench.experiment.reference_optimum import box_study
from bench.records import OWN_BOX
from bench.reporting.box import box_binds, box_section
from bench.reporting.tables import load_run
from bench.storage.run_folder import validate_run
from optimizers.bounded import solve_bounded

# a length deviation of 12 mm, beyond the default box's ±5 mm: the box binds on da2
OUTSIDE_THE_BOX = Simulator(frame=(("da2", 12.0),))


def test_a_widened_problem_scales_each_side_around_the_start():
    dataset = synthetic_dataset(rows=60)
    case = make_cases(len(dataset), Protocol(cases=1, case_size=40))[0]
    problem = setup_case(dataset, case).problem
    wide = problem.widened(10.0)
    assert torch.allclose(wide.upper - wide.x0, 10 * (problem.upper - problem.x0))
    assert torch.allclose(wide.x0 - wide.lower, 10 * (problem.x0 - problem.lower))
    assert bool(torch.isinf(problem.widened(math.inf).lower).all())
    with pytest.raises(ValueError, match="positive"):
        problem.widened(0.0)
    assert torch.allclose(setup_case(dataset, case, box_scale=10.0).problem.upper, wide.upper)


def test_where_the_truth_lies_outside_the_box_the_wider_optima_find_it():
    dataset = synthetic_dataset(seed=3, rows=200, noise_mm=0.05, simulator=OUTSIDE_THE_BOX)
    protocol = Protocol(cases=1, case_size=150, box_study=True)
    case = make_cases(len(dataset), protocol)[0]
    cell = before_cell(dataset, case, protocol)
    variants = {o.variant: o for o in cell.box_optima}
    assert set(variants) == {"box-x10", "unbounded", "base-subset"}
    own = cell.optimum
    assert own.variant == OWN_BOX and own.values["da2"] == pytest.approx(5.0)  # held on the default box
    wide = variants["box-x10"]
    assert wide.loss < 0.1 * own.loss  # the 12 mm the default box cut off
    assert wide.train_rmse < 0.1  # near the 0.05 mm noise
    assert wide.values["da2"] == pytest.approx(12.0, abs=0.5)
    assert variants["unbounded"].loss <= wide.loss * (1 + 1e-6)
    assert 0 < variants["base-subset"].free < own.free == 27
    assert cell.record.rmse > wide.rmse  # the validation rows agree: the wider fit is the better model


def test_where_no_bound_holds_the_optimum_the_wider_problems_take_it_over():
    dataset = synthetic_dataset(rows=200, noise_mm=0.05)
    protocol = Protocol(cases=1, case_size=150)
    case = make_cases(len(dataset), protocol)[0]
    setup = setup_case(dataset, case)
    x, loss = solve_bounded(setup.problem.fresh(), setup.problem.x0)
    interior = dataclasses.replace(setup, problem=setup.problem.widened(2.0))  # the optimum lies strictly inside
    study = box_study(interior, None, x, {"test": 1})
    assert [o.variant for o in study] == ["box-x10", "unbounded"]
    assert all(o.starts == 0 and o.loss == pytest.approx(loss, rel=1e-12) for o in study)


@pytest.mark.slow
def test_a_table_where_the_box_binds_runs_the_wide_box_companion_and_flags_ranks(tmp_path):
    """``calbench table`` on data whose truth lies outside the box: the box binds, the methods run again in the box
    ×10 (a run folder that validates), report.md's "The box" puts both side by side; ``--no-box-study`` leaves the
    study out; ``calbench run`` does not solve it."""
    out, data = tmp_path / "out", tmp_path / "outside.csv"
    dataset = synthetic_dataset(seed=3, rows=200, noise_mm=0.05, simulator=OUTSIDE_THE_BOX)
    frame = pd.DataFrame(np.degrees(dataset.q.numpy()), columns=[f"q{i + 1}" for i in range(6)])
    frame.assign(L=dataset.lengths.numpy()).to_csv(data, index=False)
    argv = ["table", "--data", str(data), "--cases", "3", "--case-size", "100", "--methods", "lm,pso", "--rankings",
            "", "--repeats", "2", "--quiet", "--jobs", "1"]
    assert main([*argv, "--out", str(out)]) == 0
    assert box_binds(out) and validate_run(out / "wide-box") == []
    assert json.loads((out / "wide-box" / "env.json").read_text())["box_scale"] == 10.0
    assert (out / "wide-box" / "records.csv").is_file()
    section = box_section(load_run(out))
    assert "**The box binds**" in section
    assert "| M2 lm |" in section and "box ×10: rank" in section
    text = (out / "report.md").read_text()
    assert "## The box" in text and "box ×10 (±50 mm, ±80°, port ±50 mm)" in text
    wide = pd.read_csv(out / "wide-box" / "records.csv").set_index(["method", "case"])["rmse"]
    default = pd.read_csv(out / "records.csv").query("repeat == 0").set_index(["method", "case"])["rmse"]
    assert f"| M2 lm | {default.loc['lm'].mean():.3f} | {wide.loc['lm'].mean():.3f} |" in section
    alone = tmp_path / "alone"
    assert main(["table", "--data", str(data), "--cases", "2", "--case-size", "100", "--methods", "lm", "--rankings",
                 "", "--repeats", "1", "--quiet", "--jobs", "1", "--no-box-study", "--out", str(alone)]) == 0
    assert not (alone / "wide-box").exists() and "no box study" in (alone / "report.md").read_text()
    plain = tmp_path / "plain"
    assert main(["run", "--data", str(data), "--cases", "1", "--case-size", "100", "--methods", "lm", "--quiet",
                 "--out", str(plain)]) == 0
    assert set(pd.read_csv(plain / "optimum.csv")["variant"]) == {"box"}
