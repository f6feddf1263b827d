"""M7: Levenberg–Marquardt with adaptive momentum, AMLM (paper eq. 10–13, Table 3 lines 3–11)."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from optimizers.bounded import Trial, Tried, descend, gain_ratio, nielsen_damping
from optimizers.problem import Problem, Result, StopRule
from optimizers.registry import register
from optimizers.stack import BATCHED, ProblemStack


def error_reduction_ratio(previous_loss: torch.Tensor, loss: torch.Tensor) -> torch.Tensor:
    """Paper eq. 12: ``ρ_k = (f(x_{k−1}) − f(x_k)) / f(x_{k−1})``, ``f`` the objective of eq. 8; ``(...)`` each.

    The relative fall of the objective over the last accepted step (not LM's gain ratio):
    1 when the error vanished, 0 when it did not move. 0 for a zero previous objective.
    """
    return torch.where(previous_loss > 0, (previous_loss - loss) / previous_loss, 0.0)


def momentum_coefficient(rho: torch.Tensor, alpha: float, gamma_max: float) -> torch.Tensor:
    """Paper eq. 11: ``γ_k = γmax · exp(−α |ρ_k − 1|)``, ``(...)`` (Table 3 line 8 drops the bars: a typo)."""
    return gamma_max * torch.exp(-alpha * (rho - 1.0).abs())


def momentum_step(gamma: torch.Tensor, previous_step: torch.Tensor, lm_step: torch.Tensor) -> torch.Tensor:
    """Paper eq. 10: ``Δx'_k = γ_k Δx_{k−1} + (1 − γ_k) Δx_k``; ``gamma: (...)``, steps ``(..., p)``."""
    return gamma[..., None] * previous_step + (1.0 - gamma[..., None]) * lm_step


@register("amlm", paper_id="M7", capabilities={"exact", "anytime", BATCHED})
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
    * A stack of problems (:meth:`minimize_stack`, how the bench runs the cases of a table): each problem iterates
      as it would alone, with its own damping, momentum, retries and stop rule, every trial one evaluation of the
      problems still trying (:func:`~optimizers.bounded.descend`); ``minimize`` is the stack of one.
    """

    mu0: float = 5.0
    alpha: float = 0.6
    gamma_max: float = 0.95
    max_retries: int = 12

    def minimize(self, problem: Problem, x0: torch.Tensor, stop: StopRule, generator: torch.Generator) -> Result:
        """AMLM on one problem: :meth:`minimize_stack` on a stack of one."""
        return self.minimize_stack(ProblemStack.of([problem]), x0[None], stop, [generator])[0]

    def minimize_stack(self, stack: ProblemStack, x0: torch.Tensor, stop: StopRule,
                       generators: list[torch.Generator]) -> list[Result]:
        """AMLM on every problem of ``stack`` at once, ``x0: (K, p)`` (:func:`~optimizers.bounded.descend`): each
        problem with its own damping, momentum, retries and stop rule; the generators are not drawn from."""
        return descend(stack, x0, stop, self.mu0, self.max_retries, self.attempt, "no descent")

    def attempt(self, at: Trial) -> Tried:
        """One trial of the problems that try (:class:`~optimizers.bounded.Trial`): eq. 10's step from the LM step
        and the momentum (dropped on a retry, which follows a rejection), accepted where it lowers the objective;
        ``(x_new, r_new, accepted, μ, ν)``, all ``(K, ...)``."""
        gamma = momentum_coefficient(error_reduction_ratio(at.loss_prev, at.loss), self.alpha, self.gamma_max)  # (K,)
        momentum = at.x - at.x_prev if at.retry == 0 else torch.zeros_like(at.x)  # Δx_{k−1}, (K, p)
        x_new = at.stack.clip(at.x + momentum_step(gamma, momentum, at.step()))
        r_new = at.residuals(x_new[:, None])[:, 0]  # (K, m)
        accepted = r_new.square().sum(dim=-1) < at.r.square().sum(dim=-1)  # damped by its gain ratio
        gain = gain_ratio(at.r, r_new, at.jac, x_new - at.x)
        mu, nu = nielsen_damping(at.mu, at.nu, torch.where(accepted, gain, -1.0))
        unpredicted = accepted & ~(gain > 0)  # a fall the linear model did not predict counts as gain 0: μ doubles
        return x_new, r_new, accepted, torch.where(unpredicted, 2.0 * at.mu, mu), torch.where(unpredicted, 2.0, nu)
