"""M6: LM-BAS, Levenberg–Marquardt (30 iterations) then beetle antennae search around its solution (30)."""

from __future__ import annotations

from dataclasses import dataclass, field

from optimizers.cascade import Cascade
from optimizers.methods.bas import BeetleAntennaeSearch
from optimizers.methods.lm import LevenbergMarquardt
from optimizers.problem import Optimizer
from optimizers.registry import register
from optimizers.scale import COVARIANCE


def refining_bas() -> BeetleAntennaeSearch:
    """The BAS stage of M6: its steps from the covariance at the LM solution."""
    return BeetleAntennaeSearch(start_scale=COVARIANCE)


@register("lm-bas", paper_id="M6", capabilities={"stochastic", "exact"})
@dataclass(frozen=True)
class LMBAS(Cascade):
    """M6: Levenberg–Marquardt (30 iterations), then beetle antennae search from its solution (30).

    The LM-BASA paper (the paper's reference 22) is not at hand: the stages are M2 and the plain
    elitist BAS of :class:`~optimizers.methods.bas.BeetleAntennaeSearch` (Jiang & Li, δ ← 0.95δ,
    d = δ/5). The budget split is the paper's 30 + 30. The BAS stage searches at the scale of
    the LM solution's remaining error: ``start_scale = "covariance"``, its unit step
    ``covariance_factor = 0.3`` standard deviations of the least-squares estimate at the LM
    solution, in the frame of that covariance (:class:`~optimizers.scale.Frame`), which the
    stage measures itself at its start (the plug-in contract hands over only the point).
    BAS only returns a point it evaluated below the LM solution, so M6 is never worse than its
    LM stage; hence "exact" is declared here (a cascade otherwise takes it from its second stage
    only).
    * Robust loss (``--loss``, :mod:`optimizers.robust`): the LM stage as
      :class:`~optimizers.methods.lm.LevenbergMarquardt` fits it; BAS compares the mean robust cost of its antennae,
      and its covariance scale is that of the robust residuals' linearisation.
    """

    first: Optimizer = field(default_factory=LevenbergMarquardt)
    second: Optimizer = field(default_factory=refining_bas)
