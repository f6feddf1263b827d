"""M5: EKF then the improved CMA-ES started at the EKF estimate (EKF-ICMA-ES)."""

from __future__ import annotations

from dataclasses import dataclass, field

from optimizers.cascade import Cascade
from optimizers.methods.cmaes import ImprovedCMAES
from optimizers.methods.ekf import ExtendedKalmanFilter
from optimizers.problem import Optimizer
from optimizers.registry import register
from optimizers.scale import COVARIANCE


def refining_cmaes() -> ImprovedCMAES:
    """The CMA-ES stage of M5: its search distribution from the covariance at the EKF estimate."""
    return ImprovedCMAES(start_scale=COVARIANCE)


@register("ekf-icmaes", paper_id="M5")
@dataclass(frozen=True)
class EKFICMAES(Cascade):
    """M5: EKF (30 passes) then the improved CMA-ES (30 generations) from the EKF estimate.

    Interpretations (the paper cites the method, its ref. 21, without its text):

    * The cascade of :class:`~optimizers.cascade.Cascade`: the budget is split evenly
      (30 + 30 under the paper's 60), each stage applies the stop rule on its own, and
      the CMA-ES mean starts at the EKF's best estimate.
    * The CMA-ES stage searches at the scale of the EKF estimate's remaining error:
      ``start_scale = "covariance"``, ``C0`` and ``σ0`` from the least-squares covariance
      ``σ̂²(JᵀJ)⁺`` at the estimate, times ``covariance_factor = 0.1``
      (:class:`~optimizers.methods.cmaes.ImprovedCMAES`, :class:`~optimizers.scale.Frame`).
      The plug-in contract hands over only the estimate, so the stage measures that
      covariance itself at its start rather than taking the filter's own ``P`` (which
      the filter's inflated ``R`` and process noise make a poor error estimate). With the
      former fixed ``σ0`` of 0.1 mm / 0.01° every sample was worse than the EKF estimate
      and M5 returned the EKF's parameters bit for bit in 10 of 10 synthetic cases.
    * Robust loss (``--loss``, :mod:`optimizers.robust`): each stage minimises it as it does alone
      (:class:`~optimizers.methods.ekf.ExtendedKalmanFilter`, :class:`~optimizers.methods.cmaes.ImprovedCMAES`); the
      covariance of the start is the robust residuals' linearisation's.
    """

    first: Optimizer = field(default_factory=ExtendedKalmanFilter)
    second: Optimizer = field(default_factory=refining_cmaes)
