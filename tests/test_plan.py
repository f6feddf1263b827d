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
from bench.tasks.plan_study import UR5_TRACKER, run_study, tuning_choice
from kinematics import IRB120
from kinematics.planning import (
    base_design_matrix,
    design_values,
    exchange,
    greedy,
    i_gains,
    i_lower_bound,
    information,
    plan,
    random_design,
    ridge,
    rigid_motions,
    workspace_reference,
)
from kinematics.simulate import ROBOTCALI_JOINT_RANGES_DEG, random_joint_angles, simulate_cable_lengths


@pytest.fixture(scope="module")
def cable_case():
    """600 IRB 120 cable candidates within RobotCali's ranges: the model, its nominal point and the analysis."""
    q = random_joint_angles(600, ROBOTCALI_JOINT_RANGES_DEG, torch.Generator().manual_seed(7))
    model, x0 = nominal_model(IRB120, q, "cable")
    jac, ident = base_design_matrix(model, x0)
    assert jac.shape == (600, 1, ident.rank) and ident.rank == 20  # the cable model's 20 base parameters of 27
    return model, x0, ident, jac


@pytest.fixture(scope="module")
def cable_jacobian(cable_case) -> torch.Tensor:
    """``(C, 1, p)``: the scaled base-parameter Jacobian of the cable candidates."""
    return cable_case[3]


@pytest.fixture(scope="module")
def tracker_case():
    """300 candidates of the study's UR5 with a tracker (its frame where it stands), its design matrix ``(C, 3, p)``
    and its gauge-free workspace reference ``(p, p)``."""
    robot = UR5_TRACKER.kinematics()
    q = random_joint_angles(300, UR5_TRACKER.joint_ranges_deg, torch.Generator().manual_seed(11))
    model, x0 = nominal_model(robot, q, "position", frame=UR5_TRACKER.true_frame)
    jac, ident = base_design_matrix(model, x0)
    return model, x0, ident, jac, workspace_reference(model, x0, ident.base)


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
    assert len(frame) == 9 and (frame["status"] != "failed").all()  # planned, d-optimal, random
    medians = frame.groupby("selection")["error_mm"].median()
    assert medians["planned"] < medians["random"] and medians["d-optimal"] < medians["random"]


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
    assert {"ratio", "d-optimal_ratio"} <= set(doc["summary"]["irb120-cable"]["25"])
    assert doc["first_seed"] == 0 and "tuning" not in doc
    assert (folder / "study.png").stat().st_size > 0 and (folder / "study.svg").stat().st_size > 0


def test_the_i_criterion_matches_numpy():
    """``I = trace((JᵀJ)⁻¹ M)`` of :func:`design_values` against numpy's inverse, relative 1e-10."""
    generator = torch.Generator().manual_seed(2)
    jac = torch.randn(9, 3, 5, generator=generator, dtype=torch.float64)
    root = torch.randn(7, 5, generator=generator, dtype=torch.float64)
    reference = root.T @ root / 7
    flat = jac.reshape(27, 5).numpy()
    expected = np.trace(np.linalg.inv(flat.T @ flat) @ reference.numpy())
    assert design_values(jac, reference)["I"] == pytest.approx(expected, rel=1e-10)
    assert "I" not in design_values(jac) and design_values(jac[:1], reference)["I"] == math.inf  # 3 rows, 5 columns


@pytest.mark.parametrize("rows", [1, 3])
def test_the_rank_one_i_gains_equal_a_fresh_computation(rows):
    """Woodbury / Sherman–Morrison gains of :func:`i_gains` against ``trace(A⁻¹M) − trace((A + J_cᵀJ_c)⁻¹M)`` by
    numpy inverses, for every candidate: within 1e-9 of ``trace(A⁻¹M)``."""
    generator = torch.Generator().manual_seed(rows)
    jac = torch.randn(40, rows, 6, generator=generator, dtype=torch.float64)
    info = information(jac[:8]) + 0.1 * torch.eye(6, dtype=torch.float64)
    reference = information(jac) / 40
    a, m = info.numpy(), reference.numpy()
    before = np.trace(np.linalg.solve(a, m))
    fresh = [before - np.trace(np.linalg.solve(a + j.T @ j, m)) for j in jac.numpy()]
    np.testing.assert_allclose(i_gains(info, jac, reference).numpy(), fresh, rtol=0, atol=1e-9 * before)


def test_the_workspace_reference_is_the_gauge_free_position_information(tracker_case):
    """:func:`workspace_reference` against a brute force: the tool-position Jacobian of the candidates, minus its
    least-squares fit by the six rigid motions of their points (numpy lstsq), ``GᵀG / C``; the tracker's frame, a
    rigid motion, then weighs nothing, while it does without the projection."""
    model, x0, ident, jac, reference = tracker_case
    _, dp = model.poses.robot.jacobian(model.poses, x0[None])  # (1, C, 3, P)
    scale = (lambda box: (box[1] - box[0]) / 2)(model.layout.search_bounds(x0))  # identify's scaling
    base = list(ident.base)
    g = (dp[0][..., base] * scale[base]).reshape(-1, len(base)).numpy()  # (3C, p)
    points = model.measured  # the nominal readings are the nominal tool points
    rigid = rigid_motions(points).numpy()  # (3C, 6)
    residual = g - rigid @ np.linalg.lstsq(rigid, g, rcond=None)[0]
    expected = residual.T @ residual / len(points)
    np.testing.assert_allclose(reference.numpy(), expected, rtol=0, atol=1e-9 * np.abs(expected).max())
    frame = [k for k, i in enumerate(base) if ident.names[i].startswith("base_")]
    assert frame and reference[frame][:, frame].abs().max() <= 1e-9 * reference.diagonal().max()
    plain = workspace_reference(model, x0, ident.base, gauge=False)
    assert plain[frame][:, frame].diagonal().min() > 1e-3 * plain.diagonal().max()
    turn = torch.linalg.cross(torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64).expand_as(points),
                              points - points.mean(dim=0), dim=-1)
    assert torch.allclose(rigid_motions(points)[:, 5].reshape(-1, 3), turn)  # a rotation about z through the centroid


@pytest.mark.parametrize("case", ["cable", "tracker"])
def test_the_i_optimal_exchange_never_loses_to_greedy_nor_to_d(case, cable_case, tracker_case):
    if case == "cable":
        model, x0, ident, jac = cable_case
        reference = workspace_reference(model, x0, ident.base)
    else:
        model, x0, ident, jac, reference = tracker_case
    jac, n = jac[:250], 24 if case == "cable" else 12
    eye = ridge(jac) * torch.eye(jac.shape[2], dtype=torch.float64)

    def i_of(indices):  # the exchange's criterion: the design's trace((JᵀJ + εI)⁻¹ M), numpy
        a = (information(jac[indices]) + eye).numpy()
        return float(np.trace(np.linalg.solve(a, reference.numpy())))

    start = greedy(jac, n, "i", reference)
    improved, _, passes = exchange(jac, start, "i", reference=reference)
    assert i_of(improved) <= i_of(start) * (1 + 1e-9) and passes >= 1 and len(set(improved.tolist())) == n
    bad = random_design(250, n, torch.Generator().manual_seed(4))
    climbed, swaps, _ = exchange(jac, bad, "i", reference=reference)
    assert swaps > 0 and i_of(climbed) < i_of(bad)
    d_design, i_design = plan(jac, n, "d", reference=reference), plan(jac, n, "i", reference=reference)
    assert i_of(i_design.indices) <= min(i_of(d_design.indices), i_of(improved)) * (1 + 1e-12)  # the better start
    assert i_design.values["I"] < 0.99 * d_design.values["I"]  # the criteria differ: I gains over the D design


def test_no_design_beats_the_i_lower_bound(tracker_case):
    """:func:`i_lower_bound`: ``N · I`` of the I-optimal, the D-optimal and random designs stays above it, and the
    I-optimal design of 30 poses comes within 15 % of it (the exact design's price over the continuous one)."""
    _, _, _, jac, reference = tracker_case
    bound = i_lower_bound(jac, reference)
    assert 0 < bound <= i_lower_bound(jac, reference, iterations=1000)  # the bound tightens with iterations
    generator = torch.Generator().manual_seed(5)
    for n in (12, 30):
        values = [plan(jac, n, c, reference=reference).values["I"] for c in ("i", "d")]
        values += [design_values(jac[random_design(300, n, generator)], reference)["I"] for _ in range(5)]
        assert min(values) * n >= bound
    assert plan(jac, 30, "i", reference=reference).values["I"] * 30 <= 1.15 * bound


def test_the_summary_and_the_tuning_rule():
    """The summary's medians and ratios over random per design, and the tuning rule: the design of the smaller
    geometric-mean ratio over random across robots and N."""
    rows = [("r", s, n, sel, err) for s in range(3) for n, scale in ((20, 1.0), (30, 2.0))
            for sel, err in (("d-optimal", 0.5), ("i-optimal", 0.4), ("random", 1.0), ("o3-optimal", 0.3))
            for err in [err * scale * (1 + s)]]
    frame = pd.DataFrame(rows, columns=["robot", "seed", "N", "selection", "error_mm"])
    summary = study_summary(frame)
    assert summary["r"]["30"]["random_median_mm"] == pytest.approx(4.0)
    assert summary["r"]["30"]["i-optimal_ratio"] == pytest.approx(0.4) and "ratio" not in summary["r"]["30"]
    assert summary["r"]["20"]["o3-optimal_ratio"] == pytest.approx(0.3) and summary["r"]["20"]["seeds"] == 3
    choice = tuning_choice(summary)
    assert choice["chosen"] == "i" and choice["geometric_mean_ratio"]["d"] == pytest.approx(0.5)
    planned = study_summary(frame.replace({"selection": {"i-optimal": "planned"}}))["r"]["30"]
    assert list(planned)[:3] == ["planned_median_mm", "random_median_mm", "ratio"] and planned["ratio"] == \
        pytest.approx(0.4)


def test_the_i_criterion_from_the_cli(tmp_path, capsys):
    out = tmp_path / "poses.csv"
    assert main(["plan", "--criterion", "i", "--poses", "24", "--candidates", "300", "--out", str(out)]) == 0
    assert "i criterion, exchange selection" in capsys.readouterr().out
    doc = json.loads(out.with_suffix(".json").read_text())
    assert doc["criterion"] == "i" and doc["plan"]["I"] < doc["random_plan"]["I"]
    assert 0 < doc["I_lower_bound"] <= doc["plan"]["I"] and doc["I_efficiency_at_least"] <= 1


def test_the_tuning_command_writes_its_choice(tmp_path, capsys):
    folder = tmp_path / "tuning"
    assert main(["plan", "--tuning", str(folder), "--study-seeds", "1", "--study-poses", "25",
                 "--study-robots", "irb120-cable", "--candidates", "300"]) == 0
    doc = json.loads((folder / "study.json").read_text())
    assert doc["first_seed"] == 1000 and doc["tuning"]["chosen"] in ("d", "i")
    assert set(pd.read_csv(folder / "study.csv")["selection"]) == {"d-optimal", "i-optimal", "random"}
    assert main(["plan", "--tuning", str(folder), "--study", str(folder)]) == 2
    assert "--study and --tuning: give one" in capsys.readouterr().err
