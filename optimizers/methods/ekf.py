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

    A model may do the whole pass itself (:meth:`Problem.filter_pass`; the cable model of a DH arm in C,
    :func:`kinematics.native.ekf_cable_pass`), with these operations in this order, bit for bit; the filter
    then does not call this loop.
    """
    for row in rows:
        cov = cov + process_cov  # (p, p)
        residual, jac = (t[0] for t in row.linearize(x[None]))  # (1,), (1, p)
        x, cov = kalman_update(x, cov, residual, jac, noise_var)
        x = clip(x)
    return x, cov


@register("ekf", paper_id="M1", capabilities={"anytime"})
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
      default 1/6 the box is the ±6σ region of the prior (σ = 0.83 mm on lengths and the
      anchor, 1.3° on angles). It keeps the rank-deficient directions (``δα6`` does not
      move the flange) finite.
    * ``R`` by covariance matching (Mehra 1972, "Approaches to adaptive filtering";
      ``adaptive_noise``), once per pass: the mean squared training residual at the start
      of the pass, floored at ``measurement_sigma²``. A measurement's noise, for the
      filter, is everything the model does not explain, which no constant knows in
      advance: a fixed ``R`` too small trusts every row too much and its first updates
      overshoot; one too large crawls.
    * ``Q = diag(process_sigma²)`` per update, from ``process_sigma_length`` mm (lengths
      and the anchor) and ``process_sigma_angle_deg``. The parameters are constant, so
      ``Q`` is not a physical drift: passing over the same rows again counts their
      information again, and without ``Q`` the gain would decay like ``1/pass``; ``Q``
      sets a floor under it.
    * The values, tuned on the synthetic tuning set (:mod:`bench.tuning`, validation RMSE in
      units of the noise, the paper's stop rule; one setting at a time: the floor with the
      others at the former defaults, then ``Q`` and the prior, each with the new floor and
      the other at its former value, then all together): the floor ``measurement_sigma = 0.03`` mm over
      {0.03, 0.1, 0.3, 1}: 1.0500, 1.0505, 1.0939, 1.2315 with covariance matching against
      1.1432, 1.1173, 1.1140, 1.2318 (and 1.3616 at 3 mm) with ``R`` fixed at the value; the
      process noise ``10⁻⁴`` mm and ``10⁻⁵``° over ``10⁻⁶ … 10⁻²`` mm (the angle a tenth in
      degrees): 1.0464, 1.0464, **1.0463**, 1.0500, 1.1195; ``prior_fraction = 1/6`` over
      {1/12, 1/6, 1/3, 2/3}: 1.0591, **1.0430**, 1.0500, 1.0625. Together 1.0402 (the
      former 0.3 mm, 10⁻³ mm, 1/3: 1.0939; with a 0.1 mm floor 1.0579, with a prior of 1/3
      1.0463, with ``R`` fixed 1.1325). On the tuning set's noise levels (0.05 and 1 mm)
      a 0.03 mm floor is not reached; it is a guard for noise-free data, which run on it
      after their first pass.
    * Bounds: after each update the state is projected onto the box (the covariance is
      left as it is, the usual practice for a projected Kalman filter).
    """

    prior_fraction: float = 1.0 / 6.0
    measurement_sigma: float = 0.03
    adaptive_noise: bool = True
    process_sigma_length: float = 1e-4
    process_sigma_angle_deg: float = 1e-5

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
        rows: list[Problem] = []  # the single-row problems, made only if the model has no pass of its own
        cov = self.initial_covariance(problem)
        process_cov = self.process_covariance(problem)
        loss = progress.best_loss
        while True:
            noise_var = max(self.measurement_sigma**2, loss) if self.adaptive_noise else self.measurement_sigma**2
            native = problem.filter_pass(x, cov, process_cov, noise_var)  # the model's own row loop (C), if any
            if native is not None:
                x, cov = native
            else:
                rows = rows or [problem.restricted(torch.tensor([i])) for i in range(r.shape[0])]
                x, cov = filter_pass(rows, x, cov, process_cov, noise_var, problem.clip)
            loss = float(problem.loss(x[None])[0])
            if progress.record(x, loss):
                break
        return progress.result()
