"""URDF in and out (kinematics.urdf): DH tables written as URDF and read back match calbench's FK;
pytorch-kinematics reads the same files to the same kinematics (float64 where it can); the rpy and
axis conventions against scipy; every bad file gives an error naming the file and the joint or link."""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest
import pytorch_kinematics as pk
import torch
from pk_float64 import pk_float64_chain, pk_frames
from scipy.spatial.transform import Rotation

from kinematics.fk import PoseSet, point_jacobian, positions
from kinematics.robot import IRB120, DHTable
from kinematics.urdf import LIMIT_ANGLE, read_urdf, write_urdf

F64_MM = 1e-9
"""The float64 target: max position error in mm."""
PK_LOADER_MM = 5e-4
"""The bound reached by pytorch-kinematics's own URDF loader, which parses origins and axes in float32
(1.2e-7 relative on about a metre of reach, a few roundings: measured 3.6e-5 mm on the IRB 120, 1.0e-4 mm
on the calibrated one and 1.4e-4 mm on the 7-joint arm, see test_pytorch_kinematics_loader_is_float32)."""


def random_angles(n: int, count: int = 500, seed: int = 0) -> torch.Tensor:
    """``(count, n)`` joint angles uniform in ±π, float64, seeded."""
    gen = torch.Generator().manual_seed(seed)
    return (2.0 * torch.rand(count, n, generator=gen, dtype=torch.float64) - 1.0) * math.pi


def irb120_deviations(seed: int = 3) -> torch.Tensor:
    """``(24,)`` DH deviations ``δa, δd, δα, δθ`` of the IRB 120: σ = 1 mm on lengths, 0.2° on angles."""
    gen = torch.Generator().manual_seed(seed)
    sigma = torch.tensor([1.0] * 12 + [math.radians(0.2)] * 12, dtype=torch.float64)
    return sigma * torch.randn(24, generator=gen, dtype=torch.float64)


ROBOTS = {"nominal": lambda: (IRB120, torch.zeros(24, dtype=torch.float64)),
          "calibrated": lambda: (IRB120.calibrated(irb120_deviations()), irb120_deviations())}
"""Each case: the table written to URDF and the deviations ``x`` that give the same robot from the
nominal IRB 120 in calbench's FK (the calibrated table is checked against ``IRB120`` with ``x``)."""


def calbench_frames(x: torch.Tensor, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """calbench's flange of the IRB 120 with deviations ``x: (24,)``: positions ``(N, 3)`` mm and
    rotations ``(N, 3, 3)`` (``point_jacobian`` at the flange origin gives the flange frame)."""
    poses = PoseSet.from_angles(IRB120, q)
    tip, _, rotation = point_jacobian(poses, x[None], torch.zeros(1, 3, dtype=torch.float64))
    torch.testing.assert_close(tip, positions(poses, x[None]), atol=1e-12, rtol=0)
    return tip[0], rotation[0]


def max_error(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a - b).abs().max())


# --------------------------------------------------------------------------- round trip

@pytest.mark.parametrize("case", sorted(ROBOTS))
def test_round_trip_matches_calbench_fk(tmp_path, case):
    robot, x = ROBOTS[case]()
    path = write_urdf(robot, tmp_path / "arm.urdf")
    assert path == tmp_path / "arm.urdf"
    chain = read_urdf(path)
    assert (chain.name, chain.base_link, chain.tool_link) == (robot.name, "base_link", "flange")
    assert chain.joint_names == tuple(f"joint_{i}" for i in range(1, 7))
    q = random_angles(6)
    position, rotation = calbench_frames(x, q)
    frames = chain.frames(q)  # (500, 4, 4)
    assert frames.dtype == torch.float64 and frames.shape == (500, 4, 4)
    assert max_error(chain.positions(q), position) <= F64_MM
    assert max_error(frames[:, :3, :3], rotation) <= 1e-14
    torch.testing.assert_close(frames[:, 3], torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=torch.float64).expand(500, 4),
                               atol=0, rtol=0)


def numbers(joint: ET.Element, tag: str, attribute: str) -> list[float]:
    """The numbers of ``<tag attribute="...">`` in a written ``<joint>``."""
    element = joint.find(tag)
    text = None if element is None else element.get(attribute)
    assert text is not None, f"<{tag} {attribute}> missing"
    return [float(v) for v in text.split()]


def test_written_urdf_structure_and_names(tmp_path):
    path = write_urdf(IRB120, tmp_path / "irb.urdf", name="cell-7 arm", base_link="base", tool_link="tool0")
    root = ET.parse(path).getroot()
    assert root.get("name") == "cell-7 arm"
    joints = root.findall("joint")
    assert [(j.get("name"), j.get("type")) for j in joints] == [
        *((f"joint_{i}", "revolute") for i in range(1, 7)), ("tool0_joint", "fixed")]
    for joint in joints[:6]:
        assert numbers(joint, "axis", "xyz") == [0.0, 0.0, 1.0]
        assert (numbers(joint, "limit", "lower"), numbers(joint, "limit", "upper")) == ([-LIMIT_ANGLE], [LIMIT_ANGLE])
        assert numbers(joint, "limit", "effort")[0] > 0 and numbers(joint, "limit", "velocity")[0] > 0
    # joint_3 carries L_2 = Rz(-90°) Tz(0) Tx(270 mm) Rx(0): rpy (α2, 0, o2), xyz (a2 cos o2, a2 sin o2, d2) in m
    assert numbers(joints[2], "origin", "rpy") == [0.0, 0.0, -math.pi / 2]
    assert numbers(joints[2], "origin", "xyz") == [0.27 * math.cos(-math.pi / 2), -0.27, 0.0]
    chain = read_urdf(path)
    assert (chain.base_link, chain.tool_link) == ("base", "tool0")
    with pytest.raises(ValueError, match=r"link names repeat"):
        write_urdf(IRB120, tmp_path / "bad.urdf", tool_link="link_3")


def test_frames_follow_the_angles_dtype_and_check_the_shape(tmp_path):
    chain = read_urdf(write_urdf(IRB120, tmp_path / "irb.urdf"))
    q = random_angles(6, count=20)
    assert chain.frames(q.float()).dtype == torch.float32
    assert max_error(chain.positions(q.float()).double(), chain.positions(q)) < 1e-2
    assert chain.positions(torch.zeros(3, 6, dtype=torch.int64)).dtype == torch.float64
    with pytest.raises(ValueError, match=r"shape \(N, 6\) for ABB IRB 120, got \(20, 5\)"):
        chain.positions(q[:, :5])


# --------------------------------------------------------------------------- pytorch-kinematics

IIWA_LIKE = """<?xml version="1.0"?>
<robot name="iiwa-like">
  <link name="world"/>
  <link name="link_0"/> <link name="link_1"/> <link name="link_2"/> <link name="link_3"/>
  <link name="link_3_spacer"/> <link name="link_4"/> <link name="link_5"/> <link name="link_6"/>
  <link name="link_7"/> <link name="tool0"/> <link name="camera"/> <link name="finger"/>
  <joint name="mount" type="fixed">
    <parent link="world"/> <child link="link_0"/>
    <origin xyz="0.1 -0.2 0.05" rpy="0.01 -0.02 0.5"/>
  </joint>
  <joint name="a1" type="revolute">
    <parent link="link_0"/> <child link="link_1"/>
    <origin xyz="0 0 0.1575" rpy="0 0 0"/> <axis xyz="0 0 1"/>
    <limit lower="-2.96" upper="2.96" effort="320" velocity="1.48"/>
  </joint>
  <joint name="a2" type="revolute">
    <parent link="link_1"/> <child link="link_2"/>
    <origin xyz="0 0 0.2025" rpy="1.5707963267948966 0 3.141592653589793"/> <axis xyz="0 1 0"/>
    <limit lower="-2.09" upper="2.09" effort="320" velocity="1.48"/>
  </joint>
  <joint name="a3" type="revolute">
    <parent link="link_2"/> <child link="link_3"/>
    <origin xyz="0.0012 0.2045 -0.0031" rpy="1.5708 0.013 3.14159"/> <axis xyz="0 0 -1"/>
    <limit lower="-2.96" upper="2.96" effort="176" velocity="1.74"/>
  </joint>
  <joint name="spacer" type="fixed">
    <parent link="link_3"/> <child link="link_3_spacer"/>
    <origin xyz="0.003 -0.002 0.011" rpy="-0.2 0.3 0.7"/>
  </joint>
  <joint name="a4" type="revolute">
    <parent link="link_3_spacer"/> <child link="link_4"/>
    <origin xyz="0 0 0.2155" rpy="1.5708 0 0"/> <axis xyz="-1 0 0"/>
    <limit lower="-2.09" upper="2.09" effort="176" velocity="2.27"/>
  </joint>
  <joint name="camera_mount" type="fixed">
    <parent link="link_4"/> <child link="camera"/>
    <origin xyz="0.05 0 0.1" rpy="0 1.2 0"/>
  </joint>
  <joint name="a5" type="revolute">
    <parent link="link_4"/> <child link="link_5"/>
    <origin xyz="0 0.1845 0" rpy="-1.5708 3.14159 0"/> <axis xyz="0 0.6 0.8"/>
    <limit lower="-2.96" upper="2.96" effort="110" velocity="2.44"/>
  </joint>
  <joint name="a6" type="revolute">
    <parent link="link_5"/> <child link="link_6"/>
    <origin xyz="0 0 0.2155" rpy="1.5708 -0.4 0.9"/> <axis xyz="1 1 1"/>
    <limit lower="-2.09" upper="2.09" effort="40" velocity="3.14"/>
  </joint>
  <joint name="a7" type="continuous">
    <parent link="link_6"/> <child link="link_7"/>
    <origin xyz="0 0.081 0" rpy="-1.5708 3.14159 0"/> <axis xyz="0 0 1"/>
  </joint>
  <joint name="tool" type="fixed">
    <parent link="link_7"/> <child link="tool0"/>
    <origin xyz="0.01 0.02 0.126" rpy="0.1 0.2 0.3"/>
  </joint>
  <joint name="finger_slide" type="prismatic">
    <parent link="link_7"/> <child link="finger"/>
    <origin xyz="0 0 0.1"/> <axis xyz="0 1 0"/> <limit lower="0" upper="0.04" effort="10" velocity="0.1"/>
  </joint>
</robot>
"""
"""A 7-joint arm after the KUKA iiwa's URDF, made harder: non-z and non-unit axes, rpy with all three
angles, fixed joints before, inside and after the chain, a continuous joint, and a camera and a
prismatic finger on side branches (so the tool link must be named)."""
IIWA_JOINTS = ("a1", "a2", "a3", "a4", "a5", "a6", "a7")


@pytest.mark.parametrize("case", sorted(ROBOTS))
def test_pytorch_kinematics_float64_matches_calbench_fk(tmp_path, case):
    robot, x = ROBOTS[case]()
    path = write_urdf(robot, tmp_path / "arm.urdf")
    chain = pk_float64_chain(path.read_bytes(), "flange")
    assert chain.get_joint_parameter_names() == [f"joint_{i}" for i in range(1, 7)]
    q = random_angles(6, seed=1)
    position, rotation = calbench_frames(x, q)
    theirs = pk_frames(chain, q)
    assert max_error(theirs[:, :3, 3], position) <= F64_MM
    assert max_error(theirs[:, :3, :3], rotation) <= 1e-14


def test_seven_joint_urdf_matches_pytorch_kinematics_float64(tmp_path):
    path = tmp_path / "iiwa_like.urdf"
    path.write_text(IIWA_LIKE)
    ours = read_urdf(path, tool_link="tool0")
    assert (ours.base_link, ours.tool_link, ours.joint_names) == ("world", "tool0", IIWA_JOINTS)
    theirs = pk_float64_chain(path.read_bytes(), "tool0")
    assert tuple(theirs.get_joint_parameter_names()) == IIWA_JOINTS
    q = random_angles(7, seed=2)
    mine, reference = ours.frames(q), pk_frames(theirs, q)
    assert max_error(mine[:, :3, 3], reference[:, :3, 3]) <= F64_MM
    assert max_error(mine[:, :3, :3], reference[:, :3, :3]) <= 1e-14
    assert float(mine[:, :3, 3].norm(dim=1).min()) > 100.0, "the tool is away from the base: a real check"


def pk_loader_chain(path: Path, end_link: str) -> pk.SerialChain:
    """pytorch-kinematics's own URDF loader, built with float64 as torch's default dtype, then moved
    to float64 (both ways it offers)."""
    default = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    try:
        chain = pk.build_serial_chain_from_urdf(path.read_bytes(), end_link_name=end_link)
    finally:
        torch.set_default_dtype(default)
    return chain.to(dtype=torch.float64)


def test_pytorch_kinematics_loader_is_float32(tmp_path):
    """pytorch-kinematics 0.10's ``build_serial_chain_from_urdf`` cannot give float64 kinematics.

    pytorch_kinematics/urdf.py, ``_convert_transform`` (line 17), casts every joint origin's rpy with
    ``torch.tensor(origin.rpy, dtype=torch.float32, device="cpu")`` and builds
    ``tf.Transform3d(rot=..., pos=origin.xyz)`` with Transform3d's own default ``dtype=torch.float32``
    (transforms/transform3d.py, ``__init__``, line 149), so the xyz are float32 too; ``frame.Joint``
    (its axis, frame.py line 48) and ``chain.Chain`` (chain.py line 230, which ``SerialChain``
    inherits) default to ``dtype=torch.float32`` as well, and the loader passes no dtype. So
    ``torch.set_default_dtype(torch.float64)`` changes nothing (every one of these dtypes is
    explicit), float64 joint angles are refused by the float32 chain ("expected scalar type Float
    but found Double"), and ``chain.to(dtype=torch.float64)`` computes in float64 from the
    float32-rounded origins (up to 6e-8 relative on 0.29 m and on π/2): 3.6e-5 mm at the IRB 120's
    flange. Hence :data:`PK_LOADER_MM` here; the float64 comparisons above go through
    :func:`pk_float64_chain`."""
    q = random_angles(6, seed=4)
    for case in sorted(ROBOTS):
        robot, x = ROBOTS[case]()
        path = write_urdf(robot, tmp_path / f"{case}.urdf")
        position, _ = calbench_frames(x, q)
        assert max_error(pk_frames(pk_loader_chain(path, "flange"), q)[:, :3, 3], position) <= PK_LOADER_MM, case
    seven = tmp_path / "iiwa_like.urdf"
    seven.write_text(IIWA_LIKE)
    q7 = random_angles(7, seed=5)
    ours = read_urdf(seven, tool_link="tool0").positions(q7)
    assert max_error(pk_frames(pk_loader_chain(seven, "tool0"), q7)[:, :3, 3], ours) <= PK_LOADER_MM


# --------------------------------------------------------------------------- conventions

def urdf(*joints: str, links: tuple[str, ...] = ("a", "b", "c")) -> str:
    """A URDF text with the given links and ``<joint>`` elements."""
    declared = "".join(f'<link name="{link}"/>' for link in links)
    return f'<robot name="t">{declared}{"".join(joints)}</robot>'


def joint(name: str, parent: str, child: str, kind: str = "revolute", body: str = "") -> str:
    return f'<joint name="{name}" type="{kind}"><parent link="{parent}"/><child link="{child}"/>{body}</joint>'


def write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "t.urdf"
    path.write_text(text)
    return path


def test_rpy_and_axis_conventions_against_scipy(tmp_path):
    xyz, rpy, axis, angle = (0.1, -0.25, 0.4), (0.3, -0.7, 1.9), (0.0, 0.6, 0.8), 0.5
    tool_xyz, tool_rpy = (0.02, 0.0, -0.03), (-1.1, 0.4, 0.2)
    path = write(tmp_path, urdf(
        joint("j", "a", "b", body=f'<origin xyz="{" ".join(map(str, xyz))}" rpy="{" ".join(map(str, rpy))}"/>'
                                  f'<axis xyz="0 3 4"/>'),
        joint("t", "b", "c", "fixed", f'<origin xyz="{" ".join(map(str, tool_xyz))}" '
                                      f'rpy="{" ".join(map(str, tool_rpy))}"/>')))
    chain = read_urdf(path)
    torch.testing.assert_close(chain.axes[0], torch.tensor(axis, dtype=torch.float64), atol=1e-16, rtol=0)
    # URDF rpy: fixed axes x, y, z (scipy's lowercase "xyz"), R = Rz(yaw) Ry(pitch) Rx(roll)
    joint_frame = Rotation.from_euler("xyz", rpy) * Rotation.from_rotvec([angle * v for v in axis])
    expected_rotation = (joint_frame * Rotation.from_euler("xyz", tool_rpy)).as_matrix()
    expected_position = 1000.0 * (torch.tensor(xyz, dtype=torch.float64) + torch.tensor(joint_frame.apply(tool_xyz)))
    frame = chain.frames(torch.tensor([[angle]], dtype=torch.float64))[0]
    torch.testing.assert_close(frame[:3, :3], torch.tensor(expected_rotation), atol=1e-15, rtol=0)
    torch.testing.assert_close(frame[:3, 3], expected_position, atol=1e-12, rtol=0)


def test_missing_origin_is_identity_and_missing_axis_is_x(tmp_path):
    chain = read_urdf(write(tmp_path, urdf(joint("j", "a", "b"), links=("a", "b"))))
    assert (chain.base_link, chain.tool_link, chain.joint_names) == ("a", "b", ("j",))
    frame = chain.frames(torch.tensor([[0.3]], dtype=torch.float64))[0]
    expected = torch.eye(4, dtype=torch.float64)
    expected[1:3, 1:3] = torch.tensor([[math.cos(0.3), -math.sin(0.3)], [math.sin(0.3), math.cos(0.3)]],
                                      dtype=torch.float64)
    torch.testing.assert_close(frame, expected, atol=1e-16, rtol=0)


def test_continuous_is_read_as_revolute(tmp_path):
    body = '<origin xyz="0.1 0 0" rpy="0 0.2 0"/><axis xyz="0 0 1"/>'
    tail = joint("t", "b", "c", "fixed", '<origin xyz="0.3 0 0"/>')
    q = random_angles(1, count=50)
    revolute = read_urdf(write(tmp_path, urdf(joint("j", "a", "b", "revolute", body), tail))).positions(q)
    continuous = read_urdf(write(tmp_path, urdf(joint("j", "a", "b", "continuous", body), tail))).positions(q)
    torch.testing.assert_close(continuous, revolute, atol=0, rtol=0)
    assert float(revolute.norm(dim=1).min()) > 100.0


def test_branch_needs_the_tool_link(tmp_path):
    path = write(tmp_path, urdf(joint("j1", "a", "b"), joint("j2", "b", "c"), joint("j3", "b", "d", "fixed"),
                                links=("a", "b", "c", "d")))
    with pytest.raises(ValueError) as err:
        read_urdf(path)
    assert str(err.value) == (f"{path}: not a serial chain: link 'b' branches into joints 'j2', 'j3' "
                              f"(name the tool_link)")
    assert read_urdf(path, tool_link="c").joint_names == ("j1", "j2")
    assert read_urdf(path, tool_link="d").joint_names == ("j1",)
    assert read_urdf(path, base_link="b", tool_link="c").joint_names == ("j2",)


REVOLUTE = joint("j1", "a", "b")
BAD_FILES = {
    "not xml": ("<robot><link", "not well-formed XML"),
    "not a robot": ("<sdf/>", "the root element is <sdf>, a URDF's is <robot>"),
    "prismatic": (urdf(REVOLUTE, joint("slide", "b", "c", "prismatic")),
                  "joint 'slide' is of type 'prismatic'; only revolute, continuous"),
    "floating": (urdf(joint("free", "a", "b", "floating")), "joint 'free' is of type 'floating'"),
    "no type": (urdf('<joint name="j1"><parent link="a"/><child link="b"/></joint>'),
                "joint 'j1': <joint> has no 'type' attribute"),
    "malformed number": (urdf(joint("j1", "a", "b", body='<origin xyz="0 0 0.1x" rpy="0 0 0"/>')),
                         "joint 'j1': <origin xyz='0 0 0.1x'> is not three finite numbers"),
    "two numbers": (urdf(joint("j1", "a", "b", body='<origin rpy="0 1"/>')),
                    "joint 'j1': <origin rpy='0 1'> is not three finite numbers"),
    "nan": (urdf(joint("j1", "a", "b", body='<axis xyz="nan 0 1"/>')),
            "joint 'j1': <axis xyz='nan 0 1'> is not three finite numbers"),
    "zero axis": (urdf(joint("j1", "a", "b", body='<axis xyz="0 0 0"/>')), "joint 'j1': <axis xyz> is the zero vector"),
    "no parent": (urdf('<joint name="j1" type="revolute"><child link="b"/></joint>'),
                  "joint 'j1' has no <parent> element"),
    "parent without link": (urdf('<joint name="j1" type="revolute"><parent/><child link="b"/></joint>'),
                            "joint 'j1': <parent> has no 'link' attribute"),
    "undeclared link": (urdf(joint("j1", "a", "z")), "joint 'j1': child link 'z' is not declared as a <link>"),
    "unnamed joint": (urdf('<joint type="fixed"/>'), "joint #1: <joint> has no 'name' attribute"),
    "repeated joint": (urdf(REVOLUTE, joint("j1", "b", "c")), "joint name(s) 'j1' declared more than once"),
    "two parents": (urdf(REVOLUTE, joint("j2", "c", "b")), "link 'b' is the child of joints 'j1' and 'j2': not a tree"),
    "two roots": (urdf(REVOLUTE, joint("j2", "c", "d"), links=("a", "b", "c", "d")),
                  "a URDF tree has one root link, found 'a', 'c'"),
    "loop": (urdf(REVOLUTE, joint("j2", "b", "a")), "found none (the joints form a loop)"),
    "no joints": (urdf(), "the URDF has no joints"),
    "only fixed": (urdf(joint("j1", "a", "b", "fixed")), "no revolute or continuous joint between links 'a' and 'b'"),
}


@pytest.mark.parametrize("case", sorted(BAD_FILES))
def test_bad_files_name_the_file_and_the_joint(tmp_path, case):
    text, message = BAD_FILES[case]
    path = write(tmp_path, text)
    with pytest.raises(ValueError) as err:
        read_urdf(path)
    assert str(err.value).startswith(f"{path}: ") and message in str(err.value)


@pytest.mark.parametrize(("kwargs", "message"), [
    ({"tool_link": "nowhere"}, "tool_link 'nowhere' is not a link of the URDF"),
    ({"base_link": "b", "tool_link": "a"}, "tool_link 'a' is not below base_link 'b'"),
    ({"base_link": "c", "tool_link": "c"}, "base_link and tool_link are the same link 'c'"),
    ({"base_link": "c"}, "base_link 'c' has no joint below it"),
    ({"base_link": "d"}, "the joints below link 'd' form a loop"),
    ({"base_link": "a", "tool_link": "e"}, "tool_link 'e' is not below base_link 'a'"),
])
def test_bad_base_or_tool_link(tmp_path, kwargs, message):
    """A chain a → b → c, and apart from it a loop d → e → d."""
    loop = (joint("j3", "d", "e"), joint("j4", "e", "d"))
    path = write(tmp_path, urdf(REVOLUTE, joint("j2", "b", "c"), *loop, links=("a", "b", "c", "d", "e")))
    with pytest.raises(ValueError) as err:
        read_urdf(path, **kwargs)
    assert str(err.value) == f"{path}: {message}"


def test_missing_file_and_directory(tmp_path):
    with pytest.raises(ValueError, match="URDF file not found"):
        read_urdf(tmp_path / "absent.urdf")
    with pytest.raises(ValueError, match="cannot read the URDF file"):
        read_urdf(tmp_path)


def test_one_joint_table_is_eq2(tmp_path):
    """A one-joint table: the written chain's frame at q is Rz(q + o) Tz(d) Tx(a) Rx(α) exactly as eq. 2."""
    robot = DHTable("one", a=(120.0,), d=(-35.0,), alpha=(0.4,), theta_offset=(-0.9,))
    chain = read_urdf(write_urdf(robot, tmp_path / "one.urdf"))
    q = torch.tensor([[0.7]], dtype=torch.float64)
    theta, alpha = 0.7 - 0.9, 0.4
    expected = torch.tensor([
        [math.cos(theta), -math.sin(theta) * math.cos(alpha), math.sin(theta) * math.sin(alpha), 120 * math.cos(theta)],
        [math.sin(theta), math.cos(theta) * math.cos(alpha), -math.cos(theta) * math.sin(alpha), 120 * math.sin(theta)],
        [0.0, math.sin(alpha), math.cos(alpha), -35.0],
        [0.0, 0.0, 0.0, 1.0]], dtype=torch.float64)
    torch.testing.assert_close(chain.frames(q)[0], expected, atol=1e-13, rtol=0)


def test_a_mimic_joint_is_refused_by_name(tmp_path):
    mimic = joint("j2", "b", "c", "revolute", '<axis xyz="0 0 1"/><mimic joint="j1" multiplier="1" offset="0"/>')
    path = write(tmp_path, urdf(joint("j1", "a", "b"), mimic))
    with pytest.raises(ValueError, match="joint 'j2' mimics joint 'j1'"):
        read_urdf(path)
    assert read_urdf(path, tool_link="b").joint_names == ("j1",)  # a chain that stops above the coupling


ROS_STYLE = """<?xml version="1.0"?>
<robot name="cell">
  <link name="world"/>
  <link name="support"/>
  <link name="base_link"/>
  <link name="link_1"/><link name="link_2"/><link name="link_3"/>
  <link name="flange"/><link name="tool0"/><link name="camera"/>
  <joint name="support_joint" type="fixed"><parent link="world"/><child link="support"/></joint>
  <joint name="wall_joint" type="fixed"><parent link="world"/><child link="base_link"/>
    <origin xyz="0.5 0 0.2" rpy="0 0 1.5707963267948966"/></joint>
  <joint name="joint_1" type="continuous"><parent link="base_link"/><child link="link_1"/>
    <origin xyz="0 0 0.29"/><axis xyz="0 0 1"/></joint>
  <joint name="joint_2" type="revolute"><parent link="link_1"/><child link="link_2"/>
    <origin xyz="0 0 0"/><axis xyz="0 1 0"/><limit lower="-1.9" upper="1.9" effort="10" velocity="1"/></joint>
  <joint name="joint_3" type="revolute"><parent link="link_2"/><child link="link_3"/>
    <origin xyz="0 0 0.27"/><axis xyz="0 1 0"/><limit lower="-1.2" upper="1.2" effort="10" velocity="1"/></joint>
  <joint name="flange_joint" type="fixed"><parent link="link_3"/><child link="flange"/>
    <origin xyz="0.3 0 0.07"/></joint>
  <joint name="tool0_joint" type="fixed"><parent link="flange"/><child link="tool0"/><origin xyz="0 0 0.1"/></joint>
  <joint name="camera_joint" type="fixed"><parent link="link_3"/><child link="camera"/></joint>
  <transmission name="t1"><type>transmission_interface/SimpleTransmission</type></transmission>
  <gazebo reference="link_1"><material>Gazebo/Orange</material></gazebo>
</robot>
"""


def test_the_cli_names_the_chain_of_a_ros_style_description(tmp_path, capsys):
    """A description with a world and a support link beside the chain, a camera on link 3, fixed joints, a
    continuous joint, a transmission and a gazebo tag: every command that takes --robot takes --base-link and
    --tool-link; without --tool-link the branch is named; with a robot that is not a URDF they are an error."""
    from bench.cli.main import main

    path = tmp_path / "cell.urdf"
    path.write_text(ROS_STYLE)
    assert main(["identify", "--robot", str(path)]) != 0
    assert "link 'world' branches into joints 'support_joint', 'wall_joint'" in capsys.readouterr().err
    chain = read_urdf(path, base_link="base_link", tool_link="tool0")
    assert chain.joint_names == ("joint_1", "joint_2", "joint_3")
    assert read_urdf(path, tool_link="tool0").base_link == "world"
    q = torch.zeros(1, 3, dtype=torch.float64)
    torch.testing.assert_close(chain.positions(q), torch.tensor([[300.0, 0.0, 290.0 + 270.0 + 70.0 + 100.0]],
                                                                dtype=torch.float64), atol=1e-9, rtol=0)
    out = tmp_path / "run"
    assert main(["run", "--robot", str(path), "--base-link", "base_link", "--tool-link", "tool0", "--methods", "lm",
                 "--cases", "2", "--case-size", "40", "--out", str(out), "--quiet"]) == 0
    rmse = __import__("pandas").read_csv(out / "records.csv").groupby("method")["rmse"].mean()
    assert rmse["lm"] < rmse["before"]
    capsys.readouterr()
    assert main(["identify", "--tool-link", "tool0"]) != 0
    assert "name the chain of a URDF robot; 'irb120' is not one" in capsys.readouterr().err
