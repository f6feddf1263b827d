"""A method's run as the bench sees it: :class:`Progress` records each iteration and applies the stop rule, and
:class:`SharedRun` lets one run of an anytime method serve several rules (:func:`sharing`); :func:`clock` is the
clock of every recorded second."""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from contextvars import ContextVar
from dataclasses import replace

import torch

from optimizers.problem import EvaluationCounts, Problem, Result, Tensor
from optimizers.status import CONVERGED, FAILED, MAX_ITER
from optimizers.stop import RELATIVE, StopRule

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


_SHARED_RUN: ContextVar[SharedRun | dict[int, SharedRun] | None] = ContextVar("calbench_shared_run", default=None)
"""The run the Progress made now joins: one :class:`SharedRun` for any problem, or one per problem of a stack
(keyed by the identity of the problem's counters, which :meth:`Problem.restricted` shares)."""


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

    Args:
        problem: the problem the method minimises (its counters are what the result reports).
        stop: the stop rule the method was given.
        x0: the start ``(p,)``; ``loss0`` its loss when the method has it (else one evaluation here).
        patience: the method's own window of iterations without improvement, if it declares one.

    Returns (of :meth:`record`): True when the method must stop; :meth:`result` the ``Result``.

    >>> import torch
    >>> from optimizers import Problem, Progress, StopRule
    >>> problem = Problem(names=("a",), kinds=("length",), lower=torch.tensor([-5.0], dtype=torch.float64),
    ...                   upper=torch.tensor([5.0], dtype=torch.float64), x0=torch.tensor([4.0], dtype=torch.float64),
    ...                   residual_fn=lambda x: x)
    >>> progress = Progress(problem, StopRule(tol=1e-3, max_iter=60), problem.x0)
    >>> x = problem.x0
    >>> while True:  # a method that halves x at each iteration
    ...     x = x / 2
    ...     if progress.record(x, float(problem.loss(x[None])[0])):
    ...         break
    >>> result = progress.result()
    >>> result.status, result.iterations, len(result.loss_trace) == result.iterations + 1  # the fall < tol: stop
    ('converged', 8, True)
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
            reason = self.rules[index].reason(self.criteria, self._own_patience, self._spend(self.rules[index]))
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
        """Evaluations since this object was made, a Jacobian row counted as its ``p`` columns (the ``budget`` rule's
        unit, :meth:`StopRule.spend`: what the row costs a method without derivatives): the traces' ``cost``."""
        counts, start = self.problem.counts, self._start_counts
        return counts.poses - start.poses + self.problem.p * (counts.jacobian_rows - start.jacobian_rows)

    def _spend(self, stop: StopRule) -> float:
        """What the method has spent since this object was made, in the unit of ``stop``'s budget
        (:meth:`StopRule.spend`; the seconds are those of the last record)."""
        counts, start = self.problem.counts, self._start_counts
        return stop.spend(counts.poses - start.poses, counts.jacobian_rows - start.jacobian_rows, self.problem.p,
                          self.times[-1])

    def _describe(self, reason: str, stop: StopRule) -> str:
        if reason == CONVERGED:
            what = "objective" if self.criteria[1:] == self.losses[1:] else "stop criterion"
            if stop.rule == RELATIVE:
                return (f"{what} fell by less than {stop.rtol:g} of itself over {stop.window} iterations at "
                        f"iteration {self.iteration}")
            return (f"{what} fell by less than {stop.tol:g} mm² over {stop.paper_window(self._own_patience)} "
                    f"iteration(s) at iteration {self.iteration}")
        if stop.is_budget and self.iteration < stop.max_iter:
            return (f"spent {self._spend(stop):,.6g} of its {stop.budget:,.6g} {stop.unit} at iteration "
                    f"{self.iteration}")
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
            loss_trace=torch.tensor(self.losses, dtype=torch.float64, device=self.best_x.device),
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
