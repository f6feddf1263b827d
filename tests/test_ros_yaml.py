"""calibrated-kinematics.yaml: the calibrated chain's joint origins as a ROS driver's kinematics calibration file
(``kinematics:`` with ``x y z roll pitch yaw`` per joint), the same numbers as calibrated.urdf's origins."""

from __future__ import annotations

import xml.etree.ElementTree as ET

import pytest

from bench.cli.main import main
from kinematics.ros_yaml import KEYS, kinematics_yaml, read_kinematics_yaml, yaml_float
from kinematics.urdf import written_origins

BRANCHED = """<?xml version="1.0"?>
<robot name="branched">
  <link name="world"/><link name="camera"/><link name="base_link"/><link name="upper"/><link name="arm"/>
  <link name="tool0"/>
  <joint name="camera_joint" type="fixed"><parent link="world"/><child link="camera"/>
    <origin xyz="9 9 9" rpy="0 0 0"/></joint>
  <joint name="world_joint" type="fixed"><parent link="world"/><child link="base_link"/>
    <origin xyz="0.1 0 0.05" rpy="0 0 0.1"/></joint>
  <joint name="shoulder" type="revolute"><parent link="base_link"/><child link="upper"/>
    <origin xyz="0 0 0.3" rpy="1e-17 -2.5e-05 3.141592653589793"/><axis xyz="0 0 1"/>
    <limit lower="-3" upper="3" effort="1" velocity="1"/></joint>
  <joint name="elbow" type="continuous"><parent link="upper"/><child link="arm"/><axis xyz="0 1 0"/></joint>
  <joint name="tool #0" type="fixed"><parent link="arm"/><child link="tool0"/>
    <origin xyz="0.1 0 0"/></joint>
</robot>
"""


def urdf_origins(path, names) -> dict[str, list[float]]:
    """Each named joint's ``<origin>`` numbers as the file writes them (xyz then rpy; missing: zero)."""
    joints = {element.get("name"): element for element in ET.parse(path).getroot().findall("joint")}
    out = {}
    for name in names:
        origin = joints[name].find("origin")
        xyz = "0 0 0" if origin is None else origin.get("xyz", "0 0 0")
        rpy = "0 0 0" if origin is None else origin.get("rpy", "0 0 0")
        out[name] = [float(v) for v in f"{xyz} {rpy}".split()]
    return out


def test_the_calibrate_command_writes_the_urdf_origins_as_ros_kinematics(tmp_path, capsys):
    """A DH table's calibration: joint_1 … joint_6 and the fixed flange joint, each the calibrated.urdf origin
    (to 1e-12; repr(float) makes it exact), read back by PyYAML where it is installed and by the small reader."""
    out = tmp_path / "cal"
    assert main(["calibrate", "--method", "lm", "--max-iter", "3", "--out", str(out)]) == 0
    assert f"ROS kinematics calibration: {out / 'calibrated-kinematics.yaml'}" in capsys.readouterr().out
    text = (out / "calibrated-kinematics.yaml").read_text()
    joints = read_kinematics_yaml(text)
    names = [*(f"joint_{i}" for i in range(1, 7)), "flange_joint"]
    assert list(joints) == names
    expected = urdf_origins(out / "calibrated.urdf", names)
    for name in names:
        assert [joints[name][key] for key in KEYS] == pytest.approx(expected[name], abs=1e-12, rel=0)
    assert max(abs(joints["joint_3"][key]) for key in ("x", "y", "z")) > 0.2  # a2 = 270 mm
    yaml = pytest.importorskip("yaml")
    assert yaml.safe_load(text) == {"kinematics": joints}


def test_a_urdfs_own_chain_from_base_to_tool_with_its_fixed_joints(tmp_path):
    """A branched URDF: only the chain base → tool (not the camera branch), its fixed joints included, a missing
    origin as zeros, every number as the file has it (tiny ones stay floats for YAML 1.1 readers), odd names
    quoted."""
    path = tmp_path / "branched.urdf"
    path.write_text(BRANCHED)
    assert [name for name, _, _ in written_origins(path, tool_link="tool0")] == [
        "world_joint", "shoulder", "elbow", "tool #0"]
    assert written_origins(path, base_link="base_link", tool_link="tool0")[0][:2] == ("shoulder", "revolute")
    text = kinematics_yaml(path, tool_link="tool0", comment="line one\nline two")
    assert text.startswith("# line one\n# line two\n") and '  "tool #0":  # fixed' in text
    joints = read_kinematics_yaml(text)
    expected = urdf_origins(path, list(joints))
    assert list(joints) == ["world_joint", "shoulder", "elbow", "tool #0"]
    assert all([joints[name][key] for key in KEYS] == expected[name] for name in joints)  # exact
    assert joints["elbow"] == dict.fromkeys(KEYS, 0.0) and joints["shoulder"]["roll"] == 1e-17
    yaml = pytest.importorskip("yaml")
    assert yaml.safe_load(text) == {"kinematics": joints}


def test_numbers_are_floats_that_read_back_exactly():
    for value in (0.0, -0.0, 1e-17, -2.5e-05, 1e16, 0.1, 3.141592653589793, 123456.789):
        text = yaml_float(value)
        assert float(text) == value and ("e" not in text or "." in text.split("e")[0])
    assert yaml_float(1e-17) == "1.0e-17"
    with pytest.raises(ValueError, match="not a line of a calbench kinematics YAML"):
        read_kinematics_yaml("kinematics:\n  joint: [1, 2]\n")
