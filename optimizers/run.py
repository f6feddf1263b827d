"""Running one method on one problem: isolated, limited, and its result checked.

:func:`run_one` is the one place where a method is called (:func:`run_rules`, one call for
several stop rules, goes through the same steps). The harness (every cell of a run),
``calbench peers`` (our side), ``calbench calibrate`` and the conformance kit all go
through it, so a plug-in is treated the same everywhere:

- **Isolation.** The method gets :meth:`Problem.fresh` (fresh copies of ``x0`` and
  the bounds, fresh counters) and a generator seeded for the cell; what it does to them
  cannot reach the next method. The caller hands a problem built for this cell (the
  harness rebuilds the case's data per cell), so the data are fresh too.
- **Limits** (:mod:`optimizers.limits`). A wall-clock ``timeout`` that the method cannot
  switch off (SIGALRM, and a watchdog thread behind it; a hang inside one C call that
  never returns is not interrupted), a ``memory_bytes`` guard (an allocation beyond it
  fails at once instead of the kernel's OOM killer ending the whole run), and every
  process the method started and left running is ended with the call.
- **Everything is recorded, nothing is fatal.** Any exception, ``SystemExit`` and a
  ``KeyboardInterrupt`` raised by the plug-in itself become a ``failed`` outcome with the
  reason. Only :class:`~optimizers.interrupt.RunInterrupted` (raised by the signal handler the CLI installs
  for a real SIGINT/SIGTERM) passes through, so a user can still stop a run.
- **Checked results.** A ``Result`` of the right shapes, finite, with a status from
  :data:`~optimizers.problem.STATUSES`, iterations within the budget, counts that agree
  with the problem's counters, and ``x`` inside the bounds (else ``out_of_bounds``, with
  the parameter and the bound named).
"""

from __future__ import annotations

import math
import traceback
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import torch

from optimizers.cascade import Cascade, batched, sub_stack
from optimizers.interrupt import RunInterrupted
from optimizers.limits import CellTimeout, ending_children, memory_limit, time_limit
from optimizers.problem import EvaluationCounts, Optimizer, Problem, Result, StopRule
from optimizers.progress import ANYTIME, clock, sharing, sharing_each
from optimizers.result_checks import check_result
from optimizers.stack import ProblemStack
from optimizers.status import FAILED, TIMEOUT, USABLE_STATUSES


@dataclass(frozen=True)
class CellLimits:
    """Per-cell limits. ``timeout``: seconds of wall time, ``None`` for none (default 600 s: the
    paper's methods take well under a second per case on a 2-core CPU). ``memory_bytes``: bytes
    a cell may allocate beyond what the process holds when it starts, ``None`` for no guard."""

    timeout: float | None = 600.0
    memory_bytes: int | None = None

    def __post_init__(self) -> None:
        if self.timeout is not None and not (math.isfinite(self.timeout) and self.timeout > 0):
            raise ValueError(f"the cell timeout (--timeout) must be a positive number of seconds, got "
                             f"{self.timeout}")
        if self.memory_bytes is not None and self.memory_bytes <= 0:
            raise ValueError(f"the cell memory limit (--memory-limit) must be positive, got {self.memory_bytes} "
                             f"bytes")


@dataclass(frozen=True)
class Outcome:
    """What one cell produced. ``result`` is the method's :class:`Result` when it returned one of
    the right shape (also for ``out_of_bounds``), else ``None``; ``counts`` the problem's counters
    after the run; ``seconds`` the CPU time of ``minimize`` (:func:`optimizers.progress.clock`)."""

    status: str
    message: str
    seconds: float
    counts: EvaluationCounts = field(default_factory=EvaluationCounts)
    result: Result | None = None

    def __post_init__(self) -> None:
        """Counters the method set below zero (they are the problem's, which a plug-in can reach) are no count at all:
        the outcome fails with zero counts, so its record passes the run folder's checks and the run completes."""
        tampered = {name: value for name, value in vars(self.counts).items() if value < 0}
        if tampered:
            listed = ", ".join(f"{name} {value}" for name, value in tampered.items())
            object.__setattr__(self, "status", FAILED)
            object.__setattr__(self, "message", f"the method set the problem's evaluation counters below zero "
                                                f"({listed}): its evaluations are unknown")
            object.__setattr__(self, "counts", EvaluationCounts())
            object.__setattr__(self, "result", None)

    @property
    def usable(self) -> bool:
        return self.status in USABLE_STATUSES and self.result is not None


def seeded_generator(seed: int, device: torch.device | str = "cpu") -> torch.Generator:
    """A generator on ``device`` (a problem's, ``problem.x0.device``: a method draws on the device of its data)
    seeded by ``seed``. The streams of a CPU and a CUDA generator differ, so a stochastic method's records on a GPU
    are other draws of the same distribution, not the CPU's records to rounding."""
    return torch.Generator(device=device).manual_seed(seed)


def run_one(optimizer: Optimizer, problem: Problem, stop: StopRule, seed: int,
            limits: CellLimits = CellLimits()) -> Outcome:
    """Runs ``optimizer`` on an isolated copy of ``problem`` from its ``x0`` with a generator
    seeded by ``seed``; never raises, except :class:`~optimizers.interrupt.RunInterrupted`."""
    isolated = problem.fresh()
    start = clock()
    ended, result = _minimize(optimizer, isolated, isolated.x0, stop, seeded_generator(seed, problem.x0.device), limits,
                              start)
    if ended is not None:
        return ended
    return _checked(result, problem, stop, clock() - start, isolated.counts)


def run_rules(optimizer: Optimizer, problem: Problem, stops: tuple[StopRule, ...], seed: int,
              limits: CellLimits = CellLimits()) -> list[Outcome]:
    """:func:`run_one` under each of ``stops``: one run serves them all when the method is
    :data:`~optimizers.progress.ANYTIME` (:func:`one_run_for_rules`), one run of the first stage when it is a
    two-stage method whose first stage is (:func:`one_first_stage_for_rules`), else a run per rule."""
    shared = None
    if len(stops) > 1:
        shared = (one_run_for_rules(optimizer, problem, stops, seed, limits)
                  or one_first_stage_for_rules(optimizer, problem, stops, seed, limits))
    return shared if shared is not None else [run_one(optimizer, problem, stop, seed, limits) for stop in stops]


def runs_stacked(optimizer: Optimizer) -> bool:
    """Whether :func:`run_stack` runs ``optimizer`` on a stack of problems at once: it is
    :func:`~optimizers.cascade.batched` (it declares :data:`~optimizers.stack.BATCHED`, with a ``minimize_stack``), or
    it is a two-stage method either of whose stages is (the stack then runs that stage, or both, and the other stage
    problem by problem: :func:`run_stack`)."""
    if isinstance(optimizer, Cascade):
        return batched(optimizer.first) or batched(optimizer.second)
    return batched(optimizer)


def run_stack(optimizer: Optimizer, problems: list[Problem], stops: tuple[StopRule, ...], seeds: list[int],
              limits: CellLimits = CellLimits(), model=None,
              first_stages: FirstStages | None = None) -> list[list[Outcome]]:
    """The outcomes ``[k][rule]`` of ``optimizer`` on each of ``problems`` under each of ``stops``: what
    :func:`run_rules` gives each problem alone, from one ``minimize_stack`` call on their stack where
    :func:`runs_stacked` (``model``: their stacked measurement model, :meth:`ProblemStack.of`). Every problem has
    its own copy (:meth:`Problem.fresh`), its own generator seeded by its seed and, for several rules, its own
    :class:`~optimizers.progress.SharedRun`. A two-stage method runs each stage on the stack where that stage is
    batched, else problem by problem: its first stage once for every rule's share of the budget where it is
    anytime and deterministic (as :func:`one_first_stage_for_rules` does for one problem), else once per rule; then,
    rule by rule, the second stages of all the problems from where their share stopped, each with its generator as
    its first stage left it (:func:`_stacked_cascade`).

    The seconds of a stacked run are the stack's CPU time (:func:`optimizers.progress.clock`) up to the moment a
    rule stopped the problem, divided by the number of problems (each problem's share of a run they made together);
    a second stage adds its own, or its share of its own stack's.
    ``limits.timeout`` applies to the stack times its size (to a stack of second stages, the time its problems have
    left, together). Where a stack call raises, runs out of time or returns something other than one result per
    problem, or a problem's run could not serve its rules (another Progress, none, a result other than its
    Progress's, a first stage shared by several rules that drew from the generator), the problems concerned run
    alone through :func:`run_rules` (a second stage: its problems' second stages alone, from the same hand-over), so
    that one failing problem is recorded as failed and the others are not.

    ``first_stages``: a two-stage method's first stages already run (:func:`run_stack_and_first_stages`, the run of
    the method that is its first stage), used where they hold every problem under every rule's share."""
    alone = [lambda problem=problem, seed=seed: run_rules(optimizer, problem, stops, seed, limits)
             for problem, seed in zip(problems, seeds)]
    if not runs_stacked(optimizer) or len(problems) == 1:  # a stack of one is its problem alone
        return [run() for run in alone]
    generators = [seeded_generator(seed, problem.x0.device) for problem, seed in zip(problems, seeds)]
    if isinstance(optimizer, Cascade):
        return _stacked_cascade(optimizer, problems, stops, generators, limits, model, alone, first_stages)
    return _plain_stack(optimizer, problems, stops, seeds, generators, limits, model, stops)[0]


def _plain_stack(optimizer: Optimizer, problems: list[Problem], stops: tuple[StopRule, ...], seeds: list[int],
                 generators: list[torch.Generator], limits: CellLimits, model,
                 rules: tuple[StopRule, ...]) -> tuple[list[list[Outcome]], list[list[_Stopped] | None]]:
    """One run of a one-stage ``optimizer`` on the stack of ``problems`` under ``rules`` (``stops`` first): the
    outcomes ``[k][rule]`` under ``stops`` (a problem the stack could not serve: alone, :func:`run_rules`) and where
    each rule left each problem (:func:`_stacked_run`)."""
    stack = ProblemStack.of([problem.fresh() for problem in problems], model)
    stopped = _stacked_run(optimizer, stack, stack.x0, rules, generators, _stack_limits(limits, [0.0] * len(problems)))
    outcomes = [run_rules(optimizer, problem, stops, seed, limits) if own is None else
                [_checked(rule.result, problem, stop, rule.seconds, rule.counts) for stop, rule in zip(stops, own)]
                for problem, seed, own in zip(problems, seeds, stopped)]
    return outcomes, stopped


def shares_first_stage(optimizer: Optimizer, cascade: Optimizer) -> bool:
    """Whether a run of ``optimizer`` can give ``cascade`` its first stages (:func:`run_stack_and_first_stages`):
    ``cascade`` is a two-stage method whose first stage is ``optimizer`` (the same class and settings), which is
    anytime, deterministic and runs on a stack, so that one run serves its own rules and the stage's shares of them."""
    capabilities: frozenset[str] = getattr(optimizer, "capabilities", frozenset())
    return (isinstance(cascade, Cascade) and type(cascade.first) is type(optimizer) and cascade.first == optimizer
            and ANYTIME in capabilities and "stochastic" not in capabilities and batched(optimizer))


def run_stack_and_first_stages(optimizer: Optimizer, problems: list[Problem], stops: tuple[StopRule, ...],
                               seeds: list[int], first_rules: tuple[StopRule, ...], limits: CellLimits = CellLimits(),
                               model=None) -> tuple[list[list[Outcome]], FirstStages | None]:
    """:func:`run_stack` of ``optimizer`` (one that :func:`shares_first_stage`) under ``stops``, whose one run on the
    stack also stops each problem under each of ``first_rules`` (the shares of ``stops`` of the two-stage methods
    whose first stage it is): the outcomes ``[k][rule]`` and those first stages, for :func:`run_stack` of the
    two-stage methods on the same problem objects (the repeats of a case included: the stage ignores the
    generator). The run is the one of ``optimizer`` alone (an anytime method's search does not depend on its rules),
    so the outcomes are :func:`run_stack`'s; a first stage is the share the two-stage method would run itself, but
    for the rounding of a stack whose problems stop later (they run on to ``stops``). No first stages (``None``) for
    a stack of one, which runs alone, or where the stack could not serve every problem."""
    if len(problems) == 1:
        return run_stack(optimizer, problems, stops, seeds, limits, model), None
    rules = tuple(dict.fromkeys(stops + first_rules))  # stops first, each rule once
    generators = [seeded_generator(seed, problem.x0.device) for problem, seed in zip(problems, seeds)]
    outcomes, stopped = _plain_stack(optimizer, problems, stops, seeds, generators, limits, model, rules)
    if any(own is None for own in stopped):
        return outcomes, None
    return outcomes, FirstStages(tuple(problems), tuple(dict(zip(rules, own)) for own in stopped if own is not None))


@dataclass(frozen=True, eq=False)
class FirstStages:
    """Where one run of a method left each of ``problems`` under each of some rules (``stopped[k][rule]``): the
    first stages it gives the two-stage methods whose first stage it is (:func:`run_stack_and_first_stages`)."""

    problems: tuple[Problem, ...]
    stopped: tuple[dict[StopRule, _Stopped], ...]

    def handed(self, problems: list[Problem], rules: tuple[StopRule, ...],
               generators: list[torch.Generator]) -> list[list[tuple[_Stopped, torch.Generator]] | None] | None:
        """Per problem of ``problems`` (these objects, each any number of times), where each of ``rules`` left it,
        with a copy of its generator, as :func:`_first_stages` hands them over; ``None`` unless every problem and
        rule is held."""
        held = {id(problem): stopped for problem, stopped in zip(self.problems, self.stopped)}
        if any(id(problem) not in held or not all(rule in held[id(problem)] for rule in rules) for problem in problems):
            return None
        return [[(held[id(problem)][rule], _copied(generator)) for rule in rules]
                for problem, generator in zip(problems, generators)]


def _stacked_run(optimizer: Optimizer, stack: ProblemStack, x0: torch.Tensor, stops: tuple[StopRule, ...],
                 generators: list[torch.Generator], limits: CellLimits) -> list[list[_Stopped] | None]:
    """One ``minimize_stack`` call of ``optimizer`` on ``stack`` (copies of the problems: fresh ones, or ones holding
    the counters a first stage left) from ``x0: (K, p)`` for every rule of ``stops``, within ``limits`` (the
    stack's, :func:`_stack_limits`): per problem where each rule left it, its seconds its share of the stack's since
    the call (:func:`run_stack`); ``None`` for a problem whose run could not serve its rules, and for every problem
    where the call itself raised, ran out of time or returned no result per problem."""
    with sharing_each(stack.problems, stops) as shared:
        start = clock()
        ended, results = _minimize(_StackCall(optimizer, stack, generators), stack.problems[0], x0, stops[0],
                                   generators[0], limits, start)
    if ended is not None or not isinstance(results, list) or len(results) != stack.size:
        why = (f"{ended.status}: {ended.message}" if ended is not None
               else f"returned {type(results).__name__}, not one result per problem")
        warnings.warn(f"{getattr(optimizer, 'name', type(optimizer).__name__)} on a stack of {stack.size} "
                      f"problems {why}; each problem runs alone", StackFallback, stacklevel=2)
        return [None] * stack.size
    runs: list[list[_Stopped] | None] = []
    for problem, run, result in zip(stack.problems, shared, results):
        progress = run.progress
        if run.spoiled or progress is None or result is not progress.results.get(0):
            runs.append(None)
            continue
        runs.append([_Stopped(progress.results[index],
                              (progress.started + progress.results[index].times[-1] - start) / stack.size,
                              run.early[index][1] if index in run.early else problem.counts)
                     for index in range(len(stops))])
    return runs


def _stack_limits(limits: CellLimits, spent: list[float]) -> CellLimits:
    """``limits`` of one stack of problems that have used ``spent`` seconds each (a first stage's): its time limit is
    what they have left, together."""
    return replace(limits, timeout=None if limits.timeout is None else sum(limits.timeout - used for used in spent))


def _stacked_cascade(cascade: Cascade, problems: list[Problem], stops: tuple[StopRule, ...],
                     generators: list[torch.Generator], limits: CellLimits, model,
                     alone: list[Callable[..., list[Outcome]]],
                     first_stages: FirstStages | None = None) -> list[list[Outcome]]:
    """:func:`run_stack` of a two-stage method, ``generators`` seeded for each of ``problems``: where each rule's
    share of the first stage left each problem (:func:`_first_stages`; a problem it could not serve runs alone,
    ``alone[k]``), then rule by rule the second stages from there, on their stack where the second stage is batched
    (:func:`_second_stack`), else (and for a problem that stack could not serve) alone (:func:`_second_stage`)."""
    stage_rules = [cascade.stage_rules(stop) for stop in stops]
    first_rules = tuple(first for first, _ in stage_rules)
    given = None if first_stages is None else first_stages.handed(problems, first_rules, generators)
    handed = given or _first_stages(cascade.first, problems, first_rules, generators, limits, model)
    outcomes = [alone[k]() if own is None else [] for k, own in enumerate(handed)]
    for j, (stop, (_, second_rule)) in enumerate(zip(stops, stage_rules)):
        ready = {k: own[j] for k, own in enumerate(handed) if own is not None}
        stacked = _second_stack(cascade, problems, stop, second_rule, ready, limits, model) if batched(
            cascade.second) else {}
        for k, (first, generator) in ready.items():
            outcomes[k].append(stacked[k] if k in stacked else
                               _second_stage(cascade, problems[k], stop, second_rule, first, _copied(generator),
                                             limits))
    return outcomes


def _first_stages(first: Optimizer, problems: list[Problem], rules: tuple[StopRule, ...],
                  generators: list[torch.Generator],
                  limits: CellLimits, model) -> list[list[tuple[_Stopped, torch.Generator]] | None]:
    """Per problem of ``problems``, where each of ``rules`` (the first stage's shares) left the first stage ``first``,
    with the generator as that run left it; ``None`` for a problem whose runs could not serve its rules. One run
    serves every rule where ``first`` is anytime and deterministic (its generator must come out of it untouched),
    else one run per rule; each run on copies of ``generators`` (the seeded ones), on the stack of the problems where
    ``first`` is batched, else problem by problem.

    A deterministic ``first`` also runs once for the problems that are one object (the repeats of a case,
    ``--repeats``: one problem, each repeat its own generator): the first of them runs, and each of the others takes
    its hand-over with its own generator, untouched (``None`` where the run drew from its generator). The
    hand-over's seconds are those of that run, so each repeat's record counts the first stage it would have paid
    alone (:func:`_distinct_runs`)."""
    capabilities: frozenset[str] = getattr(first, "capabilities", frozenset())
    shared = ANYTIME in capabilities and "stochastic" not in capabilities
    owners = _distinct_runs(problems, "stochastic" not in capabilities)
    running = sorted(set(owners))  # the problems that run; owners[k]: the one whose run serves problem k
    groups = [tuple(range(len(rules)))] if shared else [(j,) for j in range(len(rules))]
    handed: list[list[tuple[_Stopped, torch.Generator]] | None] = [[] for _ in problems]
    for group in groups:
        own = [_copied(generator) for generator in generators]
        untouched = [generator.get_state() for generator in own]
        group_rules = tuple(rules[j] for j in group)
        if batched(first):
            stack = sub_stack(ProblemStack.of(problems, model), running, [problems[k].fresh() for k in running])
            ran = _stacked_run(first, stack, stack.x0, group_rules, [own[k] for k in running],
                               _stack_limits(limits, [0.0] * stack.size))
        else:
            ran = [None if handed[k] is None else _shared_run(first, problems[k].fresh(), group_rules, own[k], limits)
                   for k in running]
        runs = dict(zip(running, ran))
        for k, owner in enumerate(owners):
            run, hands = runs[owner], handed[k]
            drew = not torch.equal(own[owner].get_state(), untouched[owner])
            if run is None or (drew and (len(group) > 1 or owner != k)):
                handed[k] = None
            elif hands is not None:
                hands += [(stopped, own[k]) for stopped in run]
    return handed


def _distinct_runs(problems: list[Problem], deterministic: bool) -> list[int]:
    """Per problem, the index of the problem whose first-stage run serves it: the first problem that is the same
    object where the stage is ``deterministic`` (the repeats of a case share their problem, :func:`run_stack`), else
    its own."""
    first_of: dict[int, int] = {}
    return [first_of.setdefault(id(problem), k) if deterministic else k for k, problem in enumerate(problems)]


def _second_stack(cascade: Cascade, problems: list[Problem], stop: StopRule, second_rule: StopRule,
                  ready: dict[int, tuple[_Stopped, torch.Generator]], limits: CellLimits, model) -> dict[int, Outcome]:
    """The outcomes under ``stop`` (the second stage's share: ``second_rule``) of the problems ``k`` of ``ready``
    (where their first stage stopped and the generator it left) that it hands a point over, from one
    ``minimize_stack`` call of the second stage on the stack of those problems: each a copy holding the counters of
    its hand-over, with a copy of its generator, within the time they have left. None where fewer than two hand
    over, and none for a problem that stack could not serve (:func:`_stacked_run`)."""
    going: dict[int, tuple[Result, _Stopped, torch.Generator]] = {}
    for k, (first, generator) in ready.items():
        in_time = limits.timeout is None or first.seconds < limits.timeout
        if first.ended is None and first.result is not None and first.result.status != FAILED and in_time:
            going[k] = (first.result, first, generator)
    if len(going) < 2:
        return {}
    members = [replace(problems[k].fresh(), counts=replace(first.counts)) for k, (_, first, _) in going.items()]
    stack = sub_stack(ProblemStack.of(problems, model), list(going), members)
    runs = _stacked_run(cascade.second, stack, torch.stack([result.x for result, _, _ in going.values()]),
                        (second_rule,), [_copied(generator) for _, _, generator in going.values()],
                        _stack_limits(limits, [first.seconds for _, first, _ in going.values()]))
    return {k: _joined(cascade, result, run[0].result, problems[k], stop, first.seconds + run[0].seconds,
                       run[0].counts, limits)
            for (k, (result, first, _)), run in zip(going.items(), runs) if run is not None}


def _copied(generator: torch.Generator) -> torch.Generator:
    """A copy of ``generator`` on its device, in its state (each rule's second stage draws from its own)."""
    return torch.Generator(device=generator.device).set_state(generator.get_state())


class StackFallback(UserWarning):
    """A stacked run that raised, ran out of time or returned no result per problem: its problems run alone
    (:func:`run_stack`), which gives the same records at the cost of the loop."""


@dataclass(frozen=True)
class _StackCall:
    """``minimize_stack`` on a stack seen as one ``minimize`` call (for :func:`_minimize`'s limits and isolation):
    its arguments other than the stack's are ignored."""

    optimizer: Optimizer
    stack: ProblemStack
    generators: list[torch.Generator]

    def minimize(self, problem: Problem, x0: torch.Tensor, stop: StopRule, generator: torch.Generator) -> object:
        return self.optimizer.minimize_stack(self.stack, x0, stop, self.generators)  # type: ignore[attr-defined]


def shares_runs(optimizer: Optimizer) -> bool:
    """Whether :func:`run_rules` may serve several stop rules with one run of ``optimizer`` (an
    :data:`~optimizers.progress.ANYTIME` method, or a two-stage one whose first stage is; the run itself
    tells whether it could)."""
    method = optimizer.first if isinstance(optimizer, Cascade) else optimizer
    return ANYTIME in getattr(method, "capabilities", frozenset())


def one_run_for_rules(optimizer: Optimizer, problem: Problem, stops: tuple[StopRule, ...], seed: int,
                      limits: CellLimits = CellLimits()) -> list[Outcome] | None:
    """The outcome under each of ``stops`` from one run of an :data:`~optimizers.progress.ANYTIME` method, or
    ``None`` when the method is not one or the run could not serve every rule (a second
    :class:`~optimizers.progress.Progress`, none, or a result other than :meth:`Progress.result`; the caller
    then runs the rules one by one).

    The method is given ``stops[0]`` and runs until every rule has stopped it (:class:`SharedRun`). A rule
    that stopped it earlier has the outcome of that moment: its result then, the seconds from the start of
    ``minimize`` to it and the counters then, which is what a run under that rule alone records (its
    search is the same, the kit checks it), apart from the wall time. A run that raises or runs out of time
    keeps the outcomes of the rules that had stopped it; the others get the failure. ``limits`` apply to
    the whole run."""
    if ANYTIME not in getattr(optimizer, "capabilities", frozenset()):
        return None
    stopped = _shared_run(optimizer, problem.fresh(), stops, seeded_generator(seed, problem.x0.device), limits)
    if stopped is None:
        return None
    return [rule.ended if rule.ended is not None else _checked(rule.result, problem, stop, rule.seconds, rule.counts)
            for stop, rule in zip(stops, stopped)]


def one_first_stage_for_rules(optimizer: Optimizer, problem: Problem, stops: tuple[StopRule, ...], seed: int,
                              limits: CellLimits = CellLimits()) -> list[Outcome] | None:
    """The outcome under each of ``stops`` of a two-stage method (:class:`~optimizers.cascade.Cascade`) whose
    first stage is :data:`~optimizers.progress.ANYTIME` and draws nothing from the generator, or ``None`` when it
    is not such a method or that run could not serve every rule.

    The first stage runs once for each rule's share of the budget (:meth:`Cascade.stage_rules`,
    :func:`one_run_for_rules`'s way); each rule's second stage then starts where that rule's first stage stopped,
    on a copy of the problem whose counters are those of that moment, with a generator in the state the first
    stage left it in (the seeded one: a first stage that drew from it makes this ``None``). Its seconds are its
    first stage's plus its second stage's, each within what is left of ``limits.timeout``. So each rule gets the
    outcome of the two-stage method run under it alone, bar the wall times."""
    if not isinstance(optimizer, Cascade) or ANYTIME not in getattr(optimizer.first, "capabilities", frozenset()):
        return None
    stage_rules = [optimizer.stage_rules(stop) for stop in stops]
    generator = seeded_generator(seed, problem.x0.device)
    untouched = generator.get_state()
    stopped = _shared_run(optimizer.first, problem.fresh(), tuple(first for first, _ in stage_rules), generator,
                          limits)
    if stopped is None or not torch.equal(generator.get_state(), untouched):
        return None
    return _second_stages(optimizer, problem, stops, stage_rules, stopped, untouched, limits)


def _second_stages(optimizer: Cascade, problem: Problem, stops: tuple[StopRule, ...],
                   stage_rules: list[tuple[StopRule, StopRule]], stopped: list[_Stopped], untouched: torch.Tensor,
                   limits: CellLimits) -> list[Outcome]:
    """Each rule's outcome of a two-stage method whose first stage one run served (``stopped``, per rule): its
    second stage from where that rule's share of the first stopped (:func:`_second_stage`), with a generator in the
    state ``untouched``."""
    outcomes = []
    for stop, (_, second_rule), first in zip(stops, stage_rules, stopped):
        second_generator = torch.Generator(device=problem.x0.device).set_state(untouched)
        outcomes.append(_second_stage(optimizer, problem, stop, second_rule, first, second_generator, limits))
    return outcomes


def _second_stage(optimizer: Cascade, problem: Problem, stop: StopRule, second_rule: StopRule, first: _Stopped,
                  generator: torch.Generator, limits: CellLimits) -> Outcome:
    """The outcome under ``stop`` of a two-stage method whose first stage stopped at ``first`` (under its share of
    ``stop``): the first stage's failure, or its second stage alone from there under ``second_rule``, on a copy of
    ``problem`` holding the counters of that moment, with ``generator``, within what is left of
    ``limits.timeout``."""
    if first.ended is not None:
        return first.ended
    assert first.result is not None  # a rule's result, when the run did not end in a failure
    if first.result.status == FAILED:  # the cascade hands over no failed first stage
        return _checked(first.result, problem, stop, first.seconds, first.counts)
    isolated = replace(problem.fresh(), counts=replace(first.counts))
    start = clock() - first.seconds  # the clock of a run whose first stage just ended
    ended, second = _minimize(optimizer.second, isolated, first.result.x, second_rule, generator, limits, start)
    if ended is not None:
        return ended
    return _joined(optimizer, first.result, second, problem, stop, clock() - start, isolated.counts, limits)


def _joined(optimizer: Cascade, first: Result, second: object, problem: Problem, stop: StopRule, seconds: float,
            counts: EvaluationCounts, limits: CellLimits) -> Outcome:
    """The checked outcome under ``stop`` of the two-stage result of ``first`` and the second stage's ``second``."""
    try:
        joined: object = optimizer.join(first, second)  # type: ignore[arg-type]  # checked below
    except Exception as err:  # noqa: BLE001 - a second stage's malformed result, as the cascade would raise
        return Outcome(FAILED, _describe_failure(err, limits), seconds, counts)
    return _checked(joined, problem, stop, seconds, counts)


@dataclass(frozen=True)
class _Stopped:
    """Where one rule of a shared run left the method: its result then (``None`` after a raise or a timeout,
    whose outcome is ``ended``), the seconds from the start of ``minimize`` and the counters then."""

    result: Result | None
    seconds: float
    counts: EvaluationCounts
    ended: Outcome | None = None


def _shared_run(optimizer: Optimizer, isolated: Problem, stops: tuple[StopRule, ...], generator: torch.Generator,
                limits: CellLimits) -> list[_Stopped] | None:
    """One run of ``optimizer`` on ``isolated`` from its ``x0`` for every rule of ``stops``
    (:func:`one_run_for_rules`); ``None`` where it could not serve them all."""
    with sharing(stops) as shared:
        start = clock()
        ended, result = _minimize(optimizer, isolated, isolated.x0, stops[0], generator, limits, start)
        seconds = clock() - start
    progress = shared.progress
    if shared.spoiled or progress is None or (ended is None and result is not progress.results.get(0)):
        return None
    stopped = []
    for index in range(len(stops)):
        if index in shared.early:
            at, counts = shared.early[index]
            stopped.append(_Stopped(progress.results[index], at - start, counts))
        elif ended is not None:
            stopped.append(_Stopped(None, ended.seconds, ended.counts, ended))
        else:
            stopped.append(_Stopped(progress.results[index], seconds, isolated.counts))
    return stopped


def _minimize(optimizer: Optimizer | _StackCall, isolated: Problem, x0: torch.Tensor, stop: StopRule,
              generator: torch.Generator, limits: CellLimits,
              start: float) -> tuple[Outcome, None] | tuple[None, object]:
    """``minimize`` on ``isolated`` from ``x0`` within ``limits`` (the time limit counted from ``start``):
    ``(None, what it returned)``, or the outcome of a raise or a timeout (its seconds from ``start``) and
    ``None``."""
    timeout = None if limits.timeout is None else limits.timeout - (clock() - start)
    try:
        if timeout is not None and timeout <= 0:  # a second stage whose first used up the time
            raise CellTimeout
        with ending_children(), time_limit(timeout), memory_limit(limits.memory_bytes):
            return None, optimizer.minimize(isolated, x0, stop, generator)
    except RunInterrupted:
        raise
    except CellTimeout:
        return Outcome(TIMEOUT, f"stopped after the cell time limit of {limits.timeout:g} s (--timeout)",
                       clock() - start, isolated.counts), None
    except BaseException as err:  # noqa: BLE001 - a plug-in's SystemExit or KeyboardInterrupt is its failure
        return Outcome(FAILED, _describe_failure(err, limits), clock() - start, isolated.counts), None


def _checked(result: object, problem: Problem, stop: StopRule, seconds: float, counts: EvaluationCounts) -> Outcome:
    """The outcome of ``result`` under ``stop`` after :func:`check_result` (``problem``: the cell's own)."""
    status, message = check_result(result, problem, stop)
    if status == FAILED:
        return Outcome(FAILED, message, seconds, counts)
    assert isinstance(result, Result)
    return Outcome(status, message, seconds, counts, result)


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
