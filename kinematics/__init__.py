"""Batched DH kinematics, robot models and measurement models (knows nothing of optimizers).

The names below are loaded when first used (PEP 562), as :mod:`optimizers`' are, so that a torch-free part of the
package (:mod:`kinematics.robot`, :mod:`kinematics.roles`) imports without torch: the report built in a figure
worker, which has no torch (:mod:`bench.experiment.processes`). ``from kinematics import PoseSet, IRB120`` works as
always.
"""

from __future__ import annotations

import logging
from typing import TYPE_CHECKING

from kinematics._distribution import check_distribution
from kinematics._lazy import lazy_exports

logging.getLogger(__name__).addHandler(logging.NullHandler())  # the library logs; bench.cli.main shows it

if TYPE_CHECKING:
    from kinematics.fk import PoseSet, flange_components, flange_jacobian, nominal_positions, positions
    from kinematics.jacobian import batched_jacobian
    from kinematics.loaders import robot_from_spec
    from kinematics.measurement import CableModel, PositionModel
    from kinematics.robot import ANCHOR, ANGLE, IRB120, LENGTH, DHTable, ParameterLayout

_WHERE = {
    **dict.fromkeys(("PoseSet", "positions", "flange_components", "flange_jacobian", "nominal_positions"),
                    "kinematics.fk"),
    "batched_jacobian": "kinematics.jacobian",
    **dict.fromkeys(("CableModel", "PositionModel"), "kinematics.measurement"),
    **dict.fromkeys(("ANCHOR", "ANGLE", "LENGTH", "IRB120", "DHTable", "ParameterLayout"), "kinematics.robot"),
    "robot_from_spec": "kinematics.loaders",
}
"""Each exported name and the module that defines it."""

__all__ = [
    "ANCHOR", "ANGLE", "LENGTH", "IRB120", "DHTable", "ParameterLayout", "robot_from_spec",
    "PoseSet", "positions", "flange_components", "flange_jacobian", "nominal_positions",
    "CableModel", "PositionModel", "batched_jacobian",
]
"""The same names as :data:`_WHERE`, spelled out for static tools (a test checks that they agree)."""


check_distribution('kinematics')  # kinematics._distribution: a PyPI project of this name would clash
__getattr__, __dir__ = lazy_exports(__name__, _WHERE, globals(), __all__)
