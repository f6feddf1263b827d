"""M4: UKF-VSLM, the unscented Kalman filter (30 iterations) then the variable-step LM (30)."""

from __future__ import annotations

from dataclasses import dataclass, field

from optimizers.cascade import Cascade
from optimizers.methods.ukf import UnscentedKalmanFilter
from optimizers.methods.vslm import VariableStepLM
from optimizers.problem import Optimizer
from optimizers.registry import register


@register("ukf-vslm", paper_id="M4")
@dataclass(frozen=True)
class UKFVSLM(Cascade):
    """M4: UKF over the parameters (30 iterations), then variable-step LM from its estimate (30).

    Li et al.'s UKF-VSLM (the paper's reference 6) is not at hand: the stages are the standard
    forms documented in :class:`~optimizers.methods.ukf.UnscentedKalmanFilter` (batch updates,
    scaled sigma points α=1e-3, β=2, κ=0) and :class:`~optimizers.methods.vslm.VariableStepLM`
    (a batched step-size search along the LM step). The budget split is the paper's 30 + 30.

    Robust loss (``--loss``, :mod:`optimizers.robust`): each stage minimises it as it does alone
    (:class:`~optimizers.methods.ukf.UnscentedKalmanFilter`, :class:`~optimizers.methods.vslm.VariableStepLM`).
    """

    first: Optimizer = field(default_factory=UnscentedKalmanFilter)
    second: Optimizer = field(default_factory=VariableStepLM)
