"""The plug-in interface, the registry, the methods and the cascade (sees only ``Problem``)."""

from optimizers.cascade import Cascade
from optimizers.problem import (
    CONVERGED,
    FAILED,
    MAX_ITER,
    STALLED,
    EvaluationCounts,
    Optimizer,
    ParameterMask,
    Problem,
    Progress,
    Result,
    StopRule,
)
from optimizers.registry import available, describe, lookup, paper_methods, register
from optimizers.spec import make, parse_methods, spec_name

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
