"""Computing a sweep's cells: one cell alone (:func:`run_cell`), or the cells of a batched method that share a shape
as one stack (:func:`work_units`, :func:`run_unit`); a failure, also of the set-up, is a failed record, never an
exception. The cells' ids, plan and data are :mod:`bench.sweeps.spec`'s."""

from __future__ import annotations

from bench.experiment.cells import StackMember, before_cell, method_cells, setup_case, stack_member_cells
from bench.experiment.harness import parameter_bound, spec_runs_stacked
from bench.experiment.protocol import Protocol, case_seed, make_cases
from bench.records import Cell, failed_record
from bench.sweeps.spec import BEFORE, CellKey, CellTask, cell_dataset, stop_rule
from optimizers import FAILED, EvaluationCounts
from optimizers.run import CellLimits
from optimizers.stack import even_pieces, stack_capacity


def _protocol(task: CellTask):
    """The protocol of a cell: its case is the last of ``key.case + 1`` cases drawn with its seed."""
    key = task.key
    return Protocol(cases=key.case + 1, case_size=key.case_size, train_fraction=key.train_fraction, seed=key.seed,
                    stop=stop_rule(task.stop), model=key.model, device=task.device)


def _set_up_failure(key: CellKey, err: Exception):
    message = f"the cell could not be set up: {type(err).__name__}: {err}"
    return Cell(failed_record(key.method, "", key.case, key.stop_rule, FAILED, message, 0.0, EvaluationCounts(),
                              key.repeat))


def run_cell(task: CellTask, dataset=None):
    """Computes one cell (in whichever process runs it) and returns ``(key, Cell)``; a failure, also of
    the set-up, is a failed record, never an exception. ``dataset``: the cell's data set when the caller
    has it (Ray's object store), else it is built or read here."""
    key = task.key
    try:
        if dataset is None:
            dataset = cell_dataset(task.source, task.robot, key.seed, key.noise_mm)
        protocol = _protocol(task)
        case = make_cases(len(dataset), protocol)[key.case]
        if key.method == BEFORE:
            return key, before_cell(dataset, case, protocol)
        return key, method_cells(dataset, case, key.method, protocol, CellLimits(task.timeout, task.memory_bytes),
                                 (protocol.stop,), key.repeat)[0]
    except Exception as err:  # noqa: BLE001 - a cell that cannot be set up is recorded, the sweep goes on
        return key, _set_up_failure(key, err)


WorkUnit = tuple[CellTask, ...]
"""What an executor runs as one task: one cell, or the cells of one stack (:func:`work_units`)."""

def work_units(tasks: list[CellTask]) -> list[WorkUnit]:
    """``tasks`` as the executor's tasks: the cells of a method that runs on a stack
    (:func:`optimizers.run.runs_stacked`) grouped by everything but their seed, noise, case and repeat, in stacks
    of at most :func:`optimizers.stack.stack_capacity` (of the cells' training rows and the method's parameters,
    split evenly), every other cell alone. The stacks come first (the longest tasks, so that the workers end
    together), then the cells in ``tasks``' order. The units depend on ``tasks`` alone, not on the worker count."""
    stacked: dict[str, bool] = {}
    groups: dict[tuple, list[CellTask]] = {}
    alone: list[WorkUnit] = []
    for task in tasks:
        key = task.key
        if key.method != BEFORE and stacked.setdefault(key.method, spec_runs_stacked(key.method)):
            groups.setdefault((key.method, key.data, key.model, key.case_size, key.train_fraction, key.stop_rule,
                               task.timeout, task.memory_bytes, task.device), []).append(task)
        else:
            alone.append((task,))
    units: list[WorkUnit] = []
    for group in groups.values():
        rows = round(group[0].key.train_fraction * group[0].key.case_size)
        capacity = stack_capacity(rows, parameter_bound(group[0].robot))
        units += [tuple(group[piece]) for piece in even_pieces(len(group), capacity)]
    return units + alone


def run_unit(unit: WorkUnit, dataset=None) -> list:
    """Computes a work unit (:func:`work_units`) and returns ``[(key, Cell)]`` in its order: one cell through
    :func:`run_cell`, a stack through :func:`bench.experiment.cells.stack_member_cells` (a cell whose set-up fails is
    recorded as failed and the others run on). ``dataset``: the data set of every cell (a file's), when the
    caller has it."""
    if len(unit) == 1:
        return [run_cell(unit[0], dataset)]

    cells: dict[str, object] = {}
    members, ready = [], []
    for task in unit:
        key = task.key
        try:
            data = dataset if dataset is not None else cell_dataset(task.source, task.robot, key.seed, key.noise_mm)
            protocol = _protocol(task)
            case = make_cases(len(data), protocol)[key.case]
            members.append(StackMember(data, setup_case(data, case, protocol.params, protocol.model,
                                                        device=protocol.device),
                                       case_seed(protocol, case, key.repeat), key.repeat))
            ready.append(task)
        except Exception as err:  # noqa: BLE001 - as in run_cell
            cells[key.cell] = _set_up_failure(key, err)
    if members:
        first = ready[0]
        limits = CellLimits(first.timeout, first.memory_bytes)
        try:
            stacked = stack_member_cells(members, first.key.method, (stop_rule(first.stop),), limits)
        except Exception:  # noqa: BLE001 - a stack that cannot even be formed: each cell alone, as run_cell records it
            stacked = [[run_cell(task, dataset)[1]] for task in ready]
        for task, own in zip(ready, stacked):
            cells[task.key.cell] = own[0]
    return [(task.key, cells[task.key.cell]) for task in unit]
