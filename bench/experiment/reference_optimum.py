"""The reference optimum of a case: the best known training objective inside the box.

A method's *optimality gap* on a case is its training objective (mean squared residual,
mm²) over the best known one, ``f / f* ≥ 1``. ``f*`` is the smaller of

* the bound-constrained Levenberg–Marquardt of :func:`optimizers.bounded.solve_bounded`,
  run to tight convergence (``ftol = 1e-12``) from the case's start ``x0`` and from
  ``EXTRA_STARTS`` points drawn uniformly in the box (seeded by the case), and
* every method's own result on the case (a method that beats the reference becomes the
  new best known; :func:`bench.reporting.stop_rule_robustness.best_known` applies this from the records).

Solving costs about a second per case, so results are cached on disk under
``$CALBENCH_CACHE`` (default ``~/.cache/calbench``; ``CALBENCH_CACHE=off`` disables it),
keyed by the data checksum, the case's training rows, the robot, the bounds and the
solver's settings: a rerun of the same table does not pay again.
"""

from __future__ import annotations

import hashlib
import json
import math
import time
from dataclasses import asdict

import torch

from bench.records import OptimumRecord
from bench.storage.environment import cache_directory
from bench.storage.run_folder import write_atomically
from optimizers.bounded import solve_bounded

EXTRA_STARTS = 4
FTOL, MAX_ITER = 1e-12, 500
SOLVER = {"name": "bounded-lm", "ftol": FTOL, "max_iter": MAX_ITER, "extra_starts": EXTRA_STARTS, "version": 2}


def _key(identity: dict) -> str:
    return hashlib.sha256(json.dumps(identity, sort_keys=True, default=str).encode()).hexdigest()


def starts(problem, seed: int) -> torch.Tensor:
    """``(1 + EXTRA_STARTS, p)``: the case's ``x0`` and uniform points in the box (seeded)."""
    generator = torch.Generator().manual_seed(seed)
    u = torch.rand(EXTRA_STARTS, problem.p, generator=generator, dtype=problem.x0.dtype)
    return torch.cat([problem.x0[None], problem.lower + u * (problem.upper - problem.lower)])


def display(setup, x: torch.Tensor) -> dict[str, float]:
    """The whole parameter vector of the problem's point ``x``, by name in display units (mm, degrees)."""
    layout = setup.train.layout
    return dict(zip(layout.names, layout.to_display(setup.full(x)).tolist()))


CACHE_RTOL = 1e-9
"""How far a cached optimum's stored training objective may be from the objective recomputed at its point."""


def _checked(setup, doc: dict, x: torch.Tensor) -> OptimumRecord:
    """The record of a cached optimum ``x: (p,)``, its numbers recomputed at ``x`` (two residual evaluations): a
    point outside the box, or a stored objective that its point does not give (an edited or foreign file), is a
    ``ValueError`` and the optimum is solved again."""
    problem = setup.problem.fresh()  # the evaluations are not the methods'
    if not bool(((x >= problem.lower) & (x <= problem.upper)).all()):
        raise ValueError("a cached optimum outside the box")
    loss = float(problem.residuals(x[None])[0].square().mean())
    if not abs(loss - float(doc["loss"])) <= CACHE_RTOL * max(loss, 1e-300):
        raise ValueError("a cached optimum whose objective its point does not give")
    validation = setup.validation.residuals(setup.full(x)[None])[0]
    return OptimumRecord(**{**doc, "loss": loss, "train_rmse": math.sqrt(loss),
                            "rmse": float(validation.square().mean().sqrt()), "case": setup.case.index,
                            "cached": True, "values": display(setup, x)})


def reference_optimum(setup, data_identity: dict, seed: int) -> tuple[OptimumRecord, torch.Tensor]:
    """The best of the multi-start bounded solves on ``setup``'s training problem (cached), and its
    point ``(p,)`` (in the problem's parameters)."""

    problem = setup.problem
    identity = {"data": data_identity, "train": setup.case.train.tolist(), "names": list(problem.names),
                "fixed": setup.full(problem.x0).tolist(), "x0": problem.x0.tolist(),
                "lower": problem.lower.tolist(), "upper": problem.upper.tolist(), "solver": SOLVER, "seed": seed}
    directory = cache_directory()
    path = None if directory is None else directory / "optimum" / f"{_key(identity)}.json"
    if path is not None and path.is_file():
        try:
            doc = json.loads(path.read_text())
            x = torch.tensor(doc.pop("x"), dtype=problem.x0.dtype)
            if x.shape != problem.x0.shape:
                raise ValueError("a cached optimum of another size")
            return _checked(setup, doc, x), x
        except (OSError, ValueError, TypeError, KeyError):
            pass  # a broken or edited cache entry is recomputed
    started = time.perf_counter()
    best_x, best_loss, best_start = problem.x0, math.inf, 0
    for k, x0 in enumerate(starts(problem, seed)):
        x, loss = solve_bounded(problem.fresh(), x0, ftol=FTOL, max_iter=MAX_ITER)
        if loss < best_loss:
            best_x, best_loss, best_start = x, loss, k
    validation = setup.validation.residuals(setup.full(best_x)[None])[0]
    record = OptimumRecord(case=setup.case.index, loss=best_loss, train_rmse=math.sqrt(best_loss),
                           rmse=float(validation.square().mean().sqrt()), starts=1 + EXTRA_STARTS,
                           best_start=best_start, seconds=time.perf_counter() - started, cached=False,
                           values=display(setup, best_x))
    if path is not None:
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            doc = {**{k: v for k, v in asdict(record).items() if k not in ("case", "cached", "values")},
                   "x": best_x.tolist()}
            write_atomically(path, json.dumps(doc).encode())
        except OSError:
            pass  # no cache where the home folder is read-only
    return record, best_x
