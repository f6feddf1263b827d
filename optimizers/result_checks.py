"""What every method's result must be before the bench records it (:func:`optimizers.run.run_one`'s "checked results"):
the right shapes, finite, a known status, iterations within the budget, traces that match, and ``x`` inside the
bounds (else ``out_of_bounds``, with the parameters and bounds named)."""

from __future__ import annotations

import math

import torch

from optimizers.problem import Problem, Result, StopRule
from optimizers.status import FAILED, OUT_OF_BOUNDS, STATUSES

TRACE_TOLERANCE = 1e-6
"""How far (relative) a result's last loss-trace value may be from the loss the bench computes at its ``x``: a
stacked or batched evaluation rounds otherwise than one alone, by far less than this; a trace that is not the
method's own losses is refused (:func:`check_result`)."""


def check_result(result: object, problem: Problem, stop: StopRule) -> tuple[str, str]:
    """``(status, message)``: the result's own when it passes every check, else ``failed`` or
    ``out_of_bounds`` with the reason. ``problem`` is the unmodified problem of the cell."""
    if not isinstance(result, Result):
        return FAILED, f"minimize returned {type(result).__name__}, not an optimizers.Result"
    if result.status not in STATUSES:
        return FAILED, f"returned status {result.status!r}, not one of {', '.join(STATUSES)}"
    if result.status == FAILED:
        return FAILED, result.message or "the method reported a failure without a message"
    p = problem.p
    if not isinstance(result.x, torch.Tensor) or result.x.shape != (p,):
        shape = tuple(result.x.shape) if isinstance(result.x, torch.Tensor) else type(result.x).__name__
        return FAILED, f"returned parameters of shape {shape}, expected ({p},)"
    if not bool(torch.isfinite(result.x).all()):
        return FAILED, "returned non-finite parameters"
    if not isinstance(result.iterations, int) or not 0 <= result.iterations <= stop.max_iter:
        return FAILED, f"reported {result.iterations!r} iterations, outside the budget 0..{stop.max_iter}"
    rows = result.iterations + 1
    if tuple(result.trace.shape) != (rows, p) or tuple(result.loss_trace.shape) != (rows,):
        return FAILED, (f"trace of shape {tuple(result.trace.shape)} and loss trace {tuple(result.loss_trace.shape)} "
                        f"do not match {result.iterations} iterations of {p} parameters")
    if not (bool(torch.isfinite(result.trace).all()) and bool(torch.isfinite(result.loss_trace).all())):
        return FAILED, "returned a non-finite trace"
    if any(len(trace) not in (0, rows) for trace in (result.costs, result.times)):
        return FAILED, f"cost or time trace of a length other than {rows} (iterations + 1)"
    if result.stages and sum(result.stages) != result.iterations:
        return FAILED, f"stages {result.stages} do not add up to {result.iterations} iterations"
    if min(result.residual_evals, result.jacobian_evals) < 0:
        return FAILED, "reported negative evaluation counts"
    outside = _outside_bounds(result.x, problem)
    if outside:
        return OUT_OF_BOUNDS, f"returned parameters outside the bounds: {outside}"
    claimed, actual = float(result.loss_trace[-1]), float(problem.fresh().loss(result.x[None])[0])
    if not math.isclose(claimed, actual, rel_tol=TRACE_TOLERANCE, abs_tol=1e-12):
        return FAILED, (f"the loss trace ends at {claimed:.6g} mm², but the loss at the returned parameters is "
                        f"{actual:.6g} mm² (the trace is the best-so-far loss at each iteration, the last at x)")
    return result.status, result.message


def _outside_bounds(x: torch.Tensor, problem: Problem) -> str:
    """The parameters of ``x: (p,)`` outside ``problem``'s box, named with value and bound ("" if none)."""
    low, high = x < problem.lower, x > problem.upper
    notes = []
    for i in torch.nonzero(low | high).flatten().tolist():
        scale, unit = (180 / math.pi, "°") if problem.kinds[i] == "angle" else (1.0, " mm")
        bound = float(problem.lower[i] if low[i] else problem.upper[i])
        side = "below its lower" if low[i] else "above its upper"
        notes.append(f"{problem.names[i]} = {float(x[i]) * scale:.6g}{unit} {side} bound {bound * scale:.6g}{unit}")
    return "; ".join(notes[:5]) + (f" and {len(notes) - 5} more" if len(notes) > 5 else "")
