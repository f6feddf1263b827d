"""Kinematics: FK against hand-worked values, an independent numpy chain and
pytorch-kinematics; the RobotCali facts; Jacobians against finite differences and
autodiff; robots from TOML; the parameter layout; the compile switch."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import pytorch_kinematics as pk
import torch

import kinematics.ahead_of_time as compiled
import kinematics.fk as fk
from kinematics import (
    ANCHOR,
    ANGLE,
    IRB120,
    LENGTH,
    CableModel,
    DHTable,
    ParameterLayout,
    PoseSet,
    PositionModel,
    batched_jacobian,
    nominal_positions,
    positions,
    robot_from_spec,
)
from kinematics.cable_kernels import CABLE_RESIDUALS
from kinematics.fk import flange_jacobian
from kinematics.simulate import (
    ROBOTCALI_ANCHOR_MM,
    ROBOTCALI_JOINT_RANGES_DEG,
    random_joint_angles,
    random_truth,
    simulate_cable_lengths,
)

ROBOTS = Path(__file__).parent / "robots"
WIDE_DEG = ((-170, 170), (-65, 110), (-90, 70), (-160, 160), (-120, 120), (-180, 180))


def deg(*values: float) -> torch.Tensor:
    return torch.deg2rad(torch.tensor([values], dtype=torch.float64))


def random_deviations(p: int, batch: int, seed: int, scale: float = 1.0) -> torch.Tensor:
    """``(batch, p)`` in the layout's order: ``scale`` × (σ = 1 mm on lengths and extra
    columns, σ = 1° on angles)."""
    gen = torch.Generator().manual_seed(seed)
    n = p // 4
    sigma = torch.tensor([1.0] * 2 * n + [math.radians(1.0)] * 2 * n + [1.0] * (p - 4 * n), dtype=torch.float64)
    return scale * sigma * torch.randn(batch, p, generator=gen, dtype=torch.float64)


def reference_flange(robot: DHTable, q: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Paper eq. 2–5 with plain 4×4 numpy matrices: ``q: (N, n)`` rad, ``x: (4n,)`` → ``(N, 3)``."""
    n = robot.n_joints
    out = []
    for qk in q:
        t = np.eye(4)
        for i in range(n):
            a, d = robot.a[i] + x[i], robot.d[i] + x[n + i]
            al, th = robot.alpha[i] + x[2 * n + i], qk[i] + robot.theta_offset[i] + x[3 * n + i]
            ct, st, ca, sa = math.cos(th), math.sin(th), math.cos(al), math.sin(al)
            t = t @ np.array([
                [ct, -st * ca, st * sa, a * ct],
                [st, ct * ca, -ct * sa, a * st],
                [0.0, sa, ca, d],
                [0.0, 0.0, 0.0, 1.0],
            ])
        out.append(t[:3, 3])
    return np.array(out)


# --------------------------------------------------------------------------- FK, by hand

@pytest.mark.parametrize(
    "q_deg, expected",
    [
        # home: wrist centre at (302 + 72, 0, 290 + 270 + 70)
        ((0, 0, 0, 0, 0, 0), (374.0, 0.0, 630.0)),
        # base turned a quarter: the same point swung onto +y
        ((90, 0, 0, 0, 0, 0), (0.0, 374.0, 630.0)),
        # upper arm forward and level: elbow at x = 270 (+70 offset), forearm + flange hang down 374
        ((0, 90, 0, 0, 0, 0), (340.0, 0.0, 290.0 - 374.0)),
        # wrist bent down: flange 72 below the wrist centre (302, 0, 630)
        ((0, 0, 0, 0, 90, 0), (302.0, 0.0, 558.0)),
        # joint 4 and 6 turn about the flange axis at home: no motion of the flange centre
        ((0, 0, 0, 37, 0, -81), (374.0, 0.0, 630.0)),
    ],
)
def test_irb120_fk_hand_worked(q_deg, expected):
    p = nominal_positions(PoseSet.from_angles(IRB120, deg(*q_deg)))[0]
    torch.testing.assert_close(p, torch.tensor(expected, dtype=torch.float64), atol=1e-9, rtol=0)


def test_fk_matches_numpy_chain_with_deviations():
    gen = torch.Generator().manual_seed(3)
    q = random_joint_angles(25, WIDE_DEG, gen)
    x = random_deviations(24, 4, seed=4, scale=10.0)  # far from nominal: 10 mm, 10°
    got = positions(PoseSet.from_angles(IRB120, q), x)  # (4, 25, 3)
    for b in range(4):
        want = reference_flange(IRB120, q.numpy(), x[b].numpy())
        np.testing.assert_allclose(got[b].numpy(), want, atol=1e-9, rtol=0)


def test_extra_columns_are_ignored_and_shapes():
    gen = torch.Generator().manual_seed(5)
    poses = PoseSet.from_angles(IRB120, random_joint_angles(7, WIDE_DEG, gen))
    x = random_deviations(27, 3, seed=6)
    assert positions(poses, x).shape == (3, 7, 3)
    assert positions(poses, x[:1]).shape == (1, 7, 3)
    torch.testing.assert_close(positions(poses, x), positions(poses, x[:, :24]), atol=0, rtol=0)
    px, py, pz = fk.flange_components(poses, x)
    assert px.shape == py.shape == pz.shape == (3, 7)
    assert nominal_positions(poses).shape == (7, 3)


def test_pose_set_checks_and_subset():
    with pytest.raises(ValueError, match=r"\(N, 6\)"):
        PoseSet.from_angles(IRB120, torch.zeros(4, 5))
    gen = torch.Generator().manual_seed(7)
    poses = PoseSet.from_angles(IRB120, random_joint_angles(10, WIDE_DEG, gen))
    assert poses.cos_theta.shape == (6, 10) and poses.cos_theta.is_contiguous()
    sub = poses.subset(torch.tensor([8, 2, 5]))
    x = random_deviations(24, 2, seed=8)
    torch.testing.assert_close(positions(sub, x), positions(poses, x)[:, [8, 2, 5]], atol=0, rtol=0)
    assert len(poses.subset(slice(0, 4))) == 4


# --------------------------------------------------------------------------- pytorch-kinematics

def pk_chain(robot: DHTable, x: np.ndarray):
    """A pytorch-kinematics chain of ``robot`` with deviations ``x: (4n,)``, built with its
    Frame/Joint/Link API in float64: per joint a revolute joint about z whose offset is
    ``Rz(θ offset + δθ)``, then a fixed joint ``Tz(d) Tx(a) Rx(α)`` – eq. 2's
    ``Rz(θ) Tz(d) Tx(a) Rx(α)``. (Its URDF reader parses origins in float32, ~1e-5 mm.)"""
    n, x = robot.n_joints, [float(v) for v in x]

    def transform(matrix: np.ndarray):
        return pk.Transform3d(matrix=torch.tensor(matrix, dtype=torch.float64), dtype=torch.float64)

    def rot_z(t: float) -> np.ndarray:
        return np.array([[math.cos(t), -math.sin(t), 0, 0], [math.sin(t), math.cos(t), 0, 0],
                         [0, 0, 1, 0], [0, 0, 0, 1]])

    def rot_x(t: float) -> np.ndarray:
        return np.array([[1, 0, 0, 0], [0, math.cos(t), -math.sin(t), 0],
                         [0, math.sin(t), math.cos(t), 0], [0, 0, 0, 1]])

    root = pk.Frame("link0", link=pk.Link("link0"), joint=pk.Joint("base", dtype=torch.float64))
    parent = root
    for i in range(n):
        a, d = robot.a[i] + x[i], robot.d[i] + x[n + i]
        alpha, offset = robot.alpha[i] + x[2 * n + i], robot.theta_offset[i] + x[3 * n + i]
        slide = np.eye(4)
        slide[0, 3], slide[2, 3] = a, d
        turn = pk.Frame(f"turn{i + 1}", link=pk.Link(f"turn{i + 1}"), joint=pk.Joint(
            f"q{i + 1}", offset=transform(rot_z(offset)), joint_type="revolute", axis=(0.0, 0.0, 1.0),
            dtype=torch.float64))
        link = pk.Frame(f"link{i + 1}", link=pk.Link(f"link{i + 1}"), joint=pk.Joint(
            f"dh{i + 1}", offset=transform(slide @ rot_x(alpha)), joint_type="fixed", dtype=torch.float64))
        parent.add_child(turn)
        turn.add_child(link)
        parent = link
    return pk.SerialChain(pk.Chain(root, dtype=torch.float64), f"link{n}", dtype=torch.float64)


@pytest.mark.parametrize("robot_spec", ["irb120", str(ROBOTS / "planar3.toml")])
def test_fk_matches_pytorch_kinematics(robot_spec):
    robot = robot_from_spec(robot_spec)
    n = robot.n_joints
    gen = torch.Generator().manual_seed(11)
    q = random_joint_angles(40, WIDE_DEG[:n], gen)
    x = random_deviations(4 * n, 3, seed=12, scale=5.0)
    ours = positions(PoseSet.from_angles(robot, q), x)  # (3, 40, 3)
    for b in range(3):
        chain = pk_chain(robot, x[b].numpy())
        assert chain.get_joint_parameter_names() == [f"q{i + 1}" for i in range(n)]
        theirs = chain.forward_kinematics(q).get_matrix()[:, :3, 3]  # (40, 3)
        torch.testing.assert_close(ours[b], theirs, atol=1e-9, rtol=0)


# --------------------------------------------------------------------------- RobotCali facts

@pytest.fixture(scope="module")
def robotcali(robotcali_new):
    """The 1042 rows of RobotCali-new read directly with pandas (not through bench)."""
    frame = pd.read_excel(robotcali_new, sheet_name="Sheet1", engine="calamine")
    q = torch.tensor(np.deg2rad(frame[[f"q{i}" for i in range(1, 7)]].to_numpy(float)))
    xyz = torch.tensor(frame[["x", "y", "z"]].to_numpy(float))
    lengths = torch.tensor(frame["L"].to_numpy(float))
    return PoseSet.from_angles(IRB120, q), xyz, lengths


def test_robotcali_controller_positions_match_nominal_fk(robotcali):
    poses, xyz, _ = robotcali
    assert len(poses) == 1042
    error = nominal_positions(poses) - xyz  # (1042, 3)
    distance = error.norm(dim=1)
    corrupt = torch.nonzero(distance > 10).flatten().tolist()
    assert corrupt == [950], "exactly one corrupt row, data row 950"
    assert 95 < abs(float(error[950, 2])) < 103 and float(error[950, :2].abs().max()) < 1
    good = distance <= 10
    rms = float(error[good].square().sum(1).mean().sqrt())
    assert 0.1 < rms < 0.6, f"RMS {rms:.3f} mm: angles rounded to 0.1° give about 0.4 mm"


def test_robotcali_anchor_fit_and_rank(robotcali):
    poses, _, lengths = robotcali
    model = CableModel(poses, lengths)
    anchor = model.fit_anchor()
    torch.testing.assert_close(anchor, torch.tensor(ROBOTCALI_ANCHOR_MM, dtype=torch.float64), atol=0.05, rtol=0)
    x0 = model.layout.x0(anchor)[None]
    rmse = float(model.residuals(x0).square().mean().sqrt())
    assert abs(rmse - 2.63) < 0.005
    # a least-squares anchor: the residual is orthogonal to the anchor columns
    jac = model.jacobian(x0)[0]  # (1042, 27)
    assert float((jac[:, 24:].T @ model.residuals(x0)[0]).abs().max()) < 1e-6
    # δα6 rotates the flange frame about its own x axis through the flange centre
    assert bool((jac[:, model.layout.names.index("dalpha6")] == 0).all())
    sv = torch.linalg.svdvals(jac)
    assert float(sv[-1] / sv[0]) < 1e-15
    # 7 exact redundancies (δα6; δθ6 with a6 = 0; δd2 ≡ δd3, z1 ∥ z2; δd1 with PEz; δθ1
    # with turning the port about z; ...): rank 20, then a wide gap
    assert int((sv / sv[0] < 1e-12).sum()) == 7
    assert float(sv[19] / sv[0]) > 1e-9


# --------------------------------------------------------------------------- Jacobians

def cable_model(robot: DHTable, n_poses: int, seed: int) -> CableModel:
    gen = torch.Generator().manual_seed(seed)
    q = random_joint_angles(n_poses, WIDE_DEG[: robot.n_joints], gen)
    truth = random_truth(robot, gen)
    return CableModel(PoseSet.from_angles(robot, q), simulate_cable_lengths(robot, q, truth, 0.01, gen))


def position_model(robot: DHTable, n_poses: int, seed: int) -> PositionModel:
    gen = torch.Generator().manual_seed(seed)
    q = random_joint_angles(n_poses, WIDE_DEG[: robot.n_joints], gen)
    measured = (nominal_positions(PoseSet.from_angles(robot, q))
                + torch.randn(n_poses, 3, generator=gen, dtype=torch.float64))
    return PositionModel(PoseSet.from_angles(robot, q), measured)


def central_differences(fn, x: torch.Tensor, step: float = 1e-6) -> torch.Tensor:
    """``fn: (B, p) -> (B, m)`` → ``(B, m, p)`` by central differences."""
    columns = []
    for j in range(x.shape[1]):
        e = torch.zeros_like(x)
        e[:, j] = step
        columns.append((fn(x + e) - fn(x - e)) / (2 * step))
    return torch.stack(columns, dim=-1)


def start(model, batch: int, seed: int) -> torch.Tensor:
    x = random_deviations(model.layout.size, batch, seed)
    if model.layout.with_anchor:
        x[:, model.layout.n_kinematic :] += torch.tensor(ROBOTCALI_ANCHOR_MM, dtype=torch.float64)
    return x


@pytest.mark.parametrize("kind", ["cable", "position"])
@pytest.mark.parametrize("robot_spec", ["irb120", str(ROBOTS / "planar3.toml")])
@pytest.mark.parametrize("batch", [1, 3])
def test_jacobian_against_finite_differences_and_autodiff(kind, robot_spec, batch):
    robot = robot_from_spec(robot_spec)
    model = (cable_model if kind == "cable" else position_model)(robot, 12, seed=21)
    x = start(model, batch, seed=22)
    jac = model.jacobian(x)
    m = len(model.poses) * (1 if kind == "cable" else 3)
    assert jac.shape == (batch, m, model.layout.size) and jac.dtype == torch.float64
    torch.testing.assert_close(jac, central_differences(model.residuals, x), atol=2e-6, rtol=1e-7)
    torch.testing.assert_close(jac, batched_jacobian(model.residuals, x), atol=1e-9, rtol=1e-10)


def test_flange_jacobian_columns():
    gen = torch.Generator().manual_seed(31)
    poses = PoseSet.from_angles(IRB120, random_joint_angles(9, WIDE_DEG, gen))
    x = random_deviations(24, 2, seed=32)
    flange, dp = flange_jacobian(poses, x)
    assert flange.shape == (2, 9, 3) and dp.shape == (2, 9, 3, 24)
    torch.testing.assert_close(flange, positions(poses, x), atol=1e-10, rtol=0)
    # ∂P/∂d1 is the base z axis; ∂P/∂δα6 vanishes (the flange centre is on x6)
    torch.testing.assert_close(dp[..., 6], torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64).expand(2, 9, 3))
    assert bool((dp[..., 17] == 0).all())


def test_chunked_evaluation_equals_one_block(monkeypatch):
    model = cable_model(IRB120, 30, seed=41)
    x = start(model, 11, seed=42)
    whole_r, whole_j = model.residuals(x), model.jacobian(x)
    monkeypatch.setattr(fk, "CHUNK_ELEMENTS", 100)  # 3 rows of 30 poses per block
    monkeypatch.setattr(fk, "JACOBIAN_CHUNK_ELEMENTS", 30 * 6 * 36 * 2)  # 2 rows per block
    assert len(fk.row_chunks(x, 30)) == 4
    torch.testing.assert_close(model.residuals(x), whole_r, atol=1e-12, rtol=0)
    torch.testing.assert_close(model.jacobian(x), whole_j, atol=1e-12, rtol=0)


# --------------------------------------------------------------------------- measurement models

def test_cable_residuals_are_distance_minus_length():
    model = cable_model(IRB120, 15, seed=51)
    x = start(model, 4, seed=52)
    p = positions(model.poses, x)  # (4, 15, 3)
    expected = (p - x[:, None, 24:]).norm(dim=-1) - model.lengths
    torch.testing.assert_close(model.residuals(x), expected, atol=1e-10, rtol=0)
    assert model.residuals(x[:1]).shape == (1, 15)
    sub = model.subset(torch.tensor([3, 9]))
    torch.testing.assert_close(sub.residuals(x), model.residuals(x)[:, [3, 9]], atol=1e-12, rtol=0)


def test_noise_free_truth_has_zero_residual():
    gen = torch.Generator().manual_seed(61)
    truth = random_truth(IRB120, gen)
    q = random_joint_angles(20, ROBOTCALI_JOINT_RANGES_DEG, gen)
    model = CableModel(PoseSet.from_angles(IRB120, q), simulate_cable_lengths(IRB120, q, truth, 0.0, gen))
    assert float(model.residuals(truth.x[None]).abs().max()) < 1e-10
    # the truth is realistic: within three sigma, well inside the default bounds
    lower, upper = model.layout.bounds(model.layout.x0(torch.tensor(ROBOTCALI_ANCHOR_MM)))
    assert bool(((truth.x > lower) & (truth.x < upper)).all())


def test_position_model_layout_and_order():
    model = position_model(IRB120, 5, seed=71)
    x = random_deviations(24, 2, seed=72)
    r = model.residuals(x)
    assert r.shape == (2, 15) and model.layout.size == 24
    torch.testing.assert_close(r.reshape(2, 5, 3), positions(model.poses, x) - model.measured, atol=1e-12, rtol=0)
    with pytest.raises(ValueError, match="one 3-D point per pose"):
        PositionModel(model.poses, model.measured[:4])
    with pytest.raises(ValueError, match="one cable length per pose"):
        CableModel(model.poses, torch.zeros(4, dtype=torch.float64))


def test_fit_anchor_recovers_a_known_port():
    gen = torch.Generator().manual_seed(81)
    q = random_joint_angles(60, ROBOTCALI_JOINT_RANGES_DEG, gen)
    poses = PoseSet.from_angles(IRB120, q)
    port = torch.tensor([200.0, -400.0, 30.0], dtype=torch.float64)
    model = CableModel(poses, (nominal_positions(poses) - port).norm(dim=1))
    torch.testing.assert_close(model.fit_anchor(), port, atol=1e-8, rtol=0)


def test_a_kept_port_fit_is_the_fit_itself_and_a_copy(monkeypatch):
    """The second fit of the same positions and lengths comes from the per-process store: the one computation's
    numbers kept (equal to a fresh fit on this machine), and a copy (changing it changes nothing later); other
    lengths are another fit."""
    from kinematics import measurement

    monkeypatch.setattr(measurement, "_ANCHOR_FITS", {})
    gen = torch.Generator().manual_seed(82)
    poses = PoseSet.from_angles(IRB120, random_joint_angles(40, ROBOTCALI_JOINT_RANGES_DEG, gen))
    lengths = (nominal_positions(poses) - torch.tensor([150.0, -300.0, 20.0], dtype=torch.float64)).norm(dim=1)
    model = CableModel(poses, lengths)
    first = model.fit_anchor()
    assert len(measurement._ANCHOR_FITS) == 1
    first += 1.0  # the caller's copy
    again = model.fit_anchor()
    assert torch.equal(again, model._fit_anchor(nominal_positions(poses), 20)) and not torch.equal(again, first)
    other = CableModel(poses, lengths + 0.5).fit_anchor()
    assert len(measurement._ANCHOR_FITS) == 2 and not torch.equal(other, again)


# --------------------------------------------------------------------------- robots as data

def test_planar_arm_from_toml_hand_checked():
    robot = DHTable.from_toml(ROBOTS / "planar3.toml")
    assert robot.name == "planar 3R" and robot.n_joints == 3
    q = deg(0, 0, 0)[0], deg(90, 0, 0)[0], deg(0, 90, -90)[0], deg(30, 60, 90)[0]
    p = nominal_positions(PoseSet.from_angles(robot, torch.stack(q)))
    expected = torch.tensor([
        [230.0, 0.0, 0.0],
        [0.0, 230.0, 0.0],
        [150.0, 80.0, 0.0],
        [100 * math.cos(math.pi / 6) - 50.0, 100 * 0.5 + 80.0, 0.0],  # links at 30°, 90°, 180°
    ], dtype=torch.float64)
    torch.testing.assert_close(p, expected, atol=1e-10, rtol=0)
    layout = CableModel(PoseSet.from_angles(robot, torch.stack(q)), torch.ones(4, dtype=torch.float64)).layout
    assert layout.size == 15 and layout.names[:3] == ("da1", "da2", "da3") and layout.names[-1] == "PEz"


def test_irb120_toml_equals_preset():
    assert DHTable.from_toml(ROBOTS / "irb120.toml") == IRB120
    assert robot_from_spec("IRB 120") is IRB120 and robot_from_spec("abb-irb120") is IRB120
    assert robot_from_spec(str(ROBOTS / "planar3.toml")).n_joints == 3


GOOD = 'a = [1, 2]\nd = [0, 0]\nalpha = [0, 90]\ntheta_offset = [0, 0]\n'


@pytest.mark.parametrize(
    "text, key",
    [
        ('a = [1, 2]\nd = [0, 0]\nalpha = [0, 90]\n', "theta_offset"),  # missing
        (GOOD.replace("d = [0, 0]", 'd = [0, "zero"]'), "'d'"),  # not a number
        (GOOD.replace("alpha = [0, 90]", "alpha = 90"), "'alpha'"),  # not a list
        (GOOD.replace("a = [1, 2]", "a = [1, nan]"), "'a'"),  # not finite
        (GOOD.replace("a = [1, 2]", "a = [true, 2]"), "'a'"),  # a bool is no length
        (GOOD.replace("d = [0, 0]", "d = [0, 0, 0]"), "'d'"),  # column lengths differ
        (GOOD + "alpah = [0, 0]\n", "alpah"),  # a typo is no silent extra key
        (GOOD + "name = 3\n", "'name'"),
        ("a = [1, 2\n", "TOML"),  # syntax
        ("a = []\nd = []\nalpha = []\ntheta_offset = []\n", "no joints"),
    ],
)
def test_bad_robot_file_names_the_file_and_key(tmp_path, text, key):
    path = tmp_path / "arm.toml"
    path.write_text(text)
    with pytest.raises(ValueError) as err:
        DHTable.from_toml(path)
    assert str(path) in str(err.value) and key in str(err.value)


def test_missing_robot_file(tmp_path):
    with pytest.raises(ValueError, match="robot file not found"):
        robot_from_spec(str(tmp_path / "none.toml"))


# --------------------------------------------------------------------------- parameter layout

def test_parameter_layout_names_kinds_bounds():
    layout = ParameterLayout(6)
    assert layout.size == 27 and layout.n_kinematic == 24
    assert layout.names[:6] == tuple(f"da{i}" for i in range(1, 7))
    assert layout.names[6:12] == tuple(f"dd{i}" for i in range(1, 7))
    assert layout.names[12:18] == tuple(f"dalpha{i}" for i in range(1, 7))
    assert layout.names[18:24] == tuple(f"dtheta{i}" for i in range(1, 7))
    assert layout.names[24:] == ("PEx", "PEy", "PEz")
    assert layout.kinds == (LENGTH,) * 12 + (ANGLE,) * 12 + (ANCHOR,) * 3
    anchor = torch.tensor([240.0, -450.0, 10.0], dtype=torch.float64)
    x0 = layout.x0(anchor)
    assert bool((x0[:24] == 0).all()) and torch.equal(x0[24:], anchor)
    lower, upper = layout.bounds(x0)
    half = upper - x0
    torch.testing.assert_close(lower, x0 - half, atol=1e-12, rtol=0)
    assert bool((half[:12] == 5.0).all()) and bool((half[24:] == 5.0).all())
    torch.testing.assert_close(half[12:24], torch.full((12,), math.radians(8.0), dtype=torch.float64))
    with pytest.raises(ValueError, match="anchor"):
        layout.x0()
    bare = ParameterLayout(6, with_anchor=False)
    assert bare.size == 24 and ANCHOR not in bare.kinds and bare.x0().shape == (24,)


def test_display_units_round_trip():
    layout = ParameterLayout(6)
    x = random_deviations(27, 2, seed=91)
    shown = layout.to_display(x)
    torch.testing.assert_close(shown[:, 12:24], torch.rad2deg(x[:, 12:24]))
    assert torch.equal(shown[:, :12], x[:, :12]) and torch.equal(shown[:, 24:], x[:, 24:])
    torch.testing.assert_close(layout.from_display(shown), x, atol=1e-15, rtol=1e-15)
    assert layout.to_display(x[0]).shape == (27,)


# --------------------------------------------------------------------------- compile switch (no compiling here)

@pytest.mark.parametrize("value, mode", [("", None), ("auto", "auto"), ("1", "auto"), ("ON", "auto"), ("0", "off"),
                                         ("no", "off")])
def test_compile_mode_from_environment(monkeypatch, value, mode):
    if value:
        monkeypatch.setenv(compiled.COMPILE_ENV, value)
        assert compiled.compile_mode() == mode
    else:
        monkeypatch.delenv(compiled.COMPILE_ENV, raising=False)
        assert compiled.compile_mode() == "auto"


def test_bad_compile_mode(monkeypatch):
    monkeypatch.setenv(compiled.COMPILE_ENV, "sometimes")
    with pytest.raises(ValueError, match=compiled.COMPILE_ENV):
        compiled.compile_mode()
    with pytest.raises(ValueError, match="compile mode"):
        CABLE_RESIDUALS.wants((torch.zeros(2),), mode="fast")


def test_model_compile_mode_is_kept_by_subset():
    model = CableModel(cable_model(IRB120, 8, seed=111).poses, torch.ones(8, dtype=torch.float64), compile_mode="off")
    assert model.subset(slice(0, 3)).compile_mode == "off"
    with pytest.raises(ValueError, match="compile_mode"):
        CableModel(model.poses, model.lengths, compile_mode="fast")


def test_linearize_equals_residuals_and_jacobian():
    """The one-pass residuals and Jacobian of the row-wise filters match the separate calls."""
    gen = torch.Generator().manual_seed(11)
    truth = random_truth(IRB120, gen)
    q = random_joint_angles(20, ROBOTCALI_JOINT_RANGES_DEG, gen)
    model = CableModel(PoseSet.from_angles(IRB120, q), simulate_cable_lengths(IRB120, q, truth, 0.05, gen))
    x = truth.x + 0.01 * torch.randn(3, truth.x.numel(), generator=gen, dtype=torch.float64)
    r, jac = model.linearize(x)
    assert torch.allclose(r, model.residuals(x), rtol=0, atol=1e-10)
    assert torch.allclose(jac, batched_jacobian(model.residuals, x), rtol=0, atol=1e-9)


def test_filters_update_one_coordinate_of_a_position_model_at_a_time():
    """A position model gives three residual rows per pose; Problem.restricted selects residual rows, so
    the filters (one measurement per update) run on it and recover a planted deviation."""
    from kinematics.simulate import random_truth
    from optimizers import Problem, StopRule, make
    from optimizers.run import run_one

    gen = torch.Generator().manual_seed(5)
    q = random_joint_angles(40, WIDE_DEG[:6], gen)
    poses = PoseSet.from_angles(IRB120, q)
    truth = random_truth(IRB120, gen).x[:24]
    model = PositionModel(poses, positions(poses, truth[None])[0])
    problem = Problem.from_model(model, torch.zeros(24, dtype=torch.float64))
    rows = torch.tensor([0, 4, 119, 58])
    point = 0.01 * torch.randn(1, 24, generator=gen, dtype=torch.float64)
    assert torch.equal(problem.restricted(rows).residuals(point)[0], problem.residuals(point)[0, rows])
    assert torch.equal(problem.restricted(rows).jacobian(point)[0], problem.jacobian(point)[0, rows])
    for spec in ("ekf", "ukf"):
        # 40 passes: the EKF is at 1e-4 mm by then (200 passes, 2e-5 mm, took 21 s), the UKF stops at 18
        outcome = run_one(make(spec), problem.fresh(), StopRule.relative(rtol=1e-6, window=5, max_iter=40), 0)
        assert outcome.status != "failed", outcome.message
        assert float(model.residuals(outcome.result.x[None]).square().mean().sqrt()) < 1e-3, spec
