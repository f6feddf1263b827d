"""A calibrated chain as a ROS driver's kinematics calibration file: per joint ``x y z roll pitch yaw``.

ROS drivers read a robot's calibrated kinematics as YAML of this form (ur_description's
``default_kinematics.yaml``, the ``calibration.yaml`` a UR arm's factory calibration is extracted to): a
top-level ``kinematics:`` mapping with one entry per joint, each the joint's URDF ``<origin>`` as
``x, y, z`` (metres) and ``roll, pitch, yaw`` (radians, fixed axes: ``R = Rz(yaw) Ry(pitch) Rx(roll)``)::

    kinematics:
      "joint_1":
        x: 0.0
        ...

:func:`kinematics_yaml` reads the numbers off a URDF file (:func:`kinematics.urdf.written_origins`), the
``calibrated.urdf`` ``calbench calibrate`` writes, so the YAML mirrors that file exactly: every joint of its chain
from the base link to the tool link, in order, fixed joints included (a DH table's last link sits on the fixed joint
to the flange), each ``<origin>`` as written (a missing one is zero). The keys are the file's joint names (``joint_1
… joint_n`` and ``flange_joint`` for a DH table; a URDF's own names otherwise); a driver that expects other keys
(UR's ``shoulder``, ``upper_arm``, …) needs them renamed, and one that checks a hash of its factory calibration
needs that too.

The structure is small and fixed, so it is written by hand (no YAML library needed): keys as JSON strings (valid
YAML), numbers with ``repr(float)`` (which reads back to the same float64) and, where ``repr`` has an exponent but
no point (``1e-17``), a ``.0`` inserted (``1.0e-17``) so that YAML 1.1 readers (PyYAML) take it as a float too.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

from kinematics.urdf import written_origins

KEYS = ("x", "y", "z", "roll", "pitch", "yaw")


def yaml_float(value: float) -> str:
    """``repr(float)``, with a point in the mantissa where it has an exponent but none (a float for YAML 1.1 and
    1.2 readers alike)."""
    text = repr(float(value))
    if "e" in text and "." not in text:
        mantissa, exponent = text.split("e")
        text = f"{mantissa}.0e{exponent}"
    return text


def kinematics_yaml(path: str | Path, base_link: str | None = None, tool_link: str | None = None,
                    comment: str = "") -> str:
    """The ``kinematics:`` YAML of the URDF at ``path`` (its chain from ``base_link`` to ``tool_link``): one
    entry per joint with its origin's ``x y z roll pitch yaw`` (module docstring). ``comment``: lines for the
    header."""
    joints = written_origins(path, base_link, tool_link)
    head = [f"# {line}" if line else "#" for line in comment.splitlines()]
    head += [f"# The chain of {Path(path).name}: each joint's <origin> as x y z (m) and roll pitch yaw (rad, "
             "R = Rz(yaw) Ry(pitch) Rx(roll)),",
             "# base to tool, fixed joints included; the form of a ROS driver's kinematics calibration file "
             "(ur_description's default_kinematics.yaml).",
             "kinematics:"]
    for name, kind, values in joints:
        head.append(f"  {json.dumps(name)}:  # {kind}")
        head += [f"    {key}: {yaml_float(value)}" for key, value in zip(KEYS, values)]
    return "\n".join(head) + "\n"


def read_kinematics_yaml(text: str) -> dict[str, dict[str, float]]:
    """Reads back what :func:`kinematics_yaml` writes (that fixed structure only, not YAML at large): joint name →
    ``{x, y, z, roll, pitch, yaw}``; a ``ValueError`` for any other line."""
    joints: dict[str, dict[str, float]] = {}
    current: dict[str, float] | None = None
    for line in text.splitlines():
        if not line.strip() or line.startswith("#") or line == "kinematics:":
            continue
        if (key := _JOINT_LINE.fullmatch(line)) is not None:
            current = joints.setdefault(json.loads(key.group(1)), {})
        elif (value := _VALUE_LINE.fullmatch(line)) is not None and current is not None:
            current[value.group(1)] = float(value.group(2))
        else:
            raise ValueError(f"not a line of a calbench kinematics YAML: {line!r}")
    return joints


_JOINT_LINE = re.compile(r'  ("(?:[^"\\]|\\.)*"):(?:\s+#.*)?')
_VALUE_LINE = re.compile(r"    (x|y|z|roll|pitch|yaw): (\S+)")
