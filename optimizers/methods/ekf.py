"""M1: extended Kalman filter over the parameter vector, one cable length per update."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from optimizers.problem import Problem, Result, StopRule
from optimizers.progress import Progress
from optimizers.registry import register
from optimizers.stack import BATCHED, ProblemStack


def kalman_update(
    x: torch.Tensor, cov: torch.Tensor, residual: torch.Tensor, jac: torch.Tensor, noise_var: torch.Tensor | float
) -> tuple[torch.Tensor, torch.Tensor]:
    """One Kalman measurement update, covariance in Joseph form, batched over leading dimensions.

    ``x: (..., p)`` prior state, ``cov: (..., p, p)`` its (symmetric) covariance; ``residual: (..., k)`` the
    residuals at ``x`` (predicted minus measured, so the innovation is ``−residual``);
    ``jac: (..., k, p)`` their Jacobian; ``noise_var`` the variance R of each measurement (a number, or
    ``(...)`` one per problem of a stack). Returns the posterior ``(x (..., p), cov (..., p, p))``::

        S = H P Hᵀ + R,  K = P Hᵀ S⁻¹,  x ← x − K r,
        P ← (I − K H) P (I − K H)ᵀ + K R Kᵀ

    The Joseph form is a sum of two positive semi-definite terms and, unlike the short form ``P − K H P``,
    insensitive to first order to an error in the gain (Bucy & Joseph 1968), so the thousands of updates
    that shrink ``P`` by orders of magnitude keep it a covariance. For one measurement (``k = 1``, the
    filter's case) it is evaluated in ``O(p²)``: with ``v = P hᵀ`` and ``g = v / S``, ``(I − g h) P (I − g h)ᵀ +
    R g gᵀ = P − g vᵀ − v gᵀ + S g gᵀ`` exactly (``h P = vᵀ``), symmetric by construction; no ``p × p`` product
    and no solver (which could raise on a problem of a stack whose state is no longer finite). Otherwise the
    products and a solve with ``S``.
    """
    k, p = jac.shape[-2], jac.shape[-1]
    noise = torch.as_tensor(noise_var, dtype=cov.dtype, device=cov.device)
    if k == 1:
        h = jac[..., 0, :]  # (..., p)
        v = (cov @ h[..., None])[..., 0]  # (..., p)  P hᵀ
        innovation = (h * v).sum(dim=-1) + noise  # (...,)  S
        gain = v / innovation[..., None]  # (..., p)
        outer = gain[..., :, None] * v[..., None, :]  # (..., p, p)  g vᵀ
        cov = cov - outer - outer.mT + innovation[..., None, None] * (gain[..., :, None] * gain[..., None, :])
        return x - gain * residual, cov
    noise = noise[..., None, None]  # (..., 1, 1)
    innovation_cov = jac @ cov @ jac.mT + noise * torch.eye(k, dtype=cov.dtype, device=cov.device)  # (..., k, k)
    full_gain = torch.linalg.solve(innovation_cov, jac @ cov).mT  # (..., p, k); S and P are symmetric
    reduce = torch.eye(p, dtype=cov.dtype, device=cov.device) - full_gain @ jac  # (..., p, p)
    cov = reduce @ cov @ reduce.mT + noise * (full_gain @ full_gain.mT)  # (..., p, p)
    return x - (full_gain @ residual[..., None])[..., 0], cov


def filter_pass(
    rows: list[ProblemStack],
    x: torch.Tensor,
    cov: torch.Tensor,
    process_cov: torch.Tensor,
    noise_var: torch.Tensor,
    lower: torch.Tensor,
    upper: torch.Tensor,
    active: list[bool],
) -> tuple[torch.Tensor, torch.Tensor]:
    """One pass of the filter over the measurement rows of every problem of a stack, in the given order.

    ``rows``: the stack restricted to one row each (:meth:`ProblemStack.restricted`); ``x: (K, p)``,
    ``cov, process_cov: (K, p, p)``, ``noise_var: (K,)``, the boxes ``lower, upper: (K, p)``; ``active: (K,)``
    the problems still running (the others are evaluated but not counted, and their state is left as it is).
    Each row is a random-walk prediction ``P ← P + Q`` followed by :func:`kalman_update` with that row's
    residual and ``(1, p)`` Jacobian at the current state, then the projection onto each problem's box.
    Returns ``(x, cov)`` after the pass.
    """
    running = torch.tensor(active, device=x.device)  # (K,)
    for row in rows:
        residual, jac = row.linearize(x[:, None], active)  # (K, 1, 1), (K, 1, 1, p)
        x_new, cov_new = kalman_update(x, cov + process_cov, residual[:, 0], jac[:, 0], noise_var)
        x = torch.where(running[:, None], torch.clamp(x_new, lower, upper), x)
        cov = torch.where(running[:, None, None], cov_new, cov)
    return x, cov


@register("ekf", paper_id="M1", capabilities={"anytime", BATCHED})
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
    * Prior ``P0 = diag((prior_fraction · half-width)²)`` from the search box (the bounds but on a tracker's
      frame and tool, whose ±200 mm, ±180° would make a prior of 33 mm and 30°): with the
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
    * The values (``measurement_sigma = 0.03`` mm with covariance matching, ``Q`` from 10⁻⁴ mm and 10⁻⁵°,
      ``prior_fraction = 1/6``) are tuned on the synthetic tuning set (:mod:`bench.experiment.tuning`, validation
      RMSE, the paper's stop rule); the grids and scores: ``docs/methods/ekf.md``.
    * Bounds: after each update the state is projected onto the box (the covariance is
      left as it is, the usual practice for a projected Kalman filter).
    * Robust loss (``--loss``, :mod:`optimizers.robust`): each row's measurement is its robust residual ``r̃`` with
      the Jacobian ``g·J`` (:func:`~optimizers.robust.robust_linearized`), so a gross error's innovation shrinks by
      ``q`` and its measurement Jacobian by ``g`` (for ``soft_l1`` about ``√(2s/|r|)`` and ``√(s/(2|r|))``): an
      M-estimator's Kalman update, while an inlier's is the plain one; the covariance matching (``R`` from the
      mean square of the residuals) and the stop rule use the mean robust cost.
    """

    prior_fraction: float = 1.0 / 6.0
    measurement_sigma: float = 0.03
    adaptive_noise: bool = True
    process_sigma_length: float = 1e-4
    process_sigma_angle_deg: float = 1e-5

    def initial_covariance(self, stack: ProblemStack) -> torch.Tensor:
        """``(K, p, p)`` prior covariance of each problem from the half-widths of its search box (its bounds but on
        a tracker's frame and tool, :attr:`optimizers.Problem.search_width`)."""
        half_width = stack.search_width / 2  # (K, p)
        return torch.diag_embed((self.prior_fraction * half_width) ** 2)

    def process_covariance(self, stack: ProblemStack) -> torch.Tensor:
        """``(K, p, p)`` random-walk covariance Q added before each update (the same for every problem)."""
        sigma = stack.problems[0].by_kind(self.process_sigma_length, self.process_sigma_angle_deg)  # (p,)
        return torch.diag(sigma**2).to(stack.x0.device).expand(stack.size, -1, -1)

    def minimize(self, problem: Problem, x0: torch.Tensor, stop: StopRule, generator: torch.Generator) -> Result:
        """The filter on one problem: :meth:`minimize_stack` on a stack of one."""
        return self.minimize_stack(ProblemStack.of([problem]), x0[None], stop, [generator])[0]

    def minimize_stack(self, stack: ProblemStack, x0: torch.Tensor, stop: StopRule,
                       generators: list[torch.Generator]) -> list[Result]:
        """The filter on every problem of ``stack`` at once, ``x0: (K, p)``: one row update of all the problems per
        kernel call, each problem stopped by its own :class:`Progress` (and frozen from then on)."""
        lower, upper = stack.lower, stack.upper  # (K, p)
        x = torch.clamp(x0, lower, upper)  # (K, p)
        r = stack.residuals(x[:, None])[:, 0]  # (K, m)
        loss = r.square().mean(dim=-1)  # (K,)
        progress = [Progress(problem, stop, x[k], float(loss[k])) for k, problem in enumerate(stack.problems)]
        rows = [stack.restricted(torch.tensor([i], device=x.device)) for i in range(r.shape[-1])]  # a stack per row
        cov, process_cov = self.initial_covariance(stack), self.process_covariance(stack)
        active = [True] * stack.size
        floor = torch.full_like(loss, self.measurement_sigma**2)
        while any(active):
            noise_var = torch.maximum(floor, loss) if self.adaptive_noise else floor  # (K,)
            x, cov = filter_pass(rows, x, cov, process_cov, noise_var, lower, upper, active)
            loss = stack.loss(x[:, None], active)[:, 0]
            for k in range(stack.size):
                if active[k] and progress[k].record(x[k], float(loss[k])):
                    active[k] = False
        return [own.result() for own in progress]
