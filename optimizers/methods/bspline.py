"""Batched interpolating B-splines for BIPSO (paper eq. 19–27), one curve per row.

Every function works on ``P`` independent curves at once (BIPSO: one per parameter
dimension), each through ``N`` data values: chord-length parameters (eq. 20–22), a
not-a-knot knot vector over them, the Cox–de Boor basis (eq. 25) evaluated as one
``(P, Q, N)`` tensor, and one batched solve of ``A C = Pt`` (eq. 26). No Python loop
runs over curves, data points or evaluation points; the only loops run over the degree.

Knot vector: scipy's not-a-knot one for odd degree ``k`` (de Boor, *A Practical Guide to
Splines*, XIII(12)): the first and last parameters repeated ``k + 1`` times, the
interior knots the parameters ``t_{(k+1)/2} … t_{N-1-(k+1)/2}``. With strictly increasing
parameters it satisfies the Schoenberg–Whitney conditions, so ``A`` is non-singular.
``tests/test_bipso.py`` checks these curves against ``scipy.interpolate.make_interp_spline``.

:func:`basis_functions` runs in C where it can (:data:`BASIS_SOURCE`, compiled on first use by
:func:`kinematics.native.compile_library`): the same recursion, operation for operation (no fused
multiply-add, which torch's separate element-wise kernels do not have either), so the dense rows are the
torch path's bit for bit (``tests/test_bipso.py``).

:func:`resample` runs its fit and sampling in C too (``bspline_resample``), and there bit for bit is harder:
the torch path solves ``A C = Pt`` with MKL's dense LU (``dgetrf``/``dgetrs``, through
``torch.linalg.solve``), about 1.4 ms per BIPSO iteration for 27 systems of 100 × 100, and a solver that is
right only to rounding changes every BIPSO record (its argsort and personal-best comparisons turn a last-bit
difference into another swarm). ``A`` is banded (``degree`` + 1 non-zeros per row), so the C performs exactly
the floating-point operations MKL performs on the non-zero entries and skips the exact zeros, which change
nothing: measured on 6,993 collocation matrices of real BIPSO runs, MKL's ``dgetrf`` at n = 100 on this
machine's AVX-512 path is blocked in panels of 48 columns, left-looking in a panel (entries above the
diagonal ``c − round(l·u)``, on and below it fused multiply-adds, multipliers times the reciprocal pivot),
with the columns right of a panel updated by ``c − round(l·u)`` in the panel's rows and ``c − Σ`` (an fma
chain from 0) below them; ``dgetrs`` substitutes forward column by column with fused multiply-adds and
back in blocks of 32 rows from the bottom (divisions), the rows above a block updated in ascending order;
``bmm`` sums each row as an fma chain from 0. The blocking is MKL's choice per size and CPU, so the C path
runs only for a size where a one-time check (:func:`_c_matches_mkl`, up to 128 seeded curves against
``torch.linalg.solve``) found it equal; elsewhere the torch path runs. BIPSO is about four times faster and
its records are unchanged.
"""

from __future__ import annotations

import ctypes
import functools

import torch

from kinematics import native


def chord_parameters(values: torch.Tensor, uniform_share: float, chord: torch.Tensor | None = None) -> torch.Tensor:
    """Normalised chord-length parameters, paper eq. 20–22, made strictly increasing.

    ``values: (P, N)`` → ``(P, N)`` from 0 to 1. ``chord: (P or 1, N − 1)`` the distances
    between consecutive points (default: each row's own ``|Pt[i+1] − Pt[i]|``, eq. 20 per
    dimension). Each step is the share of the curve's
    total chord ``|Pt[i+1] − Pt[i]| / Σ|ΔPt|`` blended with the uniform step ``1/(N−1)``:
    ``step = (1 − s)·chord share + s/(N−1)``, ``s = uniform_share`` in (0, 1]. Equal
    consecutive values (a zero chord, which would make ``A`` singular) still get the step
    ``s/(N−1)``, and a curve whose values are all equal (total chord 0) gets uniform
    parameters.
    """
    if not 0.0 < uniform_share <= 1.0:
        raise ValueError(f"uniform_share must be in (0, 1], got {uniform_share}")
    if chord is None:
        chord = (values[:, 1:] - values[:, :-1]).abs()  # (P, N-1)  eq. 20
    chord = chord.expand(values.shape[0], -1)  # (P, N-1)
    total = chord.sum(dim=1, keepdim=True)  # (P, 1)
    share = torch.where(total > 0, chord / torch.where(total > 0, total, 1.0), 0.0)  # (P, N-1)
    steps = (1.0 - uniform_share) * share + uniform_share / chord.shape[1]  # (P, N-1)
    t = torch.cat([torch.zeros_like(total), torch.cumsum(steps, dim=1)], dim=1)  # (P, N)  eq. 21
    return t / t[:, -1:]  # eq. 22


def not_a_knot_knots(params: torch.Tensor, degree: int) -> torch.Tensor:
    """``params: (P, N)`` increasing → knot vectors ``(P, N + degree + 1)`` (odd ``degree``)."""
    if degree < 1 or degree % 2 == 0:
        raise ValueError(f"the not-a-knot knot vector needs an odd degree, got {degree}")
    n = params.shape[1]
    if n <= degree:
        raise ValueError(f"a degree-{degree} interpolating spline needs more than {degree} points, got {n}")
    half = (degree + 1) // 2
    first = params[:, :1].expand(-1, degree + 1)  # (P, k+1)
    last = params[:, -1:].expand(-1, degree + 1)  # (P, k+1)
    return torch.cat([first, params[:, half : n - half], last], dim=1)  # (P, N+k+1)


BASIS_SOURCE = r"""
#include <math.h>
#include <stdlib.h>
#include <string.h>

#define GETRF_PANEL 48  /* MKL's dgetrf: panels of 48 columns (n = 100, AVX-512; module docstring) */
#define GETRS_BLOCK 32  /* MKL's dgetrs: the back substitution in blocks of 32 rows from the bottom */

/* The degree + 1 basis functions that can be non-zero at x (knots t of length K): their first index,
   span - degree, is returned and their values written to values[0..degree]. */
static long local_basis(const double *t, long K, int degree, double x, double *values) {
    const long n_basis = K - degree - 1;
    double left[64], right[64];
    long lo = 0, hi = K;  /* torch.searchsorted(right=True): the first knot above x */
    while (lo < hi) {
        const long mid = lo + (hi - lo) / 2;
        if (!(x < t[mid])) lo = mid + 1; else hi = mid;
    }
    long span = lo - 1;
    span = span < degree ? degree : (span > n_basis - 1 ? n_basis - 1 : span);
    for (int j = 1; j <= degree; ++j) {
        left[j] = x - t[span + 1 - j];
        right[j] = t[span + j] - x;
    }
    values[0] = 1.0;
    for (int order = 1; order <= degree; ++order) {
        double carry = 0.0;
        for (int r = 0; r < order; ++r) {
            const double ratio = values[r] / (right[r + 1] + left[order - r]);
            values[r] = carry + right[r + 1] * ratio;
            carry = left[order - r] * ratio;
        }
        values[order] = carry;
    }
    return span - degree;
}

/* basis_functions: knots (P, K) non-decreasing, u (P, Q) -> out (P, Q, K - degree - 1), dense. */
void bspline_basis(long P, long K, long Q, int degree, const double *knots, const double *u, double *out) {
    const long n_basis = K - degree - 1;
    double values[64];
    memset(out, 0, (size_t)P * Q * n_basis * sizeof(double));
    for (long p = 0; p < P; ++p)
        for (long q = 0; q < Q; ++q) {
            const long first = local_basis(knots + p * K, K, degree, u[p * Q + q], values);
            double *row = out + (p * Q + q) * n_basis + first;
            for (int i = 0; i <= degree; ++i) row[i] = values[i];
        }
}

#define A(i, j) a[(i) + (long)(j) * n]
static long min_l(long x, long y) { return x < y ? x : y; }
static long max_l(long x, long y) { return x > y ? x : y; }

/* a(i, j) -= round(a(i, k) * a(k, j)) for k from k0 up to i - 1, the exact zeros skipped: MKL's update of an
   entry of U by forward substitution (band_getrf) */
static void subtract_rounded(long n, double *a, long i, long j, long k0) {
    for (long k = k0; k < i; ++k) {
        const double l = A(i, k), u = A(k, j);
        if (l == 0.0 || u == 0.0) continue;
        const double product = l * u;
        A(i, j) = A(i, j) - product;
    }
}

/* MKL's dgetrf on the n x n column-major a (this CPU's code path, measured: module docstring), restricted to
   where a matrix of kl sub- and ku super-diagonals has non-zeros after partial pivoting: column j in rows up to
   j + kl, U within kl + ku above the diagonal. The row interchanges move whole rows, multipliers included, so
   row i's multipliers may lie further left than i - kl: first[i] is the first column where they may be non-zero. */
static void band_getrf(long n, long kl, long ku, double *a, long *piv, long *first) {
    const long wide = kl + ku;
    for (long p0 = 0; p0 < n; p0 += GETRF_PANEL) {
        const long p1 = min_l(p0 + GETRF_PANEL, n);
        for (long j = p0; j < p1; ++j) {  /* left-looking in the panel */
            for (long i = max_l(p0 + 1, j - wide); i < j; ++i)  /* above the diagonal */
                subtract_rounded(n, a, i, j, max_l(p0, j - wide));
            for (long i = j; i <= min_l(n - 1, j + kl); ++i)  /* on and below: fused, k ascending */
                for (long k = max_l(p0, j - wide); k < j; ++k) {
                    const double l = A(i, k), u = A(k, j);
                    if (l == 0.0 || u == 0.0) continue;
                    A(i, j) = fma(-l, u, A(i, j));
                }
            long pivot = j;
            double best = fabs(A(j, j));
            for (long i = j + 1; i <= min_l(n - 1, j + kl); ++i)
                if (fabs(A(i, j)) > best) { best = fabs(A(i, j)); pivot = i; }
            piv[j] = pivot;
            if (pivot != j) {  /* the interchange, over the columns where either row may hold a non-zero: its
                                  multipliers from first[], U within wide of the diagonal (the rest is 0 in both) */
                const long c1 = min_l(n, j + wide + 1);
                for (long c = min_l(first[j], first[pivot]); c < c1; ++c) {
                    const double swap = A(j, c); A(j, c) = A(pivot, c); A(pivot, c) = swap;
                }
                const long swap = first[j]; first[j] = first[pivot]; first[pivot] = swap;
            }
            const double reciprocal = 1.0 / A(j, j);
            for (long i = j + 1; i <= min_l(n - 1, j + kl); ++i) {
                A(i, j) *= reciprocal;
                first[i] = min_l(first[i], j);
            }
        }
        for (long j = p1; j < min_l(n, p1 + wide); ++j) {  /* the columns right of the panel */
            for (long i = max_l(p0, j - wide); i < p1; ++i)  /* rows of the panel */
                subtract_rounded(n, a, i, j, max_l(p0, j - wide));
            for (long i = p1; i <= min_l(n - 1, p1 - 1 + kl); ++i) {  /* rows below: c - (fma chain from 0) */
                double sum = 0.0;
                int any = 0;
                for (long k = max_l(p0, j - wide); k < p1; ++k) {
                    const double l = A(i, k), u = A(k, j);
                    if (l == 0.0 || u == 0.0) continue;
                    sum = fma(l, u, sum);
                    any = 1;
                }
                if (any) A(i, j) = A(i, j) - sum;
            }
        }
    }
}

/* MKL's dgetrs for one right-hand side b (n) in place, as band_getrf (first: its multipliers' first columns). */
static void band_getrs(long n, long kl, long ku, const double *a, const long *piv, const long *first, double *b) {
    const long wide = kl + ku;
    for (long k = 0; k < n; ++k)
        if (piv[k] != k) { const double swap = b[k]; b[k] = b[piv[k]]; b[piv[k]] = swap; }
    for (long i = 1; i < n; ++i)  /* L y = P b: each row's updates in the column order, k ascending */
        for (long k = first[i]; k < i; ++k) {
            const double l = A(i, k);
            if (l != 0.0 && b[k] != 0.0) b[i] = fma(-l, b[k], b[i]);
        }
    for (long end = n; end > 0; end -= GETRS_BLOCK) {  /* U x = y in blocks from the bottom */
        const long start = max_l(0, end - GETRS_BLOCK);
        for (long k = end - 1; k >= start; --k) {
            b[k] = b[k] / A(k, k);
            const double x = b[k];
            if (x == 0.0) continue;
            for (long i = max_l(start, k - wide); i < k; ++i) {
                const double u = A(i, k);
                if (u != 0.0) b[i] = fma(-u, x, b[i]);
            }
        }
        for (long i = max_l(0, start - wide); i < start; ++i)  /* the rows above the block, k ascending */
            for (long k = start; k <= min_l(end - 1, i + wide); ++k) {
                const double u = A(i, k);
                if (u != 0.0 && b[k] != 0.0) b[i] = fma(-u, b[k], b[i]);
            }
    }
}

/* fit_interpolating_spline + evaluate_spline for P curves: knots (P, N + degree + 1), params and values (P, N),
   u (P, Q) -> out (P, Q); work: n * n doubles, piv: 2 n longs, control: n doubles. */
void bspline_resample(long P, long N, long Q, int degree, const double *knots, const double *params,
                      const double *values, const double *u, double *out, double *work, long *piv, double *control) {
    long *first = piv + N;
    const long K = N + degree + 1, n = N;
    double local[64];
    double *a = work;
    for (long p = 0; p < P; ++p) {
        const double *t = knots + p * K;
        memset(a, 0, (size_t)n * n * sizeof(double));
        long kl = 0, ku = 0;
        for (long i = 0; i < n; ++i) {  /* the collocation matrix A, eq. 26 */
            const long first = local_basis(t, K, degree, params[p * N + i], local);
            for (int r = 0; r <= degree; ++r) {
                A(i, first + r) = local[r];
                if (local[r] != 0.0) {
                    kl = max_l(kl, i - (first + r));
                    ku = max_l(ku, first + r - i);
                }
            }
        }
        for (long i = 0; i < n; ++i) first[i] = i;
        band_getrf(n, kl, ku, a, piv, first);
        memcpy(control, values + p * N, (size_t)n * sizeof(double));
        band_getrs(n, kl, ku, a, piv, first, control);
        for (long q = 0; q < Q; ++q) {  /* eq. 27: sum over the basis, an fma chain from 0, k ascending */
            const long first = local_basis(t, K, degree, u[p * Q + q], local);
            double sum = 0.0;
            for (int r = 0; r <= degree; ++r) sum = fma(local[r], control[first + r], sum);
            out[p * Q + q] = sum;
        }
    }
}
"""
MAX_NATIVE_DEGREE = 63
"""The C basis keeps its recursion on the stack: degrees up to this (BIPSO's is 3)."""


@functools.cache
def basis_library() -> ctypes.CDLL | None:
    return native.typed_library("bspline", BASIS_SOURCE, {
        "bspline_basis": (None, [ctypes.c_long] * 3 + [ctypes.c_int] + [ctypes.c_void_p] * 3),
        "bspline_resample": (None, [ctypes.c_long] * 3 + [ctypes.c_int] + [ctypes.c_void_p] * 8)})


def _native_basis(knots: torch.Tensor, u: torch.Tensor, degree: int) -> torch.Tensor | None:
    """:func:`basis_functions` in C, or ``None`` where it does not apply (not plain float64 tensors, no compiler,
    ``CALBENCH_NATIVE=off``, a degree above :data:`MAX_NATIVE_DEGREE`)."""
    if degree > MAX_NATIVE_DEGREE or not native.plain(knots, u):
        return None
    library = basis_library()
    if library is None:
        return None
    knots, u = knots.contiguous(), u.contiguous()
    out = knots.new_empty(u.shape[0], u.shape[1], knots.shape[1] - degree - 1)
    library.bspline_basis(knots.shape[0], knots.shape[1], u.shape[1], degree, knots.data_ptr(), u.data_ptr(),
                          out.data_ptr())
    return out


def _c_resample(library: ctypes.CDLL, knots: torch.Tensor, params: torch.Tensor, values: torch.Tensor,
                u: torch.Tensor, degree: int) -> torch.Tensor:
    """``bspline_resample``: ``knots (P, N+k+1)``, ``params, values (P, N)``, ``u (P, Q)`` → ``(P, Q)``."""
    knots, params, values, u = (t.contiguous() for t in (knots, params, values, u))
    count, n = values.shape[0], values.shape[1]
    out = values.new_empty(count, u.shape[1])
    work, control = values.new_empty(n, n), values.new_empty(n)
    pivots = torch.empty(2 * n, dtype=torch.int64)  # the pivots and each row's first multiplier column
    library.bspline_resample(count, n, u.shape[1], degree, knots.data_ptr(), params.data_ptr(), values.data_ptr(),
                             u.data_ptr(), out.data_ptr(), work.data_ptr(), pivots.data_ptr(), control.data_ptr())
    return out


SELF_CHECK_CURVES = 64
"""Curves of the one-time check that the C resampling is MKL's bit for bit at a size (:func:`_c_matches_mkl`),
at most; fewer for large sizes, so that the check's dense matrices stay within :data:`SELF_CHECK_ENTRIES`."""
SELF_CHECK_ENTRIES = 1 << 22  # 32 MiB of float64 per dense (curves, points, points) matrix


@functools.cache
def _c_matches_mkl(n: int, count: int, degree: int, threads: int) -> bool:
    """Whether the C resampling gives torch's numbers bit for bit for ``n`` points sampled at ``count``, checked
    once per size (and thread count) on up to :data:`SELF_CHECK_CURVES` seeded curves like BIPSO's: random values,
    some of them repeated (zero chords, so the floor of ``uniform_share`` acts) or on a bound. The C emulates
    MKL's dense LU and solve, whose blocking is MKL's choice per size and CPU; where it differs, the torch
    path runs."""
    library = basis_library()
    if library is None:
        return False
    generator = torch.Generator().manual_seed(20261217 + n)
    curves = max(4, min(SELF_CHECK_CURVES, SELF_CHECK_ENTRIES // (n * max(n, count))))
    values = torch.rand(curves, n, generator=generator, dtype=torch.float64)
    values[::4, n // 3 : n // 3 + 3] = values[::4, n // 3 : n // 3 + 1]  # repeated values (zero chords)
    values[1::4] = values[1::4].clamp(0.1, 0.9)  # stuck on a bound
    values[2::4] = values[2::4].sort(dim=1).values  # monotone
    for share in (0.01, 0.5):
        params = chord_parameters(values, share)
        knots = not_a_knot_knots(params, degree)
        u = torch.linspace(0.0, 1.0, count, dtype=values.dtype).expand(values.shape[0], -1)
        if not torch.equal(_c_resample(library, knots, params, values, u, degree),
                           _torch_resample(knots, params, values, u, degree)):
            return False
    return True


def _native_resample(knots: torch.Tensor, params: torch.Tensor, values: torch.Tensor, u: torch.Tensor,
                     degree: int) -> torch.Tensor | None:
    """Eq. 23–27 in C (module docstring), or ``None`` where it does not apply (as :func:`_native_basis`, or a
    size where the C is not MKL's bit for bit)."""
    if degree > MAX_NATIVE_DEGREE or not native.plain(knots, params, values, u):
        return None
    library = basis_library()
    if library is None or not _c_matches_mkl(values.shape[1], u.shape[1], degree, torch.get_num_threads()):
        return None
    return _c_resample(library, knots, params, values, u, degree)


def basis_functions(knots: torch.Tensor, u: torch.Tensor, degree: int) -> torch.Tensor:
    """Cox–de Boor recursion (paper eq. 25), batched over curves and evaluation points.

    ``knots: (P, K)`` non-decreasing with ``degree + 1`` equal end knots, ``u: (P, Q)`` inside
    ``[knots[:, 0], knots[:, -1]]`` → ``(P, Q, K − degree − 1)``, row ``q`` the values of the
    ``K − degree − 1`` basis functions at ``u[:, q]``.

    Only the ``degree + 1`` functions that can be non-zero on the knot span of each point
    are computed (the triangular form of the recursion, Piegl & Tiller, *The NURBS Book*,
    A2.2), then scattered into the dense rows; every denominator is the width of a knot
    interval that contains the span, so none is zero. The degree-0 functions are half-open
    intervals ``[t_i, t_{i+1})`` except that the right end of the domain belongs to the
    last non-empty interval (eq. 25 writes ``≤`` on both sides, which would count a point
    on an interior knot twice). In C where it can be (module docstring), the same numbers.
    """
    done = _native_basis(knots, u, degree)
    if done is not None:
        return done
    n_basis = knots.shape[1] - degree - 1
    span = torch.searchsorted(knots, u.contiguous(), right=True) - 1  # (P, Q)
    span = span.clamp(degree, n_basis - 1)
    # left[j] = u − t_{span+1−j}, right[j] = t_{span+j} − u, j = 1..degree
    unused = torch.empty(0, dtype=u.dtype)  # index 0 is never read (j runs from 1)
    left = [unused] + [u - knots.gather(1, span + 1 - j) for j in range(1, degree + 1)]  # (P, Q) each
    right = [unused] + [knots.gather(1, span + j) - u for j in range(1, degree + 1)]  # (P, Q) each
    values = [torch.ones_like(u)]  # order 0: the span's indicator
    for order in range(1, degree + 1):
        carry = torch.zeros_like(u)
        raised = []
        for r in range(order):
            ratio = values[r] / (right[r + 1] + left[order - r])  # (P, Q)
            raised.append(carry + right[r + 1] * ratio)
            carry = left[order - r] * ratio
        values = raised + [carry]
    local = torch.stack(values, dim=-1)  # (P, Q, k+1)  functions span−k … span
    columns = span[..., None] - degree + torch.arange(degree + 1)  # (P, Q, k+1)
    dense = torch.zeros(*u.shape, n_basis, dtype=knots.dtype)  # (P, Q, n)
    return dense.scatter_(2, columns, local)


def fit_interpolating_spline(params: torch.Tensor, values: torch.Tensor, degree: int):
    """Control points of the curves through ``values`` at ``params`` (paper eq. 23–26).

    ``params, values: (P, N)`` → ``(knots (P, N + degree + 1), control points (P, N))``;
    ``A: (P, N, N)`` is the basis matrix at the parameters, ``A C = Pt`` one batched solve.
    """
    knots = not_a_knot_knots(params, degree)  # (P, N+k+1)
    return knots, _control_points(knots, params, values, degree)


def _control_points(knots: torch.Tensor, params: torch.Tensor, values: torch.Tensor, degree: int) -> torch.Tensor:
    """Eq. 26 in torch: the dense collocation matrix ``A: (P, N, N)`` and one batched solve of ``A C = Pt``."""
    collocation = basis_functions(knots, params, degree)  # (P, N, N)
    return torch.linalg.solve(collocation, values[..., None])[..., 0]  # (P, N)


def evaluate_spline(knots: torch.Tensor, control: torch.Tensor, u: torch.Tensor, degree: int) -> torch.Tensor:
    """Paper eq. 24/27: ``S(u) = Σ_b N_b(u) C_b``.

    ``knots: (P, K)``, ``control: (P, n)``, ``u: (P, Q)`` → ``(P, Q)``.
    """
    return (basis_functions(knots, u, degree) @ control[..., None])[..., 0]  # (P, Q)


def _torch_resample(knots: torch.Tensor, params: torch.Tensor, values: torch.Tensor, u: torch.Tensor,
                    degree: int) -> torch.Tensor:
    """Eq. 23–27 in torch: the dense collocation matrix, one batched solve, the dense basis at ``u``."""
    return evaluate_spline(knots, _control_points(knots, params, values, degree), u, degree)  # (P, Q)


def resample(values: torch.Tensor, count: int, degree: int, uniform_share: float,
             chord: torch.Tensor | None = None) -> torch.Tensor:
    """BIPSO's interpolation step, eq. 19–27: ``values: (P, N)`` → ``(P, count)``.

    Each row is interpolated over its chord parameters (``chord`` as in
    :func:`chord_parameters`) and sampled at ``count`` evenly spaced parameters over the
    whole knot range ``[0, 1]`` (both ends included, so the first and last samples are
    the first and last data values). The fit and the sampling run in C where they give the torch path's
    numbers bit for bit (module docstring).
    """
    params = chord_parameters(values, uniform_share, chord)  # (P, N)
    knots = not_a_knot_knots(params, degree)  # (P, N+k+1)
    u = torch.linspace(0.0, 1.0, count, dtype=values.dtype).expand(values.shape[0], -1)  # (P, count)
    done = _native_resample(knots, params, values, u, degree)
    return done if done is not None else _torch_resample(knots, params, values, u, degree)
