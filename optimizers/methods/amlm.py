"""M7: Levenberg–Marquardt with adaptive momentum, AMLM (paper eq. 10–13, Table 3 lines 3–11)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from optimizers.bounded import bounded_step, gain_ratio, nielsen_damping, with_stationarity
from optimizers.problem import STALLED, Problem, Result, StopRule
from optimizers.progress import Progress
from optimizers.registry import register


def error_reduction_ratio(previous_loss: float, loss: float) -> float:
    """Paper eq. 12: ``ρ_k = (f(x_{k−1}) − f(x_k)) / f(x_{k−1})``, ``f`` the objective of eq. 8.

    The relative fall of the objective over the last accepted step (not LM's gain ratio):
    1 when the error vanished, 0 when it did not move. 0 for a zero previous objective.
    """
    return (previous_loss - loss) / previous_loss if previous_loss > 0 else 0.0


def momentum_coefficient(rho: float, alpha: float, gamma_max: float) -> float:
    """Paper eq. 11: ``γ_k = γmax · exp(−α |ρ_k − 1|)`` (Table 3 line 8 drops the bars: a typo)."""
    return gamma_max * math.exp(-alpha * abs(rho - 1.0))


def momentum_step(gamma: float, previous_step: torch.Tensor, lm_step: torch.Tensor) -> torch.Tensor:
    """Paper eq. 10: ``Δx'_k = γ_k Δx_{k−1} + (1 − γ_k) Δx_k``; steps ``(p,)``."""
    return gamma * previous_step + (1.0 - gamma) * lm_step


@register("amlm", paper_id="M7", capabilities={"exact", "anytime"})
@dataclass(frozen=True)
class AdaptiveMomentumLM:
    """Levenberg–Marquardt with adaptive momentum (AMLM), paper eq. 9–13, μ=5, α=0.6, γmax=0.95.

    Per iteration ``k``: the LM step ``Δx_k`` of eq. 9 at ``x_k`` (inside the box: M2's
    :func:`~optimizers.bounded.bounded_step`), ``ρ_k`` of eq. 12, ``γ_k`` of eq. 11, the corrected
    step ``Δx'_k`` of eq. 10 and ``x_{k+1} = P(x_k + Δx'_k)`` (eq. 13, ``P`` the projection onto the
    box). Interpretations (the paper gives the equations and the pseudocode of Table 3, nothing more):

    * ``f`` in eq. 12 is the training objective of eq. 8 (mean squared residual), and
      ``ρ_k`` compares the last two *accepted* iterates ``x_{k−1}, x_k``.
    * Start (Table 3 line 3): ``Δx_0 = 0``, read as ``x_{−1} = x_0``; hence ``ρ_1 = 0`` and
      ``γ_1 = γmax·e^{−α}``, so the first applied step is ``(1 − γ_1)·Δx_1``, as the
      pseudocode gives it.
    * ``Δx_{k−1}`` in eq. 10 is the previous *applied* step (Table 3 line 9 overwrites
      ``Δx_k`` with the corrected step), after projection onto the bounds.
    * μ is adapted, not fixed: Table 3 sets μ = 5 once (its start) and the stability
      analysis (condition 3) says "the damping factor μ dynamically adjusts the step
      scale". The rule is M2's (Nielsen) applied to the gain ratio of the step actually
      taken, ``(‖r‖² − ‖r_new‖²) / (‖r‖² − ‖r + J h‖²)`` (taken as 0 when the linear model
      predicts no decrease): ``μ ← μ·max(1/3, 1 − (2ρ_gain − 1)³)`` on acceptance. So M7
      differs from M2 only by the momentum.
    * Acceptance (the pseudocode has none; an unguarded momentum step can climb on this
      rank-deficient problem): a step that does not lower the objective is rejected, the
      momentum is dropped (``Δx_{k−1} ← 0``, so the retry is ``(1 − γ_k)·Δx_k``), μ is
      raised as in M2 (``μ ← μν``, ``ν ← 2ν``) and the step is retried, at most
      ``max_retries`` times; then the method stops as ``stalled``.
    * Bounds are a constraint, as in M2: ``Δx_k`` is the minimiser of eq. 9's damped model over
      the steps that stay in the box (eq. 9 itself while eq. 9 stays inside; on a bound that the
      gradient pushes against, eq. 9 on the free parameters). ``x_k + Δx'_k`` is the convex
      combination ``γ_k (x_k + Δx_{k−1}) + (1 − γ_k)(x_k + Δx_k)`` of a feasible point and one that
      may leave the box (the momentum keeps pushing a parameter that the last step took onto its
      bound), so it is projected onto the box; the gain ratio is that of the projected step.
    * One **iteration** = one accepted step (with its retries), then the Jacobian at the new point.
    * The message ends with the projected gradient ``‖P(x − Jᵀr) − x‖∞`` at the returned point
      (first-order stationarity inside the box) and the number of parameters on a bound.
    * Robust loss (``--loss``, :mod:`optimizers.robust`): as for :class:`~optimizers.methods.lm.LevenbergMarquardt`:
      the steps are the reweighted Gauss–Newton steps on the robust residuals, the momentum combines them, and the
      gain ratio, ``γ_k`` and the stop rule see the mean robust cost.
    """

    mu0: float = 5.0
    alpha: float = 0.6
    gamma_max: float = 0.95
    max_retries: int = 12

    def minimize(self, problem: Problem, x0: torch.Tensor, stop: StopRule, generator: torch.Generator) -> Result:
        x = problem.clip(x0)
        r = problem.residuals(x[None])[0]  # (m,)
        loss = float(r.square().mean())
        progress = Progress(problem, stop, x, loss)
        jac = problem.jacobian(x[None])[0]  # (m, p)
        progress.annotate = lambda result: with_stationarity(result, problem, jac, r)  # at the current jac, r
        mu, nu = self.mu0, 2.0
        previous_step, previous_loss = torch.zeros_like(x), loss  # Δx_0 = 0, x_{−1} = x_0
        while True:
            gamma = momentum_coefficient(error_reduction_ratio(previous_loss, loss), self.alpha, self.gamma_max)
            momentum = previous_step
            for _ in range(self.max_retries):
                lm_step = bounded_step(jac, r, x, problem.lower, problem.upper, mu)
                x_new = problem.clip(x + momentum_step(gamma, momentum, lm_step))
                r_new = problem.residuals(x_new[None])[0]  # (m,)
                if r_new.square().sum() < r.square().sum():  # accepted: damped by its gain ratio
                    gain = gain_ratio(r, r_new, jac, x_new - x)
                    # a fall the linear model did not predict counts as gain 0: μ doubles
                    mu, nu = nielsen_damping(mu, nu, gain) if gain > 0 else (2.0 * mu, 2.0)
                    break
                momentum = torch.zeros_like(x)
                mu, nu = nielsen_damping(mu, nu, -1.0)
            else:
                progress.finish(STALLED, f"no descent after {self.max_retries} damping increases (μ = {mu:.3g})")
                break
            previous_step, previous_loss = x_new - x, loss
            x, r, loss = x_new, r_new, float(r_new.square().mean())
            jac = problem.jacobian(x[None])[0]
            if progress.record(x, loss):
                break
        return progress.result()
