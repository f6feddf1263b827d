"""Joint limits (issue 28, item 1): read from a URDF's ``<limit>`` and a robot file's ``lower``/``upper``, used by
simulated poses and ``calbench plan``'s random candidates, and a warning for data rows outside them; continuous
joints unbounded; robots without limits (the IRB 120) draw what they drew before."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch

from bench.cli.main import main
from bench.data.datasets import Simulator, load_dataset, simulated_joint_ranges, synthetic_dataset
from bench.tasks.plan import DEFAULT_LIMIT_DEG, candidate_ranges, random_candidates
from kinematics import IRB120, robot_from_spec
from kinematics.chain import dh_chain, with_frames
from kinematics.limits import LIMIT_TOLERANCE_RAD, outside_limits, ranges_within_limits
from kinematics.robot import DHTable
from kinematics.simulate import ROBOTCALI_JOINT_RANGES_DEG
from kinematics.urdf import read_urdf, write_urdf

# A ROS-style description written for this test (the structure of such files, no vendor's numbers): a world link with
# a pedestal beside the chain, fixed joints before and after it, a continuous last joint, limits of various widths, a
# transmission and a gazebo tag.
ARM = """<?xml version="1.0"?>
<robot name="limited_arm">
  <link name="world"/><link name="pedestal"/><link name="base_link"/>
  <link name="shoulder"/><link name="upper_arm"/><link name="forearm"/><link name="wrist_1"/><link name="wrist_2"/>
  <link name="wrist_3"/><link name="flange"/><link name="tool0"/>
  <joint name="pedestal_joint" type="fixed"><parent link="world"/><child link="pedestal"/></joint>
  <joint name="world_joint" type="fixed"><parent link="world"/><child link="base_link"/>
    <origin xyz="0 0 0.4" rpy="0 0 0"/></joint>
  <joint name="shoulder_pan_joint" type="revolute"><parent link="base_link"/><child link="shoulder"/>
    <origin xyz="0 0 0.1625"/><axis xyz="0 0 1"/>
    <limit lower="-2.9670597283903604" upper="2.9670597283903604" effort="150" velocity="3.15"/></joint>
  <joint name="shoulder_lift_joint" type="revolute"><parent link="shoulder"/><child link="upper_arm"/>
    <origin xyz="0 0.138 0" rpy="1.5707963267948966 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-1.9198621771937625" upper="0.3490658503988659" effort="150" velocity="3.15"/></joint>
  <joint name="elbow_joint" type="revolute"><parent link="upper_arm"/><child link="forearm"/>
    <origin xyz="0 -0.131 0.425"/><axis xyz="0 1 0"/>
    <limit lower="-2.6179938779914944" upper="2.6179938779914944" effort="150" velocity="3.15"/></joint>
  <joint name="wrist_1_joint" type="revolute"><parent link="forearm"/><child link="wrist_1"/>
    <origin xyz="0 0 0.392" rpy="1.5707963267948966 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-3.490658503988659" upper="0.5235987755982988" effort="28" velocity="3.2"/></joint>
  <joint name="wrist_2_joint" type="revolute"><parent link="wrist_1"/><child link="wrist_2"/>
    <origin xyz="0 0.127 0"/><axis xyz="0 0 1"/>
    <limit lower="-2.0943951023931953" upper="2.0943951023931953" effort="28" velocity="3.2"/></joint>
  <joint name="wrist_3_joint" type="continuous"><parent link="wrist_2"/><child link="wrist_3"/>
    <origin xyz="0 0 0.1"/><axis xyz="0 1 0"/><limit effort="28" velocity="3.2"/></joint>
  <joint name="flange_joint" type="fixed"><parent link="wrist_3"/><child link="flange"/>
    <origin xyz="0 0.1 0" rpy="0 0 1.5707963267948966"/></joint>
  <joint name="tool0_joint" type="fixed"><parent link="flange"/><child link="tool0"/><origin xyz="0 0 0.05"/></joint>
  <transmission name="shoulder_pan_trans"><type>transmission_interface/SimpleTransmission</type></transmission>
  <gazebo reference="shoulder"><material>Gazebo/Grey</material></gazebo>
</robot>
"""
LIMITS_DEG = ((-170.0, 170.0), (-110.0, 20.0), (-150.0, 150.0), (-200.0, 30.0), (-120.0, 120.0), None)
"""The limits ARM writes, degrees; ``None``: the continuous joint."""
SYNTHETIC_SHA256 = "4eccfa166de788406debcb15d5aa321e5bd4f33712cb42f193d4f089e836b111"
"""``synthetic_dataset(seed=0).content_sha256`` at the commit before joint limits were read (11da576)."""
JOINTS = ("shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint", "wrist_1_joint", "wrist_2_joint",
          "wrist_3_joint")


@pytest.fixture
def arm(tmp_path) -> Path:
    path = tmp_path / "limited_arm.urdf"
    path.write_text(ARM)
    return path


def chain_of(path: Path):
    return robot_from_spec(str(path), "base_link", "tool0")


def inside(q: torch.Tensor, limits_deg=LIMITS_DEG) -> bool:
    """Whether every row of ``q: (N, n)`` (radians) lies within ``limits_deg`` (a ``None`` joint: anything)."""
    deg = torch.rad2deg(q)
    return all(limit is None or bool(((deg[:, j] >= limit[0] - 1e-9) & (deg[:, j] <= limit[1] + 1e-9)).all())
               for j, limit in enumerate(limits_deg))


def test_a_urdf_s_limits_are_read_in_radians_and_continuous_joints_are_unbounded(arm):
    chain = read_urdf(arm, "base_link", "tool0")
    assert chain.joint_names == JOINTS
    for (low, high), expected in zip(chain.joint_limits, LIMITS_DEG):
        if expected is None:
            assert (low, high) == (-math.inf, math.inf)
        else:
            assert math.degrees(low) == pytest.approx(expected[0], abs=1e-12)
            assert math.degrees(high) == pytest.approx(expected[1], abs=1e-12)
    robot = chain_of(arm)
    assert robot.joint_limits == chain.joint_limits
    assert with_frames(robot).joint_limits == chain.joint_limits  # a tracker's frames keep the arm's limits
    assert robot.calibrated(torch.zeros(len(robot.order), dtype=torch.float64)).joint_limits == chain.joint_limits
    assert "joint_limits" not in json.dumps(robot.describe())  # run folders and cache keys are unchanged by limits


def test_a_revolute_joint_without_bounds_is_unbounded_and_bad_bounds_are_refused(tmp_path):
    def joint(body: str) -> Path:
        path = tmp_path / "one.urdf"
        path.write_text(f'<robot name="one"><link name="a"/><link name="b"/><joint name="j1" type="revolute">'
                        f'<parent link="a"/><child link="b"/><axis xyz="0 0 1"/>{body}</joint></robot>')
        return path

    assert read_urdf(joint("")).joint_limits == ((-math.inf, math.inf),)
    assert read_urdf(joint('<limit effort="1" velocity="1"/>')).joint_limits == ((-math.inf, math.inf),)
    assert read_urdf(joint('<limit lower="-1.5" effort="1" velocity="1"/>')).joint_limits == ((-1.5, 0.0),)  # URDF
    with pytest.raises(ValueError, match=r"one.urdf: joint 'j1': <limit lower=1.0 upper=-1.0> has lower above upper"):
        read_urdf(joint('<limit lower="1" upper="-1" effort="1" velocity="1"/>'))
    with pytest.raises(ValueError, match=r"one.urdf: joint 'j1': <limit upper='x'> is not a finite number"):
        read_urdf(joint('<limit lower="-1" upper="x" effort="1" velocity="1"/>'))


def test_a_robot_file_carries_limits_in_degrees_and_writes_them_back(tmp_path):
    text = ('name = "ABB IRB 120"\na = [0, 270, 70, 0, 0, 0]\nd = [290, 0, 0, 302, 0, 72]\n'
            'alpha = [-90, 0, -90, 90, -90, 0]\n'
            'theta_offset = [0, -90, 0, 0, 0, 0]\nlower = [-165, -110, -110, -160, -120, -inf]\n'
            'upper = [165, 110, 70, 160, 120, inf]\n')
    path = tmp_path / "irb120-limits.toml"
    path.write_text(text)
    table = DHTable.from_toml(path)
    assert table == IRB120 and IRB120.joint_limits == ()  # the same kinematics; the preset has no limits
    assert math.degrees(table.joint_limits[2][1]) == pytest.approx(70.0) and table.joint_limits[5] == (-math.inf,
                                                                                                         math.inf)
    again = tmp_path / "again.toml"
    again.write_text(table.to_toml())
    assert DHTable.from_toml(again).joint_limits == table.joint_limits
    assert "lower" not in IRB120.to_toml()  # a table without limits writes the file it wrote before
    assert dh_chain(table).joint_limits == table.joint_limits
    urdf = write_urdf(table, tmp_path / "limited.urdf")
    read_back = read_urdf(urdf).joint_limits
    assert read_back[:5] == table.joint_limits[:5] and read_back[5] == (-math.inf, math.inf)
    for bad, message in (("lower = [-1, -1, -1, -1, -1, -1]\n", "key 'lower' without upper"),
                         ("lower = [-1]\nupper = [1]\n", "key 'lower' must hold 6 numbers, got 1"),
                         ("lower = [1, 1, 1, 1, 1, 1]\nupper = [0, 2, 2, 2, 2, 2]\n", "joint 1's limits"),
                         ("lower = [-inf, 1, 1, 1, 1, 1]\nupper = [0, 2, 2, 2, 2, 2]\n", "bounded on one side")):
        path.write_text(text.split("lower")[0] + bad)
        with pytest.raises(ValueError, match=message):
            DHTable.from_toml(path)


def test_simulated_poses_lie_within_the_limits(arm):
    robot = chain_of(arm)
    data = synthetic_dataset(seed=3, rows=600, robot=robot)
    assert inside(data.q)
    deg = torch.rad2deg(data.q)
    assert float(deg[:, 0].abs().max()) > 150  # the limits, not ±90°, are drawn from
    assert float(deg[:, 5].abs().max()) <= 90  # the continuous joint: the range drawn without limits
    tracked = Simulator(measurement="position").dataset(with_frames(robot), torch.Generator().manual_seed(1), 400,
                                                        0.02, "limited-tracker")
    assert inside(tracked.q) and float(torch.rad2deg(tracked.q)[:, 3].min()) < -150
    given = ((-10.0, 10.0),) * 6  # a simulator's own ranges still win
    assert simulated_joint_ranges(robot, given, simulator=True) == given


def test_robots_without_limits_draw_as_before():
    assert simulated_joint_ranges(IRB120) == ROBOTCALI_JOINT_RANGES_DEG
    assert simulated_joint_ranges(IRB120, simulator=True) == ((-90.0, 90.0),) * 6
    assert ranges_within_limits(IRB120, ((-1.0, 1.0),) * 6) == ((-1.0, 1.0),) * 6
    q = synthetic_dataset(seed=0, rows=1042).q
    low, high = torch.rad2deg(q).min(dim=0).values, torch.rad2deg(q).max(dim=0).values
    expected = torch.tensor(ROBOTCALI_JOINT_RANGES_DEG, dtype=torch.float64)
    assert bool((low >= expected[:, 0]).all() and (high <= expected[:, 1]).all())
    assert candidate_ranges(IRB120) == ((-DEFAULT_LIMIT_DEG, DEFAULT_LIMIT_DEG),) * 6
    # the embedded default's bytes (joint angles and lengths), as before joint limits were read
    assert synthetic_dataset(seed=0).content_sha256 == SYNTHETIC_SHA256


def test_plan_s_random_candidates_lie_within_the_urdf_s_limits(arm, tmp_path, capsys):
    robot = chain_of(arm)
    ranges = candidate_ranges(robot)
    assert ranges[5] == (-DEFAULT_LIMIT_DEG, DEFAULT_LIMIT_DEG)  # the continuous joint
    assert inside(random_candidates(robot, 500, ranges, seed=0).q)
    out = tmp_path / "poses.csv"
    argv = ["plan", "--robot", str(arm), "--base-link", "base_link", "--tool-link", "tool0", "--poses", "30",
            "--candidates", "300"]
    assert main([*argv, "--out", str(out)]) == 0
    planned = torch.deg2rad(torch.tensor(pd.read_csv(out)[[f"q{j}" for j in range(1, 7)]].to_numpy()))
    assert inside(planned)
    doc = json.loads(out.with_suffix(".json").read_text())
    assert doc["joint_ranges_deg"][1] == pytest.approx([-110.0, 20.0])
    assert "q2 -110..20°" in capsys.readouterr().out
    assert main([*argv, "--limits", "30", "--out", str(out)]) == 0  # --limits still wins
    assert json.loads(out.with_suffix(".json").read_text())["joint_ranges_deg"] == [[-30.0, 30.0]] * 6


def tracker_file(arm: Path, path: Path, rows: int = 40) -> pd.DataFrame:
    """A tracker file of the arm in radians and metres with joint-named columns, rows 0, 3, 7 of it moved outside
    the limits of shoulder_lift_joint (q2) and wrist_2_joint (q5), and row 9's continuous joint turned by 5 rad."""
    robot = with_frames(chain_of(arm))
    data = Simulator(measurement="position").dataset(robot, torch.Generator().manual_seed(4), rows, 0.02, "f")
    q = data.q.numpy().copy()
    q[0, 1], q[3, 1], q[7, 4] = 0.6, -2.2, 2.3  # beyond 20°, beyond -110°, beyond 120°
    q[9, 5] = 5.0  # the continuous joint: no limit
    table = pd.DataFrame(q, columns=list(JOINTS))
    table[["x", "y", "z"]] = data.measured.numpy() / 1000.0
    table.to_csv(path, index=False)
    return table


def test_data_rows_outside_the_limits_are_a_warning_naming_rows_and_joints(arm, tmp_path, capsys):
    path = tmp_path / "measured.csv"
    tracker_file(arm, path)
    columns = ",".join(f"{name}=q{j}" for j, name in enumerate(JOINTS, 1))
    argv = ["identify", "--robot", str(arm), "--base-link", "base_link", "--tool-link", "tool0", "--data", str(path),
            "--model", "position", "--angle-unit", "rad", "--length-unit", "m", "--columns", columns]
    assert main(argv) == 0
    lines = [line for line in capsys.readouterr().err.splitlines() if "outside the joint limits" in line]
    assert len(lines) == 1
    assert lines[0] == (
        f"warning: {path}: 3 of 40 rows have joint angles outside the joint limits of robot 'limited_arm' "
        f"(q2 (shoulder_lift_joint) in 2, q5 (wrist_2_joint) in 1): row 2 q2 (shoulder_lift_joint) = 0.6 rad (limits "
        f"-1.91986..0.349066), row 5 q2 (shoulder_lift_joint) = -2.2 rad (limits -1.91986..0.349066), row 9 q5 "
        f"(wrist_2_joint) = 2.3 rad (limits -2.0944..2.0944); the rows are kept and fitted (a joint zero, direction "
        f"or unit other than the robot file's, or the data of another robot?)")


def test_rows_within_the_limits_or_a_robot_without_limits_give_no_warning(arm, tmp_path):
    path = tmp_path / "inside.csv"
    table = tracker_file(arm, path)
    table.iloc[[0, 3, 7], :6] = 0.0
    table = table.rename(columns={name: f"q{j}" for j, name in enumerate(JOINTS, 1)})
    table.to_csv(path, index=False)
    from bench.data.files import DataOptions

    robot = with_frames(chain_of(arm))
    options = DataOptions(angle_unit="rad", length_unit="m")
    assert not [w for w in load_dataset(str(path), robot=robot, options=options).warnings if "limits" in w]
    assert not outside_limits(np.array([[1e3] * 6]), ()).any()
    edge = np.array([[robot.joint_limits[1][1] + LIMIT_TOLERANCE_RAD / 2] + [0.0] * 5])
    assert not outside_limits(edge, robot.joint_limits).any()  # a reading rounded just past a limit
