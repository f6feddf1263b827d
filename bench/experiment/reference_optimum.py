"""The reference optimum of a case: the best known training objective inside the box.

A method's *optimality gap* on a case is its training objective (mean squared residual,
mm²) over the best known one, ``f / f* ≥ 1``. ``f*`` is the smaller of

* the bound-constrained Levenberg–Marquardt of :func:`optimizers.bounded.solve_bounded`,
  run to tight convergence (``ftol = 1e-12``) from the case's start ``x0`` and from
  ``EXTRA_STARTS`` points drawn uniformly in the box (seeded by the case), and
* every method's own result on the case (a method that beats the reference becomes the
  new best known; :func:`bench.reporting.stop_rule_robustness.best_known` applies this from the records).

The *box study* (:func:`box_study`) solves the same case again in wider problems, where the default box (±5 mm,
±8°, the port ±5 mm) binds: the box widened ×10, no box at all, and the identifiable (base) subset of the parameters
alone inside the default box (:data:`BOX_VARIANTS`), each from the default optimum. Where
the box binds the default optimum is the box's, not the arm's; the report (:mod:`bench.reporting.box`) sets the three
beside it.

Solving costs about a second per case, so results are cached on disk under
``$CALBENCH_CACHE`` (default ``~/.cache/calbench``; ``CALBENCH_CACHE=off`` disables it),
keyed by the data checksum, the case's training rows, the robot, the bounds, the fit's loss and the
solver's settings: a rerun of the same table does not pay again.

A robust fit (``--loss``, :mod:`optimizers.robust`): the case's problem has the robust residuals ``r̃`` already,
so both solvers minimise the mean robust cost the methods minimise (trf on ``r̃`` with ``loss="linear"`` has the
minimiser of scipy's ``loss=..., f_scale=s`` on ``r``; passing the loss to scipy again would apply it twice), and the
optimality gaps compare like with like. The records' ``loss`` is that robust objective; ``train_rmse`` and ``rmse``
stay the plain training and validation RMSEs.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import time
from dataclasses import asdict

import numpy as np
import torch

from bench.records import OWN_BOX, OptimumRecord
from bench.storage.environment import cache_directory
from bench.storage.run_folder import write_atomically
from optimizers.bounded import solve_bounded

EXTRA_STARTS = 4
FTOL, MAX_ITER = 1e-12, 500
SOLVER = {"name": "bounded-lm", "ftol": FTOL, "max_iter": MAX_ITER, "extra_starts": EXTRA_STARTS, "version": 2}
STUDY_TOL, STUDY_EVALUATIONS = 1e-8, 3000
STUDY_SOLVER = {"name": "scipy-trf", "x_scale": "jac", "tol": STUDY_TOL, "max_nfev": STUDY_EVALUATIONS, "version": 1}
BASE_SUBSET = "base-subset"
BOX_VARIANTS = (("box-x10", 10.0), ("unbounded", math.inf), (BASE_SUBSET, 1.0))
"""The box study's problems (name, scale of the default box): every parameter in the box widened ×10 (±50 mm,
±80°, the port ±50 mm), every parameter without bounds, and the base parameters of the case (QR with column
pivoting of its training Jacobian at the start, as ``--params base``) alone in the default box, the others held at
the start. ×10 shows where the default box binds and keeps the swarms' uniform draws physical (±50 mm on links of
70–300 mm); no box shows what the data alone determine; the subset, what is left of the fit where the data do.
Solved only where the run's own box is the default one (``--box-scale 1``) and every parameter is estimated."""


def _key(identity: dict) -> str:
    return hashlib.sha256(json.dumps(identity, sort_keys=True, default=str).encode()).hexdigest()


def starts(problem, seed: int) -> torch.Tensor:
    """``(1 + EXTRA_STARTS, p)``: the case's ``x0`` and uniform points in the search box (seeded;
    :attr:`optimizers.Problem.search_box`: the box but on a tracker's frame and tool, whose ±180° would start a
    solve with the tracker turned round), projected onto the box."""
    generator = torch.Generator().manual_seed(seed)
    u = torch.rand(EXTRA_STARTS, problem.p, generator=generator, dtype=problem.x0.dtype, device="cpu")
    u = u.to(problem.x0.device)  # the same starts on every device
    lower, upper = problem.search_box
    return problem.clip(torch.cat([problem.x0[None], lower + u * (upper - lower)]))


def display(setup, x: torch.Tensor) -> dict[str, float]:
    """The whole parameter vector of the problem's point ``x``, by name in display units (mm, degrees)."""
    layout = setup.train.layout
    return dict(zip(layout.names, layout.to_display(setup.full(x)).tolist()))


CACHE_RTOL = 1e-9
"""How far a cached optimum's stored training objective may be from the objective recomputed at its point."""


def _checked(setup, doc: dict, x: torch.Tensor, variant: str) -> OptimumRecord:
    """The record of a cached optimum ``x: (p,)``, its numbers recomputed at ``x`` (two residual evaluations): a
    point outside the box, or a stored objective that its point does not give (an edited or foreign file), is a
    ``ValueError`` and the optimum is solved again."""
    problem = setup.problem.fresh()  # the evaluations are not the methods'
    if not bool(((x >= problem.lower) & (x <= problem.upper)).all()):
        raise ValueError("a cached optimum outside the box")
    loss = float(problem.residuals(x[None])[0].square().mean())
    if not abs(loss - float(doc["loss"])) <= CACHE_RTOL * max(loss, 1e-300):
        raise ValueError("a cached optimum whose objective its point does not give")
    stored = {k: v for k, v in doc.items() if k not in ("loss", "train_rmse", "rmse")}  # recomputed at x
    return _record_at(setup, x, loss, **stored, cached=True, variant=variant)


def _record_at(setup, x: torch.Tensor, loss: float, **fields) -> OptimumRecord:
    """The record of ``setup``'s point ``x: (p,)`` whose training objective is ``loss``: its RMSE, the validation
    RMSE, the point by name, the case and the free parameters, with the other ``fields`` as given. The RMSEs are of
    plain residuals: with a robust loss (``--loss``) ``loss`` is the mean robust cost, not the square of either."""
    validation = setup.validation.residuals(setup.full(x)[None])[0]
    robust = getattr(setup, "robust", None)
    train_rmse = (math.sqrt(loss) if robust is None or robust.is_linear
                  else float(setup.train.residuals(setup.full(x)[None])[0].square().mean().sqrt()))
    return OptimumRecord(**{**fields, "case": setup.case.index, "loss": loss, "train_rmse": train_rmse,
                            "rmse": float(validation.square().mean().sqrt()), "values": display(setup, x),
                            "free": setup.problem.p})


def reference_optimum(setup, data_identity: dict, seed: int, points: torch.Tensor | None = None,
                      variant: str = OWN_BOX, study: bool = False) -> tuple[OptimumRecord, torch.Tensor]:
    """The best of the multi-start bounded solves on ``setup``'s training problem (cached), and its
    point ``(p,)`` (in the problem's parameters). ``points: (k, p)``: the starts (default: :func:`starts`);
    ``variant`` labels the record (:attr:`bench.records.OptimumRecord.variant`); ``study``: solved by
    :func:`trf_solve` (the box study's wide problems) instead of :func:`optimizers.bounded.solve_bounded`."""

    problem = setup.problem
    identity = {"data": data_identity, "train": setup.case.train.tolist(), "names": list(problem.names),
                "fixed": setup.full(problem.x0).tolist(), "x0": problem.x0.tolist(),
                "lower": problem.lower.tolist(), "upper": problem.upper.tolist(),
                "solver": STUDY_SOLVER if study else SOLVER, "seed": seed if points is None else points.tolist()}
    robust = getattr(setup, "robust", None)
    if robust is not None and not robust.is_linear:  # a plain fit keeps the keys it had
        identity["loss"] = robust.describe()
    directory = cache_directory()
    path = None if directory is None else directory / "optimum" / f"{_key(identity)}.json"
    if path is not None and path.is_file():
        try:
            doc = json.loads(path.read_text())
            x = torch.tensor(doc.pop("x"), dtype=problem.x0.dtype, device=problem.x0.device)
            if x.shape != problem.x0.shape:
                raise ValueError("a cached optimum of another size")
            return _checked(setup, doc, x, variant), x
        except (OSError, ValueError, TypeError, KeyError):
            pass  # a broken or edited cache entry is recomputed
    started = time.perf_counter()
    best_x, best_loss, best_start = problem.x0, math.inf, 0
    points = starts(problem, seed) if points is None else points
    for k, x0 in enumerate(points):
        x, loss = trf_solve(problem.fresh(), x0) if study else solve_bounded(problem.fresh(), x0, ftol=FTOL,
                                                                                max_iter=MAX_ITER)
        if loss < best_loss:
            best_x, best_loss, best_start = x, loss, k
    record = _record_at(setup, best_x, best_loss, starts=len(points), best_start=best_start,
                        seconds=time.perf_counter() - started, cached=False, variant=variant)
    if path is not None:
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            doc = {**{k: v for k, v in asdict(record).items()
                      if k not in ("case", "cached", "values", "free", "variant")},
                   "x": best_x.tolist()}
            write_atomically(path, json.dumps(doc).encode())
        except OSError:
            pass  # no cache where the home folder is read-only
    return record, best_x


def box_study(setup, base_setup, x_box: torch.Tensor, data_identity: dict) -> tuple[OptimumRecord, ...]:
    """The optima of the box study's problems (:data:`BOX_VARIANTS`) of ``setup``'s case, each solved by
    :func:`trf_solve` from the default optimum ``x_box: (p,)`` (projected on its box: the wider problems go on where
    the default box stopped it; where no parameter of ``x_box`` is on a bound, the wider problems' records are its
    own, ``starts = 0``);
    ``base_setup``: the case over its base parameters (``None``: no such record, as where the run estimates a subset
    already)."""
    records = []
    problem = setup.problem
    binding = bool(((x_box <= problem.lower) | (x_box >= problem.upper)).any())
    for variant, scale in BOX_VARIANTS:
        if variant == BASE_SUBSET:
            if base_setup is None:
                continue
            study, start = base_setup, x_box[list(base_setup.mask.free_indices)]
        else:
            study, start = dataclasses.replace(setup, problem=problem.widened(scale)), x_box
            if not binding:  # no bound holds the default optimum: it is a stationary point of the wider problem too
                records.append(_inherited(setup, x_box, variant))
                continue
        points = study.problem.clip(start)[None]
        records.append(reference_optimum(study, data_identity, 0, points, variant, study=True)[0])
    return tuple(records)


def trf_solve(problem, x0: torch.Tensor) -> tuple[torch.Tensor, float]:
    """``scipy.optimize.least_squares`` (trust-region reflective, Jacobian-scaled variables, ``ftol = xtol = gtol =
    STUDY_TOL``, at most ``STUDY_EVALUATIONS`` residual evaluations) on ``problem`` from ``x0: (p,)`` (in its box):
    ``(x (p,), mean squared residual)``, on ``x0``'s device and dtype. The box study's solver: in the widened or
    absent box the objective falls along directions the data barely determine (lengths of metres), where the
    unscaled damping of :func:`optimizers.bounded.solve_bounded` crawls (thousands of iterations) and trf's scaling
    does not. The evaluations count on ``problem``."""
    # deferred: scipy.optimize only for the box study
    from scipy.optimize import least_squares

    def as_point(z: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(z, dtype=x0.dtype, device=x0.device)[None]

    solution = least_squares(lambda z: problem.residuals(as_point(z))[0].cpu().numpy(), x0.cpu().numpy(),
                             jac=lambda z: problem.jacobian(as_point(z))[0].cpu().numpy(),
                             bounds=(problem.lower.cpu().numpy(), problem.upper.cpu().numpy()), method="trf",
                             x_scale="jac", ftol=STUDY_TOL, xtol=STUDY_TOL, gtol=STUDY_TOL,
                             max_nfev=STUDY_EVALUATIONS)
    x = problem.clip(as_point(solution.x)[0])
    return x, float(problem.residuals(x[None])[0].square().mean())


def _inherited(setup, x: torch.Tensor, variant: str) -> OptimumRecord:
    """The record of ``setup``'s point ``x: (p,)`` taken over unsolved (``starts = 0``) as ``variant``'s."""
    loss = float(setup.problem.fresh().residuals(x[None])[0].square().mean())
    return _record_at(setup, x, loss, starts=0, best_start=0, seconds=0.0, cached=False, variant=variant)
