"""The plug-in interface, the registry, the methods and the cascade (sees only ``Problem``).

The names below are loaded when first used (PEP 562), so that importing a torch-free part of the package, such
as :mod:`optimizers.status`, does not import torch: ``from optimizers import Problem, register`` works as always.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from kinematics._distribution import check_distribution
from kinematics._lazy import lazy_exports

if TYPE_CHECKING:
    from optimizers.cascade import Cascade
    from optimizers.problem import EvaluationCounts, Optimizer, ParameterMask, Problem, Result
    from optimizers.progress import Progress
    from optimizers.registry import available, describe, lookup, paper_methods, register
    from optimizers.spec import make, parse_methods, spec_name
    from optimizers.status import CONVERGED, FAILED, MAX_ITER, STALLED
    from optimizers.stop import StopRule

_WHERE = {
    "Cascade": "optimizers.cascade",
    **dict.fromkeys(("CONVERGED", "FAILED", "MAX_ITER", "STALLED"), "optimizers.status"),
    **dict.fromkeys(("EvaluationCounts", "Optimizer", "ParameterMask", "Problem", "Result"), "optimizers.problem"),
    "Progress": "optimizers.progress",
    "StopRule": "optimizers.stop",
    **dict.fromkeys(("available", "describe", "lookup", "paper_methods", "register"), "optimizers.registry"),
    **dict.fromkeys(("make", "parse_methods", "spec_name"), "optimizers.spec"),
}
"""Each exported name and the module that defines it."""

__all__ = [
    "CONVERGED",
    "FAILED",
    "MAX_ITER",
    "STALLED",
    "Cascade",
    "EvaluationCounts",
    "Optimizer",
    "ParameterMask",
    "Problem",
    "Progress",
    "Result",
    "StopRule",
    "available",
    "describe",
    "lookup",
    "make",
    "paper_methods",
    "parse_methods",
    "register",
    "spec_name",
]
"""The same names as :data:`_WHERE`, spelled out for static tools (a test checks that they agree)."""


check_distribution('optimizers')  # kinematics._distribution: a PyPI project of this name would clash
__getattr__, __dir__ = lazy_exports(__name__, _WHERE, globals(), __all__)
