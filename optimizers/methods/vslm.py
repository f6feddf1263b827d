"""Levenberg–Marquardt with a variable step size, VSLM: the second stage of M4 (UKF-VSLM)."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from optimizers.bounded import Trial, Tried, descend, gain_ratio, nielsen_damping
from optimizers.problem import Problem, Result, StopRule
from optimizers.registry import register
from optimizers.stack import BATCHED, ProblemStack


@register("vslm", capabilities={"exact", "anytime", BATCHED})
@dataclass(frozen=True)
class VariableStepLM:
    """Levenberg–Marquardt with a variable step size: a batched line search along the LM step.

    Li et al.'s VSLM (the paper's reference 6) is not at hand; this is a standard variable-step
    LM. Per iteration, the direction is the LM step ``Δx`` of eq. 9 inside the box (M2's
    :func:`~optimizers.bounded.bounded_step`) and the new iterate is ``P(x + s·Δx)`` with the step
    size ``s`` chosen per iteration from the grid ``s = step_factor^j, j = −step_extent …
    step_extent`` (default 1/4, 1/2, 1, 2, 4): all candidates are evaluated in one batch, and the
    one with the lowest objective is taken if it lowers the objective. Interpretations:

    * ``s < 1`` shortens a step that overshoots (the LM model is too optimistic), ``s > 1``
      lengthens one that the damping made too timid (flat valleys of this rank-deficient
      problem); ``s = 1`` alone is M2.
    * The damping evolves by M2's rule (Nielsen) applied to the unit step ``s = 1`` of the
      batch: ``μ ← μ·max(1/3, 1 − (2ρ − 1)³)`` when its gain ratio ρ is positive, else
      ``μ ← μν, ν ← 2ν``; starting at ``mu0 = 5`` as M2 and M7.
    * When no step size lowers the objective, the step is recomputed with the raised μ, at
      most ``max_retries`` times; then the method stops as ``stalled``.
    * Bounds are a constraint, as in M2: ``Δx`` minimises eq. 9's damped model over the steps
      that stay in the box (eq. 9 itself while eq. 9 stays inside), so every ``s ≤ 1`` is
      feasible; a longer step ``s > 1`` may leave the box and is projected onto it (``P``), which
      moves a parameter onto the bound it was heading for. The gain ratio is that of ``P(x + Δx)``.
    * One **iteration** = one accepted step (each try is one batch of ``2·step_extent + 1``
      residual evaluations), then the Jacobian at the new point.
    * The message ends with the projected gradient ``‖P(x − Jᵀr) − x‖∞`` at the returned point
      (first-order stationarity inside the box) and the number of parameters on a bound.
    * Robust loss (``--loss``, :mod:`optimizers.robust`): the direction is the reweighted Gauss–Newton step on the
      robust residuals (as in :class:`~optimizers.methods.lm.LevenbergMarquardt`) and the step sizes are judged by
      the mean robust cost.
    * A stack of problems (:meth:`minimize_stack`): each problem iterates as it would alone, with its own damping,
      retries and stop rule, every try one evaluation of the ``(K, 2·step_extent + 1)`` candidates of the problems
      still trying (:func:`~optimizers.bounded.descend`); ``minimize`` is the stack of one.
    """

    mu0: float = 5.0
    step_factor: float = 2.0
    step_extent: int = 2
    max_retries: int = 12

    def __post_init__(self) -> None:
        if not (self.mu0 > 0 and self.step_factor > 1 and self.step_extent >= 0 and self.max_retries >= 1):
            raise ValueError(
                f"vslm: need mu0 > 0, step_factor > 1, step_extent ≥ 0, max_retries ≥ 1; got mu0={self.mu0}, "
                f"step_factor={self.step_factor}, step_extent={self.step_extent}, max_retries={self.max_retries}"
            )

    def step_sizes(self, like: torch.Tensor | None = None) -> torch.Tensor:
        """``(2·step_extent + 1,)`` the grid of step sizes, ascending; the middle one is 1. In the dtype and on the
        device of ``like`` (default: float64 on the CPU)."""
        dtype, device = (torch.float64, None) if like is None else (like.dtype, like.device)
        powers = torch.arange(-self.step_extent, self.step_extent + 1, dtype=dtype, device=device)
        return self.step_factor**powers

    def minimize(self, problem: Problem, x0: torch.Tensor, stop: StopRule, generator: torch.Generator) -> Result:
        """VSLM on one problem: :meth:`minimize_stack` on a stack of one."""
        return self.minimize_stack(ProblemStack.of([problem]), x0[None], stop, [generator])[0]

    def minimize_stack(self, stack: ProblemStack, x0: torch.Tensor, stop: StopRule,
                       generators: list[torch.Generator]) -> list[Result]:
        """VSLM on every problem of ``stack`` at once, ``x0: (K, p)`` (:func:`~optimizers.bounded.descend`): each
        problem with its own damping, retries and stop rule; the generators are not drawn from."""
        return descend(stack, x0, stop, self.mu0, self.max_retries, self.attempt, "no step size lowers the objective")

    def attempt(self, at: Trial) -> Tried:
        """One try of the problems that try (:class:`~optimizers.bounded.Trial`): the grid of step sizes along the
        bounded step, the best taken where it lowers the objective, the damping by the unit step's gain ratio;
        ``(x_new, r_new, accepted, μ, ν)``, all ``(K, ...)``."""
        unit = self.step_extent  # index of s = 1
        sizes = self.step_sizes(at.x)[:, None]  # (k, 1)
        candidates = at.stack.clip(at.x[:, None] + sizes * at.step()[:, None])  # (K, k, p)
        r_candidates = at.residuals(candidates)  # (K, k, m)
        gain = gain_ratio(at.r, r_candidates[:, unit], at.jac, candidates[:, unit] - at.x)
        mu, nu = nielsen_damping(at.mu, at.nu, gain)
        sq_candidates = r_candidates.square().sum(dim=-1)  # (K, k)
        best = sq_candidates.argmin(dim=-1)  # (K,)
        rows = torch.arange(best.shape[0], device=best.device)
        accepted = sq_candidates[rows, best] < at.r.square().sum(dim=-1)
        return candidates[rows, best], r_candidates[rows, best], accepted, mu, nu
