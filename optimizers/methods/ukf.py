"""Unscented Kalman filter over the parameter vector: the first stage of M4 (UKF-VSLM).

Each update's algebra after the sigma points' residuals (:func:`posterior`: three weighted moments, the innovation
solve, the gain, the projection in the metric of the posterior) is three dozen small torch calls, 0.6 ms of
call overhead per update. It runs in C (:data:`POSTERIOR_SOURCE`, compiled by
:func:`kinematics.native.compile_library`) with torch's operations in torch's order: element-wise products and
sums as written; ``sum(0)`` as ATen's ``vectorized_outer_sum`` adds (``aten/src/ATen/native/cpu/SumKernel.cpp``:
blocks of four vectors of columns through ``multi_row_sum``'s four-level cascade, the other columns one by one
through ``row_sum``, whose four partial sums interleave the rows); and the products and solves through the MKL
routines torch calls, with torch's arguments (``mm`` of a transposed left factor: ``dgemm`` 'N', 'T' with the
factors swapped; ``gain @ cross.T``: 'T', 'N'; ``mv``: ``dgemv`` 'T'; ``linalg.solve``: ``dgetrf`` on the
column-major copy, ``dgetrs`` 'N'). So its numbers are the torch path's bit for bit, which a one-time check per
shape (:func:`_c_matches_torch`) confirms before it is used; where it fails, for float32 or autograd, or with
``CALBENCH_NATIVE=off`` the torch path runs.
"""

from __future__ import annotations

import ctypes
import functools
from dataclasses import dataclass

import torch

from kinematics import native
from optimizers.problem import FAILED, Problem, Progress, Result, StopRule
from optimizers.registry import register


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
    def scaled(cls, n: int, alpha: float = 1e-3, beta: float = 2.0, kappa: float = 0.0) -> SigmaWeights:
        spread = alpha**2 * (n + kappa)  # n + λ, computed without the cancellation of λ = α²(n+κ) − n
        lam = spread - n
        mean = torch.full((2 * n + 1,), 0.5 / spread, dtype=torch.float64)
        mean[0] = lam / spread
        cov = mean.clone()
        cov[0] = mean[0] + 1.0 - alpha**2 + beta
        return cls(alpha, beta, spread, mean, cov)

    def moments(self, a: torch.Tensor, b: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Weighted means of ``a: (2n+1, u)``, ``b: (2n+1, v)`` and their weighted cross-covariance ``(u, v)``.

        Algebraically ``Σ W^(m)_i a_i`` and ``Σ W^(c)_i (a_i − ā)(b_i − b̄)ᵀ``, evaluated about the
        central point (``a'_i = a_i − a_0``, so that ``ā = a_0 + Σ_{i>0} W_i a'_i`` and the
        covariance is ``Σ_{i>0} W_i a'_i b'_iᵀ + (β − α²)(ā − a_0)(b̄ − b_0)ᵀ``): with α = 1e-3 the
        textbook sums add terms of size ``|W_0| ≈ 1e6`` that cancel; this form has none.
        """
        w = self.mean[1:, None]  # (2n, 1)
        da, db = a[1:] - a[0], b[1:] - b[0]  # (2n, u), (2n, v)
        shift_a, shift_b = (w * da).sum(0), (w * db).sum(0)  # (u,), (v,)
        cov = (w * da).T @ db + (self.beta - self.alpha**2) * torch.outer(shift_a, shift_b)  # (u, v)
        return a[0] + shift_a, b[0] + shift_b, cov


def sigma_points(x: torch.Tensor, cov: torch.Tensor, spread: float) -> torch.Tensor:
    """``x: (n,)``, ``cov: (n, n)`` → ``(2n+1, n)``: ``x``, then ``x ± √(n+λ)·L_j`` with ``cov = L Lᵀ``."""
    offsets = (spread**0.5) * torch.linalg.cholesky(cov).T  # (n, n), row j = √(n+λ)·L[:, j]
    return torch.cat([x[None], x + offsets, x - offsets])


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


def unscented_update(
    problem: Problem, x: torch.Tensor, cov: torch.Tensor, weights: SigmaWeights, noise_variance: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """One batch measurement update: every residual of the training set at once.

    The measurement is ``z = 0`` (the residual of a perfect model), predicted by the unscented
    transform of ``problem.residuals``. ``x: (p,)``, ``cov: (p, p)`` the predicted state and
    covariance, ``noise_variance`` that of each residual (mm²); returns ``(x⁺ (p,), cov⁺ (p, p))``.
    The sigma points (one ``(2p+1, p)`` batch) are projected onto the box and their own mean and
    covariance serve as the prior (equal to ``x, cov`` when no point was projected, so the joint
    statistics stay consistent and ``cov⁺`` positive semi-definite); the updated mean is projected
    in the metric of ``cov⁺``.
    """
    points = problem.clip(sigma_points(x, cov, weights.spread))  # (2p+1, p)
    predicted = problem.residuals(points)  # (2p+1, m)
    updated = _native_posterior(points, predicted, weights, noise_variance, problem.lower, problem.upper)
    if updated is not None:
        return updated
    return posterior(points, predicted, weights, noise_variance, problem.lower, problem.upper)


def posterior(points: torch.Tensor, predicted: torch.Tensor, weights: SigmaWeights, noise_variance: float,
              lower: torch.Tensor, upper: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The measurement update of :func:`unscented_update` from its sigma points ``points: (2p+1, p)`` (projected
    onto the box ``lower, upper: (p,)``) and their residuals ``predicted: (2p+1, m)``; returns
    ``(x⁺ (p,), cov⁺ (p, p))``."""
    mean, z_mean, cross = weights.moments(points, predicted)  # (p,), (m,), (p, m)
    _, _, prior_cov = weights.moments(points, points)  # (p, p)
    _, _, z_cov = weights.moments(predicted, predicted)  # (m, m)
    innovation_cov = z_cov + noise_variance * torch.eye(len(z_mean), dtype=z_cov.dtype)  # (m, m)
    gain = torch.linalg.solve(innovation_cov, cross.T).T  # (p, m)  K = P_xz P_zz⁻¹
    cov_new = prior_cov - gain @ cross.T  # P − K P_zz Kᵀ = P − K P_xzᵀ
    x_new = project_in_metric(mean - gain @ z_mean, cov_new, lower, upper)  # z = 0
    return x_new, 0.5 * (cov_new + cov_new.T)


SUM_VECTOR = 4
"""Doubles per vector in torch's ``sum`` kernel (``aten/src/ATen/native/cpu/SumKernel.cpp``), which this torch
runs with 256-bit vectors on an AVX-512 machine too; a machine where it differs fails the check of
:func:`_c_matches_torch`."""

POSTERIOR_SOURCE = f"#define SUM_VECTOR {SUM_VECTOR}\n" + native.LAPACK_TABLE + r"""
static int ceil_log2(long x) { int r = 0; while ((1L << r) < x) ++r; return r; }

/* ATen's multi_row_sum: the sums over `size` rows (row i at in + i * row) of `count` columns (column k at
   in + k * column), in its cascade of four levels. out: count doubles; acc: 4 * count doubles. */
static void multi_row_sum(const double *in, long row, long column, long size, int count, double *acc,
                          double *out) {
    const int power = ceil_log2(size) / 4 > 4 ? ceil_log2(size) / 4 : 4;
    const long step = 1L << power, mask = step - 1;
    for (int k = 0; k < 4 * count; ++k) acc[k] = 0.0;
    long i = 0;
    while (i + step <= size) {
        for (long j = 0; j < step; ++j, ++i)
            for (int k = 0; k < count; ++k) acc[k] += in[i * row + k * column];
        for (int level = 1; level < 4; ++level) {
            for (int k = 0; k < count; ++k) {
                acc[level * count + k] += acc[(level - 1) * count + k];
                acc[(level - 1) * count + k] = 0.0;
            }
            if ((i & (mask << (level * power))) != 0) break;
        }
    }
    for (; i < size; ++i)
        for (int k = 0; k < count; ++k) acc[k] += in[i * row + k * column];
    for (int level = 1; level < 4; ++level)
        for (int k = 0; k < count; ++k) acc[k] += acc[level * count + k];
    for (int k = 0; k < count; ++k) out[k] = acc[k];
}

/* ATen's row_sum of one column (entries at in + i * row, i < size): four interleaved partial sums. */
static double row_sum(const double *in, long row, long size, double *acc) {
    double partial[4];
    const long groups = size / 4;
    multi_row_sum(in, 4 * row, row, groups, 4, acc, partial);
    for (long i = 4 * groups; i < size; ++i) partial[0] += in[i * row];
    for (int k = 1; k < 4; ++k) partial[0] += partial[k];
    return partial[0];
}

/* torch's a.sum(0) of a contiguous (rows, columns) with columns >= SUM_VECTOR (vectorized_outer_sum): blocks of
   4 vectors of columns through multi_row_sum, the rest column by column through row_sum; the output starts at 0.
   acc: 16 * SUM_VECTOR doubles. */
static void column_sums(long rows, int columns, const double *a, double *out, double *acc) {
    const int block = 4 * SUM_VECTOR;
    int j = 0;
    for (; j + block <= columns; j += block) {
        multi_row_sum(a + j, columns, 1, rows, block, acc, out + j);
        for (int k = 0; k < block; ++k) out[j + k] = 0.0 + out[j + k];
    }
    for (; j < columns; ++j) out[j] = 0.0 + row_sum(a + j, columns, rows, acc);
}

/* SigmaWeights.moments of a: (S, u) and b: (S, v), weights w: (S - 1,), coefficient c = beta - alpha^2:
   mean_a (u,), mean_b (v,), cov (u, v). work: (S - 1)(u + 2 v) + 16 SUM_VECTOR doubles. */
static void moments(const mkl *f, int S, int u, int v, const double *a, const double *b, const double *w, double c,
                    double *mean_a, double *mean_b, double *cov, double *work) {
    const int R = S - 1;
    double *weighted_a = work, *db = weighted_a + (long)R * u, *weighted_b = db + (long)R * v;
    double *acc = weighted_b + (long)R * v;
    for (int i = 0; i < R; ++i) {
        for (int k = 0; k < u; ++k) weighted_a[(long)i * u + k] = w[i] * (a[(long)(i + 1) * u + k] - a[k]);
        for (int k = 0; k < v; ++k) {
            db[(long)i * v + k] = b[(long)(i + 1) * v + k] - b[k];
            weighted_b[(long)i * v + k] = w[i] * db[(long)i * v + k];
        }
    }
    column_sums(R, u, weighted_a, mean_a, acc);  /* shift_a */
    column_sums(R, v, weighted_b, mean_b, acc);  /* shift_b */
    f->gemm("N", "T", &v, &u, &R, &ONE, db, &v, weighted_a, &u, &ZERO, cov, &v);  /* (w * da).T @ db */
    for (int i = 0; i < u; ++i)
        for (int j = 0; j < v; ++j) cov[(long)i * v + j] = cov[(long)i * v + j] + c * (mean_a[i] * mean_b[j]);
    for (int k = 0; k < u; ++k) mean_a[k] = a[k] + mean_a[k];
    for (int k = 0; k < v; ++k) mean_b[k] = b[k] + mean_b[k];
}

static double clamp(double v, double lo, double hi) { return v != v ? v : (v < lo ? lo : (v > hi ? hi : v)); }

/* The doubles of work posterior needs: its own blocks, then the scratch of moments. */
long posterior_work(int S, int p, int m) {
    const long L = p > m ? p : m;
    return 2L * p + m + 2L * p * m + 3L * p * p + (long)m * m + L * L + 2 * L + 5L * p
           + 3L * (S - 1) * L + 16 * SUM_VECTOR;
}

/* optimizers.methods.ukf.posterior: points (S, p), predicted (S, m) row-major, w (S - 1,) the mean weights after
   the first, c = beta - alpha^2, noise the residuals' variance, lower, upper (p,) -> x (p,), cov (p, p).
   work: posterior_work(S, p, m) doubles, iwork: p + m ints. Returns 0, or LAPACK's info of a singular system
   (then the caller runs the torch path, which raises). Every operation is the torch path's, in its order. */
int posterior(const mkl *f, int S, int p, int m, const double *points, const double *predicted, const double *w,
              double c, double noise, const double *lower, const double *upper, double *x, double *cov,
              double *work, int *iwork) {
    const long L = p > m ? p : m;
    double *mean = work, *z_mean = mean + p, *cross = z_mean + m, *prior = cross + (long)p * m;
    double *z_cov = prior + (long)p * p, *lu = z_cov + (long)m * m, *gain = lu + L * L;
    double *product = gain + (long)p * m, *spare = product + (long)p * p, *start = spare + 2 * L;
    double *projected = start + p, *bound = projected + p, *rhs = bound + p, *solution = rhs + p;
    double *columns = solution + p, *scratch = columns + (long)p * p;
    int *pivots = iwork;
    unsigned char pinned[p];
    int index[p];
    moments(f, S, p, m, points, predicted, w, c, mean, z_mean, cross, scratch);
    moments(f, S, p, p, points, points, w, c, spare, spare + p, prior, scratch);
    moments(f, S, m, m, predicted, predicted, w, c, spare, spare + m, z_cov, scratch);
    for (int i = 0; i < m; ++i)
        for (int j = 0; j < m; ++j) z_cov[(long)i * m + j] = z_cov[(long)i * m + j] + noise * (i == j ? 1.0 : 0.0);
    int info = solve(f, m, p, z_cov, cross, gain, lu, pivots);  /* solve(innovation_cov, cross.T).T */
    if (info != 0) return info;
    f->gemm("T", "N", &p, &p, &m, &ONE, cross, &m, gain, &m, &ZERO, product, &p);  /* gain @ cross.T */
    for (long k = 0; k < (long)p * p; ++k) cov[k] = prior[k] - product[k];           /* cov_new */
    f->gemv("T", &m, &p, &ONE, gain, &m, z_mean, &INC, &ZERO, rhs, &INC);             /* gain @ z_mean */
    for (int i = 0; i < p; ++i) {
        start[i] = mean[i] - rhs[i];
        bound[i] = projected[i] = start[i];
        pinned[i] = 0;
    }
    /* project_in_metric(start, cov_new, lower, upper) */
    for (int round = 0; round < p; ++round) {
        int outside = 0;
        for (int i = 0; i < p; ++i) outside |= (projected[i] < lower[i]) | (projected[i] > upper[i]);
        if (!outside) break;
        int k = 0;
        for (int i = 0; i < p; ++i) {
            if ((projected[i] < lower[i]) | (projected[i] > upper[i])) {
                bound[i] = clamp(projected[i], lower[i], upper[i]);
                pinned[i] = 1;
            }
            if (pinned[i]) index[k++] = i;
        }
        for (int r = 0; r < k; ++r) {
            rhs[r] = start[index[r]] - bound[index[r]];
            for (int s = 0; s < k; ++s) product[(long)r * k + s] = cov[(long)index[r] * p + index[s]];
        }
        info = solve(f, k, 1, product, rhs, solution, lu, pivots);
        if (info != 0) return info;
        for (int i = 0; i < p; ++i)
            for (int s = 0; s < k; ++s) columns[(long)i * k + s] = cov[(long)i * p + index[s]];
        f->gemv("T", &k, &p, &ONE, columns, &k, solution, &INC, &ZERO, rhs, &INC);  /* cov[:, a] @ solution */
        for (int i = 0; i < p; ++i) projected[i] = start[i] - rhs[i];
    }
    for (int i = 0; i < p; ++i) x[i] = clamp(projected[i], lower[i], upper[i]);
    memcpy(product, cov, (size_t)p * p * sizeof(double));
    for (int i = 0; i < p; ++i)
        for (int j = 0; j < p; ++j) cov[(long)i * p + j] = 0.5 * (product[(long)i * p + j] + product[(long)j * p + i]);
    return 0;
}
"""


@functools.cache
def posterior_library() -> tuple[ctypes.CDLL, ctypes.Array] | None:
    """The compiled :data:`POSTERIOR_SOURCE` and the table of :data:`kinematics.native.LAPACK_SYMBOLS` it calls, or
    ``None`` (no compiler, a torch without MKL)."""
    pointer, integer = ctypes.c_void_p, ctypes.c_int
    return native.library_with_symbols("ukf", POSTERIOR_SOURCE, {
        "posterior": (integer, [pointer, integer, integer, integer, *[pointer] * 3, ctypes.c_double, ctypes.c_double,
                                *[pointer] * 6]),
        "posterior_work": (ctypes.c_long, [integer] * 3)})


def _c_posterior(points: torch.Tensor, predicted: torch.Tensor, weights: SigmaWeights, noise_variance: float,
                 lower: torch.Tensor, upper: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor] | None:
    """:func:`posterior` in C (contiguous float64 inputs), or ``None`` for a singular system."""
    built = posterior_library()
    assert built is not None
    library, table = built
    sigma, p = points.shape
    m = predicted.shape[1]
    w = weights.mean[1:].contiguous()
    x, cov = points.new_empty(p), points.new_empty(p, p)
    work, pivots = points.new_empty(library.posterior_work(sigma, p, m)), torch.empty(p + m, dtype=torch.int32)
    info = library.posterior(table, sigma, p, m, points.data_ptr(), predicted.data_ptr(), w.data_ptr(),
                             weights.beta - weights.alpha**2, noise_variance, lower.data_ptr(), upper.data_ptr(),
                             x.data_ptr(), cov.data_ptr(), work.data_ptr(), pivots.data_ptr())
    return (x, cov) if info == 0 else None


@functools.cache
def _c_matches_torch(sigma: int, p: int, m: int, threads: int) -> bool:
    """Whether the C posterior gives the torch path's numbers bit for bit for ``sigma`` points of ``p`` parameters
    and ``m`` residuals (and this many threads), checked once per shape on seeded updates: points spread about a
    centre, a box that some of them leave (so the projection pins parameters over several rounds), residuals of
    several scales. MKL and torch's kernels may take other routes for other shapes, and there the torch path
    runs."""
    if posterior_library() is None or sigma != 2 * p + 1:
        return False
    generator = torch.Generator().manual_seed(20261217 + 1000 * p + m)
    weights = SigmaWeights.scaled(p)
    for trial in range(8):
        centre = torch.randn(p, generator=generator, dtype=torch.float64)
        spread = 10.0 ** -(trial % 4) * torch.rand(p, generator=generator, dtype=torch.float64)
        offsets = spread * torch.randn(p, p, generator=generator, dtype=torch.float64)
        points = torch.cat([centre[None], centre + offsets, centre - offsets])  # (2p+1, p)
        width = spread * (0.5 + torch.rand(p, generator=generator, dtype=torch.float64))
        lower, upper = centre - width, centre + width
        points = torch.maximum(torch.minimum(points, upper), lower)
        predicted = 10.0 ** (trial % 3) * torch.randn(sigma, m, generator=generator, dtype=torch.float64)
        noise_variance = 10.0 ** (-trial)
        native_result = _c_posterior(points, predicted, weights, noise_variance, lower, upper)
        if native_result is None:
            return False
        expected = posterior(points, predicted, weights, noise_variance, lower, upper)
        if not (torch.equal(native_result[0], expected[0]) and torch.equal(native_result[1], expected[1])):
            return False
    return True


def _native_posterior(points: torch.Tensor, predicted: torch.Tensor, weights: SigmaWeights, noise_variance: float,
                      lower: torch.Tensor, upper: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor] | None:
    """:func:`posterior` in C where it gives the torch path's numbers (module docstring), else ``None``."""
    tensors = (points, predicted, lower, upper)
    if points.dim() != 2 or predicted.dim() != 2 or not native.plain(*tensors):
        return None
    if not all(t.is_contiguous() for t in tensors) or min(points.shape[1], predicted.shape[1]) < SUM_VECTOR:
        return None
    if not _c_matches_torch(points.shape[0], points.shape[1], predicted.shape[1], torch.get_num_threads()):
        return None
    return _c_posterior(points, predicted, weights, noise_variance, lower, upper)


@register("ukf", capabilities={"exact", "anytime"})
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
      pays one residual evaluation of the sigma points instead of ``m``.
    * One **iteration** = one prediction (``P ← P + Q``) and one batch update of the same
      training set (an iterated filter: each pass relinearises and tightens the posterior),
      then one evaluation of the new mean for the record.
    * Prior ``P_0 = diag(σ_0²)``: ``prior_length`` mm for lengths and the anchor,
      ``prior_angle_deg`` for angles; it regularises the directions the data do not see
      (``δα6``). 1 mm and 0.2°, tuned on the synthetic tuning set (:mod:`bench.tuning`,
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
        x = problem.clip(x0)
        progress = Progress(problem, stop, x)
        loss = progress.best_loss
        weights = SigmaWeights.scaled(problem.p, self.alpha, self.beta, self.kappa)
        prior = problem.by_kind(self.prior_length, self.prior_angle_deg).square()  # (p,) σ_0²
        cov = torch.diag(prior)  # (p, p)
        process = torch.diag(self.process_fraction**2 * prior)  # (p, p)
        while True:
            noise_variance = max(loss, self.noise_floor**2)
            try:
                x, cov = unscented_update(problem, x, cov + process, weights, noise_variance)
            except torch.linalg.LinAlgError as err:
                progress.finish(FAILED, f"covariance update failed at iteration {progress.iteration + 1}: {err}")
                break
            loss = float(problem.loss(x[None])[0])
            if progress.record(x, loss):
                break
        return progress.result()
