"""Parameter masks (--params base, --fix, --free), calbench identify and the calibrate warnings."""

from __future__ import annotations

import json

import pandas as pd
import pytest
import torch

from bench.cli.main import main
from bench.data.datasets import synthetic_dataset
from bench.experiment.cells import setup_case
from bench.experiment.parameters import ParameterSelection
from bench.experiment.protocol import Protocol, make_cases
from optimizers import ParameterMask, paper_methods


def test_a_masked_problem_is_the_full_one_with_the_fixed_entries_held():
    data = synthetic_dataset()
    case = make_cases(len(data), Protocol())[0]
    full = setup_case(data, case)
    fixed = setup_case(data, case, ParameterSelection.parse(fix="dalpha6,dtheta6,PEz"))
    problem = fixed.problem
    assert problem.p == full.problem.p - 3 and "PEz" not in problem.names
    x = problem.x0[None] + 0.01 * torch.randn(2, problem.p, generator=torch.Generator().manual_seed(0),
                                              dtype=torch.float64)
    embedded = fixed.full(x)  # (2, 27)
    assert torch.equal(embedded[:, -1], full.problem.x0[-1].expand(2))
    assert torch.equal(problem.residuals(x), full.problem.residuals(embedded))
    columns = [full.problem.names.index(n) for n in problem.names]
    assert torch.allclose(problem.jacobian(x), full.problem.jacobian(embedded)[..., columns], rtol=0, atol=1e-12)
    rows = torch.tensor([1, 4])
    assert torch.equal(problem.restricted(rows).residuals(x), full.problem.residuals(embedded)[:, rows])
    free = setup_case(data, case, ParameterSelection.parse(free="da2,dd4"))
    assert free.problem.names == ("da2", "dd4")


def test_base_selection_keeps_the_identifiable_set():
    data = synthetic_dataset()
    setup = setup_case(data, make_cases(len(data), Protocol())[0], ParameterSelection("base"))
    assert setup.problem.p == 20
    assert {"dalpha6", "dtheta6"} <= set(setup.fixed.split())
    assert "dalpha6" not in setup.problem.names


@pytest.mark.parametrize("selection, message", [
    (ParameterSelection.parse(fix="dalpha7"), "--fix: no parameter named dalpha7; the parameters are da1"),
    (ParameterSelection.parse(free="da1,da1"), "--free names a parameter twice"),
])
def test_bad_selections_are_refused(selection, message):
    with pytest.raises(ValueError, match=message):
        selection.check(synthetic_dataset().truth.layout.names)


def test_fix_and_free_exclude_each_other_and_a_mask_must_leave_something():
    with pytest.raises(ValueError, match="exclude each other"):
        ParameterSelection.parse(fix="da1", free="da2")
    with pytest.raises(ValueError, match="nothing is left"):
        ParameterMask((False, False), torch.zeros(2))


@pytest.mark.slow
@pytest.mark.parametrize("data", ["synthetic", "robotcali-new"])
def test_table_params_base_runs_all_nine_methods(data, robotcali_new, tmp_path, capsys):
    out = tmp_path / "base"
    source = "synthetic" if data == "synthetic" else str(robotcali_new)
    argv = ["table", "--data", source, "--params", "base", "--cases", "2", "--rankings", "", "--repeats", "1",
            "--no-sessions", "--out", str(out), "--quiet"]
    assert main(argv) == 0
    records = pd.read_csv(out / "records.csv")
    assert set(paper_methods()) <= set(records["method"])
    assert (records["status"].isin(["converged", "max_iter", "stalled", "reference"])).all(), records["message"]
    params = pd.read_csv(out / "params.csv", dtype={"fixed": str})
    assert params["fixed"].str.contains("dalpha6").all()
    fixed = params["fixed"].iloc[0].split()
    assert (params[fixed[0]] == params[params.method == "before"][fixed[0]].iloc[0]).all()
    report = (out / "report.md").read_text()
    assert "## Identifiability" in report and "base parameters of each case" in report
    identify = pd.read_csv(out / "identify.csv")
    assert set(identify["point"]) == {"start", "optimum"} and len(identify) == 2 * 2 * 27


def test_identify_prints_rank_and_base_parameters(tmp_path, capsys):
    assert main(["identify", "--out", str(tmp_path / "ident")]) == 0
    printed = capsys.readouterr().out
    assert "rank 20 of 27 parameters" in printed
    assert "unidentifiable (no effect on the measurements): dalpha6, dtheta6" in printed
    assert "dd1 := dd1 − 1·PEz" in printed
    doc = json.loads((tmp_path / "ident" / "identify.json").read_text())
    assert doc["start"]["rank"] == 20 and len(doc["start"]["base"]) == 20
    assert doc["solution"]["sigma_estimated"] and 0.01 < doc["solution"]["sigma_mm"] < 0.1  # synthetic 0.05 mm
    assert (tmp_path / "ident" / "correlation.png").stat().st_size > 0
    assert main(["identify", "--case", "3", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["start"]["rows"] == 96


def test_calibrate_warns_of_bounds_on_robotcali_old(robotcali_old, tmp_path, capsys):
    out = tmp_path / "cal"
    assert main(["calibrate", "--data", str(robotcali_old), "--method", "lm", "--out", str(out)]) == 0
    err = capsys.readouterr().err
    assert "of 27 parameters on a bound" in err and "do not enter them one by one in a controller" in err
    assert "not identifiable: dalpha6" in err and "correlations above 0.95" in err
    summary = json.loads((out / "calibration.json").read_text())
    bound = next(w for w in summary["warnings"] if w["kind"] == "bound")
    assert {"dalpha4", "dalpha5", "dtheta4"} <= set(bound["parameters"])
    assert summary["identifiability"]["sigma_estimated"] and summary["fixed"] == []


def test_calibrate_with_base_parameters_names_what_was_fixed(robotcali_old, tmp_path, capsys):
    out = tmp_path / "cal"
    assert main(["calibrate", "--data", str(robotcali_old), "--method", "lm", "--params", "base",
                 "--out", str(out)]) == 0
    summary = json.loads((out / "calibration.json").read_text())
    assert "dalpha6" in summary["fixed"] and summary["parameters"]["dalpha6"] == 0.0
