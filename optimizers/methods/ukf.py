"""Unscented Kalman filter over the parameter vector: the first stage of M4 (UKF-VSLM)."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from optimizers.problem import FAILED, Problem, Result, StopRule
from optimizers.progress import Progress
from optimizers.registry import register
from optimizers.stack import BATCHED, ProblemStack


@dataclass(frozen=True)
class SigmaWeights:
    """Scaled unscented transform weights (Wan & van der Merwe 2000) for ``n`` dimensions.

    ``spread = n + λ = α²(n + κ)`` (the squared distance of the points from the mean in
    units of the covariance), ``mean, cov: (2n+1,)`` the weights ``W^(m), W^(c)``:
    ``W_0^(m) = λ/(n+λ)``, ``W_0^(c) = W_0^(m) + 1 − α² + β``, ``W_i = 1/(2(n+λ))``.
    """

    alpha: float
    beta: float
    spread: float
    mean: torch.Tensor
    cov: torch.Tensor

    @classmethod
    def scaled(cls, n: int, alpha: float = 1e-3, beta: float = 2.0, kappa: float = 0.0,
               device: torch.device | str = "cpu") -> SigmaWeights:
        """The weights of ``n`` dimensions, float64 on ``device`` (the problems')."""
        spread = alpha**2 * (n + kappa)  # n + λ, computed without the cancellation of λ = α²(n+κ) − n
        lam = spread - n
        mean = torch.full((2 * n + 1,), 0.5 / spread, dtype=torch.float64, device=device)
        mean[0] = lam / spread
        cov = mean.clone()
        cov[0] = mean[0] + 1.0 - alpha**2 + beta
        return cls(alpha, beta, spread, mean, cov)

    def moments(self, a: torch.Tensor, b: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Weighted means of ``a: (..., 2n+1, u)``, ``b: (..., 2n+1, v)`` and their weighted cross-covariance
        ``(..., u, v)`` (the leading dimensions: problems of a stack).

        Algebraically ``Σ W^(m)_i a_i`` and ``Σ W^(c)_i (a_i − ā)(b_i − b̄)ᵀ``, evaluated about the
        central point (``a'_i = a_i − a_0``, so that ``ā = a_0 + Σ_{i>0} W_i a'_i`` and the
        covariance is ``Σ_{i>0} W_i a'_i b'_iᵀ + (β − α²)(ā − a_0)(b̄ − b_0)ᵀ``): with α = 1e-3 the
        textbook sums add terms of size ``|W_0| ≈ 1e6`` that cancel; this form has none.
        """
        w = self.mean[1:, None]  # (2n, 1)
        da, db = a[..., 1:, :] - a[..., :1, :], b[..., 1:, :] - b[..., :1, :]  # (..., 2n, u), (..., 2n, v)
        shift_a, shift_b = (w * da).sum(-2), (w * db).sum(-2)  # (..., u), (..., v)
        outer = shift_a[..., :, None] * shift_b[..., None, :]  # (..., u, v)
        cov = (w * da).mT @ db + (self.beta - self.alpha**2) * outer  # (..., u, v)
        return a[..., 0, :] + shift_a, b[..., 0, :] + shift_b, cov


def sigma_points(x: torch.Tensor, factor: torch.Tensor, spread: float) -> torch.Tensor:
    """``x: (..., n)`` and the Cholesky factor ``factor: (..., n, n)`` of its covariance ``L Lᵀ`` → ``(..., 2n+1, n)``:
    ``x``, then ``x ± √(n+λ)·L_j``."""
    offsets = (spread**0.5) * factor.mT  # (..., n, n), row j = √(n+λ)·L[:, j]
    centre = x[..., None, :]  # (..., 1, n)
    return torch.cat([centre, centre + offsets, centre - offsets], dim=-2)


def project_in_metric(x: torch.Tensor, cov: torch.Tensor, lower: torch.Tensor, upper: torch.Tensor) -> torch.Tensor:
    """Projects ``x: (n,)`` onto the box in the metric of ``cov⁻¹`` (Simon & Chia 2002).

    The parameters outside the box are pinned to the bound they cross and the others move
    with them along their correlation, ``x − P_{:A} P_{AA}⁻¹ (x_A − b_A)``; pinning repeats
    until nothing is outside (at most ``n`` rounds), then a clip removes rounding.
    """
    pinned = torch.zeros_like(x, dtype=torch.bool)
    bound = x.clone()
    projected = x
    for _ in range(len(x)):
        outside = (projected < lower) | (projected > upper)
        if not bool(outside.any()):
            break
        bound = torch.where(outside, projected.clamp(lower, upper), bound)
        pinned |= outside
        a = pinned.nonzero().flatten()
        projected = x - cov[:, a] @ torch.linalg.solve(cov[a][:, a], x[a] - bound[a])
    return torch.clamp(projected, lower, upper)


def unscented_update(stack: ProblemStack, x: torch.Tensor, cov: torch.Tensor, weights: SigmaWeights,
                     noise_variance: torch.Tensor, active: list[bool]) -> tuple[torch.Tensor, torch.Tensor, list[str]]:
    """One batch measurement update of every active problem of ``stack``: all its training residuals at once.

    The measurement is ``z = 0`` (the residual of a perfect model), predicted by the unscented
    transform of the residuals. ``x: (K, p)``, ``cov: (K, p, p)`` the predicted states and
    covariances, ``noise_variance: (K,)`` that of each residual (mm²). The sigma points (one ``(K, 2p+1, p)`` batch,
    evaluated for the problems still ``active``) are projected onto each box and their own mean and covariance serve
    as the prior (equal to ``x, cov`` when no point was projected, so the joint statistics stay consistent and
    ``cov⁺`` positive semi-definite); the updated mean is projected in the metric of ``cov⁺``
    (:func:`project_in_metric`). Returns ``(x⁺ (K, p), cov⁺ (K, p, p), failures)``: ``failures[k]`` why problem
    ``k``'s update failed (a covariance that is not positive definite, whose sigma points are then not evaluated, or
    a singular innovation or projection; ``""`` where it did not); the rows of the problems not updated (stopped or
    failed) are ``x, cov`` as given.
    """
    factor, info = torch.linalg.cholesky_ex(cov)  # (K, p, p), (K,)
    failures = [f"the covariance is not positive definite (its leading minor of order {order} is not)" if on and order
                else "" for on, order in zip(active, info.tolist())]
    evaluated = [on and not why for on, why in zip(active, failures)]
    if not any(evaluated):
        return x, cov, failures
    points = stack.clip(sigma_points(x, factor, weights.spread))  # (K, 2p+1, p)
    predicted = stack.residuals(points, evaluated)  # (K, 2p+1, m)
    chosen = [k for k, on in enumerate(evaluated) if on]
    index = torch.tensor(chosen, device=x.device)  # (k,)
    points, predicted = points[index], predicted[index]  # (k, 2p+1, p), (k, 2p+1, m): the evaluated problems'
    mean, z_mean, cross = weights.moments(points, predicted)  # (k, p), (k, m), (k, p, m)
    _, _, prior_cov = weights.moments(points, points)  # (k, p, p)
    _, _, z_cov = weights.moments(predicted, predicted)  # (k, m, m)
    eye = torch.eye(z_cov.shape[-1], dtype=z_cov.dtype, device=z_cov.device)
    innovation_cov = z_cov + noise_variance[index, None, None] * eye  # (k, m, m)
    gain_t, singular = torch.linalg.solve_ex(innovation_cov, cross.mT)  # (k, m, p)  Kᵀ = P_zz⁻¹ P_xzᵀ
    gain = gain_t.mT  # (k, p, m)  K = P_xz P_zz⁻¹
    cov_new = prior_cov - gain @ cross.mT  # P − K P_zz Kᵀ = P − K P_xzᵀ
    # z = 0; a matrix-vector product per problem: a batched one rounds otherwise than one alone (bmm, gemv), which the
    # filter's ill-conditioned gain amplifies (to 1e-7 of x over 60 iterations), so a problem's update is the same in
    # any stack
    x_new = mean - torch.stack([row_gain @ row_z for row_gain, row_z in zip(gain, z_mean)])  # (k, p)
    lower, upper = stack.lower[index], stack.upper[index]  # (k, p)
    outside = ((x_new < lower) | (x_new > upper)).any(dim=-1)  # (k,)
    x_out, cov_out = x.clone(), cov.clone()
    x_out[index] = torch.clamp(x_new, lower, upper)  # the projection of a mean inside its box
    cov_out[index] = 0.5 * (cov_new + cov_new.mT)
    for row, (k, bad, out) in enumerate(zip(chosen, singular.tolist(), outside.tolist())):
        try:
            if bad:
                raise torch.linalg.LinAlgError("the innovation covariance is singular")
            if out:
                x_out[k] = project_in_metric(x_new[row], cov_new[row], lower[row], upper[row])
        except torch.linalg.LinAlgError as err:
            failures[k] = str(err)
            x_out[k], cov_out[k] = x[k], cov[k]
    return x_out, cov_out, failures


@register("ukf", capabilities={"exact", "anytime", BATCHED})
@dataclass(frozen=True)
class UnscentedKalmanFilter:
    """Unscented Kalman filter over the parameter vector (scaled sigma points, α=1e-3, β=2, κ=0).

    State: the parameter vector with a random-walk model ``x_k = x_{k−1} + w``,
    ``w ~ N(0, Q)``; measurement: the training residuals, whose value at the true
    parameters is 0 up to noise ``N(0, R)``. Interpretations (Li et al.'s UKF-VSLM is not at hand):

    * Batch update: one update takes all ``m`` training residuals as one measurement
      vector, so the ``2p+1`` sigma points are one ``(2p+1, p)`` batch through
      ``problem.residuals`` and each update relinearises (statistically) the whole data
      set at the current estimate. For a linear model, ``m`` scalar updates with no
      process noise in between give the same posterior as one batch update; the batch
      pays one residual evaluation of the sigma points instead of ``m``. On a stack of problems
      (:meth:`minimize_stack`) the sigma points of every problem are one ``(K, 2p+1, p)`` batch.
    * One **iteration** = one prediction (``P ← P + Q``) and one batch update of the same
      training set (an iterated filter: each pass relinearises and tightens the posterior),
      then one evaluation of the new mean for the record.
    * Prior ``P_0 = diag(σ_0²)``: ``prior_length`` mm for lengths and the anchor,
      ``prior_angle_deg`` for angles; it regularises the directions the data do not see
      (``δα6``). 1 mm and 0.2°, tuned on the synthetic tuning set (:mod:`bench.experiment.tuning`,
      validation RMSE in units of the noise, the paper's stop rule) over {0.3, 1, 3} mm ×
      {0.06, 0.2, 0.6}°: 1.0714, 1.0701, 1.0798 / 1.0340, **1.0309**, 1.0374 / 1.0371,
      1.0332, 1.0419 (rows by length; the former values had been read off the synthetic
      evaluation set's truth, which draws 0.8 mm and 0.2°).
    * Process noise ``Q = (process_fraction·σ_0)²`` on the diagonal: the random walk keeps the
      posterior from collapsing over the passes. ``process_fraction = 0.1``: on the tuning set
      {0.01, 0.03, 0.1, 0.3} score 1.0295, 1.0294, 1.0309, 1.0351, within 0.15 % for
      0.01–0.1; of those only 0.1 converges on noise-free data (0.01 and 0.03 stall near
      2·10⁻⁷ mm² on the conformance kit's case, 0.1 reaches 10⁻¹⁶), so 0.1 is kept.
    * Measurement noise ``R = σ̂² I`` with ``σ̂²`` the mean squared residual at the current
      estimate (the residual-variance estimate of an adaptive filter, covariance matching
      as in Mehra 1972), at least ``noise_floor²`` (a numerical guard against a zero
      residual, not a tuned setting). A fixed R has to guess the misfit of the data set,
      which on real data is mostly model error rather than noise; the EKF's fixed-R variant
      scored worse than covariance matching at every value on the tuning set
      (:class:`~optimizers.methods.ekf.ExtendedKalmanFilter`).
    * Bounds: the sigma points are projected onto the box before evaluation and their
      statistics use the projected points; the updated mean is projected in the metric of
      the posterior covariance (:func:`project_in_metric`), so a parameter stopped at a
      bound does not leave the correlated ones where its unconstrained value wanted them.
    * No acceptance test (a filter); the result is the best mean evaluated.
    * Robust loss (``--loss``, :mod:`optimizers.robust`): the measurements the filter drives to zero are the robust
      residuals ``r̃`` predicted at the sigma points, so a gross error enters with ``|r̃| = s√ρ`` instead of ``|r|``
      (about ``√(2s|r|)`` for ``soft_l1``): an M-estimator's update; covariance matching measures the spread of
      ``r̃``, and the best mean is the one of lowest mean robust cost.
    """

    alpha: float = 1e-3
    beta: float = 2.0
    kappa: float = 0.0
    prior_length: float = 1.0
    prior_angle_deg: float = 0.2
    process_fraction: float = 0.1
    noise_floor: float = 1e-6

    def __post_init__(self) -> None:
        if not (self.alpha > 0 and self.prior_length > 0 and self.prior_angle_deg > 0):
            raise ValueError("ukf: alpha and the prior deviations must be > 0")
        if not (self.process_fraction > 0 and self.noise_floor > 0):
            raise ValueError(
                f"ukf: process_fraction and noise_floor must be > 0 (the covariances must stay positive "
                f"definite), got {self.process_fraction}, {self.noise_floor}"
            )

    def minimize(self, problem: Problem, x0: torch.Tensor, stop: StopRule, generator: torch.Generator) -> Result:
        """The filter on one problem: :meth:`minimize_stack` on a stack of one."""
        return self.minimize_stack(ProblemStack.of([problem]), x0[None], stop, [generator])[0]

    def minimize_stack(self, stack: ProblemStack, x0: torch.Tensor, stop: StopRule,
                       generators: list[torch.Generator]) -> list[Result]:
        """The filter on every problem of ``stack`` at once, ``x0: (K, p)``: one batch update of all the problems per
        iteration (their ``(K, 2p+1, p)`` sigma points in one evaluation), each problem stopped by its own
        :class:`Progress` and frozen from then on, or by the failure of its update."""
        x = stack.clip(x0)  # (K, p)
        progress = [Progress(problem, stop, x[k]) for k, problem in enumerate(stack.problems)]
        loss = x.new_tensor([own.best_loss for own in progress])  # (K,)
        weights = SigmaWeights.scaled(stack.p, self.alpha, self.beta, self.kappa, device=x.device)
        prior = stack.problems[0].by_kind(self.prior_length, self.prior_angle_deg).square()  # (p,) σ_0²
        cov = torch.diag(prior).expand(stack.size, -1, -1)  # (K, p, p)
        process = torch.diag(self.process_fraction**2 * prior)  # (p, p)
        active = [True] * stack.size
        while any(active):
            noise_variance = torch.clamp(loss, min=self.noise_floor**2)  # (K,)
            x_new, cov_new, failures = unscented_update(stack, x, cov + process, weights, noise_variance, active)
            for k, why in enumerate(failures):
                if why:
                    progress[k].finish(FAILED, f"covariance update failed at iteration {progress[k].iteration + 1}: "
                                               f"{why}")
                    active[k] = False
            running = torch.tensor(active, device=x.device)  # (K,)
            x = torch.where(running[:, None], x_new, x)
            cov = torch.where(running[:, None, None], cov_new, cov)
            if not any(active):
                break
            loss = stack.loss(x[:, None], active)[:, 0]  # (K,), zeros for the stopped problems
            for k, value in enumerate(loss.tolist()):
                if active[k] and progress[k].record(x[k], value):
                    active[k] = False
        return [own.result() for own in progress]
