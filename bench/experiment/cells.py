"""The cells of a case: its setup (:class:`CaseSetup`: data, start and bounds, built for each cell from scratch), the
``before`` cell, a method's cells on one case or on a stack of problems (:func:`method_cells`,
:func:`stack_member_cells`) and the typed records of an outcome (:func:`outcome_cell`): validation and truth
metrics, parameters, traces and residuals."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import torch

from bench.data.datasets import Dataset
from bench.experiment.case_models import Model, case_models
from bench.experiment.identify import identify_records
from bench.experiment.parameters import BASE, ParameterSelection, fixed_names
from bench.experiment.protocol import Case, Protocol, case_seed
from bench.experiment.reference_optimum import box_study, reference_optimum
from bench.records import (
    BEFORE,
    REFERENCE,
    CaseRecord,
    Cell,
    MethodRecord,
    OptimumRecord,
    ParamsRecord,
    ResidualRecord,
    TraceRecord,
    failed_record,
)
from kinematics import DHTable, PoseSet, positions
from kinematics.devices import moved
from kinematics.extensions import BASE_MODEL
from kinematics.identifiability import model_identifiability
from kinematics.measurement import BASE_FRAME, StackedCableModel
from kinematics.truth import truth_reference
from optimizers import FAILED, EvaluationCounts, ParameterMask, Problem, Result, StopRule, make, spec_name
from optimizers.robust import RobustLoss
from optimizers.run import (
    CellLimits,
    Outcome,
    run_one,
    run_rules,
    run_stack,
    run_stack_and_first_stages,
    runs_stacked,
    shares_runs,
)


@dataclass(frozen=True)
class CaseSetup:
    """What every method of one case shares. ``problem`` is over the free parameters of ``mask``
    (all of them unless ``--params``, ``--fix`` or ``--free`` say otherwise); :meth:`full` maps
    its points back to the whole vector, which the models and the records use. ``robust``: the loss the problem's
    residuals carry (``--loss``, :mod:`optimizers.robust`); ``train`` and ``validation`` are the plain models, so the
    records' RMSEs and truth metrics are of plain residuals whatever the fit minimised."""

    case: Case
    problem: Problem
    train: Model
    validation: Model
    mask: ParameterMask
    robust: RobustLoss = RobustLoss()

    def full(self, x: torch.Tensor) -> torch.Tensor:
        """``x: (..., k)`` of the problem → ``(..., p)`` of the models."""
        return self.mask.embed(x)

    @property
    def fixed(self) -> str:
        return fixed_names(self.train.layout.names, self.mask)


def setup_case(dataset: Dataset, case: Case, params: ParameterSelection = ParameterSelection(),
               model: str = BASE_MODEL, box_scale: float = 1.0, robust: RobustLoss = RobustLoss(),
               device: str = "cpu") -> CaseSetup:
    """The case's training and validation models (``model``, :mod:`bench.experiment.case_models`) and its problem,
    built from the data afresh, in the default box scaled by ``box_scale`` around the start (``--box-scale``,
    :meth:`optimizers.Problem.widened`), its residuals robust under ``robust`` (``--loss``,
    :func:`optimizers.robust.robust_problem`; the identity for ``linear``), on ``device`` (``--device``).

    The models, the start and the mask are built on the CPU, where the data are; only the problem (a copy of the
    training model, :func:`kinematics.devices.moved`) is on ``device``, so that the methods run there and the
    records, which :func:`outcome_cell` computes from ``train`` and ``validation``, are the CPU's."""
    train, validation = case_models(dataset, case.train, case.validation, model)
    x0 = train.start()
    mask = ParameterMask.everything(x0) if params.is_all else params.mask(train, x0)
    problem = Problem.from_model(moved(train, device), moved(x0, device))
    problem = problem if box_scale == 1.0 else problem.widened(box_scale)
    problem = robust.problem(problem if mask.is_full else problem.masked(moved(mask, device)))
    return CaseSetup(case, problem, train, validation, mask, robust)


def residual_metrics(r: torch.Tensor) -> dict:
    """Validation metrics of residuals ``r: (m,)`` mm (paper eq. 32; ``mae`` is its "STD")."""
    r = r.detach()
    return {
        "rmse": float(r.square().mean().sqrt()),
        "mae": float(r.abs().mean()),
        "std": float(r.std(correction=0)),
        "max": float(r.abs().max()),
    }


def truth_metrics(dataset: Dataset, setup: CaseSetup, x: torch.Tensor, r: torch.Tensor,
                  r_truth: torch.Tensor | None = None) -> dict:
    """Errors of ``x: (p,)`` against a known truth (synthetic data, or ``--truth``; ``{}`` otherwise):
    raw and gauge-free (:mod:`kinematics.truth`), and ``noise_free_rmse_mm``, the cable lengths (or, for a
    tracker, the tool positions) the identified model predicts at the validation poses against the true,
    noise-free ones. ``r: (m,)``: the validation residuals at ``x``; ``r_truth: (m,)``: those at the truth, where
    :func:`validation_residuals` gives them (the measured readings cancel in ``r − r_truth``, which is then the
    noise-free error), else the true readings are computed here (:func:`noise_free_readings`)."""
    if dataset.truth is None:
        return {}
    if r_truth is not None:
        noise_free_error = r - r_truth
    else:
        rows = setup.case.validation
        if dataset.lengths is not None:  # the model's lengths, extensions included
            predicted = r + dataset.lengths[rows]  # (m,)
        else:
            predicted = positions(PoseSet.from_angles(dataset.robot, dataset.q[rows]), x[None])[0].reshape(-1)  # (3m,)
        noise_free_error = predicted - noise_free_readings(dataset, rows)
    return {**truth_reference(dataset.robot, dataset.truth, dataset.q).metrics(x),
            "noise_free_rmse_mm": float(noise_free_error.square().mean().sqrt())}


def validation_residuals(dataset: Dataset, setup: CaseSetup,
                         points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
    """The validation residuals at ``points: (T, p)`` (the whole vector), ``(T, m)``, and, in the same kinematics
    call, ``(m,)`` those at the truth where the validation model predicts its noise-free readings: a truth of the
    models' own robot and vector, whose readings are one per residual (a cable length, or a tool position's x, y, z);
    ``None`` otherwise (a truth of another robot, a model extension, a pose model's rotation rows)."""
    truth = dataset.truth
    if truth is None or truth.robot is not None or truth.layout.names != setup.validation.layout.names:
        return setup.validation.residuals(points), None
    r = setup.validation.residuals(torch.cat([points, truth.x[None].to(points)]))  # (T + 1, m)
    rows = len(setup.case.validation)
    readings = rows if dataset.lengths is not None else 3 * rows
    return r[:-1], (r[-1] if r.shape[-1] == readings else None)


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
                   repeat: int = 0, validation: tuple[torch.Tensor, torch.Tensor | None] | None = None) -> Cell:
    """The cell of parameters ``x: (p,)`` (the whole vector): validation metrics, params and residuals.
    ``validation: ((m,), (m,) | None)``: the validation residuals at ``x`` and at the truth
    (:func:`validation_residuals`), where the caller has them."""
    index = setup.case.index
    if validation is None:
        at_x, at_truth = validation_residuals(dataset, setup, x[None])
        validation = at_x[0], at_truth
    r, r_truth = validation
    train_rmse = float(setup.train.residuals(x[None])[0].square().mean().sqrt())
    record = MethodRecord(method=method, paper_id=paper_id, case=index, stop_rule=rule, **base,
                          **residual_metrics(r), train_rmse=train_rmse,
                          **truth_metrics(dataset, setup, x, r, r_truth), repeat=repeat)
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
    labelled with the primary stop rule; with the protocol's ``box_study`` (``calbench table``) the box study's optima
    too (:func:`bench.experiment.reference_optimum.box_study`), where the run's box is the default one and it
    estimates every parameter."""
    setup = setup_case(dataset, case, protocol.params, protocol.model, protocol.box_scale, protocol.robust)
    split = tuple(CaseRecord(case.index, int(s), role, dataset.groups[int(s)] if dataset.groups else "")
                  for role, rows in (("train", case.train), ("validation", case.validation)) for s in rows.tolist())
    base = {"status": REFERENCE, "message": start_message(dataset, setup), "seconds": 0.0,
            "iterations": 0, "residual_evals": 0, "jacobian_evals": 0, "pose_evals": 0}
    start = setup.full(setup.problem.x0)  # (p,)
    cell = _solution_cell(dataset, setup, BEFORE, "", protocol.stop.rule, start, base, cases=split)
    identity = {k: v for k, v in dataset.describe().items() if k not in ("warnings", "path")}
    identity["content"] = dataset.content_sha256  # synthetic sets differ in more than describe() says (outliers)
    identity["robot"] = dataset.robot
    optimum, x_optimum = case_optimum(dataset, setup, protocol, identity)
    identify = (identify_records(case.index, "start", model_identifiability(setup.train, start))
                + identify_records(case.index, "optimum", model_identifiability(setup.train, setup.full(x_optimum),
                                                                                 with_residuals=True)))
    box_optima = _box_optima(dataset, setup, protocol, x_optimum, identity) if protocol.box_study else ()
    return dataclasses.replace(cell, optimum=optimum, identify=identify, box_optima=box_optima)


def case_optimum(dataset: Dataset, setup: CaseSetup, protocol: Protocol,
                 data_identity: dict) -> tuple[OptimumRecord, torch.Tensor]:
    """The reference optimum of the case of ``setup`` and its point ``(p,)``: in the default box the multi-start
    bounded LM's (:func:`reference_optimum`); in a box scaled by ``--box-scale``, trf's from the default box's
    optimum (the box study's solver, :func:`bench.experiment.reference_optimum.trf_solve`: the unscaled LM crawls in a
    wide box), which for ×10 is the box study's ``box-x10`` optimum, from the same cache."""
    seed = case_seed(protocol, setup.case)
    if protocol.box_scale == 1.0:
        return reference_optimum(setup, data_identity, seed)
    default = setup_case(dataset, setup.case, protocol.params, protocol.model, robust=protocol.robust)
    x_default = reference_optimum(default, data_identity, seed)[1]
    return reference_optimum(setup, data_identity, 0, setup.problem.clip(x_default)[None], study=True)


def _box_optima(dataset: Dataset, setup: CaseSetup, protocol: Protocol, x_optimum: torch.Tensor,
                identity: dict) -> tuple[OptimumRecord, ...]:
    """The box study of the case of ``setup`` (:func:`box_study`) around its optimum ``x_optimum: (p,)``, where the
    run's box is the default one and it estimates every parameter; ``()`` elsewhere."""
    if protocol.box_scale != 1.0 or not protocol.params.is_all:
        return ()
    subset = setup_case(dataset, setup.case, ParameterSelection(BASE), protocol.model, robust=protocol.robust)
    return box_study(setup, None if subset.mask.is_full else subset, x_optimum, identity)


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
        setup = setup_case(dataset, case, protocol.params, protocol.model, protocol.box_scale, protocol.robust,
                           protocol.device)
        outcomes = run_rules(optimizer, setup.problem, stops, case_seed(protocol, case, repeat), limits)
        return [outcome_cell(dataset, setup, method, paper_id, stop.rule, outcome, repeat)
                for stop, outcome in zip(stops, outcomes)]
    cells = []
    for stop in stops:
        setup = setup_case(dataset, case, protocol.params, protocol.model, protocol.box_scale, protocol.robust,
                           protocol.device)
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
    members = stack_members(dataset, instances, protocol, {})
    return [cell for own in stack_member_cells(members, spec, stops, limits) for cell in own]


def stack_members(dataset: Dataset, instances: list[tuple[Case, int]], protocol: Protocol,
                  setups: dict[int, CaseSetup]) -> list[StackMember]:
    """The members of a stack of ``instances`` (a case and the repeat of its seed), each with its case's setup from
    ``setups`` (by case index), built there where it is not yet: a case's repeats, and the methods that share a run
    (:func:`first_stage_sharing_cells`), share one setup, so one problem object, each repeat its own seed."""
    for case, _ in instances:
        if case.index not in setups:
            setups[case.index] = setup_case(dataset, case, protocol.params, protocol.model, protocol.box_scale,
                                            protocol.robust, protocol.device)
    return [StackMember(dataset, setups[case.index], case_seed(protocol, case, repeat), repeat)
            for case, repeat in instances]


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
    optimizer = make(spec)
    groups: dict[tuple[str, ...], list[int]] = {}  # a stack holds problems of one vector
    for k, member in enumerate(members):
        groups.setdefault(member.setup.problem.names, []).append(k)
    cells: list[list[Cell]] = [[] for _ in members]
    for group in groups.values():
        chosen = [members[k] for k in group]
        outcomes = run_stack(optimizer, [m.setup.problem for m in chosen], stops, [m.seed for m in chosen], limits,
                             stacked_model([m.setup for m in chosen]))
        for k, own in zip(group, _member_cells(chosen, spec, optimizer, stops, outcomes)):
            cells[k] = own
    return cells


def first_stage_sharing_cells(dataset: Dataset, instances: list[tuple[Case, int]], spec: str,
                              cascades: list[tuple[str, list[tuple[Case, int]]]], protocol: Protocol,
                              limits: CellLimits, stops: tuple[StopRule, ...]) -> list[Cell]:
    """The cells under each of ``stops`` of the method of ``spec`` on ``instances`` and of each two-stage method of
    ``cascades`` (its spec and instances: the same cases, with the repeats of its seeds) whose first stage that
    method is (:func:`optimizers.run.shares_first_stage`, which the caller checked): one run of the method on the
    stack of the cases serves its own cells and every rule's share of the cascades' first stages
    (:func:`optimizers.run.run_stack_and_first_stages`), and each cascade runs its second stages from there on its
    own stack. The cases' setups are shared, so that each cascade's problems are the method's objects. Where the
    cases' problems have other vectors (``--params base``), each method runs on its own
    (:func:`method_stack_cells`)."""
    setups: dict[int, CaseSetup] = {}
    members = stack_members(dataset, instances, protocol, setups)
    cascade_members = [stack_members(dataset, own, protocol, setups) for _, own in cascades]
    if len({setup.problem.names for setup in setups.values()}) > 1:
        return [cell for method, own in [(spec, instances), *cascades]
                for cell in method_stack_cells(dataset, own, method, protocol, limits, stops)]
    optimizer = make(spec)
    cascade_optimizers = [make(cascade) for cascade, _ in cascades]
    first_rules = tuple(dict.fromkeys(cascade.stage_rules(stop)[0] for cascade in cascade_optimizers
                                      for stop in stops))
    outcomes, first_stages = run_stack_and_first_stages(
        optimizer, [m.setup.problem for m in members], stops, [m.seed for m in members], first_rules, limits,
        stacked_model([m.setup for m in members]))
    cells = [cell for own in _member_cells(members, spec, optimizer, stops, outcomes) for cell in own]
    for (cascade_spec, _), cascade, own_members in zip(cascades, cascade_optimizers, cascade_members):
        outcomes = run_stack(cascade, [m.setup.problem for m in own_members], stops, [m.seed for m in own_members],
                             limits, stacked_model([m.setup for m in own_members]), first_stages)
        cells += [cell for own in _member_cells(own_members, cascade_spec, cascade, stops, outcomes) for cell in own]
    return cells


def _member_cells(members: list[StackMember], spec: str, optimizer: object, stops: tuple[StopRule, ...],
                  outcomes: list[list[Outcome]]) -> list[list[Cell]]:
    """The cells ``[k][rule]`` of ``outcomes[k][rule]``, the method of ``spec`` on each of ``members`` under each of
    ``stops``, labelled as :func:`method_cell` labels them."""
    method = spec.strip()
    paper_id = _paper_id(method, optimizer)
    return [[outcome_cell(member.dataset, member.setup, method, paper_id, stop.rule, outcome, member.repeat)
             for stop, outcome in zip(stops, own)] for member, own in zip(members, outcomes)]


def stacked_model(setups: list[CaseSetup]):
    """The training models of ``setups`` as one stacked model (:class:`kinematics.measurement.StackedCableModel`),
    or ``None`` where they do not stack (an extension, a chain, another measurement model, or parameters held
    fixed, whose problems see another vector than the model): the stack then loops over the problems' own
    functions. Robust residuals (``--loss``) are the stacked model's made robust (where the setups share a loss)."""
    if not all(setup.mask.is_full for setup in setups) or len({setup.robust for setup in setups}) != 1:
        return None
    stacked = StackedCableModel.of([setup.train for setup in setups])
    return setups[0].robust.stacked(moved(stacked, setups[0].problem.x0.device))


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
    result = outcome.result.to("cpu")  # a GPU run's result: the records are computed on the CPU (setup_case)
    base = {"status": outcome.status, "message": outcome.message, "seconds": outcome.seconds,
            # the evaluations the bench counted through the problem, not those the method reports (a plug-in's
            # claims are not taken on trust; a paper method's own count leaves out its set-up's one or two)
            "iterations": result.iterations, "residual_evals": counts.residuals,
            "jacobian_evals": counts.jacobians, "pose_evals": counts.poses, "stage2_gain": stage2_gain(result)}
    x = setup.full(result.x)  # (p,)
    r, r_truth = validation_residuals(dataset, setup, torch.cat([setup.full(result.trace), x[None]]))  # the trace, x
    val_rmse = r[:-1].square().mean(dim=1).sqrt()  # (T,)
    stage_of = [1] + [s + 1 for s, n in enumerate(result.stages or (result.iterations,)) for _ in range(n)]
    costs = result.costs or (math.nan,) * len(val_rmse)
    times = result.times or (math.nan,) * len(val_rmse)
    traces = tuple(TraceRecord(method, index, rule, k, stage_of[min(k, len(stage_of) - 1)],
                               float(result.loss_trace[k]), float(val_rmse[k]), float(costs[k]), float(times[k]),
                               repeat) for k in range(len(val_rmse)))
    return _solution_cell(dataset, setup, method, paper_id, rule, x, base, traces, repeat=repeat,
                          validation=(r[-1], r_truth))
