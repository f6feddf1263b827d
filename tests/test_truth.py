"""Gauge-free truth metrics and truth files (kinematics.truth)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from bench.data.datasets import load_dataset, synthetic_dataset
from bench.experiment.harness import run_experiment
from bench.experiment.protocol import Protocol
from bench.records import frames
from kinematics import IRB120, DHTable
from kinematics.truth import aligned_rmse, load_truth, truth_reference


def test_alignment_removes_a_rigid_motion_and_keeps_a_scale_error():
    rng = np.random.default_rng(0)
    points = rng.normal(size=(200, 3)) * 300
    rotation = Rotation.from_rotvec([0.3, -0.2, 0.5])
    moved = rotation.apply(points) + np.array([10.0, -4.0, 7.0])
    assert aligned_rmse(moved, points) < 1e-9
    centroid = points.mean(axis=0)
    scaled = centroid + 1.01 * (points - centroid)  # no rigid motion is closer than the identity
    raw = float(np.sqrt(np.square(scaled - points).sum(axis=1).mean()))
    assert aligned_rmse(scaled, points) == pytest.approx(raw, rel=1e-9)
    assert aligned_rmse(rotation.apply(scaled), points) == pytest.approx(raw, rel=1e-9)


def test_the_truth_moved_by_what_a_cable_cannot_see_is_an_error_only_raw():
    """Turning the arm about the base z axis with the port (δθ1 and the port rotated), and raising
    both (δd1 and PEz), leave every distance unchanged: raw position error, no aligned one."""
    data = synthetic_dataset()
    truth = data.truth
    names = truth.layout.names
    reference = truth_reference(data.robot, truth, data.q)
    x = truth.x.clone()
    angle, lift = 0.01, 2.0
    x[names.index("dtheta1")] += angle
    port = truth.x[-3:].clone()
    x[-3] = math.cos(angle) * port[0] - math.sin(angle) * port[1]
    x[-2] = math.sin(angle) * port[0] + math.cos(angle) * port[1]
    x[names.index("dd1")] += lift
    x[-1] += lift
    metrics = reference.metrics(x)
    assert metrics["pos_err_rmse_mm"] > 1.0
    assert metrics["pos_err_aligned_mm"] < 1e-9
    assert metrics["dist_err_workspace_mm"] < 1e-9
    assert metrics["param_err_ident_length_mm"] < 1e-6 < metrics["param_err_length_mm"]
    exact = reference.metrics(truth.x)
    assert all(v == pytest.approx(0.0, abs=1e-9) for v in exact.values())


def test_an_observable_error_stays_after_alignment():
    data = synthetic_dataset()
    reference = truth_reference(data.robot, data.truth, data.q)
    x = data.truth.x.clone()
    x[data.truth.layout.names.index("da2")] += 0.5  # the upper arm 0.5 mm longer
    metrics = reference.metrics(x)
    assert metrics["pos_err_aligned_mm"] > 0.05
    assert metrics["dist_err_workspace_mm"] > 0.05
    assert metrics["param_err_ident_length_mm"] > 0.5 * metrics["param_err_length_mm"]


def test_the_synthetic_table_shows_raw_and_aligned_position_errors():
    data = synthetic_dataset()
    cells = run_experiment(data, ["lm"], Protocol(cases=2))
    records = frames(cells)["records"].set_index("method")
    lm = records.loc["lm"]
    assert (lm["pos_err_aligned_mm"] < lm["pos_err_rmse_mm"]).all()
    assert (lm["pos_err_aligned_mm"] < 0.5).all() and (lm["noise_free_rmse_mm"] < 0.1).all()


def write_truth(path, robot: DHTable, port) -> None:
    lines = [f'name = "{robot.name}"'] + [f"{key} = {list(map(float, values))}" for key, values in (
        ("a", robot.a), ("d", robot.d), ("alpha", [math.degrees(v) for v in robot.alpha]),
        ("theta_offset", [math.degrees(v) for v in robot.theta_offset]))] + [f"port = {list(map(float, port))}"]
    path.write_text("\n".join(lines) + "\n")


def test_a_truth_file_reproduces_the_synthetic_truth(tmp_path):
    data = synthetic_dataset()
    true_robot = IRB120.calibrated(data.truth.x, name="the true arm")
    path = tmp_path / "truth.toml"
    write_truth(path, true_robot, data.truth.x[-3:].tolist())
    loaded = load_truth(path, IRB120)
    assert torch.allclose(loaded.x, data.truth.x, atol=1e-12)
    json_path = tmp_path / "truth.json"
    json_path.write_text(json.dumps({"a": list(true_robot.a), "d": list(true_robot.d),
                                     "alpha": [math.degrees(v) for v in true_robot.alpha],
                                     "theta_offset": [math.degrees(v) for v in true_robot.theta_offset],
                                     "port": data.truth.x[-3:].tolist()}))
    assert torch.allclose(load_truth(json_path, IRB120).x, data.truth.x, atol=1e-12)


def test_a_data_file_with_a_truth_file_is_scored(tmp_path):
    """A user's simulator: the synthetic rows as a CSV and the truth beside it give the same
    truth metrics as the embedded set."""
    data = synthetic_dataset()
    q = np.degrees(data.q.numpy())
    csv = tmp_path / "sim.csv"
    header = ",".join([f"q{i + 1}" for i in range(6)] + ["L"])
    rows = [",".join(f"{v:.17g}" for v in (*qi, li)) for qi, li in zip(q, data.lengths.tolist())]
    csv.write_text(header + "\n" + "\n".join(rows) + "\n")
    truth_file = tmp_path / "truth.toml"
    write_truth(truth_file, IRB120.calibrated(data.truth.x), data.truth.x[-3:].tolist())
    loaded = load_dataset(str(csv), truth=truth_file)
    assert loaded.truth is not None
    protocol = Protocol(cases=1)
    ours = frames(run_experiment(loaded, ["lm"], protocol))["records"]
    embedded = frames(run_experiment(data, ["lm"], protocol))["records"]
    for column in ("pos_err_aligned_mm", "dist_err_workspace_mm", "noise_free_rmse_mm"):
        assert ours[column].to_numpy() == pytest.approx(embedded[column].to_numpy(), rel=1e-6)


def test_a_truth_of_other_data_is_refused_by_its_port(tmp_path):
    """A truth whose port is 9 m off (8995 mm from the port the data imply, the nominal sphere fit) is not these
    data's truth: refused, naming both ports; the right truth, the same file with its own port, loads."""
    from bench.data.files import DataError

    data = synthetic_dataset()
    q = np.degrees(data.q.numpy())
    csv = tmp_path / "sim.csv"
    header = ",".join([f"q{i + 1}" for i in range(6)] + ["L"])
    csv.write_text(header + "\n" + "\n".join(",".join(f"{v:.17g}" for v in (*qi, li))
                                             for qi, li in zip(q, data.lengths.tolist())) + "\n")
    port = data.truth.x[-3:].tolist()
    far = tmp_path / "far.toml"
    write_truth(far, IRB120.calibrated(data.truth.x), [port[0] + 9000.0, port[1], port[2]])
    with pytest.raises(DataError, match=r"far.toml: the truth's port \[.*\] mm is 899[0-9] mm from the port the data"):
        load_dataset(str(csv), truth=far)
    right = tmp_path / "right.toml"
    write_truth(right, IRB120.calibrated(data.truth.x), port)
    assert load_dataset(str(csv), truth=right).truth is not None


def test_bad_truth_files_say_what_is_wrong(tmp_path):
    path = tmp_path / "t.toml"
    path.write_text('a = [0, 270, 70, 0, 0, 0]\nd = [290, 0, 0, 302, 0, 72]\n'
                    'alpha = [-90, 0, -90, 90, -90, 0]\ntheta_offset = [0, -90, 0, 0, 0, 0]\n')
    with pytest.raises(ValueError, match="t.toml: missing key 'port'"):
        load_truth(path, IRB120)
    path.write_text(path.read_text() + "port = [1, 2]\n")
    with pytest.raises(ValueError, match="'port' must hold 3 numbers"):
        load_truth(path, IRB120)
    path.write_text(path.read_text().replace("port = [1, 2]", "port = [1, 2, 3]").replace("270", "290"))
    with pytest.raises(ValueError, match="beyond the bounds .* da2"):
        load_truth(path, IRB120)
    with pytest.raises(ValueError, match="no.toml: truth file not found"):
        load_truth(tmp_path / "no.toml", IRB120)


@pytest.mark.parametrize("scenario", [None, "irb120-tracker"])
def test_the_noise_free_error_from_the_truths_residuals_is_the_true_readings(scenario):
    """``validation_residuals`` evaluates the truth with the points it is given, and the record's noise-free error
    ``r − r_truth`` (the measured readings cancel) is what the true readings computed from the truth's own
    kinematics give (``noise_free_readings``), to rounding: cable lengths, and a tracker's tool positions."""
    from bench.data.scenarios import lookup
    from bench.experiment.cells import setup_case, truth_metrics, validation_residuals
    from bench.experiment.protocol import make_cases

    dataset = synthetic_dataset(5) if scenario is None else lookup(scenario).dataset(seed=5)
    case = make_cases(len(dataset), Protocol(cases=1, case_size=60))[0]
    setup = setup_case(dataset, case, model="cable" if scenario is None else lookup(scenario).model)
    x = setup.full(setup.problem.x0) + 1e-3  # (p,) off the start, so that the error is not the noise alone
    at_x, at_truth = validation_residuals(dataset, setup, x[None])
    assert at_truth is not None and at_truth.shape == at_x[0].shape
    assert at_truth.abs().max() < 10 * at_x[0].abs().max()  # the truth's residuals are the noise: small
    direct = truth_metrics(dataset, setup, x, at_x[0])["noise_free_rmse_mm"]
    cancelled = truth_metrics(dataset, setup, x, at_x[0], at_truth)["noise_free_rmse_mm"]
    assert direct > 1e-3 and math.isclose(cancelled, direct, rel_tol=1e-9)


def test_a_pose_models_records_compute_the_true_readings_themselves():
    """A pose model's residuals hold rotation rows beside the positions: its truth's residuals are not its noise-free
    readings, so ``validation_residuals`` gives none and the noise-free error is computed from the true positions."""
    from bench.data.scenarios import lookup
    from bench.experiment.cells import setup_case, truth_metrics, validation_residuals
    from bench.experiment.protocol import make_cases

    scenario = lookup("irb120-pose")
    dataset = scenario.dataset(seed=5)
    setup = setup_case(dataset, make_cases(len(dataset), Protocol(cases=1, case_size=60))[0], model=scenario.model)
    x = setup.full(setup.problem.x0)
    at_x, at_truth = validation_residuals(dataset, setup, x[None])
    assert at_truth is None and at_x.shape[-1] == 6 * len(setup.case.validation)
    assert truth_metrics(dataset, setup, x, at_x[0])["noise_free_rmse_mm"] > 0
