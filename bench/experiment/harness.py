"""The experiment of the paper: cases, the before row, every method on every case, raw records.

Protocol ("Experimental verifications"; DESIGN.md): a case is ``case_size`` (120) samples
drawn uniformly without replacement from the data set (seeded), the first 80 % (96)
train, the rest (24) validate. The anchor is pre-fitted on the training set with the
nominal model; that start is the ``before`` row. Each method runs on each case from
that start, with the same seeded generator per case for every method (common random
numbers, so paired tests compare methods, not seeds).

The unit of work is a *cell*: one method (or the ``before`` baseline) on one case under one
stop rule. Each cell is built from scratch (:func:`bench.experiment.cells.setup_case` per cell: fresh data, start and
bounds), run through :func:`optimizers.run.run_one` (isolation, time and memory limits, checked
result) and returned as a typed :class:`~bench.records.Cell`. An anytime method (its search does
not depend on the rule, :data:`~optimizers.progress.ANYTIME`) has its cells of every rule of a case
from one run and one setup (:func:`optimizers.run.run_rules`), the same records but for the wall
times; that saves the runs under the rules that stop it earlier. A two-stage method whose first
stage is anytime shares that stage's run the same way, and where that stage is another method of the
experiment (EKF for EKF-ICMA-ES, LM for LM-BAS, AMLM for AMLM→BIPSO: deterministic, the same settings) it takes
its first stages from that method's own run (:func:`_sharing_first_stages`). A :class:`CellSink` may
store each cell the moment it is finished (the run folder's checkpoints,
:mod:`bench.storage.run_folder`), and cells already stored are not computed again (``--resume``).
The records of a cell depend only on the data, the protocol, the case and the spec (and, for a two-stage method,
to rounding, on whether its first stage's method is in the experiment), never on which other cells ran, in which
process or in which order.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple
from typing import Protocol as TypingProtocol

import torch

from bench.data.datasets import Dataset
from bench.experiment.cells import (
    before_cell,
    first_stage_sharing_cells,
    method_cells,
    method_stack_cells,
    worker_died_cell,
)
from bench.experiment.processes import cell_context, run_pooled, worker_setup
from bench.experiment.protocol import Case, Protocol, make_cases, repeats_of
from bench.records import (
    BEFORE,
    Cell,
    CellKey,
)
from bench.storage.run_folder import CellStore
from optimizers import Optimizer, StopRule, make
from optimizers.run import CellLimits, runs_stacked, shares_first_stage, shares_runs
from optimizers.stack import STACK_PROBLEMS, even_pieces, stack_capacity


class CellSink(TypingProtocol):
    """Where finished cells go (the run folder's checkpoints); must pickle for worker processes, and a cell put
    in one process is done and got in every other."""

    def done(self, case: int, method: str, rule: str, repeat: int = 0) -> bool: ...

    def put(self, cell: Cell) -> None: ...

    def get(self, case: int, method: str, rule: str, repeat: int = 0) -> Cell: ...


def case_work(methods: list[str], protocol: Protocol, stops: tuple[StopRule, ...]) -> list[tuple[str, StopRule]]:
    """The cells of one case under ``stops``, in the order of the records: ``(method, rule)``, the ``before``
    cell first (only with the primary rule), then every method (as given) under each rule in turn."""
    work = [(BEFORE, protocol.stop)] if protocol.stop in stops else []
    return work + [(method, stop) for stop in stops for method in methods]


def case_runs(methods: list[str], protocol: Protocol,
              stops: tuple[StopRule, ...]) -> list[tuple[str, tuple[StopRule, ...]]]:
    """The runs that compute the cells of one case whose rule is one of ``stops`` (of the protocol's), in the
    order they are computed: ``(method, rules)``. As :func:`case_work`, except that a method whose rules one
    run may serve (:func:`optimizers.run.shares_runs`: anytime, or two-stage with an anytime first stage) runs
    once for all of the protocol's rules, under the primary one: with ``stops`` that hold it, else not at all.
    ``before`` keeps to the primary rule."""
    shared = {method for method in methods if len(protocol.stops) > 1 and _shares_runs(method)}
    runs: list[tuple[str, tuple[StopRule, ...]]] = []
    for method, stop in case_work(methods, protocol, stops):
        if method not in shared:
            runs.append((method, (stop,)))
        elif stop == protocol.stop:
            runs.append((method, protocol.stops))
    return runs


def _shares_runs(spec: str) -> bool:
    """:func:`optimizers.run.shares_runs` of the method of ``spec`` (False for a spec that does not build: its
    cells fail)."""
    try:
        return shares_runs(make(spec))
    except (ValueError, KeyError, TypeError):
        return False


Instance = tuple[int, int]
"""One run's case index and the repeat of its seed (``--repeats``; 0 for every deterministic method)."""


class ExperimentRun(NamedTuple):
    """One run of :func:`experiment_runs`: ``method`` under ``rules`` on ``instances`` and, where it is the first
    stage of two-stage methods of the experiment, those (``cascades``: each spec and its instances, the same cases
    with the repeats of its seeds), whose first stages the same run gives (:func:`_sharing_first_stages`)."""

    instances: tuple[Instance, ...]
    method: str
    rules: tuple[StopRule, ...]
    cascades: tuple[tuple[str, tuple[Instance, ...]], ...] = ()


def parameter_bound(robot) -> int:
    """An upper bound of the free parameters of a case's problem on ``robot`` (a DH table or a chain): six per
    joint, a base and a tool frame and the port; what :func:`optimizers.stack.stack_capacity` sizes stacks by."""
    return 6 * robot.n_joints + 15


def experiment_runs(cases: list[Case], methods: list[str], protocol: Protocol, stops: tuple[StopRule, ...],
                    capacity: int = STACK_PROBLEMS) -> list[ExperimentRun]:
    """The runs that compute the cells of ``cases`` whose rule is one of ``stops``, in the order they are computed.
    Each case's runs are :func:`case_runs`'s, one per repeat of a stochastic
    method (:func:`repeats_of`), except that a method that runs on a stack of problems
    (:func:`optimizers.run.runs_stacked`) has one run for all the cases and repeats, where its first one stood,
    split evenly into stacks of at most ``capacity`` instances (:func:`optimizers.stack.stack_capacity`), and that a
    two-stage method whose first stage is another method of the experiment runs with it
    (:func:`_sharing_first_stages`)."""
    runs: list[tuple[tuple[Instance, ...], str, tuple[StopRule, ...]]] = []
    stacked: dict[tuple[str, tuple[StopRule, ...]], int] = {}  # (method, rules) → its run's place in runs
    repeats = {method: repeats_of(method, protocol) for method in methods}
    for case in cases:
        for method, rules in case_runs(methods, protocol, stops):
            instances = tuple((case.index, repeat) for repeat in range(repeats.get(method, 1)))
            if method == BEFORE or not spec_runs_stacked(method):
                runs += [((instance,), method, rules) for instance in instances]
            elif (method, rules) in stacked:
                at = stacked[method, rules]
                runs[at] = ((*runs[at][0], *instances), method, rules)
            else:
                stacked[method, rules] = len(runs)
                runs.append((instances, method, rules))
    shared = _sharing_first_stages([ExperimentRun(*run) for run in runs], capacity)
    return [piece for run in shared for piece in _split(run, capacity)]


def _split(run: ExperimentRun, capacity: int) -> list[ExperimentRun]:
    """A stacked run of :func:`experiment_runs` in even pieces of at most ``capacity`` instances (one with its
    cascades fits in one)."""
    return [run._replace(instances=run.instances[piece]) for piece in even_pieces(len(run.instances), capacity)]


def _sharing_first_stages(runs: list[ExperimentRun], capacity: int) -> list[ExperimentRun]:
    """``runs`` with each two-stage method's run joined to the run of the method that is its first stage
    (:func:`optimizers.run.shares_first_stage`: an anytime, deterministic, stacked method of the same settings, EKF
    for EKF-ICMA-ES) where both are stacks of the same cases under the same rules within ``capacity``: that
    method's one run then also stops each problem under every rule's share of the first stage, and the two-stage
    method's second stages start from there (:func:`bench.experiment.cells.first_stage_sharing_cells`), instead of
    running the same filter again. The method's records are those of its run alone; the two-stage method's, those
    of its own first stage but for rounding (its problems stay in the stack until the method's rules stop them), so
    the joining is fixed by the experiment (its methods and cases), never by the jobs or the order."""
    built = [_built(run.method) for run in runs]
    joined: list[ExperimentRun | None] = list(runs)
    for at, (run, cascade) in enumerate(zip(runs, built)):
        cases = {case for case, _ in run.instances}
        for host, (first_run, first) in enumerate(zip(runs, built)):
            current = joined[host]
            if (current is not None and first is not None and cascade is not None and host != at
                    and 1 < len(first_run.instances) <= capacity and len(run.instances) <= capacity
                    and first_run.rules == run.rules and {case for case, _ in first_run.instances} == cases
                    and shares_first_stage(first, cascade)):
                joined[host] = current._replace(cascades=(*current.cascades, (run.method, run.instances)))
                joined[at] = None
                break
    return [run for run in joined if run is not None]


def _built(spec: str) -> Optimizer | None:
    """The optimizer of ``spec``, ``None`` for ``before`` and a spec that does not build (its cells fail)."""
    try:
        return None if spec == BEFORE else make(spec)
    except (ValueError, KeyError, TypeError):
        return None


def spec_runs_stacked(spec: str) -> bool:
    """:func:`optimizers.run.runs_stacked` of the method of ``spec`` (False for a spec that does not build)."""
    try:
        return runs_stacked(make(spec))
    except (ValueError, KeyError, TypeError):
        return False


def case_cells(dataset: Dataset, case: Case, methods: list[str], protocol: Protocol, limits: CellLimits,
               sink: CellSink | None = None, on_step: Callable[[str, int], None] | None = None,
               stops: tuple[StopRule, ...] | None = None) -> list[Cell]:
    """The ``before`` cell and every method's cell under every stop rule (and repeat) of one case that ``sink``
    does not hold yet (each handed to ``sink`` as soon as its run is finished), in :func:`case_work`'s order.
    ``stops``: only the runs of these rules (default: every rule of the protocol; :func:`case_runs`: an
    anytime method's cells of every rule come with the primary rule's), and the ``before`` cell only with the
    primary rule."""
    runs = experiment_runs([case], methods, protocol, protocol.stops if stops is None else stops)
    cells = [cell for run in runs
             for cell in cells_of_run(dataset, {case.index: case}, run, protocol, limits, sink, on_step)]
    return in_record_order(cells, methods, protocol)


def cells_of_run(dataset: Dataset, cases: Mapping[int, Case] | Sequence[Case], run: ExperimentRun | _CaseTask,
                 protocol: Protocol, limits: CellLimits, sink: CellSink | None = None,
                 on_step: Callable[[str, int], None] | None = None) -> list[Cell]:
    """:func:`run_cells` of one run of :func:`experiment_runs` (or its task), its instances and its cascades' read as
    the ``cases`` of their indices."""
    def of(instances: tuple[Instance, ...]) -> list[tuple[Case, int]]:
        return [(cases[case], repeat) for case, repeat in instances]

    return run_cells(dataset, of(run.instances), run.method, run.rules, protocol, limits, sink, on_step,
                     [(spec, of(own)) for spec, own in run.cascades])


def run_cells(dataset: Dataset, instances: list[tuple[Case, int]], method: str, rules: tuple[StopRule, ...],
              protocol: Protocol, limits: CellLimits, sink: CellSink | None = None,
              on_step: Callable[[str, int], None] | None = None,
              cascades: list[tuple[str, list[tuple[Case, int]]]] | None = None) -> list[Cell]:
    """The cells of one run of :func:`experiment_runs` (``method`` or ``before`` under ``rules`` on each case and
    repeat of ``instances``, and the ``cascades`` whose first stage it is: each spec with its instances) that
    ``sink`` does not hold yet, each handed to ``sink`` once the run is done. An
    instance whose cells ``sink`` holds under every rule is left out of the run (of the stack, for a stacked
    method); a run with cascades runs whole while any of its cells is missing (a resumed run computes what the
    uninterrupted one did)."""
    def missing(spec: str, case: Case, repeat: int) -> tuple[StopRule, ...]:
        return tuple(stop for stop in rules
                     if sink is None or not sink.done(case.index, spec.strip(), stop.rule, repeat))

    if cascades:
        missing_cells = {(spec.strip(), case.index, stop.rule, repeat) for spec, own in [(method, instances), *cascades]
                         for case, repeat in own for stop in missing(spec, case, repeat)}
        if not missing_cells:
            return []
        cells = [cell for cell in first_stage_sharing_cells(dataset, instances, method, cascades, protocol, limits,
                                                            rules)
                 if (cell.record.method, cell.record.case, cell.record.stop_rule, cell.record.repeat) in missing_cells]
        return _handed(cells, sink, on_step)
    todo = [(case, repeat) for case, repeat in instances if missing(method, case, repeat)]
    if not todo:
        return []
    if method == BEFORE:
        cells = [before_cell(dataset, case, protocol) for case, _ in todo]
    elif len(todo) > 1 or spec_runs_stacked(method):
        wanted = {(case.index, stop.rule, repeat) for case, repeat in todo for stop in missing(method, case, repeat)}
        every = set().union(*(missing(method, case, repeat) for case, repeat in todo))
        cells = [cell for cell in method_stack_cells(dataset, todo, method, protocol, limits,
                                                     tuple(stop for stop in rules if stop in every))
                 if (cell.record.case, cell.record.stop_rule, cell.record.repeat) in wanted]
    else:
        case, repeat = todo[0]
        cells = method_cells(dataset, case, method, protocol, limits, missing(method, case, repeat), repeat)
    return _handed(cells, sink, on_step)


def _handed(cells: list[Cell], sink: CellSink | None, on_step: Callable[[str, int], None] | None) -> list[Cell]:
    """``cells``, each handed to ``sink`` and counted by ``on_step`` (but ``before``'s)."""
    for cell in cells:
        if sink is not None:
            sink.put(cell)
        if on_step is not None and cell.record.method != BEFORE:
            on_step(cell.record.method, cell.record.case)
    return cells


def in_record_order(cells: list[Cell], methods: list[str], protocol: Protocol) -> list[Cell]:
    """``cells`` in the order of the records: case by case, in :func:`case_work`'s order within a case."""
    work = case_work(methods, protocol, protocol.stops)
    place = {(method.strip(), stop.rule): index for index, (method, stop) in enumerate(work)}
    return sorted(cells, key=lambda cell: (cell.record.case, place[cell.record.method, cell.record.stop_rule],
                                           cell.record.repeat))


def _worker_start(threads: int, parent: int) -> None:
    """Worker process set-up (:func:`bench.experiment.processes.worker_setup`: SIGINT to the parent, end with
    ``parent``) and
    the parent's torch threads."""

    worker_setup(parent)
    torch.set_num_threads(threads)


@dataclass(frozen=True)
class _CaseRun:
    """What every task of one :func:`run_experiment` shares: handed to each worker process once, as it starts
    (:func:`_case_worker_start`; a forked worker inherits it without a copy), not with every task. A task that
    carried the data set's tensors would have torch move them to shared memory and pass their file descriptors
    through a server thread of this process, per task."""

    dataset: Dataset
    cases: list[Case]
    methods: list[str]
    protocol: Protocol
    limits: CellLimits
    sink: CellSink

    def cells(self, task: _CaseTask) -> list[CellKey]:
        """``(case, method, rule, repeat)`` of a task's cells, in the order they are computed, keyed as the sink
        keys them."""
        return [(case, method.strip(), stop.rule, repeat) for method, own in [(task.method, task.instances),
                                                                               *task.cascades]
                for case, repeat in own for stop in task.rules]


_CASE_RUN: _CaseRun | None = None
"""In a case worker process: the run its tasks belong to (set by :func:`_case_worker_start`)."""


@dataclass(frozen=True, eq=False)  # eq=False: hashed by identity, so the parent can key its tasks
class _CaseTask:
    """What a worker process computes as one task: one run of :func:`experiment_runs` (its cases and repeats): the
    ``before`` cell of a case, a method on a case (and repeat) under one rule or under every rule one run serves,
    or a stacked method on all the cases and repeats."""

    instances: tuple[Instance, ...]
    method: str
    rules: tuple[StopRule, ...]
    cascades: tuple[tuple[str, tuple[Instance, ...]], ...] = ()


def _case_worker_start(threads: int, parent: int, run: _CaseRun) -> None:
    """:func:`_worker_start`, and ``run`` kept for the worker's tasks."""
    global _CASE_RUN
    _worker_start(threads, parent)
    _CASE_RUN = run


def _case_in_worker(task: _CaseTask) -> list[Cell]:
    run = _CASE_RUN
    assert run is not None, "a case task outside a case worker"
    return cells_of_run(run.dataset, run.cases, task, run.protocol, run.limits, run.sink)


def run_experiment(dataset: Dataset, methods: list[str], protocol: Protocol,
                   on_step: Callable[[str, int], None] | None = None, jobs: int = 1,
                   limits: CellLimits = CellLimits(), sink: CellSink | None = None,
                   on_started: Callable[[], None] | None = None) -> list[Cell]:
    """Every method on every case; returns the cells computed now (case by case, ``before`` first,
    then the methods in order), each also handed to ``sink``. ``on_step(method, case)`` is called
    after each method's cell computed now (progress bars; with ``jobs > 1`` when its case and stop rule are done).
    ``on_started()`` is called once the cells have started: before the first with one job, with ``jobs > 1`` once
    the worker processes run (so that a thread it starts does not keep them from being forked).

    The runs are :func:`experiment_runs`': one per method and case, or one per stacked method for all the cases.
    ``jobs > 1`` runs each as one task in that many worker
    processes (each with this process's torch thread count; :func:`bench.experiment.processes.run_pooled`); the
    records are
    the same as with one job, except for the wall times. Workers ignore SIGINT (the parent stops them) and die
    with the parent. Plug-ins registered at run time (not through an entry point or an importable module) are not
    seen by the workers.

    A worker that dies (a segfault, ``os._exit``, the out-of-memory killer) loses no finished cell: its cells are
    in ``sink`` as soon as each is done. A task that kills its worker even when run alone is blamed on its first
    cell not in ``sink``: that cell is recorded as failed (:data:`WORKER_DIED`) and the rest of the task runs
    again, until the task completes. Without a ``sink`` the cells go to a scratch one (a temporary folder) for
    that. With one job a cell that ends the process ends the run.
    """
    cases = make_cases(len(dataset), protocol, dataset.groups)
    runs = experiment_runs(cases, methods, protocol, protocol.stops,
                           stack_capacity(protocol.n_train, parameter_bound(dataset.robot)))
    if jobs <= 1:
        if on_started is not None:
            on_started()
        return in_record_order([cell for run in runs
                                for cell in cells_of_run(dataset, cases, run, protocol, limits, sink, on_step)],
                               methods, protocol)
    if sink is None:

        with tempfile.TemporaryDirectory(prefix="calbench-cells-") as scratch:
            return run_experiment(dataset, methods, protocol, on_step, jobs, limits, CellStore(Path(scratch)),
                                  on_started)
    run = _CaseRun(dataset, cases, methods, protocol, limits, sink)
    return in_record_order(_pooled_cells(run, runs, jobs, on_step, on_started), methods, protocol)


def _pooled_cells(run: _CaseRun, runs: list[ExperimentRun], jobs: int,
                  on_step: Callable[[str, int], None] | None, on_started: Callable[[], None] | None) -> list[Cell]:
    """The cells of ``runs`` on ``jobs`` worker processes (:func:`run_experiment`), in the tasks' order."""

    sink = run.sink
    # one task per run (a method on a case, under one rule or under all that one run serves; a stacked method on
    # all the cases, first): small tasks, handed out case by case, so that the last ones are short and the workers
    # end together
    tasks = [_CaseTask(*experiment_run) for experiment_run in runs]
    tasks.sort(key=lambda task: len(task.instances) == 1)  # the stacks first: the longest tasks
    to_compute = {task: [cell for cell in run.cells(task) if not sink.done(*cell)] for task in tasks}
    computed: dict[_CaseTask, list[Cell]] = {}

    def done(task: _CaseTask, cells: list[Cell]) -> None:
        if len(cells) < len(to_compute[task]):  # run again after a worker died: the cells it finished are in sink
            cells = [sink.get(*cell) for cell in to_compute[task]]
        computed[task] = cells
        if on_step is not None:
            for case, method, _, _ in to_compute[task]:
                if method != BEFORE:
                    on_step(method, case)

    def crashed(task: _CaseTask) -> bool:
        culprit = next((cell for cell in to_compute[task] if not sink.done(*cell)), None)
        if culprit is None:  # the worker died after it had stored the task's last cell
            done(task, [])
            return False
        sink.put(worker_died_cell(*culprit))
        return True

    run_pooled(_case_in_worker, tasks, jobs, cell_context, done, crashed, initializer=_case_worker_start,
               initargs=(torch.get_num_threads(), os.getpid(), run), on_started=on_started)
    return [cell for task in tasks for cell in computed[task]]
