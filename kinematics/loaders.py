"""Robots by name or file: the presets, robot TOML files and URDFs (:func:`robot_from_spec`).

The loaders sit above the model modules: they import :mod:`kinematics.robot`, :mod:`kinematics.chain` and
:mod:`kinematics.urdf`, and none of those imports them (pytorch-kinematics keeps its parsers above the chain and
the frame the same way), so the package has no import cycle (tests/test_layout.py).
"""

from __future__ import annotations

from pathlib import Path

from kinematics.chain import urdf_chain
from kinematics.robot import PRESETS, DHTable
from kinematics.urdf import read_urdf

URDF_PRESETS = {"arm7": Path(__file__).with_name("robots") / "arm7.urdf"}
"""Robots shipped as URDF files: ``arm7``, a 7-joint arm after the KUKA LBR iiwa 7 R800."""


def _preset_key(spec: str) -> str:
    return spec.lower().replace(" ", "").replace("-", "")


def is_preset(spec: str) -> bool:
    """Whether ``spec`` names a preset (``"IRB 120"``, ``"ur5"``, ``"arm7"``, …) rather than a file."""
    return _preset_key(spec) in PRESETS or _preset_key(spec) in URDF_PRESETS


def urdf_source(spec: str) -> Path | None:
    """The URDF file a robot spec names (a preset's or the path given), ``None`` for any other robot."""
    urdf = Path(URDF_PRESETS.get(_preset_key(spec), spec))
    return urdf if urdf.suffix.lower() == ".urdf" else None


def robot_from_spec(spec: str, base_link: str | None = None, tool_link: str | None = None):
    """A preset (``"irb120"``, ``"ur5"``, the URDF ``"arm7"``), a URDF file (``.urdf``: its serial chain with
    the joint origins as the parameters, :func:`kinematics.chain.urdf_chain`, from ``base_link`` to ``tool_link``
    where given, :func:`kinematics.urdf.read_urdf`) or a robot TOML file (:meth:`DHTable.from_toml`). The links
    name the chain of a URDF only: with any other robot they are an error."""
    urdf = urdf_source(spec)
    if urdf is not None:
        return urdf_chain(read_urdf(urdf, base_link, tool_link))
    if base_link is not None or tool_link is not None:
        raise ValueError(f"--base-link and --tool-link name the chain of a URDF robot; {spec!r} is not one")
    preset = PRESETS.get(_preset_key(spec))
    if preset is not None:
        return preset
    return DHTable.from_toml(spec)
