"""M2: Levenberg–Marquardt with gain-ratio damping (paper eq. 9)."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from optimizers.problem import STALLED, Problem, Progress, Result, StopRule
from optimizers.registry import register


def damped_step(jac: torch.Tensor, r: torch.Tensor, mu: float) -> torch.Tensor:
    """Paper eq. 9: ``Δx = −(JᵀJ + μI)⁻¹ Jᵀ f``; ``jac: (m, p)``, ``r: (m,)`` → ``(p,)``.

    ``μ > 0`` keeps the system positive definite even though the DH Jacobian is
    rank-deficient (``δα6`` does not move the flange centre).
    """
    jtj = jac.T @ jac  # (p, p)
    eye = torch.eye(jtj.shape[0], dtype=jtj.dtype)
    return -torch.linalg.solve(jtj + mu * eye, jac.T @ r)


def gain_ratio(r: torch.Tensor, r_new: torch.Tensor, jac: torch.Tensor, h: torch.Tensor) -> float:
    """Actual over predicted fall of ``||r||²`` for the step ``h: (p,)`` taken from residuals
    ``r: (m,)`` to ``r_new: (m,)``; the prediction is the linear model's, ``||r||² − ||r + J h||²``
    with ``jac: (m, p)``. −1 when the model predicts no fall."""
    predicted = r.square().sum() - (r + jac @ h).square().sum()
    return float((r.square().sum() - r_new.square().sum()) / predicted) if predicted > 0 else -1.0


def nielsen_damping(mu: float, nu: float, gain: float) -> tuple[float, float]:
    """Nielsen's (1999) damping update: ``(μ, ν)`` after a step of gain ratio ``gain``.

    Accepted (``gain > 0``): ``μ ← μ·max(1/3, 1 − (2·gain − 1)³)``, ``ν ← 2``;
    rejected: ``μ ← μ·ν``, ``ν ← 2ν``.
    """
    if gain > 0:
        return mu * max(1.0 / 3.0, 1.0 - (2.0 * gain - 1.0) ** 3), 2.0
    return mu * nu, nu * 2.0


def lm_trial(problem: Problem, x: torch.Tensor, r: torch.Tensor, jac: torch.Tensor, mu: float):
    """One bounded LM trial step from ``x: (p,)``.

    Returns ``(x_new (p,), r_new (m,), gain ratio)``: the step is projected onto the bounds and
    judged by :func:`gain_ratio` of the projected step.
    """
    x_new = problem.clip(x + damped_step(jac, r, mu))
    r_new = problem.residuals(x_new[None])[0]
    return x_new, r_new, gain_ratio(r, r_new, jac, x_new - x)


@register("lm", paper_id="M2", capabilities={"exact"})
@dataclass(frozen=True)
class LevenbergMarquardt:
    """Levenberg–Marquardt, paper eq. 9, damping adapted by the gain ratio (Nielsen).

    Interpretations (the paper gives eq. 9 only):

    * Initial damping ``mu0 = 5`` (the value the paper's Table 3 uses for AMLM, so M2
      and M7 differ only by the momentum).
    * Damping update of Nielsen (1999) / Madsen–Nielsen–Tingleff: on an accepted step
      (ρ > 0) ``μ ← μ·max(1/3, 1 − (2ρ − 1)³)``, ``ν ← 2``; on a rejected one
      ``μ ← μ·ν``, ``ν ← 2ν``.
    * One **iteration** = one Jacobian and at most ``max_retries`` trial steps until one
      lowers the objective; when none does the method stops as ``stalled``.
    * Bounds: every trial point is projected onto the box.
    """

    mu0: float = 5.0
    max_retries: int = 12

    def __post_init__(self) -> None:
        if not self.mu0 > 0 or self.max_retries < 1:
            raise ValueError("lm: mu0 must be > 0 and max_retries ≥ 1, "
                             f"got mu0={self.mu0}, max_retries={self.max_retries}")

    def minimize(self, problem: Problem, x0: torch.Tensor, stop: StopRule, generator: torch.Generator) -> Result:
        x = problem.clip(x0)
        r = problem.residuals(x[None])[0]  # (m,)
        progress = Progress(problem, stop, x, float(r.square().mean()))
        mu, nu = self.mu0, 2.0
        while True:
            jac = problem.jacobian(x[None])[0]  # (m, p)
            for _ in range(self.max_retries):
                x_new, r_new, gain = lm_trial(problem, x, r, jac, mu)
                mu, nu = nielsen_damping(mu, nu, gain)
                if gain > 0:
                    x, r = x_new, r_new
                    break
            else:
                progress.finish(STALLED, f"no descent after {self.max_retries} damping increases (μ = {mu:.3g})")
                break
            if progress.record(x, float(r.square().mean())):
                break
        return progress.result()
