"""``calbench plan``: the designs of kinematics.planning, the command's files and errors, and a small planned-against-
random study."""

from __future__ import annotations

import json
import math

import numpy as np
import pandas as pd
import pytest
import torch

from bench.cli.main import main
from bench.data.datasets import load_dataset, synthetic_dataset
from bench.reporting.plan_figure import study_summary
from bench.tasks.plan import nominal_model, random_candidates
from bench.tasks.plan_study import run_study
from kinematics import IRB120
from kinematics.planning import base_design_matrix, design_values, exchange, greedy, plan, random_design
from kinematics.simulate import ROBOTCALI_JOINT_RANGES_DEG, random_joint_angles, simulate_cable_lengths


@pytest.fixture(scope="module")
def cable_jacobian() -> torch.Tensor:
    """``(C, 1, p)``: the scaled base-parameter Jacobian of 600 IRB 120 cable candidates within RobotCali's ranges."""
    q = random_joint_angles(600, ROBOTCALI_JOINT_RANGES_DEG, torch.Generator().manual_seed(7))
    model, x0 = nominal_model(IRB120, q, "cable")
    jac, ident = base_design_matrix(model, x0)
    assert jac.shape == (600, 1, ident.rank) and ident.rank == 20  # the cable model's 20 base parameters of 27
    return jac


def test_d_optimal_greedy_beats_every_random_design_on_log_det(cable_jacobian):
    chosen = greedy(cable_jacobian, 30)
    planned = design_values(cable_jacobian[chosen])["log_det"]
    generator = torch.Generator().manual_seed(0)
    randoms = [design_values(cable_jacobian[random_design(600, 30, generator)])["log_det"] for _ in range(50)]
    assert len(set(chosen.tolist())) == 30
    assert planned > max(randoms) + 5.0  # more than e⁵ in det(JᵀJ) over the best of 50 random designs


@pytest.mark.parametrize("criterion, key", [("d", "log_det"), ("o3", "O3")])
def test_exchange_never_lowers_the_criterion(cable_jacobian, criterion, key):
    jac = cable_jacobian[:250]
    start = greedy(jac, 24, criterion)
    improved, swaps, passes = exchange(jac, start, criterion)
    before, after = design_values(jac[start])[key], design_values(jac[improved])[key]
    assert after >= before - 1e-9 * abs(before) and 1 <= passes
    assert len(set(improved.tolist())) == 24
    bad = random_design(250, 24, torch.Generator().manual_seed(3))  # from a poor start it must climb
    climbed, bad_swaps, _ = exchange(jac, bad, criterion)
    assert bad_swaps > 0 and design_values(jac[climbed])[key] > design_values(jac[bad])[key]


def test_the_greedy_design_of_n_is_the_start_of_a_larger_one_and_o1_selects_as_d(cable_jacobian):
    assert torch.equal(greedy(cable_jacobian, 30)[:22], greedy(cable_jacobian, 22))
    assert torch.equal(plan(cable_jacobian, 25, "o1").indices, plan(cable_jacobian, 25, "d").indices)


def test_the_criteria_match_numpy_s_svd():
    jac = torch.randn(6, 3, 5, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    values = design_values(jac)
    sv = np.linalg.svd(jac.reshape(18, 5).numpy(), compute_uv=False)
    assert values["rows"] == 18
    assert values["log_det"] == pytest.approx(np.linalg.slogdet(jac.reshape(18, 5).numpy().T
                                                                @ jac.reshape(18, 5).numpy())[1], rel=1e-10)
    assert values["O1"] == pytest.approx(np.prod(sv) ** (1 / 5) / math.sqrt(18), rel=1e-10)
    assert values["O3"] == pytest.approx(sv.min(), rel=1e-10)
    assert values["condition"] == pytest.approx(sv.max() / sv.min(), rel=1e-10)
    singular = design_values(jac[:1])  # 3 rows for 5 parameters
    assert singular["log_det"] == -math.inf and singular["O3"] == 0.0 and singular["condition"] == math.inf


def test_the_cli_writes_poses_that_calbench_run_can_read(tmp_path, capsys):
    out = tmp_path / "plan" / "poses.csv"
    assert main(["plan", "--poses", "24", "--candidates", "400", "--seed", "2", "--out", str(out)]) == 0
    assert "written:" in capsys.readouterr().out
    frame = pd.read_csv(out)
    assert list(frame.columns) == ["pose", "candidate", "q1", "q2", "q3", "q4", "q5", "q6"]
    assert frame["pose"].tolist() == list(range(1, 25)) and frame["candidate"].nunique() == 24
    assert frame[[f"q{j}" for j in range(1, 7)]].abs().to_numpy().max() <= 170.0  # degrees, within ±170°
    doc = json.loads(out.with_suffix(".json").read_text())
    assert doc["poses"] == 24 and doc["criterion"] == "d" and len(doc["base_parameters"]) == 20
    assert doc["plan"]["log_det"] > doc["random_plan"]["log_det"] and doc["plan"]["O3"] > 0
    again = random_candidates(IRB120, 400, ((-170.0, 170.0),) * 6, 2)  # the same candidates, seeded
    np.testing.assert_allclose(torch.rad2deg(again.q[frame["candidate"].tolist()]).numpy(),
                               frame[[f"q{j}" for j in range(1, 7)]].to_numpy(), atol=1e-6)
    truth = synthetic_dataset(seed=0).truth  # measure them on a simulated arm: the controller's file
    assert truth is not None
    q = torch.deg2rad(torch.tensor(frame[[f"q{j}" for j in range(1, 7)]].to_numpy()))
    frame["L"] = simulate_cable_lengths(IRB120, q, truth, 0.05, torch.Generator().manual_seed(0)).numpy()
    frame.to_csv(tmp_path / "measured.csv", index=False)
    dataset = load_dataset(str(tmp_path / "measured.csv"))
    assert len(dataset) == 24 and torch.allclose(dataset.q, q, atol=1e-7)


def test_a_data_file_s_rows_are_the_candidates(tmp_path, capsys):
    data = synthetic_dataset(seed=1, rows=200)
    frame = pd.DataFrame(torch.rad2deg(data.q).numpy(), columns=[f"q{j}" for j in range(1, 7)])
    assert data.lengths is not None
    frame["L"] = data.lengths.numpy()
    frame.to_csv(tmp_path / "campaign.csv", index=False)
    out = tmp_path / "poses.csv"
    assert main(["plan", "--data", str(tmp_path / "campaign.csv"), "--poses", "25", "--out", str(out)]) == 0
    planned = pd.read_csv(out)
    np.testing.assert_allclose(planned[["q1", "q2"]].to_numpy(), frame.loc[planned["candidate"], ["q1", "q2"]],
                               atol=1e-6)
    doc = json.loads(out.with_suffix(".json").read_text())
    assert doc["candidates"] == 200 and doc["candidate_rows"][0].startswith("row ")
    assert main(["plan", "--data", str(tmp_path / "campaign.csv"), "--candidates", "50", "--out", str(out)]) == 2
    assert "--candidates: the candidates are the data file's rows" in capsys.readouterr().err


def test_a_tracker_plan(tmp_path):
    out = tmp_path / "tracker.csv"
    assert main(["plan", "--model", "position", "--poses", "12", "--candidates", "300", "--out", str(out)]) == 0
    doc = json.loads(out.with_suffix(".json").read_text())
    assert doc["model"] == "position" and doc["plan"]["rows"] == 36 and "base_x" in doc["base_parameters"]


@pytest.mark.parametrize("argv, message", [
    (["--poses", "500", "--candidates", "300"], "--poses 500 is more than the 300 candidates"),
    (["--poses", "12"], "--poses 12: 12 poses give 12 measurements, fewer than the 20 base parameters"),
    (["--criterion", "a-optimal"], "--criterion 'a-optimal' is not a criterion; the criteria are d:"),
    (["--selection", "annealing"], "--selection 'annealing' is not a selection"),
    (["--limits", "10:-10"], "--limits takes L"),
    (["--model", "cable+group"], "a plan is made for the cable or the position model"),
    (["--study", "--study-robots", "robotcali-new"], "the study simulates its robots"),
])
def test_bad_input_is_one_line_not_a_traceback(argv, message, tmp_path, capsys):
    assert main(["plan", *argv, "--out", str(tmp_path / "p.csv")]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err and err.count("\n") == 1


def test_planned_poses_calibrate_better_than_random_ones_on_the_simulator():
    """The study in small: 3 true IRB 120 arms, 30 cable readings each at planned and at random poses, LM on the
    base parameters; the gauge-free position error over held-out poses, median over the seeds."""
    frame = run_study(("irb120-cable",), seeds=3, poses=(30,), candidates=800, held_out=300)
    assert len(frame) == 6 and (frame["status"] != "failed").all()
    medians = frame.groupby("selection")["error_mm"].median()
    assert medians["planned"] < medians["random"]


def test_the_study_command_writes_its_csv_figure_and_summary(tmp_path, capsys):
    folder = tmp_path / "study"
    assert main(["plan", "--study", str(folder), "--study-seeds", "1", "--study-poses", "10,25",
                 "--study-robots", "irb120-cable", "--candidates", "300"]) == 0
    assert "irb120-cable   N  25: planned" in capsys.readouterr().out
    frame = pd.read_csv(folder / "study.csv")
    assert list(frame.columns) == ["robot", "seed", "N", "selection", "error_mm", "status", "on_bound"]
    assert frame["N"].unique().tolist() == [25]  # 10 cable readings cannot identify 20 base parameters
    doc = json.loads((folder / "study.json").read_text())
    assert doc["summary"] == json.loads(json.dumps(study_summary(frame)))  # recomputed from the CSV alone
    assert (folder / "study.png").stat().st_size > 0 and (folder / "study.svg").stat().st_size > 0
