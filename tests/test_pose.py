"""The pose model (a 6-DoF tracker probe): the SO(3) log and its Jacobian, the closed-form Jacobian against
torch.func, pose files (x, y, z and a unit quaternion), and a calibration that uses the orientations."""

from __future__ import annotations

import math

import pandas as pd
import pytest
import torch
from scipy.spatial.transform import Rotation

from bench.cli.main import main
from bench.data.datasets import Simulator, load_table
from bench.data.files import DataError
from kinematics import IRB120
from kinematics.chain import chain_pose_jacobian, dh_chain
from kinematics.fk import PoseSet
from kinematics.measurement import PoseModel, inverse_left_jacobian, rotation_log
from kinematics.simulate import ROBOTCALI_JOINT_RANGES_DEG

ROBOT = dh_chain(IRB120, base=True, tool=(30.0, 0.0, 80.0))
AD_HOC = dh_chain(IRB120, base=True, tool=(0.0, 0.0, 0.0))
"""What ``--model pose`` makes of ``--robot irb120``: the tracker frame and a reflector nominally at the flange."""
FRAME = (("base_x", 1200.0), ("base_y", 300.0), ("base_z", -200.0), ("base_rz", -0.4))


def test_rotation_log_is_scipys_rotation_vector_also_near_zero_and_near_pi():
    """The log of ``exp([φ]×)`` gives ``φ`` back for angles from 1e-9 to 3 rad."""
    gen = torch.Generator().manual_seed(0)
    axes = torch.nn.functional.normalize(torch.randn(6, 3, generator=gen, dtype=torch.float64), dim=1)
    for angle in (1e-9, 1e-4, 0.5, 2.0, 3.0):
        phi = angle * axes
        matrix = torch.from_numpy(Rotation.from_rotvec(phi.numpy()).as_matrix())
        torch.testing.assert_close(rotation_log(matrix), phi, atol=1e-12, rtol=1e-9)


def test_inverse_left_jacobian_is_the_derivative_of_the_log():
    """``log(exp([δ]×) R) ≈ log R + J_l⁻¹(log R) δ`` to first order, checked by central differences."""
    gen = torch.Generator().manual_seed(1)
    for angle in (1e-8, 0.3, 1.5):
        phi = angle * torch.nn.functional.normalize(torch.randn(3, generator=gen, dtype=torch.float64), dim=0)
        base = torch.from_numpy(Rotation.from_rotvec(phi.numpy()).as_matrix())
        step = 1e-6
        columns = []
        for k in range(3):
            delta = torch.zeros(3, dtype=torch.float64)
            delta[k] = step
            plus = torch.from_numpy(Rotation.from_rotvec(delta.numpy()).as_matrix()) @ base
            minus = torch.from_numpy(Rotation.from_rotvec((-delta).numpy()).as_matrix()) @ base
            columns.append((rotation_log(plus) - rotation_log(minus)) / (2 * step))
        torch.testing.assert_close(inverse_left_jacobian(phi), torch.stack(columns, dim=1), atol=1e-7, rtol=0)


def test_pose_jacobian_is_torch_func_of_the_residuals():
    """Six residuals per pose (position, weighted rotation vector); the closed form equals autodiff, and the
    orientation rows see a joint-6 twist that the reflector's position alone barely sees."""
    gen = torch.Generator().manual_seed(2)
    q = (torch.rand(15, 6, generator=gen, dtype=torch.float64) * 2 - 1) * math.pi
    poses = PoseSet.from_angles(ROBOT, q)
    truth = torch.randn(len(ROBOT.order), generator=gen, dtype=torch.float64) * 0.01
    tip, _, rotation, _ = chain_pose_jacobian(ROBOT, poses, truth[None])
    model = PoseModel(poses, tip[0], rotation[0])
    assert float(model.residuals(truth[None]).abs().max()) < 1e-9
    x = torch.stack([truth + 0.01 * torch.randn(len(ROBOT.order), generator=gen, dtype=torch.float64)
                     for _ in range(2)])  # (2, p): a batch
    jac = model.jacobian(x)
    assert jac.shape == (2, 6 * 15, len(ROBOT.order))
    for b in range(2):
        reference = torch.func.jacrev(lambda v: model.residuals(v[None])[0])(x[b])
        torch.testing.assert_close(jac[b], reference, atol=1e-9, rtol=0)
    rows = model.residual_rows(torch.tensor([4, 11, 89]))  # orientation y of pose 0, z of pose 1, ...
    torch.testing.assert_close(rows.residuals(x), model.residuals(x)[:, [4, 11, 89]])
    torch.testing.assert_close(rows.jacobian(x), jac[:, [4, 11, 89]])


def pose_file(tmp_path, rows: int = 300, quaternion_scale: float = 1.0):
    data = Simulator(measurement="pose", ranges_deg=ROBOTCALI_JOINT_RANGES_DEG, frame=FRAME).dataset(
        AD_HOC, torch.Generator().manual_seed(5), rows, 0.02, "pose")
    table = pd.DataFrame(torch.rad2deg(data.q).numpy(), columns=[f"q{i}" for i in range(1, 7)])
    table[["x", "y", "z"]] = data.measured.numpy()
    xyzw = Rotation.from_matrix(data.orientations.numpy()).as_quat()  # scipy: x, y, z, w
    table[["qw", "qx", "qy", "qz"]] = quaternion_scale * xyzw[:, [3, 0, 1, 2]]
    path = tmp_path / "pose.csv"
    table.to_csv(path, index=False)
    return path, data


def test_a_pose_file_supports_the_pose_and_the_position_model(tmp_path):
    """x, y, z with qw, qx, qy, qz and no L: positions and orientations, both models; ``run --model pose`` reaches
    the noise and its residuals hold six rows per sample."""
    path, data = pose_file(tmp_path)
    dataset = load_table(path, robot=AD_HOC)
    assert dataset.models == ("pose", "position") and dataset.lengths is None
    torch.testing.assert_close(dataset.orientations, data.orientations, atol=1e-12, rtol=0)
    out = tmp_path / "run"
    argv = ["run", "--data", str(path), "--cases", "2", "--methods", "lm", "--quiet", "--out", str(out)]
    assert main([*argv, "--model", "cable"]) == 2
    assert main([*argv, "--model", "pose"]) == 0
    rmse = pd.read_csv(out / "records.csv").groupby("method")["rmse"]
    assert rmse.min()["before"] > 0.2 and rmse.max()["lm"] < 0.03
    residuals = pd.read_csv(out / "residuals.csv")
    assert residuals.groupby(["method", "case"])["sample"].value_counts().eq(6).all()


def test_orientation_columns_without_their_partners_are_refused(tmp_path):
    """Part of a quaternion, or orientations in a cable file, is an error naming the columns, never silently
    read as a position-only file."""
    path, _ = pose_file(tmp_path, rows=20)
    table = pd.read_csv(path)
    table.drop(columns=["qz"]).to_csv(path, index=False)
    with pytest.raises(DataError, match=r"pose.csv: orientation column\(s\) qw, qx, qy, but missing qz"):
        load_table(path, robot=AD_HOC)
    table.assign(L=1000.0).to_csv(path, index=False)
    with pytest.raises(DataError, match=r"a cable file \(it has L\) takes no orientations"):
        load_table(path, robot=AD_HOC)


def test_a_quaternion_that_is_not_unit_is_refused_with_its_row(tmp_path):
    path, _ = pose_file(tmp_path, rows=20, quaternion_scale=1.01)
    with pytest.raises(DataError, match=r"pose.csv, row 2, columns qw, qx, qy, qz: the orientation is no unit "
                                        r"quaternion \(norm 1.01\)"):
        load_table(path, robot=AD_HOC)


def test_the_orientations_make_the_pose_model_more_accurate_than_positions_alone():
    """On the same 6-DoF data (irb120-pose), LM with the pose model ends closer to the true arm than with the
    positions only: the orientation rows fix the wrist parameters the reflector's positions leave loose."""
    from bench.data.scenarios import lookup
    from bench.experiment.cells import method_cell
    from bench.experiment.protocol import Protocol, make_cases

    dataset = lookup("irb120-pose").dataset(seed=0)
    errors = {}
    for model in ("pose", "position"):
        protocol = Protocol(model=model)
        cells = [method_cell(dataset, case, "lm", protocol) for case in make_cases(len(dataset), protocol)[:3]]
        errors[model] = sorted(c.record.param_err_ident_angle_deg for c in cells)[1]
    assert errors["pose"] < 0.8 * errors["position"], errors


def test_a_urdf_robot_measured_by_a_tracker_gets_the_tracker_frame(tmp_path, capsys):
    """``--robot arm7 --model position``: the URDF chain gains the base group and a reflector point
    (``with_frames``), and a tracker file of it calibrates to the noise; ``--truth`` (a DH table) is refused on a
    chain by name."""
    from kinematics import robot_from_spec
    from kinematics.chain import with_frames

    robot = with_frames(robot_from_spec("arm7"))
    assert robot.order[-9:] == ("base_x", "base_y", "base_z", "base_rz", "base_ry", "base_rx", "tool_x", "tool_y",
                                "tool_z")
    data = Simulator(measurement="position", ranges_deg=((-120, 120),) * 7, frame=FRAME).dataset(
        robot, torch.Generator().manual_seed(6), 300, 0.02, "arm7-tracker")
    table = pd.DataFrame(torch.rad2deg(data.q).numpy(), columns=[f"q{i}" for i in range(1, 8)])
    table[["x", "y", "z"]] = data.measured.numpy()
    path = tmp_path / "arm7.csv"
    table.to_csv(path, index=False)
    out = tmp_path / "run"
    argv = ["run", "--data", str(path), "--robot", "arm7", "--model", "position", "--cases", "1", "--case-size",
            "200", "--methods", "lm", "--quiet"]
    assert main([*argv, "--out", str(out)]) == 0
    rmse = pd.read_csv(out / "records.csv").set_index("method")["rmse"]
    assert rmse["before"] > 0.2 and rmse["lm"] < 0.03
    truth = tmp_path / "truth.toml"
    truth.write_text("a = [0]\nd = [0]\nalpha = [0]\ntheta_offset = [0]\nport = [0, 0, 0]\n")
    capsys.readouterr()
    assert main([*argv, "--truth", str(truth), "--out", str(tmp_path / "t")]) == 2
    assert "a truth file holds a DH table, but robot 'arm7' is a urdf chain" in capsys.readouterr().err


@pytest.mark.parametrize("form", ["rotvec", "rpy", "matrix"])
def test_every_orientation_form_reads_the_same_rotations(form, tmp_path):
    """``--orientation rotvec|rpy|matrix`` (issue 28): the same orientations written as a rotation vector (degrees),
    roll-pitch-yaw about the fixed axes x, y, z (degrees, as ROS) or the matrix by rows read back to the quaternion
    file's rotations; the quaternion columns under another form's flag, and a matrix that is no rotation, are
    refused naming the flag and the row."""
    from bench.data.files import ORIENTATION_COLUMNS, DataOptions

    path, data = pose_file(tmp_path, rows=20)
    table = pd.read_csv(path)
    rotation = Rotation.from_matrix(data.orientations.numpy())
    values = {"rotvec": rotation.as_rotvec(degrees=True), "rpy": rotation.as_euler("xyz", degrees=True),
              "matrix": rotation.as_matrix().reshape(-1, 9)}[form]
    other = table.drop(columns=["qw", "qx", "qy", "qz"])
    other[list(ORIENTATION_COLUMNS[form])] = values
    written = tmp_path / f"{form}.csv"
    other.to_csv(written, index=False)
    dataset = load_table(written, robot=AD_HOC, options=DataOptions(orientation=form))
    torch.testing.assert_close(dataset.orientations, data.orientations, atol=1e-9, rtol=0)
    if form == "rpy":  # ROS: R = Rz(yaw) Ry(pitch) Rx(roll)
        roll, pitch, yaw = (math.radians(v) for v in values[0])
        by_hand = (Rotation.from_euler("z", yaw) * Rotation.from_euler("y", pitch) * Rotation.from_euler("x", roll))
        torch.testing.assert_close(dataset.orientations[0], torch.from_numpy(by_hand.as_matrix()), atol=1e-9, rtol=0)
    with pytest.raises(DataError, match="for a quat orientation give --orientation quat"):
        load_table(path, robot=AD_HOC, options=DataOptions(orientation=form))
    if form == "matrix":
        other.loc[3, "r11"] += 0.1
        other.to_csv(written, index=False)
        with pytest.raises(DataError, match=r"matrix.csv, row 5, columns r11, .*no rotation matrix"):
            load_table(written, robot=AD_HOC, options=DataOptions(orientation=form))


def test_a_tracker_file_in_another_length_unit_is_refused(tmp_path):
    """x, y, z in metres read as millimetres (issue 31): the measured points move a thousandth as far as the robot's
    flange between the same rows, whatever the tracker's frame; refused with the flag to give, read with it."""
    from bench.data.files import DataOptions

    path, data = pose_file(tmp_path, rows=60)
    table = pd.read_csv(path)
    table[["x", "y", "z"]] /= 1000
    table.to_csv(path, index=False)
    with pytest.raises(DataError, match=r"move 0.00\d+ × as far as the robot's flange .* look like metres: read them "
                                        r"with --length-unit m"):
        load_table(path, robot=AD_HOC)
    dataset = load_table(path, robot=AD_HOC, options=DataOptions(length_unit="m"))
    torch.testing.assert_close(dataset.measured, data.measured, atol=1e-9, rtol=0)


def test_a_reflector_a_decimetre_from_the_flange_is_reached_without_a_start(tmp_path, capsys):
    """``--tool x,y,z`` (issue 28): a reflector 120 mm out along the flange's z, given no start, is pre-fitted with the
    tracker's frame (:meth:`kinematics.measurement.PositionModel.fit_frame_and_tool`) and moves within the tool
    group's own bounds (±200 mm, not the arm's ±5 mm): the fit reaches the noise floor as one started at the tool
    point does, with no frame or tool parameter on a bound (``dd6``, which only its sum with ``tool_z`` determines,
    may rest on its ±5 mm). ``--tool`` on a cable model, or not three numbers, is a usage error."""
    from bench.experiment.identify import bound_half_width, on_a_bound

    data = Simulator(measurement="position", ranges_deg=ROBOTCALI_JOINT_RANGES_DEG,
                     frame=(*FRAME, ("tool_z", 120.0))).dataset(AD_HOC, torch.Generator().manual_seed(6), 200, 0.02,
                                                                 "reflector")
    table = pd.DataFrame(torch.rad2deg(data.q).numpy(), columns=[f"q{i}" for i in range(1, 7)])
    table[["x", "y", "z"]] = data.measured.numpy()
    path = tmp_path / "reflector.csv"
    table.to_csv(path, index=False)
    argv = ["run", "--data", str(path), "--model", "position", "--cases", "2", "--case-size", "100", "--methods",
            "lm", "--stop", "relative", "--quiet"]
    kinds = dict(zip(AD_HOC.order, (kind for _, kind in AD_HOC.parameters)))
    for label, extra in (("flange", []), ("tool", ["--tool", "0,0,120"])):
        assert main([*argv, *extra, "--out", str(tmp_path / label)]) == 0
        records = pd.read_csv(tmp_path / label / "records.csv")
        assert records.loc[records["method"] == "lm", "rmse"].max() < 0.03, label  # noise 0.02 mm per axis
        params = pd.read_csv(tmp_path / label / "params.csv")
        start, fit = (params[params["method"] == m].set_index("case")[list(kinds)] for m in ("before", "lm"))
        half = pd.Series({name: bound_half_width(name, kind) for name, kind in kinds.items()})
        assert half["tool_z"] == 200.0 and half["base_rz"] == 180.0 and half["dd6"] == 5.0
        if label == "flange":  # the start is the pre-fit: within millimetres of the reflector and the tracker
            assert (start["tool_z"] - 120.0).abs().max() < 15.0 and (start["base_x"] - 1200.0).abs().max() < 5.0
        on_bound = {name for case in fit.index for name, hit in zip(kinds, on_a_bound(
            fit.loc[case].to_numpy(float), (start.loc[case] - half).to_numpy(float),
            (start.loc[case] + half).to_numpy(float)).tolist()) if hit}
        assert on_bound <= {"dd6"}, (label, on_bound)
    for extra, message in ((["--tool", "0,0"], "--tool takes x,y,z in mm"),
                           (["--tool", "0,0,120", "--model", "cable"], "--tool gives a tracker's measured point")):
        assert main([*argv, *extra, "--out", str(tmp_path / "bad")]) == 2
        assert message in capsys.readouterr().err
