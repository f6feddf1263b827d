"""M1: extended Kalman filter over the parameter vector, one cable length per update."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch

from optimizers.problem import Problem, Progress, Result, StopRule
from optimizers.registry import register


def kalman_update(
    x: torch.Tensor, cov: torch.Tensor, residual: torch.Tensor, jac: torch.Tensor, noise_var: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """One Kalman measurement update, covariance in Joseph form.

    ``x: (p,)`` prior state, ``cov: (p, p)`` its covariance; ``residual: (k,)`` the
    residuals at ``x`` (predicted minus measured, so the innovation is ``−residual``);
    ``jac: (k, p)`` their Jacobian; ``noise_var`` the variance R of each measurement.
    Returns the posterior ``(x (p,), cov (p, p))``::

        S = H P Hᵀ + R,  K = P Hᵀ S⁻¹,  x ← x − K r,
        P ← (I − K H) P (I − K H)ᵀ + K R Kᵀ

    The Joseph form is a sum of two positive semi-definite terms, so rounding cannot
    make ``P`` indefinite; the short form ``P − K H P`` subtracts and, over thousands of
    updates that shrink ``P`` by orders of magnitude, can.
    """
    k = jac.shape[0]
    innovation_cov = jac @ cov @ jac.T + noise_var * torch.eye(k, dtype=cov.dtype)  # (k, k)
    gain = torch.linalg.solve(innovation_cov, jac @ cov).T  # (p, k); S and P are symmetric
    reduce = torch.eye(cov.shape[0], dtype=cov.dtype) - gain @ jac  # (p, p)
    cov = reduce @ cov @ reduce.T + noise_var * (gain @ gain.T)  # (p, p)
    return x - gain @ residual, cov


def filter_pass(
    rows: list[Problem],
    x: torch.Tensor,
    cov: torch.Tensor,
    process_cov: torch.Tensor,
    noise_var: float,
    clip: Callable[[torch.Tensor], torch.Tensor],
) -> tuple[torch.Tensor, torch.Tensor]:
    """One pass of the filter over the measurement rows, in the given order.

    ``rows``: one single-row problem per measurement (:meth:`Problem.restricted`);
    ``x: (p,)``, ``cov, process_cov: (p, p)``; ``clip`` projects a ``(p,)`` state onto
    the bounds. Each row is a random-walk prediction ``P ← P + Q`` followed by
    :func:`kalman_update` with that row's residual and ``(1, p)`` Jacobian at the
    current state, then the projection. Returns ``(x, cov)`` after the pass.
    """
    for row in rows:
        cov = cov + process_cov  # (p, p)
        residual, jac = (t[0] for t in row.linearize(x[None]))  # (1,), (1, p)
        x, cov = kalman_update(x, cov, residual, jac, noise_var)
        x = clip(x)
    return x, cov


@register("ekf", paper_id="M1")
@dataclass(frozen=True)
class ExtendedKalmanFilter:
    """Extended Kalman filter over the parameter vector (M1), one cable length per update.

    The parameters are the state of a random walk ``x_{k+1} = x_k + w``, ``w ~ N(0, Q)``;
    the measurement of row ``i`` is its cable length, whose residual (paper eq. 8,
    predicted minus measured) the filter predicts to be 0 with noise variance ``R``.
    Each update linearises that one residual at the current estimate (the "extended"
    filter); :func:`kalman_update` gives the equations.

    Interpretations (the paper names the method only, citing its ref. 7):

    * One **iteration** = one pass over all training rows, in the order of the training
      set. The bench draws a case's rows uniformly at random, so that order is already
      a random one; keeping it fixed makes the filter deterministic (it ignores the
      generator). State and covariance carry over from pass to pass; the training loss
      after each pass (one :meth:`Problem.loss` call) is what :class:`Progress` records.
    * Prior ``P0 = diag((prior_fraction · half-width)²)`` from the bounds: with the
      default 1/3 the box is the ±3σ region of the prior (σ = 1.7 mm on lengths and the
      anchor, 2.7° on angles). It is deliberately weak next to the data, and it is what
      keeps the rank-deficient directions (``δα6`` does not move the flange) finite.
    * ``R`` by covariance matching, once per pass: the mean squared training residual
      at the start of the pass, floored at ``measurement_sigma²``. A measurement's
      noise, for the filter, is everything the model does not explain: on RobotCali the
      calibrated model still misses the cable lengths by ~2 mm RMS, and a filter told
      ``R = (0.3 mm)²`` trusts every row too much. Its first updates overshoot, and the
      training loss of a RobotCali-new case (120 rows drawn with seed 0) rises from 6.4
      to 103 mm² in the first pass (matched: 4.1 mm²). The floor is the instrument's
      level, 0.3 mm: joint angles are stored to 0.1°, a uniform rounding error of
      σ = 0.029° = 5·10⁻⁴ rad that reaches the flange through 300–600 mm lever arms
      (0.15–0.3 mm per joint along the cable), plus the encoder's own ~0.1 mm (the data
      README finds 0.4 mm RMS between the controller's positions and the nominal model
      from the rounding alone). A noise-free problem runs on the floor after its first
      pass.
    * ``Q = diag(process_sigma²)`` per update, from ``process_sigma_length`` mm (lengths
      and the anchor) and ``process_sigma_angle_deg``. The parameters are constant, so
      ``Q`` is not a physical drift: passing over the same rows again counts their
      information again, and without ``Q`` the gain would decay like ``1/pass``: the
      filter would grow more and more certain of an estimate that re-used the same
      rows. ``Q`` sets a floor under the gain: on the kit's synthetic problem the mean
      per-row leverage ``H P Hᵀ / R`` levels off near 0.035 after ten passes (0.021
      after twelve without ``Q``, still falling like ``1/pass``), a memory of about ten
      passes, while 96 × 60 updates add only 0.006 mm² to the variance of a direction
      the data do not see (against P0 = 2.8 mm²). Defaults: 10⁻³ mm and 10⁻⁴° (1.7 µrad,
      ~1 µm at the flange) per update.
    * Bounds: after each update the state is projected onto the box (the covariance is
      left as it is, the usual practice for a projected Kalman filter).
    """

    prior_fraction: float = 1.0 / 3.0
    measurement_sigma: float = 0.3
    process_sigma_length: float = 1e-3
    process_sigma_angle_deg: float = 1e-4

    def initial_covariance(self, problem: Problem) -> torch.Tensor:
        """``(p, p)`` prior covariance from the half-widths of the bounds."""
        half_width = (problem.upper - problem.lower) / 2
        return torch.diag((self.prior_fraction * half_width) ** 2)

    def process_covariance(self, problem: Problem) -> torch.Tensor:
        """``(p, p)`` random-walk covariance Q added before each update."""
        return torch.diag(problem.by_kind(self.process_sigma_length, self.process_sigma_angle_deg) ** 2)

    def minimize(self, problem: Problem, x0: torch.Tensor, stop: StopRule, generator: torch.Generator) -> Result:
        x = problem.clip(x0)
        r = problem.residuals(x[None])[0]  # (m,)
        progress = Progress(problem, stop, x, float(r.square().mean()))
        rows = [problem.restricted(torch.tensor([i])) for i in range(r.shape[0])]
        cov = self.initial_covariance(problem)
        process_cov = self.process_covariance(problem)
        loss = progress.best_loss
        while True:
            noise_var = max(self.measurement_sigma**2, loss)
            x, cov = filter_pass(rows, x, cov, process_cov, noise_var, problem.clip)
            loss = float(problem.loss(x[None])[0])
            if progress.record(x, loss):
                break
        return progress.result()
