"""The contract between the bench and every identification method (DESIGN.md, "The plug-in contract").

``Problem`` is one training set seen as a black box ``x: (B, p) -> residuals (B, m)``
with bounds, a start and names/kinds; ``StopRule`` is the paper's stop criterion;
``Progress`` is the one place that applies it and records the trace; ``Result``
is what every method returns.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from contextvars import ContextVar
from dataclasses import dataclass, field, replace
from typing import Protocol, runtime_checkable

import torch

from kinematics.jacobian import batched_jacobian
from optimizers.status import CONVERGED, FAILED, MAX_ITER, STALLED, STATUSES  # noqa: F401  (the plug-in API's names)
from optimizers.stop import BUDGET, PAPER, RELATIVE, STOP_RULES, StopRule  # noqa: F401  (the plug-in API's names)

Tensor = torch.Tensor


@dataclass
class EvaluationCounts:
    """Parameter sets evaluated: each row of a ``(B, p)`` batch counts once."""

    residuals: int = 0
    jacobians: int = 0
    poses: int = 0  # residual rows computed (B × m): a cost measure that is fair to row-wise filters
    jacobian_rows: int = 0  # Jacobian rows computed (B × m)

    def add_linearisations(self, points: int, rows: int) -> None:
        """Counts ``points`` parameter sets whose residuals and Jacobian were computed together, ``rows`` rows of
        each."""
        self.residuals += points
        self.poses += rows
        self.jacobians += points
        self.jacobian_rows += rows

    @property
    def cost(self) -> int:
        """Pose evaluations spent: residual rows plus Jacobian rows (the budget rule's currency;
        an analytic Jacobian row of the cable model costs about one residual row here)."""
        return self.poses + self.jacobian_rows


@dataclass(frozen=True, eq=False)
class Problem:
    """One training set of a calibration case; built by the bench, read by methods.

    ``residual_fn: (B, p) -> (B, m)`` (mm); ``jacobian_fn: (B, p) -> (B, m, p)``,
    forward-mode autodiff of ``residual_fn`` when not given. ``lower, upper, x0: (p,)``.
    ``linearize_fn: (B, p) -> ((B, m), (B, m, p))`` gives both at once where the model can
    do so cheaper (:meth:`linearize`). ``restrict_fn(rows: (k,) long) -> (residual_fn,
    jacobian_fn, linearize_fn)`` gives the functions of a subset of the residual rows (for
    filters that update one measurement at a time); :meth:`restricted` uses it. Only ``counts`` changes: it
    counts the evaluations.
    """

    names: tuple[str, ...]
    kinds: tuple[str, ...]
    lower: Tensor
    upper: Tensor
    x0: Tensor
    residual_fn: Callable[[Tensor], Tensor]
    jacobian_fn: Callable[[Tensor], Tensor] | None = None
    restrict_fn: Callable[[Tensor], tuple[Callable, Callable | None, Callable | None]] | None = None
    linearize_fn: Callable[[Tensor], tuple[Tensor, Tensor]] | None = None
    counts: EvaluationCounts = field(default_factory=EvaluationCounts)

    def __post_init__(self) -> None:
        p = len(self.names)
        if len(self.kinds) != p:
            raise ValueError(f"{p} names but {len(self.kinds)} kinds")
        for label in ("lower", "upper", "x0"):
            value = getattr(self, label)
            if value.shape != (p,):
                raise ValueError(f"{label} must have shape ({p},), got {tuple(value.shape)}")
        if not bool((self.lower <= self.upper).all()):
            bad = [self.names[i] for i in torch.nonzero(self.lower > self.upper).flatten().tolist()]
            raise ValueError(f"lower bound above upper bound for {', '.join(bad)}")

    @property
    def p(self) -> int:
        return len(self.names)

    def _check(self, x: Tensor) -> None:
        if x.ndim != 2 or x.shape[1] != self.p:
            raise ValueError(f"parameters must have shape (B, {self.p}), got {tuple(x.shape)}")

    def residuals(self, x: Tensor) -> Tensor:
        """``x: (B, p)`` → ``(B, m)`` mm."""
        self._check(x)
        r = self.residual_fn(x)
        self.counts.residuals += x.shape[0]
        self.counts.poses += r.numel()
        return r

    def loss(self, x: Tensor) -> Tensor:
        """Mean squared residual, paper eq. 8: ``x: (B, p)`` → ``(B,)`` mm²."""
        return self.residuals(x).square().mean(dim=-1)

    def jacobian(self, x: Tensor) -> Tensor:
        """``x: (B, p)`` → ``(B, m, p)``."""
        self._check(x)
        jac = self.jacobian_fn(x) if self.jacobian_fn is not None else batched_jacobian(self.residual_fn, x)
        self.counts.jacobians += x.shape[0]
        self.counts.jacobian_rows += jac.shape[0] * jac.shape[1]
        return jac

    def linearize(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """Residuals and Jacobian at ``x: (B, p)``: ``(B, m)``, ``(B, m, p)`` (counted as both)."""
        if self.linearize_fn is None:
            return self.residuals(x), self.jacobian(x)
        self._check(x)
        r, jac = self.linearize_fn(x)
        self.counts.add_linearisations(x.shape[0], r.numel())
        return r, jac

    def clip(self, x: Tensor) -> Tensor:
        """Projects ``(..., p)`` onto the bounds."""
        return torch.clamp(x, self.lower, self.upper)

    def by_kind(self, length: float, angle_deg: float, anchor: float | None = None) -> Tensor:
        """``(p,)`` per-parameter value by kind: mm for lengths and the anchor, degrees for angles
        (converted to radians here). ``anchor`` defaults to ``length``."""
        per_kind = {"length": length, "angle": math.radians(angle_deg), "anchor": length if anchor is None else anchor}
        return torch.tensor([per_kind[k] for k in self.kinds], dtype=self.x0.dtype)

    def restricted(self, rows: Tensor) -> Problem:
        """The same problem on a subset of the residual rows, ``rows: (k,)``; shares the counters."""
        if self.restrict_fn is None:
            full_fn = self.residual_fn
            residual_fn, jacobian_fn, linearize_fn = (lambda x: full_fn(x)[:, rows]), None, None
        else:
            residual_fn, jacobian_fn, linearize_fn = self.restrict_fn(rows)
        return replace(self, residual_fn=residual_fn, jacobian_fn=jacobian_fn, linearize_fn=linearize_fn,
                       restrict_fn=None)

    @classmethod
    def from_model(cls, model, x0: Tensor) -> Problem:
        """A problem from a measurement model (``layout``, ``residuals``, ``jacobian``, ``subset``, and
        ``residual_rows`` where a data row gives several residuals, as in ``kinematics.measurement``),
        starting at ``x0: (p,)`` with the layout's default
        bounds around it (DESIGN.md: ±5 mm, ±8°, anchor ±5 mm)."""
        lower, upper = model.layout.bounds(x0)

        def restrict(rows):  # residual rows: the data rows of a model with one residual per row
            sub = model.residual_rows(rows) if hasattr(model, "residual_rows") else model.subset(rows)
            return sub.residuals, sub.jacobian, getattr(sub, "linearize", None)

        return cls(model.layout.names, model.layout.kinds, lower, upper, x0, model.residuals, model.jacobian, restrict,
                   getattr(model, "linearize", None))

    def masked(self, mask: ParameterMask) -> Problem:
        """The problem over the free parameters of ``mask`` alone, the fixed ones held at their
        values in ``mask``: a method sees ``p = mask.free_count`` through the same interface, and
        :meth:`ParameterMask.embed` maps its result back. Shares the counters."""
        if mask.size != self.p:
            raise ValueError(f"a mask of {mask.size} parameters does not fit a problem of {self.p}")
        free = list(mask.free_indices)
        embed = mask.embed

        def functions(residual_fn, jacobian_fn, linearize_fn):
            def residuals(x):
                return residual_fn(embed(x))

            def jacobian(x):
                full = jacobian_fn(embed(x)) if jacobian_fn is not None else batched_jacobian(residual_fn, embed(x))
                return full[..., free]

            def linearize(x):
                r, jac = linearize_fn(embed(x))
                return r, jac[..., free]

            return residuals, jacobian, None if linearize_fn is None else linearize

        restrict = None
        if self.restrict_fn is not None:
            parent_restrict = self.restrict_fn

            def restrict(rows):
                return functions(*parent_restrict(rows))

        residual_fn, jacobian_fn, linearize_fn = functions(self.residual_fn, self.jacobian_fn, self.linearize_fn)
        return Problem(tuple(self.names[i] for i in free), tuple(self.kinds[i] for i in free), self.lower[free],
                       self.upper[free], self.x0[free], residual_fn, jacobian_fn, restrict, linearize_fn, self.counts)

    def fresh(self) -> Problem:
        """The same problem with zeroed counters and its own copies of ``x0`` and the bounds, so
        a method that edits them in place cannot reach the next one (:func:`optimizers.run.run_one`)."""
        return replace(self, x0=self.x0.clone(), lower=self.lower.clone(), upper=self.upper.clone(),
                       counts=EvaluationCounts())


@dataclass(frozen=True, eq=False)
class ParameterMask:
    """Which parameters a method estimates (``free: (p,)`` bool) and the values of the fixed ones
    (``values: (p,)``, usually the start ``x0``): the parameter masks of ``--fix``, ``--free`` and
    ``--params base`` (:meth:`Problem.masked`)."""

    free: tuple[bool, ...]
    values: Tensor

    def __post_init__(self) -> None:
        if self.values.shape != (len(self.free),):
            raise ValueError(f"a mask of {len(self.free)} parameters needs {len(self.free)} values")
        if not any(self.free):
            raise ValueError("every parameter is fixed: nothing is left to estimate")

    @classmethod
    def everything(cls, values: Tensor) -> ParameterMask:
        return cls((True,) * values.shape[0], values)

    @property
    def size(self) -> int:
        return len(self.free)

    @property
    def free_indices(self) -> tuple[int, ...]:
        return tuple(i for i, f in enumerate(self.free) if f)

    @property
    def free_count(self) -> int:
        return sum(self.free)

    @property
    def is_full(self) -> bool:
        return all(self.free)

    def embed(self, x: Tensor) -> Tensor:
        """``x: (..., k)`` free parameters → ``(..., p)`` with the fixed ones at their values."""
        if self.is_full:
            return x
        full = self.values.to(x.dtype).expand(*x.shape[:-1], self.size).clone()  # (..., p)
        full[..., list(self.free_indices)] = x
        return full


@dataclass(frozen=True)
class Result:
    """What a method returns.

    ``x: (p,)`` the best parameters; ``trace: (iterations + 1, p)`` the best-so-far
    parameters after each iteration, row 0 the start; ``loss_trace: (iterations + 1,)``
    their training objective (mm²); evaluation counts as in :class:`EvaluationCounts`;
    ``status`` one of ``STATUSES``; ``message`` says why it stopped or failed;
    ``stages`` the iterations spent in each stage (one entry unless a cascade);
    ``costs`` and ``times`` (``iterations + 1`` entries, or empty when a method does not
    keep them; :class:`Progress` does) the pose evaluations spent and the seconds elapsed
    up to each iteration, for convergence curves against work rather than iterations.
    """

    x: Tensor
    trace: Tensor
    loss_trace: Tensor
    iterations: int
    residual_evals: int
    jacobian_evals: int
    status: str
    message: str
    stages: tuple[int, ...] = ()
    costs: tuple[int, ...] = ()
    times: tuple[float, ...] = ()


ANYTIME = "anytime"
"""The capability of a method whose search does not depend on the stop rule: the rule only decides when it stops
(it reads the rule only through its one :class:`Progress`, and returns :meth:`Progress.result` as it is). A run
under one rule is then the first iterations of a run under a rule that stops later, so one run serves every stop
rule of a case (:func:`optimizers.run.run_rules`; COCO's anytime view of a run). The conformance kit checks the
claim against runs under each rule alone. A two-stage method is never anytime, since its stages split the rule's
budget; one whose first stage is shares that stage's run (:func:`optimizers.run.one_first_stage_for_rules`)."""


def clock() -> float:
    """The clock of every seconds the suite records (Table 6's, the traces' ``time_s``, a stack's share): the CPU
    time of this process (``time.process_time``: all its threads, so ``--threads`` counts), not the wall. A cell's
    seconds then do not depend on how many worker processes share the cores (``--jobs 4`` on two cores doubles every
    wall time) nor on what else the machine runs; a method's own worker threads count, its sleeping does not. The
    time limit (``--timeout``) is on the wall (:func:`optimizers.run.run_one`)."""
    return time.process_time()


class SharedRun:
    """One run of an :data:`ANYTIME` method serving several stop rules, ``rules[0]`` the one ``minimize`` is given
    (set up around the call by :func:`optimizers.run.run_rules`, through :func:`sharing`).

    The first :class:`Progress` the method makes for ``rules[0]`` joins the run (``progress``): it applies every
    rule and lets the method go on until each has stopped it. A rule that stops it while another still runs gets
    its result as it stands then (:attr:`Progress.results`), with the clock and the problem's counters at that
    moment (``early``: rule index → ``(clock(), counts)``). A second Progress, or one made for another
    rule, spoils the run (``spoiled``): the caller then runs the rules one by one.
    """

    def __init__(self, rules: tuple[StopRule, ...]) -> None:
        self.rules = rules
        self.progress: Progress | None = None
        self.spoiled = False
        self.early: dict[int, tuple[float, EvaluationCounts]] = {}

    def join(self, progress: Progress, stop: StopRule) -> tuple[StopRule, ...]:
        """The rules ``progress`` applies: every rule of the run for its first Progress, else ``stop`` alone."""
        if self.progress is None and not self.spoiled and stop == self.rules[0]:
            self.progress = progress
            return self.rules
        self.spoiled = True
        return (stop,)


_SHARED_RUN: ContextVar[SharedRun | dict[int, SharedRun] | None] = ContextVar("calbench_shared_run", default=None)
"""The run the Progress made now joins: one :class:`SharedRun` for any problem, or one per problem of a stack
(keyed by the identity of the problem's counters, which :meth:`Problem.restricted` shares)."""


@contextmanager
def sharing(rules: tuple[StopRule, ...]) -> Iterator[SharedRun]:
    """A :class:`SharedRun` of ``rules`` for the Progress made inside the block (in this thread or task)."""
    shared = SharedRun(rules)
    token = _SHARED_RUN.set(shared)
    try:
        yield shared
    finally:
        _SHARED_RUN.reset(token)


@contextmanager
def sharing_each(problems: tuple[Problem, ...], rules: tuple[StopRule, ...]) -> Iterator[list[SharedRun]]:
    """A :class:`SharedRun` of ``rules`` for each of ``problems`` (a stack): the first Progress made inside the block
    on problem ``k`` joins the ``k``-th."""
    runs = [SharedRun(rules) for _ in problems]
    token = _SHARED_RUN.set({id(problem.counts): run for problem, run in zip(problems, runs)})
    try:
        yield runs
    finally:
        _SHARED_RUN.reset(token)


class Progress:
    """Records a method's best-so-far parameters per iteration and applies the stop rule.

    A method calls :meth:`record` once per iteration with its best ``x: (p,)`` and loss;
    it returns True when the method must stop. A population method also passes the
    ``criterion`` the stop rule applies to (see :class:`StopRule`), after giving its
    start value to :meth:`start_criterion`. A method whose best rests for several
    iterations by design may measure the fall over a longer window (``patience``; the
    larger of it and the stop rule's applies). :meth:`result` builds the ``Result``
    (evaluation counts since this object was made, so stages sharing a problem count apart).

    Inside a :class:`SharedRun` (an :data:`ANYTIME` method run for several rules at once) it applies each of the
    run's ``rules`` and returns True only once all have stopped the method; ``results`` holds each rule's
    ``Result`` (index of ``rules``), kept as it stood when that rule stopped the method, or built by
    :meth:`result` for the rules that end the run. :meth:`result` returns the one of ``rules[0]``, the rule the
    method was given; alone, that is the only rule.

    ``annotate``: what a method may set to complete each ``Result`` as it is built from the method's state of that
    moment (LM's note of the stationarity of its point: a function that reads the method's current Jacobian and
    residuals), so that a rule's result stopped early carries the note of its own point.
    """

    def __init__(self, problem: Problem, stop: StopRule, x0: Tensor, loss0: float | None = None,
                 patience: int | None = None) -> None:
        self.problem, self.stop = problem, stop
        self._own_patience = patience  # the method's own window, if it declares one (StopRule.reason)
        context = _SHARED_RUN.get()
        self._shared = context.get(id(problem.counts)) if isinstance(context, dict) else context
        self.rules = (stop,) if self._shared is None else self._shared.join(self, stop)
        self._running = list(range(len(self.rules)))  # the rules that have not stopped the method yet
        self._ending: dict[int, tuple[str, str]] = {}  # the rules that stopped it at its last record: status, message
        self.results: dict[int, Result] = {}
        self._start_counts = replace(problem.counts)
        self.started = clock()  # the clock of ``times``
        if loss0 is None:
            loss0 = float(problem.loss(x0[None])[0])
        self.xs: list[Tensor] = [x0.detach().clone()]
        self.losses: list[float] = [float(loss0)]
        self.criteria: list[float] = [float(loss0)]
        self.costs: list[int] = [self._spent()]
        self.times: list[float] = [clock() - self.started]
        self.status: str | None = None
        self.message = ""
        self.annotate: Callable[[Result], Result] | None = None

    def start_criterion(self, value: float) -> None:
        """The stop criterion's value at the start (population methods; before the first record)."""
        self.criteria[0] = float(value)

    @property
    def iteration(self) -> int:
        return len(self.losses) - 1

    @property
    def best_x(self) -> Tensor:
        return self.xs[-1]

    @property
    def best_loss(self) -> float:
        return self.losses[-1]

    def record(self, x: Tensor, loss: float, criterion: float | None = None) -> bool:
        """Offers the iteration's best candidate; keeps the better of it and the previous best.
        The stop rule applies to ``criterion`` when given, else to the best loss."""
        loss = float(loss)
        if not math.isfinite(loss) or not _all_finite(x):
            self.finish(FAILED, f"non-finite objective or parameters at iteration {self.iteration + 1}")
            return True
        if loss < self.losses[-1]:
            self.xs.append(x.detach().clone())
            self.losses.append(loss)
        else:
            self.xs.append(self.xs[-1])
            self.losses.append(self.losses[-1])
        self.criteria.append(self.losses[-1] if criterion is None else float(criterion))
        self.costs.append(self._spent())
        self.times.append(clock() - self.started)
        stopping = {}
        for index in self._running:
            reason = self.rules[index].reason(self.criteria, self._own_patience, self.costs[-1])
            if reason is not None:
                stopping[index] = (reason, self._describe(reason, self.rules[index]))
        if not stopping:
            return False
        self._running = [index for index in self._running if index not in stopping]
        if self._running:  # these rules stop the method here while others run on: their results as they are now
            assert self._shared is not None
            for index, (status, message) in stopping.items():
                self.results[index] = self._result(status, message)
                self._shared.early[index] = (clock(), replace(self.problem.counts))
            return False
        self._ending = stopping
        self.finish(*next(iter(stopping.values())))
        return True

    def _spent(self) -> int:
        """Pose evaluations since this object was made (:attr:`EvaluationCounts.cost`)."""
        return self.problem.counts.cost - self._start_counts.cost

    def _describe(self, reason: str, stop: StopRule) -> str:
        if reason == CONVERGED:
            what = "objective" if self.criteria[1:] == self.losses[1:] else "stop criterion"
            if stop.rule == RELATIVE:
                return (f"{what} fell by less than {stop.rtol:g} of itself over {stop.window} iterations at "
                        f"iteration {self.iteration}")
            return (f"{what} fell by less than {stop.tol:g} mm² over {stop.paper_window(self._own_patience)} "
                    f"iteration(s) at iteration {self.iteration}")
        if stop.rule == BUDGET and self.iteration < stop.max_iter:
            return f"spent {self._spent():,} of its {stop.budget:,} pose evaluations at iteration {self.iteration}"
        return f"reached the budget of {stop.max_iter} iterations"

    def finish(self, status: str, message: str) -> None:
        if self.status is None:
            self.status, self.message = status, message

    def result(self) -> Result:
        """The result under the method's rule (``rules[0]``); also builds those of the other rules still open."""
        if self.status is None:
            self.finish(MAX_ITER, f"stopped after {self.iteration} iterations")
        assert self.status is not None
        for index in self._running:  # the method stopped itself (or failed) before these rules stopped it
            self.results[index] = self._result(self.status, self.message)
        for index, (status, message) in self._ending.items():
            self.results[index] = self._result(status, message)
        return self.results[0]

    def _result(self, status: str, message: str) -> Result:
        """The Result as it stands now, with ``status`` and ``message``."""
        counts = self.problem.counts
        result = Result(
            x=self.best_x,
            trace=torch.stack(self.xs),
            loss_trace=torch.tensor(self.losses, dtype=torch.float64),
            iterations=self.iteration,
            residual_evals=counts.residuals - self._start_counts.residuals,
            jacobian_evals=counts.jacobians - self._start_counts.jacobians,
            status=status,
            message=message,
            stages=(self.iteration,),
            costs=tuple(self.costs),
            times=tuple(self.times),
        )
        return result if self.annotate is None else self.annotate(result)


def _all_finite(x: Tensor) -> bool:
    """Whether every entry of ``x`` is finite: a finite sum says so in one torch call (an infinity or a NaN makes
    the sum non-finite); only a non-finite sum, which an overflow can also give, asks ``isfinite`` (three calls)."""
    return math.isfinite(float(x.sum())) or bool(torch.isfinite(x).all())


@runtime_checkable
class Optimizer(Protocol):
    """A method is a frozen dataclass of hyper-parameters with this one method.

    Class attributes set by :func:`optimizers.registry.register`: ``name``; optional
    ``paper_id`` (``"M1"``…) and ``capabilities`` (a frozenset of strings used by the
    conformance kit: ``"stochastic"`` when the generator is used, ``"exact"`` when the
    method converges to the exact optimum of a noise-free, well-conditioned problem).
    """

    def minimize(self, problem: Problem, x0: Tensor, stop: StopRule, generator: torch.Generator) -> Result: ...
