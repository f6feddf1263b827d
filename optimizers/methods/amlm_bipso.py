"""M9: the paper's cascade, AMLM then BIPSO (Table 3)."""

from __future__ import annotations

from dataclasses import dataclass, field

from optimizers.cascade import Cascade
from optimizers.methods.amlm import AdaptiveMomentumLM
from optimizers.methods.bipso import BSplinePSO
from optimizers.problem import Optimizer
from optimizers.registry import register
from optimizers.scale import COVARIANCE


def refining_bipso() -> BSplinePSO:
    """The BIPSO stage of M9: its initial spread from the covariance at the AMLM result."""
    return BSplinePSO(start_scale=COVARIANCE)


@register("amlm-bipso", paper_id="M9")
@dataclass(frozen=True)
class AMLMBIPSO(Cascade):
    """AMLM-BIPSO cascade (M9): AMLM for K1 = 30 iterations, then BIPSO for K2 = 30 around its result.

    Table 3: ``x_AMLM`` (line 12) is the centre of BIPSO's initial swarm, eq. 14; the budget of
    60 iterations is split 30 + 30 (``split = 0.5``). Each stage applies the stop rule on its
    own (see :class:`~optimizers.cascade.Cascade`). Interpretation: the paper gives eq. 14's
    spread as ±1 mm on lengths and ±1° on angles, a hundred to a thousand times the AMLM
    result's remaining error (conditional standard deviations of 0.2–30 µm and 0.001–0.04°,
    θ6 aside, on a synthetic case with 0.05 mm noise), so that with the elitist global best
    the swarm returned AMLM's parameters bit for bit in 8 of 10 synthetic cases. Here the
    spread is taken from the AMLM result instead (``start_scale = "covariance"``): per
    parameter, ``covariance_factor = 1`` times its conditional standard deviation
    ``σ̂/||J_j||`` in the least-squares fit at that point
    (:meth:`optimizers.scale.Frame.axis_steps`), which the stage measures itself (the plug-in
    contract hands over only the point). Eq. 14 with the paper's ±1 mm / ±1° remains what the
    stand-alone ``bipso`` does and what the spec ``amlm>bipso`` runs.

    Robust loss (``--loss``, :mod:`optimizers.robust`): each stage minimises it as it does alone
    (:class:`~optimizers.methods.amlm.AdaptiveMomentumLM`, :class:`~optimizers.methods.bipso.BSplinePSO`); the
    swarm's spread is the robust fit's.
    """

    first: Optimizer = field(default_factory=AdaptiveMomentumLM)
    second: Optimizer = field(default_factory=refining_bipso)
