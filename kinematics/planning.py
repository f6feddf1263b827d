"""Which poses to measure: optimal experiment design over a set of candidate poses.

A calibration is only as good as the poses it measures. Given ``C`` candidate poses, this module picks ``N`` of
them that make the identification best conditioned, before anything is measured: the design is judged on the
Jacobian at the *nominal* parameters, which is all one knows beforehand.

* **The design matrix.** :func:`base_design_matrix` takes a measurement model over the candidates
  (:mod:`kinematics.measurement`: cable lengths, tracker positions) and its nominal point ``x0: (P,)``, computes
  the Jacobian of every candidate in one kinematics call, keeps the **base parameters** (the identifiable subset,
  QR with column pivoting by :func:`kinematics.identifiability.analyse`, the analysis ``calbench identify`` and
  ``--params base`` run) and scales the columns as that analysis does, by the half-widths of the bounds (±5 mm on
  lengths, ±8° on angles, ±5 mm on the port), so that lengths and angles compare. The result is ``J: (C, m, p)``:
  ``m`` residual rows per pose (1 for a cable, 3 for a tracker), ``p`` base parameters.
* **Criteria** (larger is better, :data:`CRITERIA`), of the ``N·m × p`` stacked Jacobian of a design with singular
  values ``σ_1 ≥ … ≥ σ_p``: ``"d"``, D-optimality, ``log det(JᵀJ) = 2 Σ log σ_i`` (the volume of the confidence
  ellipsoid of the estimate); ``"o1"``, Borm & Menq's O1 ``= (σ_1⋯σ_p)^(1/p) / √(N·m)``; ``"o3"``, Nahvi,
  Hollerbach & Hayward's O3 ``= σ_p`` (Sun & Hollerbach 2008, "Observability index selection for robot
  calibration"; the same definitions as :attr:`kinematics.identifiability.Identifiability.observability`). For a
  fixed ``N``, O1 is a monotone function of the log det, so it selects the D-optimal design: ``"o1"`` and ``"d"``
  choose the same poses and differ only in what is reported.
* **Selection** (:data:`SELECTIONS`). ``"greedy"``: sequential design, add the candidate that raises the criterion
  most, one at a time, no pose twice. The information starts as ``ε·I`` (:data:`RIDGE`), so that the log det is
  finite before the design has ``p`` rows (the usual start of a sequential D-optimal design; negligible after);
  O3 is zero until then, so an O3 design takes D-optimal steps until it has ``p`` rows. ``"exchange"``: the greedy
  design improved by Fedorov-style exchange (the modified Fedorov algorithm of Cook & Nachtsheim 1980): for each
  pose of the design in turn, the candidate that would raise the criterion most in its place replaces it if it does
  by more than :data:`SWAP_TOLERANCE`; passes over the design until one changes nothing (at most
  :data:`MAX_PASSES`). The criterion never falls below the greedy design's. D-optimal with greedy + exchange is the
  literature's default (Sun & Hollerbach; Daney, Papegay & Madeline 2005) and ``calbench plan``'s.

The D-optimal gains are closed-form (the matrix determinant lemma: ``log det(M + J_cᵀJ_c) = log det M +
log det(I_m + J_c M⁻¹ J_cᵀ)``, batched over the candidates); O3 needs the smallest eigenvalue of each candidate's
updated information, ``(C, p, p)`` per step, and is some 30 times slower. Everything is float64 torch, and follows
the device of its input.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from kinematics.identifiability import Identifiability, analyse

D_OPTIMAL, O1, O3 = "d", "o1", "o3"
CRITERIA = {D_OPTIMAL: "D-optimal, log det of the information (the default)",
            O1: "O1 = (σ1⋯σp)^(1/p)/√(rows), Borm & Menq (selects the D-optimal design)",
            O3: "O3 = σ_min, Nahvi, Hollerbach & Hayward"}
"""The criteria by name, each in words; larger is better for all three (module docstring)."""
GREEDY, EXCHANGE = "greedy", "exchange"
SELECTIONS = (GREEDY, EXCHANGE)
RIDGE = 1e-10
"""The information a design starts from, ``ε·I``, relative to the mean diagonal of one candidate's information."""
SWAP_TOLERANCE = 1e-9
"""A swap must raise the criterion by more than this: absolute for the log det, relative for O3."""
MAX_PASSES = 20
"""At most this many passes of the exchange over the design (each pass tries every pose)."""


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
    (``analyse``'s base columns, scaled by the half-widths of the layout's bounds, as ``calbench identify``)."""
    lower, upper = model.layout.bounds(x0)
    scale = (upper - lower) / 2  # (P,)
    jac = model.jacobian(x0[None])[0]  # (C·m, P): every candidate in one call
    ident = analyse(jac, model.layout.names, model.layout.kinds, scale)
    base = list(ident.base)
    candidates = len(model.poses)
    return (jac[:, base] * scale[base]).reshape(candidates, -1, len(base)), ident


def design_values(jac: torch.Tensor) -> dict[str, float]:
    """The criteria of a design ``jac: (N, m, p)``: ``log_det`` (of ``JᵀJ``, −inf when singular), ``O1``, ``O3``,
    ``condition`` (``σ_1 / σ_p``, inf when singular) and ``rows`` (``N·m``), from the singular values of the
    stacked ``(N·m, p)`` matrix."""
    rows, p = jac.shape[0] * jac.shape[1], jac.shape[2]
    sv = torch.linalg.svdvals(jac.reshape(rows, p))  # (min(rows, p),) descending
    if rows < p or float(sv[-1]) <= 0.0:
        return {"log_det": -math.inf, "O1": 0.0, "O3": 0.0, "condition": math.inf, "rows": rows}
    log_sv = sv.log()
    return {"log_det": float(2 * log_sv.sum()), "O1": float(log_sv.mean().exp() / math.sqrt(rows)),
            "O3": float(sv[-1]), "condition": float(sv[0] / sv[-1]), "rows": rows}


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


def plan(jac: torch.Tensor, n: int, criterion: str = D_OPTIMAL, selection: str = EXCHANGE) -> Design:
    """The ``n``-pose design of ``criterion`` over the candidates ``jac: (C, m, p)`` by ``selection``."""
    check_design(jac, n, criterion, selection)
    start = greedy(jac, n, criterion)
    if selection == GREEDY:
        return Design(start, criterion, selection, design_values(jac[start]))
    chosen, swaps, passes = exchange(jac, start, criterion)
    return Design(chosen, criterion, selection, design_values(jac[chosen]), swaps, passes)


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


def d_gains(info: torch.Tensor, jac: torch.Tensor) -> torch.Tensor:
    """``log det(M + J_cᵀJ_c) − log det M`` for every candidate of ``jac: (C, m, p)``, ``M = info: (p, p)``
    positive definite: ``(C,)``, by the determinant lemma, ``log det(I_m + J_c M⁻¹ J_cᵀ)``."""
    inverse = torch.cholesky_inverse(torch.linalg.cholesky(info))  # (p, p)
    small = jac @ inverse @ jac.mT  # (C, m, m)
    small = small + torch.eye(jac.shape[1], dtype=jac.dtype, device=jac.device)
    return 2 * torch.linalg.cholesky(small).diagonal(dim1=-2, dim2=-1).log().sum(dim=-1)


def o3_values(info: torch.Tensor, jac: torch.Tensor) -> torch.Tensor:
    """O3, ``σ_min``, of the design ``info: (p, p)`` plus each candidate of ``jac: (C, m, p)``: ``(C,)``."""
    updated = info + jac.mT @ jac  # (C, p, p)
    return torch.linalg.eigvalsh(updated)[:, 0].clamp(min=0.0).sqrt()


def _scores(info: torch.Tensor, eps: float, rows: int, jac: torch.Tensor, criterion: str) -> torch.Tensor:
    """What each candidate would make of the design ``info`` (ridge included) of ``rows`` rows: ``(C,)``, the D gain
    (also for O1, and for O3 while the design with the candidate has fewer rows than parameters) or the O3 value."""
    m, p = jac.shape[1:]
    if criterion == O3 and rows + m >= p:
        return o3_values(info - eps * torch.eye(p, dtype=info.dtype, device=info.device), jac)
    return d_gains(info, jac)


def greedy(jac: torch.Tensor, n: int, criterion: str = D_OPTIMAL) -> torch.Tensor:
    """The greedy (sequential) ``n``-pose design over ``jac: (C, m, p)``: ``(n,)`` candidate indices in the order
    chosen. Deterministic: a tie goes to the first candidate. The design of ``n`` is the first ``n`` of any
    larger greedy design."""
    check_design(jac, n, criterion)
    candidates, m, p = jac.shape
    eps = ridge(jac)
    info = eps * torch.eye(p, dtype=jac.dtype, device=jac.device)
    free = torch.ones(candidates, dtype=torch.bool, device=jac.device)
    chosen = []
    for step in range(n):
        score = _scores(info, eps, step * m, jac, criterion).masked_fill(~free, -math.inf)
        best = int(score.argmax())
        chosen.append(best)
        free[best] = False
        info = info + jac[best].T @ jac[best]
    return torch.tensor(chosen, dtype=torch.long, device=jac.device)


def exchange(jac: torch.Tensor, start: torch.Tensor, criterion: str = D_OPTIMAL,
             max_passes: int = MAX_PASSES) -> tuple[torch.Tensor, int, int]:
    """Fedorov-style exchange (module docstring) from the design ``start: (N,)`` over ``jac: (C, m, p)``: the
    improved design ``(N,)``, the number of swaps and of passes."""
    check_design(jac, len(start), criterion)
    candidates, m, p = jac.shape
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
            score = _scores(reduced, eps, rows, jac, criterion)
            now = float(score[current])
            score = score.masked_fill(~free, -math.inf)
            best = int(score.argmax())
            margin = SWAP_TOLERANCE * (abs(now) if criterion == O3 else 1.0)
            if float(score[best]) > now + margin:
                chosen[slot] = best
                free[current], free[best] = True, False
                info = reduced + jac[best].T @ jac[best]
                swaps += 1
                swapped = True
        if not swapped:
            break
    return chosen, swaps, passes
