"""Running one method on one problem: isolated, limited, and its result checked.

:func:`run_one` is the one place where a method is called (:func:`run_rules`, one call for
several stop rules, goes through the same steps). The harness (every cell of a run),
``calbench peers`` (our side), ``calbench calibrate`` and the conformance kit all go
through it, so a plug-in is treated the same everywhere:

- **Isolation.** The method gets :meth:`Problem.fresh` (fresh copies of ``x0`` and
  the bounds, fresh counters) and a generator seeded for the cell; what it does to them
  cannot reach the next method. The caller hands a problem built for this cell (the
  harness rebuilds the case's data per cell), so the data are fresh too.
- **Limits.** A wall-clock ``timeout`` (SIGALRM in the main thread of the process that
  runs the cell: it interrupts Python code and the gaps between torch calls; a hang
  inside one C call that never returns is not interrupted) and a ``memory_bytes`` guard
  (the address-space limit ``RLIMIT_AS`` raised by that many bytes above what the
  process holds, for the cell only: an allocation beyond it fails at once instead of
  the kernel's OOM killer ending the whole run).
- **Everything is recorded, nothing is fatal.** Any exception, ``SystemExit`` and a
  ``KeyboardInterrupt`` raised by the plug-in itself become a ``failed`` outcome with the
  reason. Only :class:`RunInterrupted` (raised by the signal handler the CLI installs
  for a real SIGINT/SIGTERM) passes through, so a user can still stop a run.
- **Checked results.** A ``Result`` of the right shapes, finite, with a status from
  :data:`~optimizers.problem.STATUSES`, iterations within the budget, counts that agree
  with the problem's counters, and ``x`` inside the bounds (else ``out_of_bounds``, with
  the parameter and the bound named).
"""

from __future__ import annotations

import math
import os
import resource
import signal
import threading
import time
import traceback
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field

import torch

from optimizers.problem import ANYTIME, EvaluationCounts, Optimizer, Problem, Result, StopRule, sharing
from optimizers.status import FAILED, OUT_OF_BOUNDS, STATUSES, TIMEOUT, USABLE_STATUSES


class RunInterrupted(KeyboardInterrupt):
    """The user stopped the run (SIGINT or SIGTERM, through :func:`stop_on_signals`); never recorded
    as a method's failure, unlike a ``KeyboardInterrupt`` that a plug-in raises itself."""


class CellTimeout(BaseException):
    """Raised into a cell that ran past its limit (a BaseException, so ``except Exception`` in a
    plug-in does not swallow it)."""


@dataclass(frozen=True)
class CellLimits:
    """Per-cell limits. ``timeout``: seconds of wall time, ``None`` for none (default 600 s: the
    paper's methods take well under a second per case on a 2-core CPU). ``memory_bytes``: bytes
    a cell may allocate beyond what the process holds when it starts, ``None`` for no guard."""

    timeout: float | None = 600.0
    memory_bytes: int | None = None

    def __post_init__(self) -> None:
        if self.timeout is not None and not (math.isfinite(self.timeout) and self.timeout > 0):
            raise ValueError(f"the cell timeout must be a positive number of seconds, got {self.timeout}")
        if self.memory_bytes is not None and self.memory_bytes <= 0:
            raise ValueError(f"the cell memory limit must be positive, got {self.memory_bytes} bytes")


@dataclass(frozen=True)
class Outcome:
    """What one cell produced. ``result`` is the method's :class:`Result` when it returned one of
    the right shape (also for ``out_of_bounds``), else ``None``; ``counts`` the problem's counters
    after the run; ``seconds`` the wall time of ``minimize``."""

    status: str
    message: str
    seconds: float
    counts: EvaluationCounts = field(default_factory=EvaluationCounts)
    result: Result | None = None

    @property
    def usable(self) -> bool:
        return self.status in USABLE_STATUSES and self.result is not None


def seeded_generator(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def run_one(optimizer: Optimizer, problem: Problem, stop: StopRule, seed: int,
            limits: CellLimits = CellLimits()) -> Outcome:
    """Runs ``optimizer`` on an isolated copy of ``problem`` from its ``x0`` with a generator
    seeded by ``seed``; never raises, except :class:`RunInterrupted`."""
    isolated = problem.fresh()
    start = time.perf_counter()
    ended, result = _minimize(optimizer, isolated, stop, seed, limits, start)
    if ended is not None:
        return ended
    return _checked(result, problem, stop, time.perf_counter() - start, isolated.counts)


def run_rules(optimizer: Optimizer, problem: Problem, stops: tuple[StopRule, ...], seed: int,
              limits: CellLimits = CellLimits()) -> list[Outcome]:
    """:func:`run_one` under each of ``stops``: one run serves them all when the method is
    :data:`~optimizers.problem.ANYTIME` (:func:`one_run_for_rules`), else a run per rule."""
    shared = one_run_for_rules(optimizer, problem, stops, seed, limits) if len(stops) > 1 else None
    return shared if shared is not None else [run_one(optimizer, problem, stop, seed, limits) for stop in stops]


def one_run_for_rules(optimizer: Optimizer, problem: Problem, stops: tuple[StopRule, ...], seed: int,
                      limits: CellLimits = CellLimits()) -> list[Outcome] | None:
    """The outcome under each of ``stops`` from one run of an :data:`~optimizers.problem.ANYTIME` method, or
    ``None`` when the method is not one or the run could not serve every rule (a second
    :class:`~optimizers.problem.Progress`, none, or a result other than :meth:`Progress.result`; the caller
    then runs the rules one by one).

    The method is given ``stops[0]`` and runs until every rule has stopped it (:class:`SharedRun`). A rule
    that stopped it earlier has the outcome of that moment: its result then, the seconds from the start of
    ``minimize`` to it and the counters then, which is what a run under that rule alone records (its
    search is the same, the kit checks it), apart from the wall time. A run that raises or runs out of time
    keeps the outcomes of the rules that had stopped it; the others get the failure. ``limits`` apply to
    the whole run."""
    if ANYTIME not in getattr(optimizer, "capabilities", frozenset()):
        return None
    isolated = problem.fresh()
    with sharing(stops) as shared:
        start = time.perf_counter()
        ended, result = _minimize(optimizer, isolated, stops[0], seed, limits, start)
        seconds = time.perf_counter() - start
    progress = shared.progress
    if shared.spoiled or progress is None or (ended is None and result is not progress.results.get(0)):
        return None
    outcomes = []
    for index, stop in enumerate(stops):
        if index in shared.early:
            at, counts = shared.early[index]
            outcomes.append(_checked(progress.results[index], problem, stop, at - start, counts))
        elif ended is not None:
            outcomes.append(ended)
        else:
            outcomes.append(_checked(progress.results[index], problem, stop, seconds, isolated.counts))
    return outcomes


def _minimize(optimizer: Optimizer, isolated: Problem, stop: StopRule, seed: int, limits: CellLimits,
              start: float) -> tuple[Outcome, None] | tuple[None, object]:
    """``minimize`` on ``isolated`` within ``limits``: ``(None, what it returned)``, or the outcome of a raise or
    a timeout (its seconds from ``start``) and ``None``."""
    try:
        with _time_limit(limits.timeout), _memory_limit(limits.memory_bytes):
            return None, optimizer.minimize(isolated, isolated.x0, stop, seeded_generator(seed))
    except RunInterrupted:
        raise
    except CellTimeout:
        return Outcome(TIMEOUT, f"stopped after the cell time limit of {limits.timeout:g} s (--timeout)",
                       time.perf_counter() - start, isolated.counts), None
    except BaseException as err:  # noqa: BLE001 - a plug-in's SystemExit or KeyboardInterrupt is its failure
        return Outcome(FAILED, _describe_failure(err, limits), time.perf_counter() - start, isolated.counts), None


def _checked(result: object, problem: Problem, stop: StopRule, seconds: float, counts: EvaluationCounts) -> Outcome:
    """The outcome of ``result`` under ``stop`` after :func:`check_result` (``problem``: the cell's own)."""
    status, message = check_result(result, problem, stop)
    if status == FAILED:
        return Outcome(FAILED, message, seconds, counts)
    assert isinstance(result, Result)
    return Outcome(status, message, seconds, counts, result)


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


def _describe_failure(err: BaseException, limits: CellLimits) -> str:
    if isinstance(err, SystemExit):
        return f"the method called sys.exit({err.code!r})"
    if isinstance(err, KeyboardInterrupt):
        return "the method raised KeyboardInterrupt"
    text = f"{type(err).__name__}: {err}"
    if isinstance(err, MemoryError) or "can't allocate memory" in str(err):
        limit = f"{limits.memory_bytes / 2**30:.1f} GiB" if limits.memory_bytes else "the machine's memory"
        text = f"out of memory: the method tried to allocate beyond {limit} (--memory-limit); {text.splitlines()[0]}"
    frames = traceback.extract_tb(err.__traceback__)
    if frames:
        text += f" (at {frames[-1].filename}:{frames[-1].lineno})"
    return text


@contextmanager
def _time_limit(seconds: float | None) -> Iterator[None]:
    """Raises :class:`CellTimeout` into the body after ``seconds`` (main thread only; elsewhere none)."""
    if seconds is None or threading.current_thread() is not threading.main_thread():
        yield
        return

    def expire(signum, frame):
        raise CellTimeout

    previous = signal.signal(signal.SIGALRM, expire)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


def _address_space() -> int:
    """Bytes of virtual address space this process holds now (Linux ``/proc/self/statm``)."""
    with open("/proc/self/statm") as statm:
        return int(statm.read().split()[0]) * os.sysconf("SC_PAGE_SIZE")


@contextmanager
def _memory_limit(extra_bytes: int | None) -> Iterator[None]:
    """Caps the address space at what the process holds plus ``extra_bytes`` for the body."""
    if extra_bytes is None:
        yield
        return
    try:
        soft, hard = resource.getrlimit(resource.RLIMIT_AS)
        cap = _address_space() + extra_bytes
        if hard != resource.RLIM_INFINITY:
            cap = min(cap, hard)
        resource.setrlimit(resource.RLIMIT_AS, (cap, hard))
    except (OSError, ValueError):  # no /proc or no RLIMIT_AS here: run without the guard
        yield
        return
    try:
        yield
    finally:
        resource.setrlimit(resource.RLIMIT_AS, (soft, hard))


@contextmanager
def stop_on_signals() -> Iterator[None]:
    """SIGINT and SIGTERM raise :class:`RunInterrupted` in the main thread for the body (a run that
    the user stops), instead of a ``KeyboardInterrupt`` that a plug-in's own could be taken for."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def interrupt(signum, frame):
        raise RunInterrupted(signal.Signals(signum).name)

    previous = {sig: signal.signal(sig, interrupt) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
