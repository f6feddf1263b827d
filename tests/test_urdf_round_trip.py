"""calibrated.urdf is the user's URDF with the calibrated joint origins, every other byte kept (issue 32, "A URDF
that round-trips the user's file")."""

import difflib
import json
import math

import numpy as np
import pandas as pd
import pytest
import torch

from bench.cli.main import main
from kinematics import robot_from_spec
from kinematics.urdf import read_urdf, write_urdf

DESCRIPTION = """<?xml version="1.0"?>
<!-- a ROS-style description: world and support links, fixed joints, meshes, limits, unknown tags -->
<robot name="demo_arm" xmlns:xacro="http://www.ros.org/wiki/xacro">
  <link name="world"/>
  <link name="support"><visual><geometry><box size="0.5 0.5 0.1"/></geometry></visual></link>
  <joint name="support_joint" type="fixed"><parent link="world"/><child link="support"/></joint>
  <joint name="world_joint" type="fixed">
    <parent link="world"/>
    <child link="base_link"/>
    <origin xyz="0.1 0 0.05" rpy="0 0 0.1"/>
  </joint>
  <link name="base_link">
    <visual><geometry><mesh filename="package://demo_arm/meshes/base.dae" scale="0.001 0.001 0.001"/></geometry>
    </visual>
  </link>
  <joint name="shoulder_pan" type="revolute">
    <parent link="base_link"/>
    <child link="upper"/>
    <origin xyz="0 0 0.3" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.9" upper="2.9" effort="150" velocity="3.1"/>
    <dynamics damping="0.1"/>
  </joint>
  <link name="upper"><inertial><mass value="4"/><inertia ixx="0.1" ixy="0" ixz="0" iyy="0.1" iyz="0" izz="0.1"/>
  </inertial></link>
  <joint name="shoulder_lift" type="revolute">
    <parent link="upper"/>
    <child link="arm"/>
    <origin rpy="1.5707963267948966 0 0" xyz='0 0.05 0'/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.0" upper="2.0" effort="150" velocity="3.1"/>
  </joint>
  <link name="arm"/>
  <joint name="elbow_mount" type="fixed">
    <parent link="arm"/>
    <child link="arm_end"/>
    <origin xyz="0.35 0 0" rpy="0 0 0"/>
  </joint>
  <link name="arm_end"/>
  <joint name="elbow" type="continuous">
    <parent link="arm_end"/>
    <child link="forearm"/>
    <axis xyz="0 0 1"/>
  </joint>
  <link name="forearm"/>
  <joint name="wrist_1" type="revolute">
    <parent link="forearm"/>
    <child link="wrist1"/>
    <origin xyz="0.3 0 0" rpy="0 0 0"/>
    <axis xyz="0 -1 0"/>
    <limit lower="-3" upper="3" effort="28" velocity="3.2"/>
  </joint>
  <link name="wrist1"/>
  <joint name="wrist_2" type="revolute">
    <parent link="wrist1"/>
    <child link="wrist2"/>
    <origin xyz="0.08 0 0" rpy="0 0 0"/>
    <axis xyz="1 0 0"/>
    <limit lower="-3" upper="3" effort="28" velocity="3.2"/>
    <safety_controller k_velocity="10" soft_lower_limit="-2.9" soft_upper_limit="2.9"/>
  </joint>
  <link name="wrist2"/>
  <joint name="tool_joint" type="fixed">
    <parent link="wrist2"/>
    <child link="tool0"/>
    <origin xyz="0.1 0 0" rpy="0 0 0"/>
  </joint>
  <link name="tool0"/>
  <transmission name="pan_trans"><type>transmission_interface/SimpleTransmission</type>
    <joint name="shoulder_pan"><hardwareInterface>EffortJointInterface</hardwareInterface></joint>
  </transmission>
  <gazebo reference="upper"><material>Gazebo/Orange</material></gazebo>
</robot>
"""


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory):
    """The description calibrated on cable data of a slightly different arm: its folder and the input path."""
    folder = tmp_path_factory.mktemp("urdf")
    source = folder / "demo_arm.urdf"
    source.write_text(DESCRIPTION)
    nominal = robot_from_spec(str(source), tool_link="tool0")
    generator = torch.Generator().manual_seed(3)
    deviation = torch.randn(len(nominal.order), generator=generator, dtype=torch.float64)
    angle = [name[1:].startswith(("yaw", "pitch", "roll")) for name in nominal.order]
    truth = nominal.calibrated(deviation * torch.tensor([0.002 if a else 0.5 for a in angle], dtype=torch.float64))
    q = (torch.rand(400, 5, generator=generator, dtype=torch.float64) * 2 - 1) * 1.5
    truth_file = write_urdf(truth, folder / "truth.urdf")
    flange = read_urdf(truth_file).positions(q)
    port = torch.tensor([600.0, 200.0, -100.0], dtype=torch.float64)
    lengths = (flange - port).norm(dim=1) + 0.01 * torch.randn(400, generator=generator, dtype=torch.float64)
    frame = pd.DataFrame(np.degrees(q.numpy()), columns=[f"q{i}" for i in range(1, 6)])
    frame["L"] = lengths.numpy()
    data = folder / "cable.csv"
    frame.to_csv(data, index=False)
    out = folder / "cal"
    assert main(["calibrate", "--robot", str(source), "--tool-link", "tool0", "--data", str(data), "--method", "lm",
                 "--box-scale", "10", "--out", str(out)]) == 0
    return out, source, nominal


def test_the_diff_touches_only_the_calibrated_origins(calibrated):
    out, source, nominal = calibrated
    before, after = source.read_text().splitlines(), (out / "calibrated.urdf").read_text().splitlines()
    assert len(before) + 1 == len(after)  # one origin inserted: the continuous joint 'elbow' had none
    changed = [line for line in difflib.unified_diff(before, after, lineterm="", n=0)
               if line[:1] in "+-" and not line.startswith(("+++", "---"))]
    assert changed and all("<origin " in line for line in changed), changed
    moving = set(nominal.joint_names)
    assert moving == {"shoulder_pan", "shoulder_lift", "elbow", "wrist_1", "wrist_2"}
    for kept in ("world_joint", "elbow_mount", "tool_joint"):  # the fixed joints stay as they were
        block = lambda text: text[text.index(f'name="{kept}"'):][:200]  # noqa: E731
        assert block(source.read_text()) == block((out / "calibrated.urdf").read_text())
    assert "<gazebo reference" in after[-2] and "package://demo_arm/meshes/base.dae" in "\n".join(after)


def test_the_written_file_reads_back_as_the_calibrated_chain(calibrated, tmp_path):
    out, source, nominal = calibrated
    summary = json.loads((out / "calibration.json").read_text())
    values = torch.tensor([summary["parameters"][name] for name in nominal.order], dtype=torch.float64)
    angles = torch.tensor([name[1:].startswith(("yaw", "pitch", "roll")) for name in nominal.order])
    x = torch.where(angles, values * math.pi / 180, values)
    expected = read_urdf(write_urdf(nominal.calibrated(x), tmp_path / "expected.urdf"))
    written = read_urdf(out / "calibrated.urdf", tool_link="tool0")
    q = (torch.rand(200, 5, generator=torch.Generator().manual_seed(9), dtype=torch.float64) * 2 - 1) * 3
    torch.testing.assert_close(written.positions(q), expected.positions(q), atol=1e-9, rtol=0)
    assert summary["after"]["rmse"] < 0.05 < summary["before"]["rmse"]
