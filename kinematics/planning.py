"""Which poses to measure: optimal experiment design over a set of candidate poses.

A calibration is only as good as the poses it measures. Given ``C`` candidate poses, this module picks ``N`` of
them that make the identification best conditioned, before anything is measured: the design is judged on the
Jacobian at the *nominal* parameters, which is all one knows beforehand.

* **The design matrix.** :func:`base_design_matrix` takes a measurement model over the candidates
  (:mod:`kinematics.measurement`: cable lengths, tracker positions) and its nominal point ``x0: (P,)``, computes
  the Jacobian of every candidate in one kinematics call, keeps the **base parameters** (the identifiable subset,
  QR with column pivoting by :func:`kinematics.identifiability.analyse`, the analysis ``calbench identify`` and
  ``--params base`` run) and scales the columns as that analysis does, by the half-widths of the search box (±5 mm
  on lengths, ±8° on angles, ±5 mm on the port; the arm's also on a tracker's frame and tool, whose bounds are
  wider: :meth:`kinematics.robot.ParameterLayout.search_bounds`), so that lengths and angles compare. The result
  is ``J: (C, m, p)``: ``m`` residual rows per pose (1 for a cable, 3 for a tracker), ``p`` base parameters.
* **Criteria** (:data:`CRITERIA`), of the ``N·m × p`` stacked Jacobian ``J`` of a design with singular values
  ``σ_1 ≥ … ≥ σ_p``; larger is better for the first three. ``"d"``, D-optimality, ``log det(JᵀJ) = 2 Σ log σ_i``
  (the volume of the confidence ellipsoid of the estimate); ``"o1"``, Borm & Menq's O1 ``= (σ_1⋯σ_p)^(1/p) /
  √(N·m)``; ``"o3"``, Nahvi, Hollerbach & Hayward's O3 ``= σ_p`` (Sun & Hollerbach 2008, "Observability index
  selection for robot calibration"; the same definitions as
  :attr:`kinematics.identifiability.Identifiability.observability`). For a fixed ``N``, O1 is a monotone function
  of the log det, so it selects the D-optimal design: ``"o1"`` and ``"d"`` choose the same poses and differ only in
  what is reported.
* **The I criterion**, ``"i"``, is minimised: I-optimality (also V-optimality, the integrated or average prediction
  variance; Atkinson, Donev & Tobias 2007, "Optimum Experimental Designs, with SAS", ch. 10; a linear criterion),
  ``I = trace((JᵀJ)⁻¹ M)`` with ``M = (1/W) Σ_w G_wᵀ G_w`` the information of a reference sample of the
  workspace. With i.i.d. noise of variance ``σ²`` per reading the estimate's covariance is ``σ² (JᵀJ)⁻¹``, so
  ``σ² I`` is, to first order, the expected squared prediction error ``‖G_w δx‖²`` averaged over the sample: the
  criterion scores a design by the error a calibration is judged on, where D-optimality weighs every direction of
  the parameters alike. The reference of :func:`workspace_reference` is the tool-position Jacobian ``G_w: (3, p)``
  of the candidates themselves (the workspace they are drawn from; nothing of any held-out pose), with the six
  directions of a rigid motion of the points projected out (``gauge=True``), so that it measures the gauge-free
  position error, the one left after the best rigid alignment (a tracker's frame, which only moves the points
  rigidly, then weighs nothing; its correlation with the other parameters stays in ``(JᵀJ)⁻¹``). Without a
  reference, :func:`plan` takes the candidates' own measurement information ``(1/C) Σ_c J_cᵀJ_c``.
  :func:`i_lower_bound` bounds ``N · I`` of every ``N``-pose design from below (the continuous design's optimum).
* **Selection** (:data:`SELECTIONS`). ``"greedy"``: sequential design, add the candidate that raises the criterion
  most, one at a time, no pose twice. The information starts as ``ε·I`` (:data:`RIDGE`), so that the log det is
  finite before the design has ``p`` rows (the usual start of a sequential D-optimal design; negligible after);
  O3 is zero and the I criterion ridge-dominated until then, so an O3 or I design takes D-optimal steps until it
  has ``p`` rows. ``"exchange"``: the greedy design improved by Fedorov-style exchange (the modified Fedorov
  algorithm of Cook & Nachtsheim 1980): for each pose of the design in turn, the candidate that would raise the
  criterion most in its place replaces it if it does by more than :data:`SWAP_TOLERANCE`; passes over the design
  until one changes nothing (at most :data:`MAX_PASSES`). The criterion never falls below the greedy design's. The
  I design's exchange runs twice, from the I-greedy design and from the D-optimal one, and keeps the better
  (:func:`i_exchange`): near ``p`` rows the I-greedy start (D-optimal steps, then myopic I steps) can leave the
  exchange in a worse local optimum than the D-optimal design; the second start rules that out (the I design is
  never worse than the D-optimal one on ``I``). D-optimal with greedy + exchange is the literature's default (Sun &
  Hollerbach; Daney, Papegay & Madeline 2005) and ``calbench plan``'s.

The D-optimal gains are closed-form (the matrix determinant lemma: ``log det(M + J_cᵀJ_c) = log det M +
log det(I_m + J_c M⁻¹ J_cᵀ)``, batched over the candidates), and so are the I-optimal ones (Woodbury; Sherman–
Morrison for ``m = 1``: with ``A`` the design's information and ``U_c = J_c A⁻¹``, adding candidate ``c`` lowers
``trace(A⁻¹ M)`` by ``trace((I_m + U_c J_cᵀ)⁻¹ U_c M U_cᵀ)``); O3 needs the smallest eigenvalue of each
candidate's updated information, ``(C, p, p)`` per step, and is some 30 times slower. Everything is float64 torch,
and follows the device of its input.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from kinematics.fk import flange_jacobian
from kinematics.identifiability import Identifiability, analyse

D_OPTIMAL, O1, O3, I_OPTIMAL = "d", "o1", "o3", "i"
CRITERIA = {D_OPTIMAL: "D-optimal, log det of the information (the default)",
            O1: "O1 = (σ1⋯σp)^(1/p)/√(rows), Borm & Menq (selects the D-optimal design)",
            O3: "O3 = σ_min, Nahvi, Hollerbach & Hayward",
            I_OPTIMAL: "I-optimal, the mean prediction variance over the workspace, trace((JᵀJ)⁻¹M), minimised "
                       "(Atkinson, Donev & Tobias ch. 10)"}
"""The criteria by name, each in words; larger is better for d, o1 and o3, smaller for i (module docstring)."""
GREEDY, EXCHANGE = "greedy", "exchange"
SELECTIONS = (GREEDY, EXCHANGE)
RIDGE = 1e-10
"""The information a design starts from, ``ε·I``, relative to the mean diagonal of one candidate's information."""
SWAP_TOLERANCE = 1e-9
"""A swap must raise the criterion by more than this: absolute for the log det, relative for O3."""
MAX_PASSES = 20
"""At most this many passes of the exchange over the design (each pass tries every pose)."""
BOUND_ITERATIONS = 300
"""Iterations of the multiplicative algorithm of :func:`i_lower_bound` (the bound holds after any number)."""


@dataclass(frozen=True)
class Design:
    """``N`` poses chosen from ``C`` candidates: ``indices: (N,)`` into the candidates, in the order they were
    chosen (an exchanged pose takes the place of the one it replaced); ``values``: :func:`design_values`;
    ``swaps`` and ``passes``: what the exchange did (0 for a greedy design)."""

    indices: torch.Tensor
    criterion: str
    selection: str
    values: dict[str, float]
    swaps: int = 0
    passes: int = 0


def base_design_matrix(model, x0: torch.Tensor) -> tuple[torch.Tensor, Identifiability]:
    """The scaled Jacobian of the base parameters, ``(C, m, p)``, of ``model`` (a measurement model over ``C``
    candidate poses, pose-major residual rows) at ``x0: (P,)``, and the identifiability analysis it comes from
    (``analyse``'s base columns, scaled by the half-widths of the search box,
    :meth:`kinematics.robot.ParameterLayout.search_scale`, as ``calbench identify``)."""
    scale = model.layout.search_scale(x0)  # (P,)
    jac = model.jacobian(x0[None])[0]  # (C·m, P): every candidate in one call
    ident = analyse(jac, model.layout.names, model.layout.kinds, scale)
    base = list(ident.base)
    candidates = len(model.poses)
    return (jac[:, base] * scale[base]).reshape(candidates, -1, len(base)), ident


def workspace_reference(model, x0: torch.Tensor, base, gauge: bool = True) -> torch.Tensor:
    """The I criterion's reference ``M: (p, p)`` (module docstring): ``(1/C) Σ_c G_cᵀ G_c`` over the poses of
    ``model`` (its candidates), ``G_c: (3, p)`` the tool position's Jacobian in the ``base`` columns at ``x0: (P,)``,
    scaled as :func:`base_design_matrix` scales them (a port's columns are zero: it moves no tool point). With
    ``gauge``, the rigid motions of the ``C`` points (translations, rotations about their centroid) are projected
    out of the stacked ``(3C, p)`` Jacobian first: what is left is the gauge-free position error's."""
    base = list(base)
    scale = model.layout.search_scale(x0)
    point, dp = flange_jacobian(model.poses, x0[None])  # (1, C, 3), (1, C, 3, k), k ≤ P: a port has no column
    full = dp.new_zeros(*dp.shape[1:3], len(scale))
    full[..., :dp.shape[-1]] = dp[0]
    flat = (full[..., base] * scale[base]).reshape(-1, len(base))  # (3C, p)
    if gauge:
        rigid = rigid_motions(point[0])  # (3C, 6)
        basis, _ = torch.linalg.qr(rigid)
        flat = flat - basis @ (basis.T @ flat)
    return flat.T @ flat / point.shape[1]


def rigid_motions(points: torch.Tensor) -> torch.Tensor:
    """The displacements of ``points: (C, 3)`` under the six small rigid motions, stacked ``(3C, 6)``: the unit
    translations, then the unit rotations about the x, y, z axes through the centroid (``ω × (p − p̄)``)."""
    centred = points - points.mean(dim=0)
    eye = torch.eye(3, dtype=points.dtype, device=points.device)
    turns = torch.linalg.cross(eye[None, :, :], centred[:, None, :], dim=-1).mT  # (C, 3, 3): column k is e_k × p
    return torch.cat([eye.expand(len(points), 3, 3), turns], dim=-1).reshape(-1, 6)


def design_values(jac: torch.Tensor, reference: torch.Tensor | None = None) -> dict[str, float]:
    """The criteria of a design ``jac: (N, m, p)``: ``log_det`` (of ``JᵀJ``, −inf when singular), ``O1``, ``O3``,
    ``condition`` (``σ_1 / σ_p``, inf when singular) and ``rows`` (``N·m``), from the singular values of the
    stacked ``(N·m, p)`` matrix; with a ``reference: (p, p)``, also ``I``, ``trace((JᵀJ)⁻¹ M)`` (inf when
    singular)."""
    rows, p = jac.shape[0] * jac.shape[1], jac.shape[2]
    sv = torch.linalg.svdvals(jac.reshape(rows, p))  # (min(rows, p),) descending
    if rows < p or float(sv[-1]) <= 0.0:
        values = {"log_det": -math.inf, "O1": 0.0, "O3": 0.0, "condition": math.inf, "rows": rows}
        return values if reference is None else {**values, "I": math.inf}
    log_sv = sv.log()
    values = {"log_det": float(2 * log_sv.sum()), "O1": float(log_sv.mean().exp() / math.sqrt(rows)),
              "O3": float(sv[-1]), "condition": float(sv[0] / sv[-1]), "rows": rows}
    if reference is not None:
        values["I"] = i_value(information(jac), reference)
    return values


def i_value(info: torch.Tensor, reference: torch.Tensor) -> float:
    """``trace(A⁻¹ M)`` of the information ``A = info: (p, p)`` (positive definite) and ``M = reference``."""
    return float(torch.cholesky_solve(reference, torch.linalg.cholesky(info)).diagonal().sum())


def check_design(jac: torch.Tensor, n: int, criterion: str, selection: str = EXCHANGE) -> None:
    """Refuses an unknown criterion or selection, ``n`` beyond the candidates, and a design too small for its
    ``p`` base parameters (``n·m < p``: no design of that size identifies them)."""
    if criterion not in CRITERIA:
        raise ValueError(f"unknown criterion {criterion!r}; the criteria are "
                         + "; ".join(f"{name}: {words}" for name, words in CRITERIA.items()))
    if selection not in SELECTIONS:
        raise ValueError(f"unknown selection {selection!r}; the selections are {', '.join(SELECTIONS)}")
    candidates, m, p = jac.shape
    if n > candidates:
        raise ValueError(f"{n} poses asked for, but there are only {candidates} candidates")
    if n * m < p:
        raise ValueError(f"{n} poses give {n * m} measurements, fewer than the {p} base parameters: plan at least "
                         f"{math.ceil(p / m)} poses")


def plan(jac: torch.Tensor, n: int, criterion: str = D_OPTIMAL, selection: str = EXCHANGE,
         reference: torch.Tensor | None = None) -> Design:
    """The ``n``-pose design of ``criterion`` over the candidates ``jac: (C, m, p)`` by ``selection``; the I
    criterion's ``reference: (p, p)`` (:func:`workspace_reference`; default: the candidates' mean information,
    :func:`mean_information`), reported in the values (``I``) whatever the criterion."""
    check_design(jac, n, criterion, selection)
    reference = _reference(jac, criterion, reference)
    start = greedy(jac, n, criterion, reference)
    if selection == GREEDY:
        return Design(start, criterion, selection, design_values(jac[start], reference))
    if criterion == I_OPTIMAL:
        assert reference is not None
        chosen, swaps, passes = i_exchange(jac, (start, plan(jac, n, D_OPTIMAL).indices), reference)
    else:
        chosen, swaps, passes = exchange(jac, start, criterion, reference=reference)
    return Design(chosen, criterion, selection, design_values(jac[chosen], reference), swaps, passes)


def i_exchange(jac: torch.Tensor, starts, reference: torch.Tensor) -> tuple[torch.Tensor, int, int]:
    """The I-optimal exchange (:func:`exchange`) from each design of ``starts`` (the I-greedy and the D-optimal
    design, module docstring), over ``jac: (C, m, p)``: the design of the smallest ``trace((JᵀJ + εI)⁻¹ M)`` (the
    first on a tie), with its swaps and passes."""
    eye = ridge(jac) * torch.eye(jac.shape[2], dtype=jac.dtype, device=jac.device)
    runs = [exchange(jac, start, I_OPTIMAL, reference=reference) for start in starts]
    values = [i_value(eye + information(jac[chosen]), reference) for chosen, _, _ in runs]
    return runs[values.index(min(values))]


def random_design(candidates: int, n: int, generator: torch.Generator) -> torch.Tensor:
    """``(n,)`` candidates drawn uniformly without replacement (the baseline a plan is compared with)."""
    return torch.randperm(candidates, generator=generator)[:n]


def ridge(jac: torch.Tensor) -> float:
    """``ε`` of the start ``ε·I`` (:data:`RIDGE`) for candidates ``jac: (C, m, p)``."""
    return RIDGE * float(jac.square().sum(dim=1).mean())


def information(jac: torch.Tensor) -> torch.Tensor:
    """``Σ J_iᵀ J_i`` over the poses of ``jac: (N, m, p)``: ``(p, p)``."""
    flat = jac.reshape(-1, jac.shape[-1])
    return flat.T @ flat


def _reference(jac: torch.Tensor, criterion: str, reference: torch.Tensor | None) -> torch.Tensor | None:
    """The I criterion's reference: ``reference``, else the candidates' mean information (:func:`mean_information`);
    ``reference`` as given for the other criteria (reported only)."""
    return mean_information(jac) if criterion == I_OPTIMAL and reference is None else reference


def mean_information(jac: torch.Tensor) -> torch.Tensor:
    """``(1/C) Σ J_cᵀ J_c`` over the candidates ``jac: (C, m, p)``: the I criterion's default reference."""
    return information(jac) / jac.shape[0]


def d_gains(info: torch.Tensor, jac: torch.Tensor) -> torch.Tensor:
    """``log det(M + J_cᵀJ_c) − log det M`` for every candidate of ``jac: (C, m, p)``, ``M = info: (p, p)``
    positive definite: ``(C,)``, by the determinant lemma, ``log det(I_m + J_c M⁻¹ J_cᵀ)``."""
    inverse = torch.cholesky_inverse(torch.linalg.cholesky(info))  # (p, p)
    small = jac @ inverse @ jac.mT  # (C, m, m)
    small = small + torch.eye(jac.shape[1], dtype=jac.dtype, device=jac.device)
    return 2 * torch.linalg.cholesky(small).diagonal(dim1=-2, dim2=-1).log().sum(dim=-1)


def i_gains(info: torch.Tensor, jac: torch.Tensor, reference: torch.Tensor) -> torch.Tensor:
    """``trace(A⁻¹ M) − trace((A + J_cᵀJ_c)⁻¹ M)`` for every candidate of ``jac: (C, m, p)``, ``A = info: (p, p)``
    positive definite, ``M = reference: (p, p)``: ``(C,)``, by Woodbury, ``trace((I_m + U_c J_cᵀ)⁻¹ U_c M U_cᵀ)``
    with ``U_c = J_c A⁻¹`` (Sherman–Morrison when ``m = 1``)."""
    candidates, m, p = jac.shape
    inverse = torch.cholesky_inverse(torch.linalg.cholesky(info))  # (p, p)
    u = jac @ inverse  # (C, m, p)
    small = u @ jac.mT + torch.eye(m, dtype=jac.dtype, device=jac.device)  # (C, m, m)
    weighted = (u.reshape(-1, p) @ reference).reshape(candidates, m, p) @ u.mT  # (C, m, m): one big matmul first
    return torch.linalg.solve(small, weighted).diagonal(dim1=-2, dim2=-1).sum(dim=-1)  # LU beats batched Cholesky


def o3_values(info: torch.Tensor, jac: torch.Tensor) -> torch.Tensor:
    """O3, ``σ_min``, of the design ``info: (p, p)`` plus each candidate of ``jac: (C, m, p)``: ``(C,)``."""
    updated = info + jac.mT @ jac  # (C, p, p)
    return torch.linalg.eigvalsh(updated)[:, 0].clamp(min=0.0).sqrt()


def _scores(info: torch.Tensor, eps: float, rows: int, jac: torch.Tensor, criterion: str,
            reference: torch.Tensor | None) -> torch.Tensor:
    """What each candidate would make of the design ``info`` (ridge included) of ``rows`` rows: ``(C,)``, larger
    is better: the D gain (also for O1, and for O3 and I while the design with the candidate has fewer rows than
    parameters), the O3 value or the I gain (the fall of ``trace(A⁻¹ M)``)."""
    m, p = jac.shape[1:]
    if criterion == O3 and rows + m >= p:
        return o3_values(info - eps * torch.eye(p, dtype=info.dtype, device=info.device), jac)
    if criterion == I_OPTIMAL and rows + m >= p:
        assert reference is not None  # greedy and exchange resolve it (_reference)
        return i_gains(info, jac, reference)
    return d_gains(info, jac)


def _margin(criterion: str, now: float, info: torch.Tensor, reference: torch.Tensor | None) -> float:
    """How much a swap must gain (:data:`SWAP_TOLERANCE`): absolute for the log det, relative to the O3 value or
    to the design's ``trace(A⁻¹ M)`` (``A = info``, ridge included) for O3 and I."""
    if criterion == O3:
        return SWAP_TOLERANCE * abs(now)
    if criterion == I_OPTIMAL and reference is not None:
        return SWAP_TOLERANCE * abs(i_value(info, reference))
    return SWAP_TOLERANCE


def greedy(jac: torch.Tensor, n: int, criterion: str = D_OPTIMAL, reference: torch.Tensor | None = None
           ) -> torch.Tensor:
    """The greedy (sequential) ``n``-pose design over ``jac: (C, m, p)``: ``(n,)`` candidate indices in the order
    chosen (``reference``: the I criterion's, :func:`plan`). Deterministic: a tie goes to the first candidate. The
    design of ``n`` is the first ``n`` of any larger greedy design."""
    check_design(jac, n, criterion)
    reference = _reference(jac, criterion, reference)
    candidates, m, p = jac.shape
    eps = ridge(jac)
    info = eps * torch.eye(p, dtype=jac.dtype, device=jac.device)
    free = torch.ones(candidates, dtype=torch.bool, device=jac.device)
    chosen = []
    for step in range(n):
        score = _scores(info, eps, step * m, jac, criterion, reference).masked_fill(~free, -math.inf)
        best = int(score.argmax())
        chosen.append(best)
        free[best] = False
        info = info + jac[best].T @ jac[best]
    return torch.tensor(chosen, dtype=torch.long, device=jac.device)


def exchange(jac: torch.Tensor, start: torch.Tensor, criterion: str = D_OPTIMAL, max_passes: int = MAX_PASSES,
             reference: torch.Tensor | None = None) -> tuple[torch.Tensor, int, int]:
    """Fedorov-style exchange (module docstring) from the design ``start: (N,)`` over ``jac: (C, m, p)``: the
    improved design ``(N,)``, the number of swaps and of passes (``reference``: the I criterion's, :func:`plan`)."""
    check_design(jac, len(start), criterion)
    candidates, m, p = jac.shape
    reference = _reference(jac, criterion, reference)
    eps = ridge(jac)
    eye = torch.eye(p, dtype=jac.dtype, device=jac.device)
    chosen = start.clone()
    free = torch.ones(candidates, dtype=torch.bool, device=jac.device)
    free[chosen] = False
    rows = len(chosen) * m - m  # the rows of the design without the pose tried for replacement
    swaps = passes = 0
    while passes < max_passes:
        passes += 1
        swapped = False
        info = eps * eye + information(jac[chosen])  # afresh each pass: no drift from the updates
        for slot in range(len(chosen)):
            current = int(chosen[slot])
            reduced = info - jac[current].T @ jac[current]
            score = _scores(reduced, eps, rows, jac, criterion, reference)
            now = float(score[current])
            margin = _margin(criterion, now, info, reference)
            score = score.masked_fill(~free, -math.inf)
            best = int(score.argmax())
            if float(score[best]) > now + margin:
                chosen[slot] = best
                free[current], free[best] = True, False
                info = reduced + jac[best].T @ jac[best]
                swaps += 1
                swapped = True
        if not swapped:
            break
    return chosen, swaps, passes


def i_lower_bound(jac: torch.Tensor, reference: torch.Tensor, iterations: int = BOUND_ITERATIONS) -> float:
    """A lower bound ``φ_LB`` on ``N · trace((JᵀJ)⁻¹ M)`` of every design of any ``N`` poses from the candidates
    ``jac: (C, m, p)``, ``M = reference: (p, p)``: no ``N``-pose design has an I value below ``φ_LB / N``.

    The approximate (continuous) design theory's bound: with weights ``w`` on the candidates (``Σ w = 1``),
    ``φ(w) = trace(A(w)⁻¹ M)``, ``A(w) = Σ_c w_c J_cᵀJ_c``, is convex, and an ``N``-pose design is the weight
    ``1/N`` on each of its poses, of value ``N·I``. The multiplicative algorithm ``w_c ← w_c (d_c / φ)^½`` with
    ``d_c = trace(J_c A⁻¹ M A⁻¹ J_cᵀ)`` (Silvey, Titterington & Torsney 1978; monotone for this criterion: Yu 2010,
    "Monotonic convergence of a general algorithm for computing optimal designs") approaches the optimum
    ``φ*``; at any ``w``, convexity and the directional derivative ``φ − d_c`` towards candidate ``c`` give
    ``φ* ≥ 2φ(w) − max_c d_c`` (the general equivalence theorem's gap, Atkinson, Donev & Tobias ch. 9), the value
    returned. With noise of variance ``σ²`` per reading, ``σ √(φ_LB / N)`` bounds the expected RMS prediction error
    of every ``N``-pose design, to first order."""
    candidates, _, p = jac.shape
    flat = jac.reshape(-1, p)  # (C·m, p)
    weights = torch.full((candidates,), 1.0 / candidates, dtype=jac.dtype, device=jac.device)
    bound = 0.0
    for _ in range(iterations + 1):
        row_weights = weights.repeat_interleave(jac.shape[1])  # (C·m,)
        inverse = torch.cholesky_inverse(torch.linalg.cholesky((flat * row_weights[:, None]).T @ flat))
        value = float((inverse * reference).sum())  # trace(A⁻¹ M), both symmetric
        spread = ((flat @ (inverse @ reference @ inverse)) * flat).sum(dim=-1).reshape(candidates, -1).sum(dim=-1)
        bound = max(bound, 2 * value - float(spread.max()))
        weights = weights * (spread / value).sqrt()
        weights = weights / weights.sum()
    return bound
