"""The experiment of the paper: cases, the before row, every method on every case, raw records.

Protocol ("Experimental verifications"; DESIGN.md): a case is ``case_size`` (120) samples
drawn uniformly without replacement from the data set (seeded), the first 80 % (96)
train, the rest (24) validate. The anchor is pre-fitted on the training set with the
nominal model; that start is the ``before`` row. Each method runs on each case from
that start, with the same seeded generator per case for every method (common random
numbers, so paired tests compare methods, not seeds).

The unit of work is a *cell*: one method (or the ``before`` baseline) on one case under one
stop rule. Each cell is built from scratch (:func:`setup_case` per cell: fresh data, start and
bounds), run through :func:`optimizers.run.run_one` (isolation, time and memory limits, checked
result) and returned as a typed :class:`~bench.records.Cell`. An anytime method (its search does
not depend on the rule, :data:`~optimizers.problem.ANYTIME`) has its cells of every rule of a case
from one run and one setup (:func:`optimizers.run.run_rules`), the same records but for the wall
times; that saves the runs under the rules that stop it earlier. A two-stage method whose first
stage is anytime shares that stage's run the same way. A :class:`CellSink` may
store each cell the moment it is finished (the run folder's checkpoints,
:mod:`bench.storage.run_folder`), and cells already stored are not computed again (``--resume``).
The records of a cell depend only on the data, the protocol, the case and the spec,
never on which other cells ran, in which process or in which order.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import os
import tempfile
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol as TypingProtocol

import torch

from bench.data.datasets import Dataset
from bench.experiment.case_models import Model, case_models
from bench.experiment.identify import identify_records
from bench.experiment.parameters import ParameterSelection, fixed_names
from bench.experiment.reference_optimum import reference_optimum
from bench.records import (
    BEFORE,
    REFERENCE,
    CaseRecord,
    Cell,
    CellKey,
    MethodRecord,
    ParamsRecord,
    ResidualRecord,
    TraceRecord,
    failed_record,
)
from kinematics import DHTable, PoseSet, positions
from kinematics.extensions import BASE_MODEL, parse_model
from kinematics.identifiability import model_identifiability
from kinematics.measurement import BASE_FRAME, StackedCableModel
from kinematics.truth import truth_reference
from optimizers import FAILED, EvaluationCounts, ParameterMask, Problem, Result, StopRule, make, spec_name
from optimizers.run import CellLimits, Outcome, run_one, run_rules, run_stack, runs_stacked, shares_runs
from optimizers.stack import STACK_PROBLEMS, even_pieces, stack_capacity


@dataclass(frozen=True)
class Protocol:
    """The experiment's settings (paper defaults)."""

    cases: int = 10
    case_size: int = 120
    train_fraction: float = 0.8
    seed: int = 0
    stop: StopRule = field(default_factory=StopRule)
    rankings: tuple[StopRule, ...] = ()  # further stop rules every method also runs under (rankings only)
    params: ParameterSelection = field(default_factory=ParameterSelection)  # which parameters are estimated
    model: str = BASE_MODEL  # the measurement model: "cable" or "cable+<extension>[+...]" (experiment.case_models)
    repeats: int = 1  # generator seeds per case for every stochastic method (--repeats); the others run once

    def __post_init__(self) -> None:
        parse_model(self.model)
        if self.repeats < 1:
            raise ValueError(f"--repeats must be at least 1, got {self.repeats}")
        kinds = [rule.rule for rule in self.stops]
        if len(set(kinds)) != len(kinds):
            raise ValueError(f"each stop rule may appear once, got {', '.join(kinds)}")

    @property
    def stops(self) -> tuple[StopRule, ...]:
        """The stop rules of the run: the primary one (Tables 5–7) first."""
        return (self.stop, *self.rankings)

    @property
    def n_train(self) -> int:
        return round(self.train_fraction * self.case_size)

    def check(self, rows: int, parameters: int | None = None) -> None:
        """Refuses a protocol that ``rows`` data rows cannot serve, or whose training share is
        too small to identify ``parameters`` free parameters (a case needs more training rows)."""
        if self.cases < 1:
            raise ValueError(f"--cases must be at least 1, got {self.cases}")
        if not math.isfinite(self.train_fraction) or not 0 < self.n_train < self.case_size:
            raise ValueError(f"a case of {self.case_size} samples with train fraction {self.train_fraction} "
                             f"leaves no training or no validation samples")
        if rows < self.case_size:
            raise ValueError(f"the data set has {rows} samples; a case needs {self.case_size} "
                             f"(set --case-size to at most {rows})")
        if parameters is not None and self.n_train <= parameters:
            raise ValueError(f"a case of {self.case_size} samples trains on {self.n_train} rows, too few for "
                             f"{parameters} free parameters (a case needs more training rows than parameters: "
                             f"--case-size at least {math.ceil((parameters + 1) / self.train_fraction)})")

    def describe(self) -> dict:
        """The protocol as plain data (the run manifest; a resumed run must match it)."""
        return {"cases": self.cases, "case_size": self.case_size, "train_fraction": self.train_fraction,
                "seed": self.seed, "stop": self.stop.describe(),
                "rankings": [rule.describe() for rule in self.rankings], "params": self.params.describe(),
                "model": self.model, **({"repeats": self.repeats} if self.repeats > 1 else {})}


@dataclass(frozen=True)
class Case:
    index: int
    train: torch.Tensor  # (n_train,) row indices
    validation: torch.Tensor  # (n_val,) row indices


def make_cases(rows: int, protocol: Protocol) -> list[Case]:
    """Ten (``protocol.cases``) seeded draws of ``case_size`` rows without replacement."""
    protocol.check(rows)
    generator = torch.Generator().manual_seed(protocol.seed)
    cases = []
    for k in range(protocol.cases):
        draw = torch.randperm(rows, generator=generator)[: protocol.case_size]
        cases.append(Case(k, draw[: protocol.n_train], draw[protocol.n_train :]))
    return cases


def case_seed(protocol: Protocol, case: Case, repeat: int = 0) -> int:
    """The seed of the generator of every method on ``case`` (common random numbers: the same for each method),
    for its ``repeat``-th run (``--repeats``). Repeat 0 is the seed of a run without repeats; the others are
    drawn from a hash of the protocol's seed, the case and the repeat, so that no two runs share a stream."""
    if repeat == 0:
        return protocol.seed * 1_000_003 + case.index
    digest = hashlib.sha256(f"calbench repeat {protocol.seed} {case.index} {repeat}".encode()).digest()
    return int.from_bytes(digest[:8], "little") >> 1  # below 2**63: any torch.Generator seed


def repeats_of(spec: str, protocol: Protocol) -> int:
    """How many runs of ``spec`` each case gets: ``protocol.repeats`` for a method that draws random numbers
    (the capability ``"stochastic"``), else 1 (a deterministic method gives the same run for every seed)."""
    if protocol.repeats == 1 or spec.strip() == BEFORE:
        return 1
    try:
        return protocol.repeats if "stochastic" in getattr(make(spec), "capabilities", ()) else 1
    except (ValueError, KeyError, TypeError):  # a spec that does not build: its one cell is recorded as failed
        return 1


@dataclass(frozen=True)
class CaseSetup:
    """What every method of one case shares. ``problem`` is over the free parameters of ``mask``
    (all of them unless ``--params``, ``--fix`` or ``--free`` say otherwise); :meth:`full` maps
    its points back to the whole vector, which the models and the records use."""

    case: Case
    problem: Problem
    train: Model
    validation: Model
    mask: ParameterMask

    def full(self, x: torch.Tensor) -> torch.Tensor:
        """``x: (..., k)`` of the problem → ``(..., p)`` of the models."""
        return self.mask.embed(x)

    @property
    def fixed(self) -> str:
        return fixed_names(self.train.layout.names, self.mask)


def setup_case(dataset: Dataset, case: Case, params: ParameterSelection = ParameterSelection(),
               model: str = BASE_MODEL) -> CaseSetup:
    """The case's training and validation models (``model``, :mod:`bench.experiment.case_models`) and its problem,
    built from the data afresh."""
    train, validation = case_models(dataset, case.train, case.validation, model)
    x0 = train.start()
    problem = Problem.from_model(train, x0)
    mask = ParameterMask.everything(x0) if params.is_all else params.mask(train, x0)
    return CaseSetup(case, problem if mask.is_full else problem.masked(mask), train, validation, mask)


def residual_metrics(r: torch.Tensor) -> dict:
    """Validation metrics of residuals ``r: (m,)`` mm (paper eq. 32; ``mae`` is its "STD")."""
    r = r.detach()
    return {
        "rmse": float(r.square().mean().sqrt()),
        "mae": float(r.abs().mean()),
        "std": float(r.std(correction=0)),
        "max": float(r.abs().max()),
    }


def truth_metrics(dataset: Dataset, setup: CaseSetup, x: torch.Tensor) -> dict:
    """Errors of ``x: (p,)`` against a known truth (synthetic data, or ``--truth``; ``{}`` otherwise):
    raw and gauge-free (:mod:`kinematics.truth`), and ``noise_free_rmse_mm``, the cable lengths (or, for a
    tracker, the tool positions) the identified model predicts at the validation poses against the true,
    noise-free ones."""
    if dataset.truth is None:
        return {}
    rows = setup.case.validation
    if dataset.lengths is not None:  # the model's lengths, extensions included
        predicted = setup.validation.residuals(x[None])[0] + dataset.lengths[rows]  # (m,)
    else:
        predicted = positions(PoseSet.from_angles(dataset.robot, dataset.q[rows]), x[None])[0].reshape(-1)  # (3m,)
    return {**truth_reference(dataset.robot, dataset.truth, dataset.q).metrics(x),
            "noise_free_rmse_mm": float((predicted - noise_free_readings(dataset, rows)).square().mean().sqrt())}


def noise_free_readings(dataset: Dataset, rows: torch.Tensor) -> torch.Tensor:
    """What the true robot reads at ``rows: (k,)`` without noise, flat as the residuals: ``(k,)`` cable lengths
    (the true port) or ``(3k,)`` tracker positions. Needs ``dataset.truth``."""
    truth = dataset.truth
    assert truth is not None
    robot = dataset.robot if truth.robot is None else truth.robot
    tool = positions(PoseSet.from_angles(robot, dataset.q[rows]), truth.x[None])[0]  # (k, 3)
    if dataset.lengths is None:
        return tool.reshape(-1)
    return (tool - truth.x[truth.layout.n_kinematic:]).norm(dim=1)


def _solution_cell(dataset: Dataset, setup: CaseSetup, method: str, paper_id: str, rule: str, x: torch.Tensor,
                   base: dict, traces: tuple[TraceRecord, ...] = (), cases: tuple[CaseRecord, ...] = (),
                   repeat: int = 0) -> Cell:
    """The cell of parameters ``x: (p,)`` (the whole vector): validation metrics, params and residuals."""
    index = setup.case.index
    r = setup.validation.residuals(x[None])[0]  # (m,)
    train_rmse = float(setup.train.residuals(x[None])[0].square().mean().sqrt())
    record = MethodRecord(method=method, paper_id=paper_id, case=index, stop_rule=rule, **base,
                          **residual_metrics(r), train_rmse=train_rmse, **truth_metrics(dataset, setup, x),
                          repeat=repeat)
    layout = setup.train.layout
    params = ParamsRecord(method, index, rule, setup.fixed, dict(zip(layout.names, layout.to_display(x).tolist())),
                          repeat)
    per_sample = len(r) // len(setup.case.validation)  # 3 for the position model: x, y, z of a sample in turn
    residuals = tuple(ResidualRecord(method, index, rule, int(s), float(v), repeat)
                      for s, v in zip(setup.case.validation.repeat_interleave(per_sample).tolist(), r.tolist()))
    return Cell(record, params, traces, residuals, cases)


def start_message(dataset: Dataset, setup: CaseSetup) -> str:
    """What the baseline of a case is: the nominal kinematics with the port (or the tracker frame) fitted."""
    robot = dataset.robot
    kinematics = "nominal DH" if isinstance(robot, DHTable) else f"nominal {robot.parameterisation} chain"
    if setup.train.layout.with_anchor:
        return f"{kinematics}, anchor fitted on the training set"
    fitted = "tracker frame fitted" if BASE_FRAME[0] in setup.train.layout.names else "nothing fitted"
    return f"{kinematics}, {fitted} on the training set"


def before_cell(dataset: Dataset, case: Case, protocol: Protocol) -> Cell:
    """The baseline of a case (nominal DH, anchor fitted on the training set) and its split,
    labelled with the primary stop rule."""
    setup = setup_case(dataset, case, protocol.params, protocol.model)
    split = tuple(CaseRecord(case.index, int(s), role, dataset.groups[int(s)] if dataset.groups else "")
                  for role, rows in (("train", case.train), ("validation", case.validation)) for s in rows.tolist())
    base = {"status": REFERENCE, "message": start_message(dataset, setup), "seconds": 0.0,
            "iterations": 0, "residual_evals": 0, "jacobian_evals": 0, "pose_evals": 0}
    start = setup.full(setup.problem.x0)  # (p,)
    cell = _solution_cell(dataset, setup, BEFORE, "", protocol.stop.rule, start, base, cases=split)
    identity = {k: v for k, v in dataset.describe().items() if k not in ("warnings", "path")}
    identity["content"] = dataset.content_sha256  # synthetic sets differ in more than describe() says (outliers)
    optimum, x_optimum = reference_optimum(setup, {**identity, "robot": dataset.robot}, case_seed(protocol, case))
    identify = (identify_records(case.index, "start", model_identifiability(setup.train, start))
                + identify_records(case.index, "optimum", model_identifiability(setup.train, setup.full(x_optimum),
                                                                                 with_residuals=True)))
    return dataclasses.replace(cell, optimum=optimum, identify=identify)


def method_cell(dataset: Dataset, case: Case, spec: str, protocol: Protocol,
                limits: CellLimits = CellLimits(), stop: StopRule | None = None) -> Cell:
    """One method on one case under ``stop`` (default: the protocol's primary rule), from a setup
    built for this cell alone; a failure is recorded, not raised.

    The record is labelled with the spec as given (stripped), so ``lm`` and ``lm:mu0=1`` stay apart;
    ``paper_id`` is set when the spec is a paper method with its default settings."""
    return method_cells(dataset, case, spec, protocol, limits, (protocol.stop if stop is None else stop,))[0]


def method_cells(dataset: Dataset, case: Case, spec: str, protocol: Protocol, limits: CellLimits,
                 stops: tuple[StopRule, ...], repeat: int = 0) -> list[Cell]:
    """The cells of one method on one case under each of ``stops``, labelled as :func:`method_cell` labels
    them. One run serves every rule when the method is anytime, one run of its first stage when it is a
    two-stage method whose first stage is (:func:`optimizers.run.run_rules`); its cells share that run's
    setup. Otherwise each cell is :func:`method_cell`'s, from a setup of its own."""
    method = spec.strip()
    try:
        optimizer = make(spec)  # the CLI checks specs before the run; a library caller may not
    except (ValueError, KeyError, TypeError) as err:
        return [Cell(failed_record(method, "", case.index, stop.rule, FAILED, f"bad method spec: {err}", 0.0,
                                   EvaluationCounts(), repeat)) for stop in stops]
    paper_id = _paper_id(method, optimizer)
    if len(stops) > 1 and shares_runs(optimizer):
        setup = setup_case(dataset, case, protocol.params, protocol.model)
        outcomes = run_rules(optimizer, setup.problem, stops, case_seed(protocol, case, repeat), limits)
        return [outcome_cell(dataset, setup, method, paper_id, stop.rule, outcome, repeat)
                for stop, outcome in zip(stops, outcomes)]
    cells = []
    for stop in stops:
        setup = setup_case(dataset, case, protocol.params, protocol.model)
        outcome = run_one(optimizer, setup.problem, stop, case_seed(protocol, case, repeat), limits)
        cells.append(outcome_cell(dataset, setup, method, paper_id, stop.rule, outcome, repeat))
    return cells


def method_stack_cells(dataset: Dataset, instances: list[tuple[Case, int]], spec: str, protocol: Protocol,
                       limits: CellLimits, stops: tuple[StopRule, ...]) -> list[Cell]:
    """The cells of one method under each of ``stops`` on each of ``instances`` (a case and the repeat of its seed,
    ``--repeats``), one after the other, labelled as :func:`method_cell` labels them. A method that runs on a stack
    of problems (:func:`optimizers.run.runs_stacked`) runs once on the stack of the instances
    (:func:`stack_member_cells`); any other is :func:`method_cells` instance by instance."""
    try:
        optimizer = make(spec)
    except (ValueError, KeyError, TypeError):
        optimizer = None
    if optimizer is None or not runs_stacked(optimizer):
        return [cell for case, repeat in instances
                for cell in method_cells(dataset, case, spec, protocol, limits, stops, repeat)]
    members = [StackMember(dataset, setup_case(dataset, case, protocol.params, protocol.model),
                           case_seed(protocol, case, repeat), repeat) for case, repeat in instances]
    return [cell for own in stack_member_cells(members, spec, stops, limits) for cell in own]


@dataclass(frozen=True, eq=False)
class StackMember:
    """One problem of a stack as the bench builds it: its data set, its case's setup, the seed of its generator
    (:func:`case_seed`) and the repeat it labels. The members of one stack may come from other data sets (the
    synthetic instances of a sweep's seeds) as long as their problems share a shape."""

    dataset: Dataset
    setup: CaseSetup
    seed: int
    repeat: int = 0


def stack_member_cells(members: list[StackMember], spec: str, stops: tuple[StopRule, ...],
                       limits: CellLimits) -> list[list[Cell]]:
    """The cells ``[k][rule]`` of the method of ``spec`` (one that :func:`optimizers.run.runs_stacked`) on each of
    ``members`` under each of ``stops``, labelled as :func:`method_cell` labels them: one
    :func:`optimizers.run.run_stack` per set of free parameters (``--params base`` may choose another set per case),
    with one kinematics call for all of its problems where their measurement models stack (:func:`stacked_model`)."""
    method = spec.strip()
    optimizer = make(spec)
    paper_id = _paper_id(method, optimizer)
    groups: dict[tuple[str, ...], list[int]] = {}  # a stack holds problems of one vector
    for k, member in enumerate(members):
        groups.setdefault(member.setup.problem.names, []).append(k)
    cells: list[list[Cell]] = [[] for _ in members]
    for group in groups.values():
        chosen = [members[k] for k in group]
        outcomes = run_stack(optimizer, [m.setup.problem for m in chosen], stops, [m.seed for m in chosen], limits,
                             stacked_model([m.setup for m in chosen]))
        for k, member, own in zip(group, chosen, outcomes):
            cells[k] = [outcome_cell(member.dataset, member.setup, method, paper_id, stop.rule, outcome, member.repeat)
                        for stop, outcome in zip(stops, own)]
    return cells


def stacked_model(setups: list[CaseSetup]):
    """The training models of ``setups`` as one stacked model (:class:`kinematics.measurement.StackedCableModel`),
    or ``None`` where they do not stack (an extension, a chain, another measurement model, or parameters held
    fixed, whose problems see another vector than the model): the stack then loops over the problems' own
    functions."""
    if not all(setup.mask.is_full for setup in setups):
        return None
    return StackedCableModel.of([setup.train for setup in setups])


def _paper_id(method: str, optimizer: object) -> str:
    """The paper's id (M1…M9) of ``optimizer`` when ``method`` names it with its default settings, else ``""``."""
    return (getattr(optimizer, "paper_id", None) or "") if method == spec_name(optimizer) else ""


WORKER_DIED = "the worker process died running this cell (a crash or the out-of-memory killer)"


def worker_died_cell(case: int, method: str, rule: str, repeat: int = 0, why: str = WORKER_DIED) -> Cell:
    """The failed cell of ``method`` (``before`` or a spec, stripped) on ``case`` under ``rule`` whose worker
    process died (``why``), labelled as :func:`method_cell` labels the method's records."""
    paper_id = ""
    if method != BEFORE:
        try:
            paper_id = _paper_id(method, make(method))
        except (ValueError, KeyError, TypeError):
            pass
    return Cell(failed_record(method, paper_id, case, rule, FAILED, why, 0.0, EvaluationCounts(), repeat))


def stage2_gain(result: Result) -> float:
    """The relative fall of the training objective in the second stage of a two-stage result,
    ``(f₁ − f₂) / f₁`` with ``f₁`` the objective the first stage handed over; NaN otherwise."""
    if len(result.stages) != 2:
        return math.nan
    handed_over, final = float(result.loss_trace[result.stages[0]]), float(result.loss_trace[-1])
    return (handed_over - final) / handed_over if handed_over > 0 else 0.0


def outcome_cell(dataset: Dataset, setup: CaseSetup, method: str, paper_id: str, rule: str,
                 outcome: Outcome, repeat: int = 0) -> Cell:
    """The cell of an :class:`~optimizers.run.Outcome`: full records when it has a result (also
    ``out_of_bounds``, whose metrics are kept but left out of the tables), else the failure alone."""
    counts = outcome.counts
    index = setup.case.index
    if outcome.result is None:
        return Cell(failed_record(method, paper_id, index, rule, outcome.status, outcome.message,
                                  outcome.seconds, counts, repeat))
    result = outcome.result
    base = {"status": outcome.status, "message": outcome.message, "seconds": outcome.seconds,
            "iterations": result.iterations, "residual_evals": result.residual_evals,
            "jacobian_evals": result.jacobian_evals, "pose_evals": counts.poses, "stage2_gain": stage2_gain(result)}
    val_rmse = setup.validation.residuals(setup.full(result.trace)).square().mean(dim=1).sqrt()  # (T,)
    stage_of = [1] + [s + 1 for s, n in enumerate(result.stages or (result.iterations,)) for _ in range(n)]
    costs = result.costs or (math.nan,) * len(val_rmse)
    times = result.times or (math.nan,) * len(val_rmse)
    traces = tuple(TraceRecord(method, index, rule, k, stage_of[min(k, len(stage_of) - 1)],
                               float(result.loss_trace[k]), float(val_rmse[k]), float(costs[k]), float(times[k]),
                               repeat) for k in range(len(val_rmse)))
    return _solution_cell(dataset, setup, method, paper_id, rule, setup.full(result.x), base, traces,
                          repeat=repeat)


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


def parameter_bound(robot) -> int:
    """An upper bound of the free parameters of a case's problem on ``robot`` (a DH table or a chain): six per
    joint, a base and a tool frame and the port; what :func:`optimizers.stack.stack_capacity` sizes stacks by."""
    return 6 * robot.n_joints + 15


def experiment_runs(cases: list[Case], methods: list[str], protocol: Protocol, stops: tuple[StopRule, ...],
                    capacity: int = STACK_PROBLEMS) -> list[tuple[tuple[Instance, ...], str, tuple[StopRule, ...]]]:
    """The runs that compute the cells of ``cases`` whose rule is one of ``stops``, in the order they are computed:
    ``(instances, method, rules)``. Each case's runs are :func:`case_runs`'s, one per repeat of a stochastic
    method (:func:`repeats_of`), except that a method that runs on a stack of problems
    (:func:`optimizers.run.runs_stacked`) has one run for all the cases and repeats, where its first one stood,
    split evenly into stacks of at most ``capacity`` instances (:func:`optimizers.stack.stack_capacity`)."""
    runs: list[tuple[tuple[Instance, ...], str, tuple[StopRule, ...]]] = []
    stacked: dict[tuple[str, tuple[StopRule, ...]], int] = {}  # (method, rules) → its run's place in runs
    repeats = {method: repeats_of(method, protocol) for method in methods}
    for case in cases:
        for method, rules in case_runs(methods, protocol, stops):
            instances = tuple((case.index, repeat) for repeat in range(repeats.get(method, 1)))
            if method == BEFORE or not _runs_stacked(method):
                runs += [((instance,), method, rules) for instance in instances]
            elif (method, rules) in stacked:
                at = stacked[method, rules]
                runs[at] = ((*runs[at][0], *instances), method, rules)
            else:
                stacked[method, rules] = len(runs)
                runs.append((instances, method, rules))
    return [piece for run in runs for piece in _split(run, capacity)]


def _split(run: tuple[tuple[Instance, ...], str, tuple[StopRule, ...]], capacity: int):
    """A stacked run of :func:`experiment_runs` in even pieces of at most ``capacity`` instances."""
    instances, method, rules = run
    return [(instances[piece], method, rules) for piece in even_pieces(len(instances), capacity)]


def _runs_stacked(spec: str) -> bool:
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
    cells = [cell for instances, method, rules in runs
             for cell in run_cells(dataset, [(case, repeat) for _, repeat in instances], method, rules, protocol,
                                   limits, sink, on_step)]
    return in_record_order(cells, methods, protocol)


def run_cells(dataset: Dataset, instances: list[tuple[Case, int]], method: str, rules: tuple[StopRule, ...],
              protocol: Protocol, limits: CellLimits, sink: CellSink | None = None,
              on_step: Callable[[str, int], None] | None = None) -> list[Cell]:
    """The cells of one run of :func:`experiment_runs` (``method`` or ``before`` under ``rules`` on each case and
    repeat of ``instances``) that ``sink`` does not hold yet, each handed to ``sink`` once the run is done. An
    instance whose cells ``sink`` holds under every rule is left out of the run (of the stack, for a stacked
    method)."""
    def missing(case: Case, repeat: int) -> tuple[StopRule, ...]:
        return tuple(stop for stop in rules
                     if sink is None or not sink.done(case.index, method.strip(), stop.rule, repeat))

    todo = [(case, repeat) for case, repeat in instances if missing(case, repeat)]
    if not todo:
        return []
    if method == BEFORE:
        cells = [before_cell(dataset, case, protocol) for case, _ in todo]
    elif len(todo) > 1 or _runs_stacked(method):
        wanted = {(case.index, stop.rule, repeat) for case, repeat in todo for stop in missing(case, repeat)}
        every = set().union(*(missing(case, repeat) for case, repeat in todo))
        cells = [cell for cell in method_stack_cells(dataset, todo, method, protocol, limits,
                                                     tuple(stop for stop in rules if stop in every))
                 if (cell.record.case, cell.record.stop_rule, cell.record.repeat) in wanted]
    else:
        case, repeat = todo[0]
        cells = method_cells(dataset, case, method, protocol, limits, missing(case, repeat), repeat)
    for cell in cells:
        if sink is not None:
            sink.put(cell)
        if on_step is not None and method != BEFORE:
            on_step(method, cell.record.case)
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
    from bench.experiment.processes import worker_setup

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
        return [(case, task.method.strip(), stop.rule, repeat) for case, repeat in task.instances
                for stop in task.rules]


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


def _case_worker_start(threads: int, parent: int, run: _CaseRun) -> None:
    """:func:`_worker_start`, and ``run`` kept for the worker's tasks."""
    global _CASE_RUN
    _worker_start(threads, parent)
    _CASE_RUN = run


def _case_in_worker(task: _CaseTask) -> list[Cell]:
    run = _CASE_RUN
    assert run is not None, "a case task outside a case worker"
    return run_cells(run.dataset, [(run.cases[case], repeat) for case, repeat in task.instances], task.method,
                     task.rules, run.protocol, run.limits, run.sink)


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
    cases = make_cases(len(dataset), protocol)
    runs = experiment_runs(cases, methods, protocol, protocol.stops,
                           stack_capacity(protocol.n_train, parameter_bound(dataset.robot)))
    if jobs <= 1:
        if on_started is not None:
            on_started()
        return in_record_order([cell for instances, method, rules in runs
                                for cell in run_cells(dataset, [(cases[case], repeat) for case, repeat in instances],
                                                      method, rules, protocol, limits, sink, on_step)],
                               methods, protocol)
    if sink is None:
        from bench.storage.run_folder import CellStore

        with tempfile.TemporaryDirectory(prefix="calbench-cells-") as scratch:
            return run_experiment(dataset, methods, protocol, on_step, jobs, limits, CellStore(Path(scratch)),
                                  on_started)
    from bench.experiment.processes import cell_context, run_pooled

    run = _CaseRun(dataset, cases, methods, protocol, limits, sink)
    # one task per run (a method on a case, under one rule or under all that one run serves; a stacked method on
    # all the cases, first): small tasks, handed out case by case, so that the last ones are short and the workers
    # end together
    tasks = [_CaseTask(instances, method, rules) for instances, method, rules in runs]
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
    return in_record_order([cell for task in tasks for cell in computed[task]], methods, protocol)
