"""M2: Levenberg–Marquardt with gain-ratio damping (paper eq. 9), bounded by the box."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from optimizers.bounded import Trial, Tried, descend, lm_trial, nielsen_damping
from optimizers.problem import Problem, Result, StopRule
from optimizers.registry import register
from optimizers.stack import BATCHED, ProblemStack


@register("lm", paper_id="M2", capabilities={"exact", "anytime", BATCHED})
@dataclass(frozen=True)
class LevenbergMarquardt:
    """Levenberg–Marquardt, paper eq. 9, damping adapted by the gain ratio (Nielsen).

    Interpretations (the paper gives eq. 9 only):

    * Initial damping ``mu0 = 5`` (the value the paper's Table 3 uses for AMLM, so M2
      and M7 differ only by the momentum).
    * Damping update of Nielsen (1999) / Madsen–Nielsen–Tingleff: on an accepted step
      (ρ > 0) ``μ ← μ·max(1/3, 1 − (2ρ − 1)³)``, ``ν ← 2``; on a rejected one
      ``μ ← μ·ν``, ``ν ← 2ν``.
    * Bounds are a constraint (:mod:`optimizers.bounded`): eq. 9's step is the minimiser of the
      damped model ``‖f + JΔx‖² + μ‖Δx‖²``, and the step taken is that model's minimiser over the
      steps that stay in the box (:func:`~optimizers.bounded.bounded_step`). It is eq. 9 itself
      while eq. 9 stays inside; otherwise eq. 9's damped normal equations solved on the free
      parameters with the held ones on their bounds. The gain ratio ρ is that of the step taken.
    * One **iteration** = at most ``max_retries`` trial steps until one lowers the objective
      (when none does the method stops as ``stalled``), then the Jacobian at the new point.
    * The message ends with the first-order stationarity measure at the returned point, the
      projected gradient ``‖P(x − Jᵀr) − x‖∞`` (0 at a KKT point of the box-constrained problem),
      and the number of parameters on a bound.
    * Robust loss (``--loss``, :mod:`optimizers.robust`): the problem's residuals are then the robust ``r̃``, so eq.
      9 is Gauss–Newton on ``r̃``: iteratively reweighted least squares, the weights ``ρ'²z/ρ`` recomputed at each
      Jacobian, with the exact robust gradient; the gain ratio and the stop rule see the mean robust cost (mm²). Far
      beyond the scale (the L1-like part of ``soft_l1``) the step overshoots, up to twice the IRLS step, and the
      damping takes it back, so a robust fit needs more iterations (about 24 against 7 on ``synthetic-outliers`` at
      3σ, run to convergence) and the paper's absolute ``tol`` can stop it short of the robust optimum (``--stop
      relative`` does not).
    * A stack of problems (:meth:`minimize_stack`, how the bench runs the cases of a table): each problem iterates
      as it would alone, with its own damping, retries and stop rule, every trial one evaluation of the problems
      still trying (:func:`~optimizers.bounded.descend`); ``minimize`` is the stack of one.
    """

    mu0: float = 5.0
    max_retries: int = 12

    def __post_init__(self) -> None:
        if not self.mu0 > 0 or self.max_retries < 1:
            raise ValueError("lm: mu0 must be > 0 and max_retries ≥ 1, "
                             f"got mu0={self.mu0}, max_retries={self.max_retries}")

    def minimize(self, problem: Problem, x0: torch.Tensor, stop: StopRule, generator: torch.Generator) -> Result:
        """LM on one problem: :meth:`minimize_stack` on a stack of one."""
        return self.minimize_stack(ProblemStack.of([problem]), x0[None], stop, [generator])[0]

    def minimize_stack(self, stack: ProblemStack, x0: torch.Tensor, stop: StopRule,
                       generators: list[torch.Generator]) -> list[Result]:
        """LM on every problem of ``stack`` at once, ``x0: (K, p)`` (:func:`~optimizers.bounded.descend`): each
        problem with its own damping, retries and stop rule; the generators are not drawn from."""
        return descend(stack, x0, stop, self.mu0, self.max_retries, self.attempt, "no descent")

    def attempt(self, at: Trial) -> Tried:
        """One trial of the problems that try (:class:`~optimizers.bounded.Trial`): the bounded step at their
        damping, accepted where its gain ratio is positive; ``(x_new, r_new, accepted, μ, ν)``, all ``(K, ...)``."""
        x_new, r_new, gain = lm_trial(at.stack, at.x, at.r, at.jac, at.mu, at.trying)
        mu, nu = nielsen_damping(at.mu, at.nu, gain)
        return x_new, r_new, gain > 0, mu, nu
