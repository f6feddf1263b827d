"""The typed records of a run: one frozen dataclass per record kind, one CSV file each.

The CSV columns are derived from the dataclass fields (:func:`columns`), never kept as a
hand-written list. Lengths in mm, angles in degrees, times in seconds.

* :class:`MethodRecord` → ``records.csv``: one row per method × case (and the ``before``
  baseline per case): status, message, cost, validation metrics (``mae`` is the paper's
  eq. 32 "STD", ``std`` the true standard deviation), training RMSE and, where a truth is
  known (synthetic data), the errors against it (NaN otherwise).
* :class:`ParamsRecord` → ``params.csv``: the final parameters per method × case, one
  column per parameter name (DH deviations in mm/degrees, the anchor absolute in mm), and
  ``fixed``, the parameters held at their start values (``--params base``, ``--fix``, ``--free``).
* :class:`TraceRecord` → ``traces.csv``: per method × case × iteration the best-so-far
  training loss (mm²), its validation RMSE (mm) and the cascade stage.
* :class:`ResidualRecord` → ``residuals.csv``: the validation residuals per method × case × sample.
* :class:`CaseRecord` → ``cases.csv``: which data rows train and validate each case.
* :class:`OptimumRecord` → ``optimum.csv``: the reference optimum of each case
  (:mod:`bench.experiment.reference_optimum`).
* :class:`IdentifyRecord` → ``identify.csv``: per case, at its start and at its reference optimum,
  each parameter's role (base, combination, unidentifiable), standard deviation and strongest
  correlation, with the rank and observability (:mod:`bench.experiment.identify`).

A :class:`Cell` is everything one method (or the baseline) wrote for one case; it is the
unit that a run checkpoints, resumes and assembles (:mod:`bench.storage.run_folder`).
"""

from __future__ import annotations

import io
import math
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from optimizers.status import FAILED, OUTCOME_STATUSES, USABLE_STATUSES

BEFORE = "before"
REFERENCE = "reference"  # the status of the before row
RECORD_STATUSES = OUTCOME_STATUSES + (REFERENCE,)
REPORTED_STATUSES = USABLE_STATUSES + (REFERENCE,)  # records whose metrics enter the tables
NAN = math.nan


@dataclass(frozen=True)
class MethodRecord:
    method: str
    paper_id: str
    case: int
    stop_rule: str  # the protocol's stop rule the cell ran under (``StopRule.rule``)
    status: str
    message: str
    seconds: float  # CPU time of the method (optimizers.progress.clock) up to where this cell's rule stopped it
    iterations: int
    residual_evals: int  # residual evaluations the bench counted through the cell's problem (not the method's claim)
    jacobian_evals: int  # the same for Jacobians
    pose_evals: int
    rmse: float = NAN
    mae: float = NAN
    std: float = NAN
    max: float = NAN
    train_rmse: float = NAN
    noise_free_rmse_mm: float = NAN
    param_err_length_mm: float = NAN
    param_err_angle_deg: float = NAN
    pos_err_rmse_mm: float = NAN  # truth metrics: kinematics.truth
    pos_err_aligned_mm: float = NAN
    dist_err_workspace_mm: float = NAN
    param_err_ident_length_mm: float = NAN
    param_err_ident_angle_deg: float = NAN
    stage2_gain: float = NAN  # two-stage methods: relative fall of the training objective in stage 2
    repeat: int = 0  # which of the --repeats seeds of the case (0 for a deterministic method and the before row)


@dataclass(frozen=True)
class ParamsRecord:
    method: str
    case: int
    stop_rule: str
    fixed: str  # the parameters held at their start values (space-separated; "" when all are estimated)
    values: dict[str, float]  # parameter name → value in display units; one CSV column each
    repeat: int = 0

    def row(self) -> dict[str, Any]:
        return {**{f.name: getattr(self, f.name) for f in fields(self) if f.name != "values"}, **self.values}


@dataclass(frozen=True)
class TraceRecord:
    method: str
    case: int
    stop_rule: str
    iteration: int
    stage: int
    train_loss: float
    val_rmse: float
    cost: float  # evaluations up to this iteration, a Jacobian row as its p columns (budget's unit); NaN if unknown
    seconds: float  # CPU time up to this iteration (optimizers.progress.clock); NaN if unknown
    repeat: int = 0


@dataclass(frozen=True)
class ResidualRecord:
    method: str
    case: int
    stop_rule: str
    sample: int
    residual: float
    repeat: int = 0


OWN_BOX = "box"
"""The :attr:`OptimumRecord.variant` of a case's reference optimum in its own box (the one the gaps divide by)."""


@dataclass(frozen=True)
class OptimumRecord:
    """The reference optimum of a case (:mod:`bench.experiment.reference_optimum`): training objective ``loss`` (mm²)
    and RMSE, the validation RMSE of that solution, how many starts, which won, the seconds, and
    the point (one column per parameter, display units; the ``optimum`` rows of identify.csv are
    computed there).

    ``variant`` says which problem it solves: ``"box"``, the case's own (the optimum of the gaps), or one of the box
    study's (:data:`bench.experiment.reference_optimum.BOX_VARIANTS`: the box widened, no box, the identifiable
    subset alone); ``free`` how many parameters it estimates (0 in a file written before the box study)."""

    case: int
    loss: float
    train_rmse: float
    rmse: float
    starts: int
    best_start: int
    seconds: float
    cached: bool
    values: dict[str, float] = field(default_factory=dict)  # the optimum itself, as in params.csv (identify.csv)
    variant: str = OWN_BOX
    free: int = 0

    def row(self) -> dict[str, Any]:
        return {**{f.name: getattr(self, f.name) for f in fields(self) if f.name != "values"}, **self.values}


@dataclass(frozen=True)
class IdentifyRecord:
    """The identifiability of a case's training set for one parameter (:mod:`bench.experiment.identify`), at
    ``point`` ``"start"`` (nominal DH, pre-fitted port; ``std`` per mm of noise) or ``"optimum"``
    (the reference optimum; ``std`` with the noise σ̂ of its residuals). ``role`` is one of
    :data:`kinematics.identifiability.ROLES`; ``combination`` what a base parameter stands for;
    ``std`` in mm or degrees; ``max_corr`` the strongest correlation with another base parameter
    (``max_corr_with``). ``rank``, ``condition``, ``o1``, ``o3`` and ``sigma_mm`` belong to the
    case and point and repeat on each of its rows."""

    case: int
    point: str
    parameter: str
    kind: str  # length, angle or anchor (kinematics.robot)
    role: str
    combination: str
    std: float
    max_corr: float
    max_corr_with: str
    rank: int
    condition: float
    o1: float
    o3: float
    sigma_mm: float


@dataclass(frozen=True)
class CaseRecord:
    case: int
    sample: int
    role: str  # "train" or "validation"
    session: str = ""  # the row's measurement session (Dataset.groups; "" when the data set has none)


RECORD_KINDS: dict[str, type] = {
    "records": MethodRecord, "params": ParamsRecord, "traces": TraceRecord,
    "residuals": ResidualRecord, "cases": CaseRecord, "optimum": OptimumRecord, "identify": IdentifyRecord,
}
"""Raw file stem → record type, in the order the files are written."""


def columns(kind: type) -> list[str]:
    """The CSV columns of a record type (``ParamsRecord``, ``OptimumRecord``: only the leading ones)."""
    return [f.name for f in fields(kind) if f.name != "values"]


_FIELD_NAMES: dict[type, tuple[str, ...]] = {}


def as_row(record) -> dict[str, Any]:
    """A record's fields as a dict (``dataclasses.asdict`` without its deep copy: record fields are scalars and
    tuples of scalars, and a run writes some 25,000 of them)."""
    kind = type(record)
    names = _FIELD_NAMES.get(kind) or _FIELD_NAMES.setdefault(kind, tuple(f.name for f in fields(kind)))
    return {name: getattr(record, name) for name in names}


@dataclass(frozen=True)
class Cell:
    """What one method (or ``before``) produced on one case: its record and the rows that go
    with it. ``cases``, ``optimum``, ``identify`` and ``box_optima`` are filled only in the ``before`` cell (one per
    case)."""

    record: MethodRecord
    params: ParamsRecord | None = None
    traces: tuple[TraceRecord, ...] = ()
    residuals: tuple[ResidualRecord, ...] = ()
    cases: tuple[CaseRecord, ...] = field(default=())
    optimum: OptimumRecord | None = None
    identify: tuple[IdentifyRecord, ...] = ()
    box_optima: tuple[OptimumRecord, ...] = ()  # the box study's optima of the case (OptimumRecord.variant)

    def to_json(self) -> dict:
        return {"record": as_row(self.record), "params": None if self.params is None else as_row(self.params),
                "traces": [as_row(t) for t in self.traces], "residuals": [as_row(r) for r in self.residuals],
                "cases": [as_row(c) for c in self.cases],
                "optimum": None if self.optimum is None else as_row(self.optimum),
                "identify": [as_row(i) for i in self.identify],
                "box_optima": [as_row(o) for o in self.box_optima]}

    @classmethod
    def from_json(cls, doc: dict) -> Cell:
        return cls(
            record=MethodRecord(**doc["record"]),
            params=None if doc["params"] is None else ParamsRecord(**doc["params"]),
            traces=tuple(TraceRecord(**t) for t in doc["traces"]),
            residuals=tuple(ResidualRecord(**r) for r in doc["residuals"]),
            cases=tuple(CaseRecord(**c) for c in doc["cases"]),
            optimum=None if doc.get("optimum") is None else OptimumRecord(**doc["optimum"]),
            identify=tuple(IdentifyRecord(**i) for i in doc.get("identify", ())),
            box_optima=tuple(OptimumRecord(**o) for o in doc.get("box_optima", ())),
        )


def cell_rows(cell: Cell) -> dict[str, list[dict[str, Any]]]:
    """The rows ``cell`` adds to each raw table (:data:`RECORD_KINDS` order; a kind it has none of: ``[]``)."""
    return {"records": [as_row(cell.record)],
            "params": [] if cell.params is None else [cell.params.row()],
            "traces": [as_row(t) for t in cell.traces],
            "residuals": [as_row(r) for r in cell.residuals],
            "cases": [as_row(c) for c in cell.cases],
            "optimum": ([] if cell.optimum is None else [cell.optimum.row()]) + [o.row() for o in cell.box_optima],
            "identify": [as_row(i) for i in cell.identify]}


def frame_of(kind: type, rows: list[dict[str, Any]], leading: tuple[str, ...] = ()) -> pd.DataFrame:
    """The table of ``rows`` of record type ``kind``: ``leading`` columns, then the type's, then any others
    (parameter names)."""
    frame = pd.DataFrame(rows)
    first = [*leading, *(c for c in columns(kind) if c not in leading)]
    return frame.reindex(columns=first + [c for c in frame.columns if c not in first])


def frames(cells: list[Cell]) -> dict[str, pd.DataFrame]:
    """The raw tables of ``cells`` (in the given order), columns from the record types."""
    rows: dict[str, list] = {name: [] for name in RECORD_KINDS}
    for cell in cells:
        for name, part in cell_rows(cell).items():
            rows[name] += part
    return {name: frame_of(kind, rows[name]) for name, kind in RECORD_KINDS.items()}


def reported_mask(records: pd.DataFrame) -> pd.Series:
    """True for the records whose metrics enter the tables: a reported status and a finite RMSE
    (:func:`is_reported` for one record)."""
    return records["status"].isin(REPORTED_STATUSES) & np.isfinite(records["rmse"].astype(float))


def is_reported(record: MethodRecord) -> bool:
    """:func:`reported_mask` of one record."""
    return record.status in REPORTED_STATUSES and math.isfinite(record.rmse)


def failed_record(method: str, paper_id: str, case: int, stop_rule: str, status: str, message: str,
                  seconds: float, counts, repeat: int = 0) -> MethodRecord:
    """The record of a cell without a usable result (``status``: failed, timeout, out_of_bounds)."""
    assert status != REFERENCE and status in RECORD_STATUSES, status
    return MethodRecord(method, paper_id, case, stop_rule, status, message, seconds, 0, counts.residuals,
                        counts.jacobians, counts.poses, repeat=repeat)


CellKey = tuple[int, str, str, int]
"""What identifies a cell in a run: ``(case, method, stop rule, repeat)``."""


def cell_key(record: MethodRecord) -> CellKey:
    """The key of the cell of ``record``."""
    return record.case, record.method, record.stop_rule, record.repeat


def read_raw(path: Path, keys: tuple[str, ...], dtype: dict | None = None) -> pd.DataFrame:
    """A raw CSV file as written, or what is left of it: a last line cut short (a file cut by a
    kill or a full disk) is dropped, and so are rows without their ``keys``. A complete file
    (validated against ``run.json`` by :func:`bench.storage.run_folder.validate_run`) reads unchanged."""
    data = path.read_bytes()
    if data and not data.endswith(b"\n"):
        data = data[: data.rfind(b"\n") + 1]
    if not data:
        raise ValueError(f"{path}: empty")
    frame = pd.read_csv(io.BytesIO(data), dtype=dtype)
    return frame.dropna(subset=[k for k in keys if k in frame.columns]).reset_index(drop=True)


def first_repeat(frame: pd.DataFrame) -> pd.DataFrame:
    """The rows of a raw table of repeat 0 (every row of a folder written before ``--repeats``, which has no
    ``repeat`` column): what the tables, figures and tests of a report read. The other repeats of a stochastic
    method (``--repeats R``) stay in the raw records, for the statistics that use them."""
    return frame[frame["repeat"] == 0] if "repeat" in frame.columns else frame


__all__ = [
    "BEFORE", "FAILED", "REFERENCE", "RECORD_STATUSES", "REPORTED_STATUSES", "MethodRecord", "ParamsRecord",
    "TraceRecord", "ResidualRecord", "CaseRecord", "IdentifyRecord", "Cell", "RECORD_KINDS", "cell_rows", "columns",
    "frame_of", "frames", "CellKey", "cell_key", "first_repeat", "read_raw",
    "failed_record", "is_reported", "reported_mask",
]


NON_NEGATIVE = ("seconds", "iterations", "residual_evals", "jacobian_evals", "pose_evals",
                "rmse", "mae", "std", "max", "train_rmse")
"""The record fields that are finite and ≥ 0 in every reported record (the run folder's validation)."""


def cell_problems(cell: Cell) -> list[str]:
    """What the run folder's validation (:func:`bench.storage.run_folder.validate_run`) would refuse in the rows of
    this one cell: an unknown status, and in a reported record a field of :data:`NON_NEGATIVE` that is no finite
    number ≥ 0, no parameters, or a trace without ``iterations + 1`` rows."""
    record = cell.record
    if record.status not in RECORD_STATUSES:
        return [f"status {record.status!r} is none of {', '.join(RECORD_STATUSES)}"]
    if record.status not in REPORTED_STATUSES:
        return []
    problems = [f"{name} = {getattr(record, name)!r} is no finite number ≥ 0" for name in NON_NEGATIVE
                if not (math.isfinite(getattr(record, name)) and getattr(record, name) >= 0)]
    if cell.params is None:
        problems.append("it has no parameters")
    if record.method != BEFORE and len(cell.traces) != record.iterations + 1:
        problems.append(f"its trace has {len(cell.traces)} rows for {record.iterations} iterations")
    return problems


def checked_cell(cell: Cell) -> Cell:
    """``cell``, or where :func:`cell_problems` finds something, the cell failed with what was found (its record
    ``failed``, without parameters, trace or residuals; a ``before`` cell keeps its case's split and optimum), so that
    one bad cell fails alone and the run's other cells are committed."""
    problems = cell_problems(cell)
    if not problems:
        return cell
    record = cell.record
    residuals, jacobians, poses = (max(0, value) if math.isfinite(value) else 0
                                   for value in (record.residual_evals, record.jacobian_evals, record.pose_evals))
    seconds = record.seconds if math.isfinite(record.seconds) and record.seconds >= 0 else 0.0
    failed = MethodRecord(record.method, record.paper_id, record.case, record.stop_rule, FAILED,
                          f"its record fails the run folder's checks: {'; '.join(problems[:3])}", seconds, 0, residuals,
                          jacobians, poses, repeat=record.repeat)
    return replace(cell, record=failed, params=None, traces=(), residuals=())
