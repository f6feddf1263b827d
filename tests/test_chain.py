"""Kinematic chains (kinematics.chain): the DH, Hayati and MDH chains reproduce the DH table, Hayati's tilt against a
hand-built matrix product, the closed-form Jacobian against autograd, prismatic joints, the base and tool groups
against scipy, URDF export of calibrated chains against pytorch-kinematics in float64, and the errors."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from pk_float64 import pk_float64_chain, pk_frames
from scipy.spatial.transform import Rotation

from bench.data.scenarios import lookup
from bench.tasks.calibrate import calibrate
from kinematics.chain import (
    Chain,
    Step,
    chain_jacobian,
    chain_origins,
    dh_chain,
    mdh_chain,
    parameterise,
    urdf_chain,
)
from kinematics.fk import PoseSet, flange_jacobian, point_jacobian, positions
from kinematics.loaders import robot_from_spec
from kinematics.robot import IRB120, UR5, DHTable, ParameterLayout
from kinematics.urdf import read_urdf, write_urdf
from optimizers import ParameterMask, StopRule

F64_MM = 1e-9
"""The float64 target: max position error in mm."""
TABLES = {"irb120": IRB120, "ur5": UR5}
TOOL_MM = (30.0, 0.0, 80.0)
PAPER_STOP = StopRule(tol=1e-3, max_iter=60, patience=1, rule="paper")
"""The paper's stop rule ("Experimental verifications"): the defaults of StopRule, spelt out."""


def random_angles(n: int, count: int = 200, seed: int = 0) -> torch.Tensor:
    """``(count, n)`` joint angles uniform in ±π, float64, seeded."""
    gen = torch.Generator().manual_seed(seed)
    return (2.0 * torch.rand(count, n, generator=gen, dtype=torch.float64) - 1.0) * math.pi


def random_deviations(robot, seed: int = 3, batch: int | None = None) -> torch.Tensor:
    """Deviations of ``robot``'s parameters (a chain's or the 24 DH ones of a table): σ = 1 mm on lengths,
    0.3° on angles; ``(p,)`` or ``(batch, p)``."""
    kinds = ParameterLayout.of(robot, with_anchor=False).kinds
    sigma = torch.tensor([math.radians(0.3) if k == "angle" else 1.0 for k in kinds], dtype=torch.float64)
    gen = torch.Generator().manual_seed(seed)
    shape = (len(kinds),) if batch is None else (batch, len(kinds))
    return sigma * torch.randn(*shape, generator=gen, dtype=torch.float64)


def fk(robot, q: torch.Tensor, x: torch.Tensor | None = None) -> torch.Tensor:
    """calbench's tool positions ``(N, 3)`` mm of ``robot`` (table or chain) at deviations ``x: (≥p,)`` (zero)."""
    if x is None:
        x = torch.zeros(ParameterLayout.of(robot, with_anchor=False).size, dtype=torch.float64)
    return positions(PoseSet.from_angles(robot, q), x[None])[0]


def max_error(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a - b).abs().max())


# --------------------------------------------------------------------------- an independent 4x4 reference

def rot(axis: int, angle) -> np.ndarray:
    """``(..., 4, 4)`` rotation about coordinate ``axis`` by ``angle`` (scalar or array), written out per axis."""
    angle = np.asarray(angle, dtype=np.float64)
    c, s, one, zero = np.cos(angle), np.sin(angle), np.ones_like(angle), np.zeros_like(angle)
    rows = {0: [[one, zero, zero], [zero, c, -s], [zero, s, c]],
            1: [[c, zero, s], [zero, one, zero], [-s, zero, c]],
            2: [[c, -s, zero], [s, c, zero], [zero, zero, one]]}[axis]
    matrix = np.zeros((*angle.shape, 4, 4))
    matrix[..., :3, :3] = np.moveaxis(np.array(rows), (0, 1), (-2, -1))
    matrix[..., 3, 3] = 1.0
    return matrix


def trans(axis: int, length: float) -> np.ndarray:
    matrix = np.eye(4)
    matrix[axis, 3] = length
    return matrix


def hayati_reference(table: DHTable, named: dict[str, float], q: torch.Tensor, tilt_axis: int = 1) -> np.ndarray:
    """Tool positions ``(N, 3)``: ``Π_i Rz(q_i + o_i + δθ_i) Tz(d_i + δd_i) Tx(a_i + δa_i) Rx(α_i + δα_i) R(β_i)``,
    deviations by name (absent: 0), ``R`` a rotation about ``tilt_axis`` (Hayati's: ``y``)."""
    qn = q.numpy()
    frame = np.broadcast_to(np.eye(4), (len(qn), 4, 4))
    for i in range(table.n_joints):
        k = i + 1
        get = lambda sym: named.get(f"d{sym}{k}", 0.0)
        link = (rot(2, qn[:, i] + table.theta_offset[i] + get("theta")) @ trans(2, table.d[i] + get("d"))
                @ trans(0, table.a[i] + get("a")) @ rot(0, table.alpha[i] + get("alpha")) @ rot(tilt_axis, get("beta")))
        frame = frame @ link
    return frame[:, :3, 3]


# --------------------------------------------------------------------------- pytorch-kinematics in float64
# copied from tests/test_urdf.py (test modules do not import each other: tests/ is not a package)

# --------------------------------------------------------------------------- 1. DH, Hayati, MDH = the table

@pytest.mark.parametrize("case", sorted(TABLES))
def test_chains_at_zero_deviation_are_the_dh_table(case):
    """DH, Hayati and MDH chains of a table, at zero deviation, give the table's flange positions to 1e-9 mm."""
    table = TABLES[case]
    q = random_angles(6, seed=1)
    reference = fk(table, q)
    assert float(reference.norm(dim=1).min()) > 10.0, "the flange is away from the base: a real comparison"
    chains = {"dh": dh_chain(table), "hayati": dh_chain(table, hayati=True), "mdh": mdh_chain(table)}
    assert {k: c.parameterisation for k, c in chains.items()} == {"dh": "dh", "hayati": "hayati", "mdh": "mdh"}
    for kind, chain in chains.items():
        assert chain.n_joints == 6 and len(chain.order) == 24, kind
        assert max_error(fk(chain, q), reference) <= F64_MM, kind


@pytest.mark.parametrize("case", sorted(TABLES))
def test_dh_chain_with_deviations_is_the_dh_table(case):
    """``dh_chain(table)`` has the DH vector's names in its order, and at random deviations equals the table's FK."""
    table = TABLES[case]
    chain = dh_chain(table)
    assert chain.order == ParameterLayout(6).names[:24]
    assert ParameterLayout.of(chain, with_anchor=True).names == ParameterLayout(6).names
    q, x = random_angles(6, seed=2), random_deviations(table, seed=4)
    reference = fk(table, q, x)
    assert max_error(reference, fk(table, q)) > 0.5, "the deviations move the flange"
    assert max_error(fk(chain, q, x), reference) <= F64_MM


def test_mdh_names_follow_craig():
    """The MDH chain's order is ``da1..dan, dd1.., dalpha1.., dtheta1..`` (Craig's indices; ``a0 = α0`` fixed)."""
    order = mdh_chain(IRB120).order
    assert order == tuple(f"d{sym}{i}" for sym in ("a", "d", "alpha", "theta") for i in range(1, 7))
    assert "da0" not in order and "dalpha0" not in order


# --------------------------------------------------------------------------- 2. Hayati

def test_hayati_replaces_d_by_beta_on_parallel_links():
    """UR5 (α2 = α3 = 0): dbeta2, dbeta3 replace dd2, dd3; IRB 120 (only α2 = 0): dbeta2 replaces dd2."""
    ur5 = dh_chain(UR5, hayati=True).order
    assert {"dbeta2", "dbeta3"} <= set(ur5) and not {"dd2", "dd3"} & set(ur5)
    assert [n for n in ur5 if n.startswith("dbeta")] == ["dbeta2", "dbeta3"]
    assert {"dd1", "dd4", "dd5", "dd6"} <= set(ur5) and len(ur5) == 24
    irb = dh_chain(IRB120, hayati=True).order
    assert [n for n in irb if n.startswith("dbeta")] == ["dbeta2"]
    assert "dd2" not in irb and "dd3" in irb


@pytest.mark.parametrize("case", sorted(TABLES))
def test_hayati_beta_tilts_the_next_axis_about_y(case):
    """A Hayati chain with nonzero β (and other deviations) equals the hand-built product
    ``Rz(θ) Tz(d) Tx(a) Rx(α) Ry(β)`` per link; a tilt about x instead would not match."""
    table = TABLES[case]
    chain = dh_chain(table, hayati=True)
    q = random_angles(6, seed=5)
    x = random_deviations(chain, seed=6)
    x[chain.index["dbeta2"]] = math.radians(0.5)
    named = dict(zip(chain.order, x.tolist()))
    ours = fk(chain, q, x)
    assert max_error(ours, fk(chain, q)) > 1.0, "the deviations move the flange"
    np.testing.assert_allclose(hayati_reference(table, {}, q), fk(table, q).numpy(), atol=F64_MM, rtol=0)
    np.testing.assert_allclose(ours.numpy(), hayati_reference(table, named, q), atol=F64_MM, rtol=0)
    assert np.abs(ours.numpy() - hayati_reference(table, named, q, tilt_axis=0)).max() > 1.0
    only_beta = torch.zeros_like(x)
    only_beta[chain.index["dbeta2"]] = math.radians(0.5)
    np.testing.assert_allclose(fk(chain, q, only_beta).numpy(),
                               hayati_reference(table, {"dbeta2": math.radians(0.5)}, q), atol=F64_MM, rtol=0)
    assert max_error(fk(chain, q, only_beta), fk(chain, q)) > 1.0, "β alone tilts axis 3 and moves the flange"


# --------------------------------------------------------------------------- 3. closed-form Jacobian

JACOBIAN_CHAINS = {
    "ur5-hayati": lambda: dh_chain(UR5, hayati=True),
    "irb120-mdh": lambda: mdh_chain(IRB120),
    "irb120-prismatic": lambda: dh_chain(IRB120, prismatic=(2,)),
    "irb120-frames": lambda: dh_chain(IRB120, base=True, tool=TOOL_MM),
    "arm7-urdf": lambda: robot_from_spec("arm7"),
}


@pytest.mark.parametrize("case", sorted(JACOBIAN_CHAINS))
def test_closed_form_jacobian_equals_autograd(case):
    """``flange_jacobian`` of a chain equals ``torch.func.jacrev`` of its positions to 1e-9, for 3 parameter sets
    at once, and its positions are the kernel's."""
    chain = JACOBIAN_CHAINS[case]()
    assert isinstance(chain, Chain)
    q = random_angles(chain.n_joints, count=40, seed=7)
    if case == "irb120-prismatic":
        q[:, 2] = 300.0 * q[:, 2] / math.pi  # a slide of ±300 mm
    poses = PoseSet.from_angles(chain, q)
    x = random_deviations(chain, seed=8, batch=3)
    tip, dp = flange_jacobian(poses, x)
    p = len(chain.order)
    assert dp.shape == (3, 40, 3, p) and tip.shape == (3, 40, 3)
    torch.testing.assert_close(tip, positions(poses, x), atol=F64_MM, rtol=0)
    full = torch.func.jacrev(lambda xs: positions(poses, xs))(x)  # (B, N, 3, B, p)
    auto = torch.stack([full[b, :, :, b] for b in range(3)])  # rows are independent: the diagonal blocks
    assert float(auto.abs().max()) > 100.0, "derivatives of the size of the arm: a real comparison"
    assert float(full[0, :, :, 1].abs().max()) == 0.0
    torch.testing.assert_close(dp, auto, atol=1e-9, rtol=0)
    assert max_error(dp[0], dp[1]) > 1e-3, "the batch rows are different parameter sets"


def test_chain_jacobian_rotation_is_orthonormal_and_matches_the_table():
    """``chain_jacobian``'s third output is the flange rotation: the DH table's (``point_jacobian``) for a DH chain."""
    q = random_angles(6, count=50, seed=9)
    x = random_deviations(IRB120, seed=10)
    _, _, rotation = chain_jacobian(dh_chain(IRB120), PoseSet.from_angles(dh_chain(IRB120), q), x[None])
    _, _, expected = point_jacobian(PoseSet.from_angles(IRB120, q), x[None], torch.zeros(1, 3, dtype=torch.float64))
    torch.testing.assert_close(rotation, expected, atol=1e-14, rtol=0)


# --------------------------------------------------------------------------- 4. prismatic joints

@pytest.mark.parametrize("joint", [1, 2, 5])
def test_prismatic_joint_adds_to_d(joint):
    """With joint ``j`` prismatic, ``q_j = Δ`` puts the point where the table with ``d_j + Δ`` (and ``q_j = 0``)
    puts it; ``θ_j`` stays at its offset plus ``δθ_j``."""
    chain = dh_chain(IRB120, prismatic=(joint,))
    assert chain.order == ParameterLayout(6).names[:24]
    q = random_angles(6, count=100, seed=11)
    x = random_deviations(IRB120, seed=12)
    seen = []
    for delta in (-40.0, 7.5, 120.0):
        moved = q.clone()
        moved[:, joint] = delta
        shift = torch.zeros(24, dtype=torch.float64)
        shift[6 + joint] = delta  # dd_{j+1}
        table = IRB120.calibrated(x + shift)
        still = q.clone()
        still[:, joint] = 0.0
        ours = fk(chain, moved, x)
        assert max_error(ours, fk(table, still)) <= F64_MM, delta
        seen.append(ours)
    assert max_error(seen[0], seen[2]) > 100.0, "the slide moves the point"


# --------------------------------------------------------------------------- 5. base frame and tool point

BASE = {"base_x": 1500.0, "base_y": -800.0, "base_z": -350.0, "base_rz": 0.6109, "base_ry": 0.2, "base_rx": -0.3}


@pytest.mark.parametrize("mdh", [False, True])
def test_base_and_tool_groups_against_scipy(mdh):
    """Positions with the base group and the tool point are ``t + R·FK_DH(q, tool)`` with ``R`` scipy's
    intrinsic ``ZYX`` (yaw, pitch, roll: URDF's fixed-axis rpy), not another Euler convention."""
    build = mdh_chain if mdh else dh_chain
    chain = build(IRB120, base=True, tool=TOOL_MM)
    names = ("base_x", "base_y", "base_z", "base_rz", "base_ry", "base_rx", "tool_x", "tool_y", "tool_z")
    assert chain.order[24:] == names
    q = random_angles(6, count=100, seed=13)
    x = torch.cat([random_deviations(IRB120, seed=14) if not mdh else torch.zeros(24, dtype=torch.float64),
                   torch.tensor([*BASE.values(), 0.4, -0.7, 1.1], dtype=torch.float64)])
    tool = torch.tensor(TOOL_MM, dtype=torch.float64) + x[-3:]
    tip, _, _ = point_jacobian(PoseSet.from_angles(IRB120, q), x[None, :24], tool[None])  # robot base frame
    yaw, pitch, roll = BASE["base_rz"], BASE["base_ry"], BASE["base_rx"]
    rotation = Rotation.from_euler("ZYX", [yaw, pitch, roll])
    assert np.allclose(rotation.as_matrix(), Rotation.from_euler("xyz", [roll, pitch, yaw]).as_matrix(), atol=1e-15)
    translation = torch.tensor([BASE["base_x"], BASE["base_y"], BASE["base_z"]], dtype=torch.float64)
    expected = torch.as_tensor(rotation.apply(tip[0].numpy())) + translation
    ours = fk(chain, q, x)
    assert max_error(ours, expected) <= F64_MM
    wrong = torch.as_tensor(Rotation.from_euler("XYZ", [roll, pitch, yaw]).apply(tip[0].numpy())) + translation
    assert max_error(ours, wrong) > 10.0, "the Euler convention matters: the check tells them apart"


@pytest.mark.parametrize("mdh", [False, True])
def test_base_and_tool_groups_have_bounds_of_their_own(mdh):
    """Issue 28: the tracker's frame (``base_x .. base_rx``) is bounded ±200 mm, ±180° around its pre-fit and the tool
    point ±200 mm around its start, while the arm's deviations keep the paper's ±5 mm, ±8°; the search box (the
    swarms' scale, :meth:`ParameterLayout.search_bounds`) is the arm's box on every kinematic parameter. A problem
    of the layout carries both, and the box study's ×10 widens them alike."""
    from kinematics.measurement import PositionModel
    from optimizers import Problem

    chain = (mdh_chain if mdh else dh_chain)(IRB120, base=True, tool=TOOL_MM)
    layout = ParameterLayout.of(chain, with_anchor=False)
    center = torch.linspace(-3.0, 3.0, layout.size, dtype=torch.float64)
    lower, upper = layout.bounds(center)
    search_lower, search_upper = layout.search_bounds(center)
    half, search = dict(zip(layout.names, (upper - center).tolist())), dict(zip(layout.names, (search_upper - center)
                                                                              .tolist()))
    torch.testing.assert_close(center - lower, upper - center, atol=1e-12, rtol=0)
    for name, kind in zip(layout.names, layout.kinds):
        frame = name.startswith(("base_", "tool_"))
        arm = 5.0 if kind == "length" else math.radians(8.0)
        assert half[name] == pytest.approx((200.0 if kind == "length" else math.pi) if frame else arm, abs=1e-12), name
        assert search[name] == pytest.approx(arm, abs=1e-12), name
    assert [n for n in layout.names if half[n] > search[n]] == list(chain.order[24:])  # the nine frame parameters
    q = random_angles(6, count=10, seed=3)
    model = PositionModel(PoseSet.from_angles(chain, q), fk(chain, q, torch.zeros(layout.size, dtype=torch.float64)))
    problem = Problem.from_model(model, center)
    assert torch.equal(problem.upper, upper) and torch.equal(problem.search_width, search_upper - search_lower)
    wide = problem.widened(10.0)
    torch.testing.assert_close(wide.search_width, 10 * problem.search_width, atol=1e-9, rtol=0)
    masked = problem.masked(ParameterMask(tuple(not n.startswith("tool_") for n in layout.names), center))
    assert torch.equal(masked.search_width, problem.search_width[: layout.size - 3])


# --------------------------------------------------------------------------- 6. URDF round trip

def check_urdf_round_trip(tmp_path, nominal: Chain, written: Chain, x: torch.Tensor, q: torch.Tensor) -> None:
    """``written`` (the nominal chain calibrated by ``x``) as a URDF: pytorch-kinematics in float64 and calbench's
    reader give calbench's FK of ``nominal`` at ``x`` (positions 1e-9 mm, rotations 1e-12)."""
    path = write_urdf(written, tmp_path / "cal.urdf", tool_link="flange")
    ours = fk(nominal, q, x)
    assert max_error(ours, fk(nominal, q)) > 0.1, "the calibrated robot is not the nominal one"
    theirs = pk_float64_chain(path.read_bytes(), "flange")
    names = list(nominal.joint_names) or [f"joint_{i}" for i in range(1, nominal.n_joints + 1)]
    assert theirs.get_joint_parameter_names() == names
    frames = pk_frames(theirs, q)
    assert max_error(frames[:, :3, 3], ours) <= F64_MM
    _, _, rotation = chain_jacobian(nominal, PoseSet.from_angles(nominal, q), x[None, : len(nominal.order)])
    assert max_error(frames[:, :3, :3], rotation[0]) <= 1e-12
    back = urdf_chain(read_urdf(path))
    assert back.parameterisation == "urdf" and back.n_joints == nominal.n_joints
    assert max_error(fk(back, q), ours) <= F64_MM


def axes_urdf(last_axis: str) -> str:
    """Three revolute joints with rpy on every origin, the middle axis off the coordinate axes, the last ``last_axis``,
    and a fixed tool joint with its own rpy."""
    joints = [("j1", "0 0 1", "0.01 -0.02 0.15", "0.1 0.2 0.3"), ("j2", "1 1 1", "0.2 0.03 0.1", "-0.4 0.1 0.7"),
              ("j3", last_axis, "0.25 -0.05 0.02", "0.3 -0.6 0.2")]
    links = ["l0", "l1", "l2", "l3", "tool"]
    body = "".join(f'<joint name="{name}" type="revolute"><parent link="{links[k]}"/><child link="{links[k + 1]}"/>'
                   f'<origin xyz="{xyz}" rpy="{rpy}"/><axis xyz="{axis}"/></joint>'
                   for k, (name, axis, xyz, rpy) in enumerate(joints))
    tip = ('<joint name="tool_joint" type="fixed"><parent link="l3"/><child link="tool"/>'
           '<origin xyz="0.04 0.03 0.12" rpy="-0.5 0.25 0.9"/></joint>')
    return f'<robot name="axes">{"".join(f"<link name={chr(34)}{k}{chr(34)}/>" for k in links)}{body}{tip}</robot>'


@pytest.mark.parametrize("last_axis", ["0 0 1", "1 0 0", "0 -1 0", "0 0.6 0.8"])
def test_urdf_chain_with_any_axes_is_the_urdf(tmp_path, last_axis):
    """``urdf_chain`` of a URDF with axes along and off the coordinate axes gives read_urdf's own FK (Rodrigues),
    through the kernel and the closed-form Jacobian alike, to 1e-9 mm, and writes back to the same URDF kinematics."""
    path = tmp_path / "axes.urdf"
    path.write_text(axes_urdf(last_axis))
    urdf = read_urdf(path)
    chain = urdf_chain(urdf)
    assert chain.joint_names == ("j1", "j2", "j3") and len(chain.order) == 18
    q = random_angles(3, count=100, seed=21)
    reference = urdf.positions(q)
    assert float(reference.norm(dim=1).min()) > 50.0
    zero = torch.zeros(1, 18, dtype=torch.float64)
    tip, _ = flange_jacobian(PoseSet.from_angles(chain, q), zero)
    assert max_error(tip[0], reference) <= F64_MM
    assert max_error(fk(chain, q), reference) <= F64_MM
    written = write_urdf(chain, tmp_path / "written.urdf", tool_link="flange")
    assert max_error(pk_frames(pk_float64_chain(written.read_bytes(), "flange"), q)[:, :3, 3], reference) <= F64_MM


def test_arm7_calibrated_urdf_round_trip(tmp_path):
    """The issue's acceptance test: arm7 read from its URDF, calibrated by LM on the arm7-urdf scenario, written
    as a URDF that pytorch-kinematics (float64) and calbench read back to the calibrated FK to 1e-9 mm."""
    nominal = robot_from_spec("arm7")
    assert nominal.parameterisation == "urdf" and nominal.n_joints == 7 and len(nominal.order) == 42
    dataset = lookup("arm7-urdf").dataset(seed=0)
    assert dataset.robot == nominal
    cal = calibrate(dataset, "lm", PAPER_STOP)
    assert cal.x.shape == (45,) and cal.layout.n_kinematic == 42  # 42 joint-origin deviations, then the port
    assert cal.after["rmse"] < 0.5 * cal.before["rmse"], "the calibration did something"
    check_urdf_round_trip(tmp_path, nominal, cal.robot, cal.x, random_angles(7, count=300, seed=15))


def test_ur5_hayati_calibrated_urdf_round_trip(tmp_path):
    """A UR5 calibrated in Hayati's parameterisation (ur5-hayati) round-trips through URDF to 1e-9 mm."""
    dataset = lookup("ur5-hayati").dataset(seed=0)
    nominal = dataset.robot
    assert isinstance(nominal, Chain) and nominal.parameterisation == "hayati"
    cal = calibrate(dataset, "lm", PAPER_STOP)
    assert abs(float(cal.x[nominal.index["dbeta2"]])) > 1e-6, "β is identified"
    check_urdf_round_trip(tmp_path, nominal, cal.robot, cal.x, random_angles(6, count=300, seed=16))


def test_mdh_chain_with_frames_urdf_round_trip(tmp_path):
    """An MDH chain with the base and tool groups, at random deviations, round-trips through URDF to 1e-9 mm."""
    nominal = mdh_chain(IRB120, base=True, tool=TOOL_MM)
    x = random_deviations(nominal, seed=17)
    x[24:30] += torch.tensor(list(BASE.values()), dtype=torch.float64)
    check_urdf_round_trip(tmp_path, nominal, nominal.calibrated(x), x, random_angles(6, count=300, seed=18))


# --------------------------------------------------------------------------- 7. errors

def test_errors_name_the_problem():
    """A repeated parameter name, an unknown step, an unknown parameterisation, a prismatic joint out of range and
    a chain without joints are ValueErrors saying so."""
    with pytest.raises(ValueError, match=r"does not name each parameter step once"):
        Chain("twice", (Step("rz", 0.0, "p", 0), Step("tx", 1.0, "p")), ("p", "p"), "dh")
    with pytest.raises(ValueError, match=r"does not name each parameter step once"):
        Chain("missing", (Step("rz", 0.0, "p", 0), Step("tx", 1.0, "r")), ("p",), "dh")
    with pytest.raises(ValueError, match=r"a chain step is one of tx, ty, tz, rx, ry, rz, got 'tw'"):
        Step("tw", 0.0)
    with pytest.raises(ValueError, match=r"unknown parameterisation 'bogus' \(expected dh, mdh, hayati\)"):
        parameterise(IRB120, "bogus")
    with pytest.raises(ValueError, match=r"prismatic joint\(s\) \(6,\) out of"):
        dh_chain(IRB120, prismatic=(6,))
    with pytest.raises(ValueError, match=r"every joint 0..n-1 must be carried by exactly one step"):
        Chain("nojoint", (Step("tx", 1.0, "p"),), ("p",), "dh")
    with pytest.raises(ValueError, match=r"every joint 0..n-1 must be carried by exactly one step"):
        Chain("twojoints", (Step("rz", 0.0, None, 0), Step("rz", 0.0, None, 0)), (), "dh")


def test_parameterise_builds_each_kind():
    """``parameterise`` gives the table for dh and the MDH and Hayati chains for the others."""
    assert parameterise(IRB120, "dh") is IRB120
    assert parameterise(IRB120, "mdh") == mdh_chain(IRB120)
    assert parameterise(UR5, "hayati") == dh_chain(UR5, hayati=True)


def test_prismatic_chain_cannot_be_written_as_urdf(tmp_path):
    """``chain_origins`` (and so ``write_urdf``) refuses a prismatic joint, naming it (1-based)."""
    chain = dh_chain(IRB120, prismatic=(2,))
    with pytest.raises(ValueError, match=r"joint 3 is prismatic; URDF export writes revolute joints only"):
        chain_origins(chain)
    with pytest.raises(ValueError, match=r"joint 3 is prismatic"):
        write_urdf(chain, tmp_path / "slide.urdf")
    assert not (tmp_path / "slide.urdf").exists()


# --------------------------------------------------------------------------- 8. calibrated chains

@pytest.mark.parametrize("case", ["ur5-hayati", "irb120-mdh", "irb120-frames", "arm7-urdf"])
def test_calibrated_chain_at_zero_is_the_nominal_at_x(case):
    """``Chain.calibrated(x)`` (extra entries, such as the anchor, ignored) at zero deviation is the nominal chain
    at ``x``, to 1e-9 mm."""
    chain = JACOBIAN_CHAINS[case]()
    q = random_angles(chain.n_joints, seed=19)
    x = random_deviations(chain, seed=20)
    with_anchor = torch.cat([x, torch.tensor([400.0, -600.0, 0.0], dtype=torch.float64)])
    calibrated = chain.calibrated(with_anchor)
    assert calibrated.name == f"{chain.name} (calibrated)" and chain.calibrated(x, name="c").name == "c"
    assert calibrated.order == chain.order and calibrated != chain
    ours = fk(calibrated, q)
    assert max_error(ours, fk(chain, q)) > 0.5, "the deviations move the tool"
    assert max_error(ours, fk(chain, q, x)) <= F64_MM
    assert max_error(fk(calibrated, q, torch.zeros(len(chain.order) + 3, dtype=torch.float64)), ours) == 0.0
