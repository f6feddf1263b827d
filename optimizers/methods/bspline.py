"""Batched interpolating B-splines for BIPSO (paper eq. 19–27), one curve per row.

Every function works on ``P`` independent curves at once (BIPSO: one per parameter
dimension), each through ``N`` data values: chord-length parameters (eq. 20–22), a
not-a-knot knot vector over them, the Cox–de Boor basis (eq. 25) evaluated as one
``(P, Q, N)`` tensor, and one batched banded solve of ``A C = Pt`` (eq. 26, :func:`banded_solve`). No Python
loop runs over curves or evaluation points; the loops run over the degree and, in the solve, the columns.

Knot vector: scipy's not-a-knot one for odd degree ``k`` (de Boor, *A Practical Guide to
Splines*, XIII(12)): the first and last parameters repeated ``k + 1`` times, the
interior knots the parameters ``t_{(k+1)/2} … t_{N-1-(k+1)/2}``. With strictly increasing
parameters it satisfies the Schoenberg–Whitney conditions, so ``A`` is non-singular.
``tests/test_bipso.py`` checks these curves against ``scipy.interpolate.make_interp_spline``.
"""

from __future__ import annotations

import torch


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


def basis_functions(knots: torch.Tensor, u: torch.Tensor, degree: int) -> torch.Tensor:
    """Cox–de Boor recursion (paper eq. 25), batched over curves and evaluation points, as dense rows.

    ``knots: (P, K)`` non-decreasing with ``degree + 1`` equal end knots, ``u: (P, Q)`` inside
    ``[knots[:, 0], knots[:, -1]]`` → ``(P, Q, K − degree − 1)``, row ``q`` the values of the
    ``K − degree − 1`` basis functions at ``u[:, q]``: :func:`local_basis` scattered into the dense rows.
    """
    local, columns = local_basis(knots, u, degree)
    dense = local.new_zeros(*u.shape, knots.shape[1] - degree - 1)  # (P, Q, n)
    return dense.scatter_(2, columns, local)


def local_basis(knots: torch.Tensor, u: torch.Tensor, degree: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The ``degree + 1`` basis functions that can be non-zero at each point (paper eq. 25): ``knots, u`` as in
    :func:`basis_functions` → their values and their indices, ``(P, Q, degree + 1)`` each.

    Only these functions are computed, on the knot span of each point (the triangular form of the recursion,
    Piegl & Tiller, *The NURBS Book*, A2.2); every denominator is the width of a knot
    interval that contains the span, so none is zero. The degree-0 functions are half-open
    intervals ``[t_i, t_{i+1})`` except that the right end of the domain belongs to the
    last non-empty interval (eq. 25 writes ``≤`` on both sides, which would count a point
    on an interior knot twice).
    """
    n_basis = knots.shape[1] - degree - 1
    span = torch.searchsorted(knots, u.contiguous(), right=True) - 1  # (P, Q)
    span = span.clamp(degree, n_basis - 1)
    # left[j] = u − t_{span+1−j}, right[j] = t_{span+j} − u, j = 1..degree
    unused = u.new_empty(0)  # index 0 is never read (j runs from 1)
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
    return local, span[..., None] - degree + torch.arange(degree + 1, device=span.device)  # (P, Q, k+1) each


def fit_interpolating_spline(params: torch.Tensor, values: torch.Tensor, degree: int):
    """Control points of the curves through ``values`` at ``params`` (paper eq. 23–26).

    ``params, values: (P, N)`` → ``(knots (P, N + degree + 1), control points (P, N))``;
    ``A: (P, N, N)`` is the basis matrix at the parameters, ``A C = Pt`` one batched solve.
    """
    knots = not_a_knot_knots(params, degree)  # (P, N+k+1)
    return knots, _control_points(knots, params, values, degree)


BANDED_MIN_WORK = 1 << 20
"""The smallest ``P·N²`` (curves times points squared) whose collocation systems :func:`_control_points` solves
inside their band (:func:`banded_solve`) rather than densely: a dense solve costs ``O(N³)`` per curve, the band
elimination ``O(N)`` steps of a few batched calls whatever ``P`` is, so the band wins for many curves (BIPSO on a
stack of problems: ``K·p`` curves) and loses for few (one swarm's 27); the crossover measured with BIPSO's 100
points lies near 100 curves (results/README.md, "One torch path")."""


def _control_points(knots: torch.Tensor, params: torch.Tensor, values: torch.Tensor, degree: int) -> torch.Tensor:
    """Eq. 26 in torch: ``A C = Pt`` for the collocation matrix ``A: (P, N, N)``, solved densely or, for
    :data:`BANDED_MIN_WORK` and more, inside its band of :func:`collocation_bandwidth` (built as the band, never
    as the dense matrix)."""
    curves, points = values.shape
    if curves * points * points < BANDED_MIN_WORK:
        return torch.linalg.solve(basis_functions(knots, params, degree), values[..., None])[..., 0]  # (P, N)
    bandwidth = collocation_bandwidth(degree)
    local, columns = local_basis(knots, params, degree)  # (P, N, k+1): row i's functions and their columns
    offsets = columns - torch.arange(points, device=columns.device)[:, None] + bandwidth  # entry of A[i, c]
    inside = (offsets >= 0) & (offsets <= 2 * bandwidth)  # the others are the end rows' exact zeros
    band = local.new_zeros(curves, points, 2 * bandwidth + 1).scatter_add_(
        2, offsets.clamp(0, 2 * bandwidth), local * inside)  # (P, N, 2w+1)
    return banded_solve(band, values, bandwidth)  # (P, N)


def collocation_bandwidth(degree: int) -> int:
    """How far from the diagonal the not-a-knot collocation matrix of odd ``degree`` has non-zeros, on either
    side: ``max(k − 1, (k + 1)/2)``. An interior row ``i`` is the basis at ``t_i``, whose knot span is
    ``i + (k + 1)/2`` (:func:`not_a_knot_knots`), so its columns are ``i − (k − 1)/2 … i + (k + 1)/2``; row 1 lies
    in the first span, columns ``0 … k``, and the last rows mirror it (rows 0 and ``N − 1`` are one basis function
    each). ``tests/test_bipso.py`` checks it on the matrices."""
    return max(degree - 1, (degree + 1) // 2)


def banded_solve(band: torch.Tensor, rhs: torch.Tensor, bandwidth: int) -> torch.Tensor:
    """``A x = b`` for a batch of banded matrices, by Gaussian elimination without pivoting inside the band.

    ``band: (P, N, 2w + 1)`` the matrices' entries within ``bandwidth = w`` of the diagonal, ``band[:, i, d] =
    A[i, i − w + d]`` (nothing farther from the diagonal may be non-zero), ``rhs: (P, N)`` → ``(P, N)``. Each
    elimination step updates the ``w`` rows below the pivot for all ``P`` systems in one call: in the band's layout
    row ``j + s``'s entries of columns ``j .. j + w`` lie at ``(j + s, w − s .. 2w − s)``, a constant stride apart
    over ``s``, so one strided view holds all of them (on a copy, systems innermost, padded with ``w`` zero rows,
    which the last steps update with zeros). The back substitution runs up the rows: ``O(N)`` batched calls
    forward, ``O(N·w)`` back, ``O(P·N·w²)`` work; each entry gets the operations of the row-by-row elimination in
    the same order.

    Without pivoting because a B-spline collocation matrix at parameters that satisfy the Schoenberg–Whitney
    conditions is totally positive (de Boor, "Total positivity of the spline collocation matrix", 1976), and
    Gaussian elimination without pivoting is backward stable for totally positive matrices (de Boor & Pinkus,
    "Backward error analysis for totally positive linear systems", 1977), as de Boor's own SPLINT solves its
    banded collocation system. Elimination without pivoting keeps the band. ``tests/test_bipso.py`` checks it
    against ``torch.linalg.solve``.
    """
    n, w, count = rhs.shape[1], bandwidth, band.shape[0]
    # systems innermost: each step's entries of all P systems are contiguous (the (P, N, 2w+1) layout strides them)
    padded = torch.cat([band.permute(1, 2, 0), band.new_zeros(w, 2 * w + 1, count)])  # (N + w, 2w+1, P)
    x = torch.cat([rhs.T, rhs.new_zeros(w, count)])  # (N + w, P): b, then L⁻¹ b, then the solution
    s0, s1, _ = padded.stride()
    below = padded.as_strided((n - 1, w, w + 1, count), (s0, s0 - s1, s1, 1), s0 + (w - 1) * s1)  # [j, s − 1]:
    for j in range(n - 1):  # A[j + s, j .. j + w]
        rows, pivot = below[j], padded[j, w:]  # (w, w+1, P), (w+1, P): A[j, j .. j + w]
        factor = rows[:, 0] / pivot[0]  # (w, P): A[j + s, j] / A[j, j]
        rows.sub_(factor[:, None] * pivot[None])
        x[j + 1 : j + 1 + w].sub_(factor * x[j])
    for j in range(n - 1, -1, -1):
        for d in range(1, min(w, n - 1 - j) + 1):
            x[j].sub_(padded[j, w + d] * x[j + d])
        x[j].div_(padded[j, w])
    return x[:n].T


def evaluate_spline(knots: torch.Tensor, control: torch.Tensor, u: torch.Tensor, degree: int) -> torch.Tensor:
    """Paper eq. 24/27: ``S(u) = Σ_b N_b(u) C_b``.

    ``knots: (P, K)``, ``control: (P, n)``, ``u: (P, Q)`` → ``(P, Q)``.
    """
    local, columns = local_basis(knots, u, degree)  # (P, Q, k+1)
    weights = control.gather(1, columns.flatten(1)).view_as(columns)  # (P, Q, k+1)  the C_b of those functions
    return (local * weights).sum(dim=-1)  # (P, Q)


def resample(values: torch.Tensor, count: int, degree: int, uniform_share: float,
             chord: torch.Tensor | None = None) -> torch.Tensor:
    """BIPSO's interpolation step, eq. 19–27: ``values: (P, N)`` → ``(P, count)``.

    Each row is interpolated over its chord parameters (``chord`` as in
    :func:`chord_parameters`) and sampled at ``count`` evenly spaced parameters over the
    whole knot range ``[0, 1]`` (both ends included, so the first and last samples are
    the first and last data values). The fit is the dense collocation matrix and one batched solve, the sampling
    the dense basis at the new parameters.
    """
    params = chord_parameters(values, uniform_share, chord)  # (P, N)
    knots = not_a_knot_knots(params, degree)  # (P, N+k+1)
    u = torch.linspace(0.0, 1.0, count, dtype=values.dtype, device=values.device)
    u = u.expand(values.shape[0], -1)  # (P, count)
    return evaluate_spline(knots, _control_points(knots, params, values, degree), u, degree)  # (P, count)
