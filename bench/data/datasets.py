"""Data sets: the RobotCali files (xlsx or CSV) and the embedded synthetic IRB 120.

A file with a column ``L`` holds cable readings (the cable model; its ``x, y, z``, if any, are the
controller's); a file with ``x, y, z`` and no ``L`` holds laser-tracker readings of the tool point (the
position model, ``--model position``) and, with ``qw, qx, qy, qz``, of the tool frame's orientation too (a
6-DoF probe: the pose model, ``--model pose``): ``Dataset.models`` says which models a file supports.

A :class:`Dataset` holds joint angles ``q: (N, n)`` (radians), cable lengths ``(N,)`` (mm),
optionally the controller's flange positions ``(N, 3)`` and, for synthetic data, the
known truth. Calibration uses ``q`` and ``L`` only; ``x, y, z`` serve to flag suspicious
rows.

Bad input raises :class:`DataError`, one line naming the file, sheet, row and column:
an unreadable or misnamed file, duplicated or missing columns, joint columns the robot
does not have, cells that are not finite numbers or not plausible (``|q| > 720°``,
``L ≤ 0`` or ``L > 1 km``), angles that look like radians or lengths that look like
metres (:class:`DataOptions` reads such files), and a table of which a tenth or more
of the rows are exact copies. What is worth knowing but not wrong (a few copied rows,
rows whose ``x, y, z`` disagree with the nominal FK) is one summarised note per kind in
``Dataset.warnings``, bounded in size whatever the number of rows.
"""

from __future__ import annotations

import hashlib
import math
import re
import zipfile
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from functools import cached_property
from pathlib import Path
from typing import Any, Literal

import numpy as np
import pandas as pd
import torch

from kinematics import IRB120, DHTable, PoseSet, nominal_positions
from kinematics.simulate import (
    ROBOTCALI_ANCHOR_MM,
    ROBOTCALI_JOINT_RANGES_DEG,
    Truth,
    random_joint_angles,
    random_truth,
    simulate_cable_lengths,
    simulate_positions,
    simulate_rotations,
)

# A row whose controller position disagrees with nominal FK(q) by more than this is
# reported (RobotCali: 0.4 mm RMS from 0.1° rounding, max 1.2 mm, one corrupt row at 99 mm).
SUSPICIOUS_POSITION_MM = 5.0
SYNTHETIC_NOISE_MM = 0.05
SYNTHETIC_ROWS = 1042

ANGLE_UNITS = {"deg": math.pi / 180.0, "rad": 1.0}
"""Factor from each unit a file may hold joint angles in to radians."""
LENGTH_UNITS = {"mm": 1.0, "m": 1000.0}
"""Factor from each unit a file may hold lengths in to millimetres."""

ABSURD_ANGLE_RAD = 4 * math.pi
"""A joint angle beyond ±720° is no reading of a revolute joint (the IRB 120's axis 6 turns ±400°)."""
ABSURD_LENGTH_MM = 1e6
"""A cable length beyond 1 km is no reading of a cable encoder."""
UNIT_CHECK_MIN_ROWS = 10
"""Fewer rows than this say too little about units to refuse a file."""
RADIAN_LIKE_MIN_SPAN = 0.5
"""Angles all within ±2π look like radians only if some joint spans more than this (in the
file's numbers): degree data of a real calibration move joints by tens of degrees."""
METRE_LIKE_REACH_SHARE = 0.05
"""Cable lengths all below this share of the robot's reach look like metres."""
MILLIMETRE_LIKE_REACH_MULTIPLE = 20.0
"""Cable lengths given in metres that all exceed this multiple of the reach look like millimetres."""
DUPLICATE_SHARE_LIMIT = 0.10
"""From this share of exactly repeated rows on, a table is refused (``allow_duplicates`` accepts it)."""
SHOWN_ROWS = 5
"""Rows a summarised error or warning names before ``...``."""
BLOCK_ROWS = 100_000
"""Rows parsed (CSV) and checked against the nominal FK at a time, so that buffers stay small."""

_JOINT_COLUMN = re.compile(r"q(\d+)")
QUATERNION_COLUMNS = ("qw", "qx", "qy", "qz")
"""A tracker file's optional orientation of the tool frame (a 6-DoF probe), a unit quaternion, scalar first."""
UNIT_QUATERNION_TOLERANCE = 1e-3
"""A quaternion whose norm is off 1 by more than this is refused (rounding in a file is far smaller)."""
GROUP_COLUMNS = ("session", "group")
"""An optional column that names each row's measurement session (any text)."""
MIN_DETECTED_GROUP = 3
"""Runs of rows that share their wrist joints count as sessions only if the median run has at
least this many rows (random poses make every row a run of its own)."""
_ZIP_SIGNATURE = b"PK\x03\x04"
_OLE2_SIGNATURE = b"\xd0\xcf\x11\xe0\xa1\xb1\x1a\xe1"
_WORKBOOK_PART = "xl/workbook.xml"
_XLSX_SUFFIXES = (".xlsx", ".xlsm")
_CSV_SUFFIXES = (".csv", ".txt")


class DataError(ValueError):
    """A data file that cannot be used, with where and why."""


@dataclass(frozen=True)
class DataOptions:
    """How to read a data file that departs from the RobotCali format, and what to accept.

    ``angle_unit``: the unit of ``q1..qn`` in the file, ``"deg"`` (the format) or ``"rad"``.
    ``length_unit``: the unit of ``L`` and ``x, y, z``, ``"mm"`` (the format) or ``"m"``;
    either way the :class:`Dataset` holds radians and millimetres.
    ``allow_duplicates``: accept a table of which ``DUPLICATE_SHARE_LIMIT`` or more of the
    rows repeat an earlier row exactly (genuine repeated measurements); still reported.
    """

    angle_unit: Literal["deg", "rad"] = "deg"
    length_unit: Literal["mm", "m"] = "mm"
    allow_duplicates: bool = False

    def __post_init__(self) -> None:
        if self.angle_unit not in ANGLE_UNITS:
            raise ValueError(f"angle_unit must be one of {', '.join(ANGLE_UNITS)}, got {self.angle_unit!r}")
        if self.length_unit not in LENGTH_UNITS:
            raise ValueError(f"length_unit must be one of {', '.join(LENGTH_UNITS)}, got {self.length_unit!r}")


CABLE, POSITION, POSE = "cable", "position", "pose"
"""The measurement models a data set can support: cable lengths ``L``, tracker positions, or positions and
orientations (a 6-DoF probe)."""


@dataclass(frozen=True)
class Dataset:
    """The rows of one data set. ``lengths``: cable readings; ``measured``: laser-tracker readings of the
    tool point (a data set holds one of the two: :attr:`measurement`); ``xyz``: the controller's
    flange positions (a check, never a measurement)."""

    name: str
    q: torch.Tensor  # (N, n) radians
    lengths: torch.Tensor | None  # (N,) mm, cable lengths (None: a tracker data set)
    robot: DHTable = IRB120  # or a kinematics.chain.Chain
    xyz: torch.Tensor | None = None  # (N, 3) mm, controller-reported flange positions
    path: str | None = None
    sha256: str | None = None
    row_labels: tuple[str, ...] = ()  # where each row came from, e.g. "Sheet1 row 952"
    warnings: tuple[str, ...] = ()  # one summarised note per kind, each of bounded length
    truth: Truth | None = None
    noise_mm: float | None = None
    options: DataOptions | None = None  # how a file was read (None: synthetic)
    groups: tuple[str, ...] = ()  # each row's session (file column or detected runs); () for none
    group_source: str = "none"  # where the sessions come from: a column name, "detected" or "none"
    measured: torch.Tensor | None = None  # (N, 3) mm, laser-tracker readings of the tool point
    orientations: torch.Tensor | None = None  # (N, 3, 3), a 6-DoF probe's readings of the tool frame's rotation

    def __post_init__(self) -> None:
        if (self.lengths is None) == (self.measured is None):
            raise ValueError(f"data set {self.name!r}: give cable lengths or tracker positions, one of the two")
        if self.orientations is not None and self.measured is None:
            raise ValueError(f"data set {self.name!r}: orientations come with tracker positions")

    def __len__(self) -> int:
        return len(self.q)

    @property
    def measurement(self) -> str:
        """The richest measurement model the data support: ``"cable"``, ``"position"`` or ``"pose"``."""
        return self.models[0]

    @property
    def models(self) -> tuple[str, ...]:
        """The measurement models the data support: ``cable``; ``position``; or ``pose`` and ``position``."""
        if self.lengths is not None:
            return (CABLE,)
        return (POSE, POSITION) if self.orientations is not None else (POSITION,)

    def poses(self, rows: torch.Tensor | None = None) -> PoseSet:
        """The poses of every row, or of ``rows: (k,)`` only (the same values: the joint trigonometry
        is element-wise, so a case need not build the whole set)."""
        return PoseSet.from_angles(self.robot, self.q if rows is None else self.q[rows])

    @cached_property
    def content_sha256(self) -> str:
        """The sha256 of the joint angles and lengths as float64 (what the fits see), computed once."""
        digest = hashlib.sha256(self.q.double().contiguous().numpy().data)  # the buffer itself, no copy
        for readings in (self.lengths, self.measured, self.orientations):
            if readings is not None:
                digest.update(readings.double().contiguous().numpy().data)
        return digest.hexdigest()

    def describe(self) -> dict:
        """What a run folder records of the data (bounded in size: the warnings are summaries)."""
        return {"name": self.name, "path": self.path, "sha256": self.sha256, "rows": len(self),
                **({"measurement": self.measurement} if self.measured is not None else {}),
                "noise_mm": self.noise_mm, "options": asdict(self.options) if self.options else None,
                "truth": None if self.truth is None else self.truth.x.tolist(),
                "sessions": {"source": self.group_source, "count": len(set(self.groups))},
                "warnings": list(self.warnings)}


def joint_columns(robot: DHTable) -> list[str]:
    return [f"q{i + 1}" for i in range(robot.n_joints)]


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as file:
        for block in iter(lambda: file.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


@dataclass(frozen=True)
class _Rows:
    """Checked rows, in the file's units: of one sheet (or block of a CSV file), or all of them."""

    labels: list[str]  # where each row is in the file, e.g. "Sheet1 row 952" (the header is row 1)
    q: np.ndarray  # (N, n)
    lengths: np.ndarray | None  # (N,); None: a tracker file, whose x, y, z are the readings
    xyz: np.ndarray | None  # (N, 3)
    groups: list[str] | None = None  # the file's session/group column, as text
    quaternions: np.ndarray | None = None  # (N, 4) w, x, y, z of a tracker file's orientations

    @classmethod
    def joined(cls, parts: list[_Rows]) -> _Rows:
        """The rows of ``parts`` one after the other (``xyz`` and groups only if every part has them)."""
        has_xyz = all(part.xyz is not None for part in parts)
        has_groups = all(part.groups is not None for part in parts)
        has_quaternions = all(part.quaternions is not None for part in parts)
        return cls([label for part in parts for label in part.labels], np.concatenate([part.q for part in parts]),
                   np.concatenate([part.lengths for part in parts]) if parts[0].lengths is not None else None,
                   np.concatenate([part.xyz for part in parts]) if has_xyz else None,
                   [g for part in parts for g in (part.groups or [])] if has_groups else None,
                   np.concatenate([part.quaternions for part in parts]) if has_quaternions else None)


def _check_file(path: Path, sheet: str | None) -> None:
    """Refuses, before any parsing, what is no data file: a directory, an unknown suffix, a
    missing or empty file, a sheet asked of a CSV file, a zip archive named CSV, and an ``.xlsx``
    that is no zip archive (saying what it is instead), a damaged one or one without a workbook."""
    if path.is_dir():
        raise DataError(f"{path}: is a directory, not a data file (give an .xlsx or .csv file)")
    suffix = path.suffix.lower()
    if suffix not in _XLSX_SUFFIXES + _CSV_SUFFIXES:
        raise DataError(f"{path}: unsupported file type {repr(suffix) if suffix else '(no suffix)'}; "
                        f"use .xlsx or .csv")
    if not path.exists():
        raise DataError(f"{path}: file not found")
    if path.stat().st_size == 0:
        raise DataError(f"{path}: the file is empty (0 bytes)")
    with path.open("rb") as file:
        start = file.read(64)
    if suffix in _CSV_SUFFIXES:
        if sheet is not None:
            raise DataError(f"{path}: a sheet ({sheet!r}) was asked for, but this is a CSV file "
                            "(--sheet applies to .xlsx files)")
        if start.startswith(_ZIP_SIGNATURE):
            raise DataError(f"{path}: a zip archive, not CSV text (an .xlsx workbook renamed to {suffix}?)")
    else:
        _check_workbook(path, start)


def _check_workbook(path: Path, start: bytes) -> None:
    """An ``.xlsx`` file, whose first bytes are ``start``, must be a zip archive holding a workbook."""
    if not start.startswith(_ZIP_SIGNATURE):
        raise DataError(f"{path}: not an .xlsx workbook (an .xlsx file is a zip archive): {_what_it_is(start)}")
    try:
        with zipfile.ZipFile(path) as archive:
            parts = set(archive.namelist())
    except zipfile.BadZipFile as err:
        raise DataError(f"{path}: a damaged .xlsx workbook, its zip archive cannot be read ({err}); "
                        f"was it cut short?") from None
    if _WORKBOOK_PART not in parts:
        raise DataError(f"{path}: a zip archive, but not an .xlsx workbook (it has no {_WORKBOOK_PART}; "
                        f"another format renamed, such as .ods or .docx?)")


def _what_it_is(start: bytes) -> str:
    """A guess at a file from its first bytes, for a file that should have been a zip archive."""
    if start.startswith(_OLE2_SIGNATURE):
        return "an OLE2 file, i.e. an old .xls workbook or a password-protected workbook; save it as .xlsx"
    try:
        text = start.decode("utf-8")
    except UnicodeDecodeError:
        return f"it starts with the bytes {start[:8].hex(' ')}"
    first_line = text.splitlines()[0] if text.strip() else text
    return f"a text file starting {first_line[:40]!r} (a CSV file renamed? give it the .csv suffix)"


def _blank(cell: object) -> bool:
    return cell is None or (isinstance(cell, float) and math.isnan(cell)) or str(cell).strip() == ""


def _columns(header: list, where: str, robot: DHTable) -> dict[str, int]:
    """The 0-based positions of the columns to read, by name: ``q1..qn``, ``L`` and, when all
    three are present, ``x, y, z``. Names are stripped of surrounding spaces. Raises
    :class:`DataError` for a name given twice, a missing column and a joint column the robot
    does not have."""
    names = ["" if _blank(cell) else str(cell).strip() for cell in header]
    positions: dict[str, list[int]] = {}
    for position, name in enumerate(names):
        if name:
            positions.setdefault(name, []).append(position)
    for name, at in positions.items():
        if len(at) > 1:
            spelled = ", ".join(f"{i + 1} ({str(header[i])!r})" if str(header[i]) != name else str(i + 1) for i in at)
            raise DataError(f"{where}: column {name!r} appears {len(at)} times (columns {spelled}); "
                            f"rename or delete the copies so that it is clear which one holds the data")
    tracker = "L" not in positions and all(c in positions for c in ("x", "y", "z"))  # x, y, z are the readings
    needed = joint_columns(robot) + ([] if tracker else ["L"])
    missing = [c for c in needed if c not in positions]
    if missing:
        reading = "; without L, its x, y, z are read as laser-tracker positions" if tracker else ""
        raise DataError(f"{where}: missing column(s) {', '.join(missing)} (found: {', '.join(n for n in names if n)})"
                        f"{reading}")
    foreign = [n for n in positions if (m := _JOINT_COLUMN.fullmatch(n)) and not 1 <= int(m.group(1)) <= robot.n_joints]
    if foreign:
        raise DataError(f"{where}: joint column(s) {', '.join(foreign)}, but robot {robot.name!r} has {robot.n_joints} "
                        f"joints (q1..q{robot.n_joints}); give the robot the data was measured on (--robot)")
    used = needed + (["x", "y", "z"] if all(c in positions for c in ("x", "y", "z")) else [])
    quaternion = [c for c in QUATERNION_COLUMNS if c in positions]
    if quaternion and (len(quaternion) < len(QUATERNION_COLUMNS) or not tracker):
        missing = [c for c in QUATERNION_COLUMNS if c not in positions]
        why = f"missing {', '.join(missing)}" if missing else "a cable file (it has L) takes no orientations"
        raise DataError(f"{where}: orientation column(s) {', '.join(quaternion)}, but {why} (an orientation is the "
                        f"unit quaternion qw, qx, qy, qz beside a tracker's x, y, z)")
    if quaternion:
        used += list(QUATERNION_COLUMNS)
    group = [c for c in GROUP_COLUMNS if c in positions]
    if len(group) > 1:
        raise DataError(f"{where}: both a 'session' and a 'group' column; keep the one that names the sessions")
    return {name: positions[name][0] for name in used + group}


def _cell_text(cell: object) -> str:
    return "an empty cell" if _blank(cell) else f"{cell!r}, not a finite number"


def _numeric(frame: pd.DataFrame, columns: list[str], where: str, raw_column: Callable[[str], pd.Series]) -> np.ndarray:
    """``(N, k)``: the columns as float64, or an error naming the first bad cell.

    ``frame`` is indexed by file row; ``raw_column(name)`` gives a column's cells as the file
    spells them, indexed alike (read only on the error path, to quote the bad cell)."""
    out = np.empty((len(frame), len(columns)))
    for j, column in enumerate(columns):
        cells = frame[column]
        numeric = pd.api.types.is_numeric_dtype(cells) and not pd.api.types.is_bool_dtype(cells)
        values = cells.to_numpy(dtype=float) if numeric else pd.to_numeric(cells, errors="coerce").to_numpy(dtype=float)
        bad = ~np.isfinite(values)
        if bad.any():
            row = frame.index[int(np.argmax(bad))]
            raise DataError(f"{where}, row {row}, column {column!r}: {_cell_text(raw_column(column).loc[row])}")
        out[:, j] = values
    return out


def _checked_rows(frame: pd.DataFrame, columns: list[str], sheet: str, where: str,
                  raw_column: Callable[[str], pd.Series], options: DataOptions) -> _Rows:
    """The rows of one sheet as numbers, each cell checked: finite, ``|q| ≤ 720°``, ``0 < L ≤ 1 km``."""
    joints = [c for c in columns if _JOINT_COLUMN.fullmatch(c)]
    q = _numeric(frame, joints, where, raw_column)
    lengths = _numeric(frame, ["L"], where, raw_column)[:, 0] if "L" in columns else np.ones(len(frame))
    rows = frame.index.to_numpy()
    if (lengths <= 0).any():
        i = int(np.argmax(lengths <= 0))
        raise DataError(f"{where}, row {rows[i]}, column 'L': cable length {lengths[i]} must be positive")
    angle_limit = ABSURD_ANGLE_RAD / ANGLE_UNITS[options.angle_unit]
    if (np.abs(q) > angle_limit).any():
        i, j = divmod(int(np.argmax(np.abs(q) > angle_limit)), q.shape[1])
        raise DataError(f"{where}, row {rows[i]}, column {joints[j]!r}: {q[i, j]:g} {options.angle_unit} is not a "
                        f"plausible joint angle (|q| > 720 degrees)")
    length_limit = ABSURD_LENGTH_MM / LENGTH_UNITS[options.length_unit]
    if (lengths > length_limit).any():
        i = int(np.argmax(lengths > length_limit))
        raise DataError(f"{where}, row {rows[i]}, column 'L': {lengths[i]:g} {options.length_unit} is not a "
                        f"plausible cable length (L > 1e6 mm)")
    xyz = _numeric(frame, ["x", "y", "z"], where, raw_column) if "x" in columns else None
    prefix = f"{sheet} row " if sheet else "row "
    group = next((c for c in GROUP_COLUMNS if c in columns), None)
    groups = None
    if group is not None:
        cells = frame[group]
        empty = cells.map(_blank).to_numpy()
        if empty.any():
            row = frame.index[int(np.argmax(empty))]
            raise DataError(f"{where}, row {row}, column {group!r}: an empty cell (every row needs its {group})")
        groups = [_group_text(cell) for cell in cells.tolist()]
    quaternions = None
    if "qw" in columns:
        quaternions = _numeric(frame, list(QUATERNION_COLUMNS), where, raw_column)
        norm = np.linalg.norm(quaternions, axis=1)
        off = np.abs(norm - 1.0) > UNIT_QUATERNION_TOLERANCE
        if off.any():
            i = int(np.argmax(off))
            raise DataError(f"{where}, row {rows[i]}, columns qw, qx, qy, qz: the orientation is no unit quaternion "
                            f"(norm {norm[i]:.6g})")
        quaternions = quaternions / norm[:, None]
    return _Rows([prefix + str(row) for row in rows.tolist()], q, lengths if "L" in columns else None, xyz, groups,
                 quaternions)


def _group_text(cell: object) -> str:
    """A session/group cell as a label (``3.0`` read from a spreadsheet is ``"3"``)."""
    if isinstance(cell, float) and cell.is_integer():
        return str(int(cell))
    return str(cell).strip()


_CSV_READ = {"keep_default_na": False, "skipinitialspace": True, "skip_blank_lines": False}
"""How every CSV read parses: only an empty cell is missing, blank lines stay rows (so that
row ``i`` of a frame is line ``i + 2`` of the file)."""


def _read_csv(path: Path, robot: DHTable, options: DataOptions) -> list[_Rows]:
    """The rows of a CSV file, in blocks of ``BLOCK_ROWS``. Numeric columns are parsed as
    float64 by pandas' C parser (no Python object per cell); only on the error path is the bad
    column read again as text, to quote the cell."""
    where = str(path)

    def raw_column(name: str) -> pd.Series:
        cells = pd.read_csv(path, usecols=[columns[name]], dtype=str, **_CSV_READ).iloc[:, 0]
        return cells.set_axis(cells.index + 2)

    parts = []
    try:
        header = pd.read_csv(path, header=None, nrows=1, dtype=str, **_CSV_READ).iloc[0].tolist()
        columns = _columns(header, where, robot)
        names = sorted(columns, key=columns.__getitem__)  # as usecols returns them: in file order
        with pd.read_csv(path, usecols=sorted(columns.values()), na_values=[""], chunksize=BLOCK_ROWS,
                         **_CSV_READ) as blocks:
            for block in blocks:  # indexed 0, 1, ... across the blocks
                block.columns = names
                block.index += 2
                blank = block.isna().all(axis=1).to_numpy()
                if not blank.all():
                    parts.append(_checked_rows(block[~blank], list(columns), "", where, raw_column, options))
    except UnicodeDecodeError:
        raise DataError(f"{path}: not UTF-8 text; save the file as UTF-8 CSV") from None
    except pd.errors.EmptyDataError:
        raise DataError(f"{path}: the file is empty") from None
    except pd.errors.ParserError as err:
        raise DataError(f"{path}: not a readable CSV file ({str(err).strip()})") from None
    return parts


def _read_xlsx(path: Path, robot: DHTable, sheet: str | None, options: DataOptions) -> list[_Rows]:
    """The rows of every non-empty sheet of a workbook (or of ``sheet`` only), in sheet order.

    A sheet's first non-blank row is its header. pandas reads it with python-calamine (Rust: 10 ms for RobotCali-new's
    1042 rows against 160 ms with openpyxl, the same values of the same types, tests/test_data.py; pandas makes it
    its default engine in a future version)."""
    try:
        with pd.ExcelFile(path, engine="calamine") as book:
            names = [str(name) for name in book.sheet_names]
            if sheet is not None and sheet not in names:
                raise DataError(f"{path}: no sheet {sheet!r}; the workbook's sheets are {', '.join(map(repr, names))}")
            raws = {name: pd.read_excel(book, sheet_name=name, header=None, dtype=object)
                    for name in ([sheet] if sheet else names)}
    except DataError:
        raise
    except ImportError as err:  # an environment installed before calbench needed python-calamine
        raise DataError(f"{path}: reading .xlsx needs python-calamine ({err}); pip install python-calamine, "
                        f"or save the sheet as .csv") from None
    except Exception as err:  # the engine's many zip, XML and value errors of a broken workbook
        raise DataError(f"{path}: a zip archive, but not a readable .xlsx workbook "
                        f"({type(err).__name__}: {err})") from None
    parts = []
    for name, raw in raws.items():
        where = f"{path}, sheet {name!r}"
        raw = raw.set_axis(raw.index + 1).dropna(how="all")  # index: the file's 1-based rows
        if len(raw) < 2:
            if sheet is not None:
                raise DataError(f"{where}: the sheet is empty")
            continue
        columns = _columns(raw.iloc[0].tolist(), where, robot)
        frame = raw.iloc[1:, list(columns.values())].set_axis(list(columns), axis=1)
        parts.append(_checked_rows(frame, list(columns), name, where, frame.__getitem__, options))  # cells as read
    return parts


def _read(path: Path, robot: DHTable, sheet: str | None, options: DataOptions) -> _Rows:
    """Every checked row of a data file (the checks of :func:`_check_file` and of each cell)."""
    _check_file(path, sheet)
    csv = path.suffix.lower() in _CSV_SUFFIXES
    parts = _read_csv(path, robot, options) if csv else _read_xlsx(path, robot, sheet, options)
    if not parts:
        raise DataError(f"{path}: no data rows (every sheet is empty)")
    return _Rows.joined(parts)


def _check_units(path: Path, q: np.ndarray, lengths: np.ndarray | None, robot: DHTable, options: DataOptions) -> None:
    """Refuses a table whose numbers look like another unit than ``options`` says: angles
    that look like radians (every ``|q| ≤ 2π``, some joint spanning more than
    ``RADIAN_LIKE_MIN_SPAN``), cable lengths that look like metres (all below
    ``METRE_LIKE_REACH_SHARE`` of the reach) or, read as metres, like millimetres.
    ``q: (N, n)``, ``lengths: (N,)`` in the file's units (``None``, a tracker file: the angles only)."""
    if len(q) < UNIT_CHECK_MIN_ROWS:
        return
    if options.angle_unit == "deg":
        largest, spans = max(float(q.max()), -float(q.min())), q.max(axis=0) - q.min(axis=0)
        joint = int(np.argmax(spans))
        if largest <= 2 * math.pi and spans[joint] > RADIAN_LIKE_MIN_SPAN:
            raise DataError(f"{path}: the joint angles look like radians, the format is degrees: every |q| is at "
                            f"most {largest:.3g} (≤ 2π) while q{joint + 1} spans {spans[joint]:.3g}; if the file "
                            f"holds radians, read it with angle_unit='rad' (--angle-unit rad)")
    reach = robot.reach
    if lengths is None:
        return
    if options.length_unit == "mm" and lengths.max() < METRE_LIKE_REACH_SHARE * reach:
        raise DataError(f"{path}: the cable lengths look like metres, the format is millimetres: the longest L is "
                        f"{lengths.max():.4g} while robot {robot.name!r} reaches {reach:.0f} mm; if L (and x, y, z) "
                        f"are in metres, read the file with length_unit='m' (--length-unit m)")
    if options.length_unit == "m" and lengths.min() * LENGTH_UNITS["m"] > MILLIMETRE_LIKE_REACH_MULTIPLE * reach:
        raise DataError(f"{path}: the cable lengths look like millimetres, not metres: the shortest L is "
                        f"{lengths.min():.4g} m while robot {robot.name!r} reaches {reach / 1000:.3g} m; "
                        f"read the file without length_unit='m' (--length-unit m)")


def _shown(items: list[str], total: int) -> str:
    return ", ".join(items) + (", ..." if total > len(items) else "")


def _repeated_rows(table: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The rows of ``table: (N, k)`` that equal an earlier row exactly, and for each the first
    row it equals: ``(c,), (c,)`` indices. Rows are matched by a 64-bit hash of their values,
    then compared exactly (a hash collision, odds about N²/2⁶⁵, could only hide a copy).
    ``table`` must hold no ``-0.0`` (it would hash apart from ``0.0``)."""
    hashes = pd.util.hash_pandas_object(pd.DataFrame(table, copy=False), index=False).to_numpy()  # (N,)
    seen_before = pd.Series(hashes).duplicated().to_numpy()
    candidates = np.flatnonzero(seen_before)
    if len(candidates) == 0:
        return candidates, candidates
    first_of_hash = np.flatnonzero(~seen_before)  # in order of first appearance, as factorize's codes
    originals = first_of_hash[pd.factorize(hashes)[0][candidates]]
    exact = (table[candidates] == table[originals]).all(axis=1)
    return candidates[exact], originals[exact]


def _duplicate_rows(path: Path, rows: _Rows, options: DataOptions) -> list[str]:
    """A note on rows that repeat an earlier row exactly (the same ``q`` and ``L``), or an error
    from ``DUPLICATE_SHARE_LIMIT`` of the rows on unless ``options.allow_duplicates``. A joint
    configuration measured again with another cable length is no copy."""
    readings = rows.lengths if rows.lengths is not None else rows.xyz
    assert readings is not None  # a tracker file has x, y, z (_columns)
    table = np.column_stack([rows.q, readings])  # (N, n + 1 or n + 3)
    table += 0.0  # -0.0 becomes 0.0, equal as a number
    copies, originals = _repeated_rows(table)
    if len(copies) == 0:
        return []
    labels = rows.labels
    examples = _shown([f"{labels[i]} = {labels[j]}" for i, j in zip(copies[:SHOWN_ROWS], originals)], len(copies))
    share = len(copies) / len(labels)
    summary = (f"{path}: {len(copies)} of {len(labels)} rows ({share:.0%}) repeat an earlier row exactly "
               f"(same q and L): {examples}")
    if share >= DUPLICATE_SHARE_LIMIT and not options.allow_duplicates:
        raise DataError(f"{summary}; a case would put copies in training and validation; if they are genuine "
                        f"repeated measurements, pass allow_duplicates=True (--allow-duplicates)")
    return [f"{summary}; a case may put copies in training and validation"]


def _position_notes(dataset: Dataset) -> list[str]:
    """One note on the rows whose ``x, y, z`` are more than ``SUSPICIOUS_POSITION_MM`` from the
    nominal FK (computed in blocks of ``BLOCK_ROWS`` poses, so memory stays bounded)."""
    if dataset.xyz is None:
        return []
    offset = torch.cat([
        (nominal_positions(PoseSet.from_angles(dataset.robot, dataset.q[start:start + BLOCK_ROWS]))
         - dataset.xyz[start:start + BLOCK_ROWS]).norm(dim=1)
        for start in range(0, len(dataset), BLOCK_ROWS)
    ])  # (N,)
    far = torch.nonzero(offset > SUSPICIOUS_POSITION_MM).flatten().tolist()
    if not far:
        return []
    examples = _shown([f"{dataset.row_labels[i]} (data row {i}) {float(offset[i]):.1f} mm" for i in far[:SHOWN_ROWS]],
                      len(far))
    return [(f"{dataset.path}: {len(far)} row(s) with x, y, z more than {SUSPICIOUS_POSITION_MM:g} mm from the "
             f"nominal FK of their joint angles (typical: < 1.5 mm): {examples}; calibration uses q and L only, "
             f"the rows are kept")]


def load_table(path: str | Path, robot: DHTable = IRB120, sheet: str | None = None,
               min_rows: int = 1, options: DataOptions = DataOptions()) -> Dataset:
    """Reads RobotCali-style data: columns ``q1..qn`` (degrees), ``L`` (mm), optional ``x, y, z`` (mm).

    An ``.xlsx`` file is read from every non-empty sheet (or only ``sheet``), in sheet order;
    a CSV file has the same columns. ``options`` reads other units and accepts repeated rows.
    Every check of the module docstring applies; a failed one raises :class:`DataError` with
    the file, sheet, row (1-based, the header being row 1) and column. ``Dataset.warnings``
    holds at most one note on copied rows and one on rows whose ``x, y, z`` disagree with the
    nominal FK by more than ``SUSPICIOUS_POSITION_MM``.
    """
    path = Path(path)
    rows = _read(path, robot, sheet, options)
    _check_units(path, rows.q, rows.lengths, robot, options)
    if len(rows.q) < min_rows:
        raise DataError(f"{path}: {len(rows.q)} data rows, the experiment needs at least {min_rows}")
    notes = _duplicate_rows(path, rows, options)
    to_mm = LENGTH_UNITS[options.length_unit]
    xyz = torch.from_numpy(rows.xyz * to_mm) if rows.xyz is not None else None
    cable = rows.lengths is not None
    dataset = Dataset(
        name=path.stem, q=torch.from_numpy(rows.q * ANGLE_UNITS[options.angle_unit]),
        lengths=torch.from_numpy(rows.lengths * to_mm) if rows.lengths is not None else None, robot=robot,
        xyz=xyz if cable else None, measured=None if cable else xyz, orientations=_rotations(rows.quaternions),
        path=str(path), sha256=_sha256(path), row_labels=tuple(rows.labels), options=options,
    )
    if rows.groups is not None:
        groups, source = tuple(rows.groups), "column"
    else:
        detected = detect_sessions(rows.q)
        groups, source = (detected, "detected") if detected else ((), "none")
    return replace(dataset, warnings=tuple(notes + _position_notes(dataset)), groups=groups, group_source=source)


def _rotations(quaternions: np.ndarray | None) -> torch.Tensor | None:
    """``(N, 4)`` unit quaternions (w, x, y, z) → ``(N, 3, 3)`` rotations (scipy's convention is x, y, z, w)."""
    if quaternions is None:
        return None
    from scipy.spatial.transform import Rotation

    return torch.from_numpy(Rotation.from_quat(quaternions[:, [1, 2, 3, 0]]).as_matrix())


def detect_sessions(q: np.ndarray) -> tuple[str, ...]:
    """Sessions of a file without a session column: runs of consecutive rows that share the
    values of every joint after the third (the wrist held still while the arm moves, as in
    RobotCali), named ``"run 1"``, ``"run 2"``, …; ``()`` when the robot has at most three
    joints or the median run is shorter than :data:`MIN_DETECTED_GROUP` rows."""
    if q.shape[1] <= 3 or len(q) == 0:
        return ()
    wrist = q[:, 3:]
    starts = np.concatenate([[True], (wrist[1:] != wrist[:-1]).any(axis=1)])  # (N,)
    run = np.cumsum(starts)  # 1-based run number per row
    if np.median(np.bincount(run)[1:]) < MIN_DETECTED_GROUP:
        return ()
    return tuple(f"run {k}" for k in run.tolist())


def synthetic_dataset(seed: int = 0, rows: int = SYNTHETIC_ROWS, noise_mm: float = SYNTHETIC_NOISE_MM,
                      robot: DHTable = IRB120, outlier_share: float = 0.0, outlier_mm: float = 5.0,
                      name: str = "synthetic", simulator: Simulator | None = None) -> Dataset:
    """The embedded default: a seeded IRB 120 with known true deviations (``random_truth``:
    0.8 mm / 0.2° sigma), a RobotCali-like anchor and joint ranges (wrist barely excited,
    as on the real data), and Gaussian cable noise of ``noise_mm``. The controller's
    ``x, y, z`` are the nominal FK, as a real controller reports.

    ``outlier_share`` of the rows (rounded; drawn after the noise, so the other rows are those of
    the outlier-free set) get a gross error of random sign and size ``outlier_mm·(1 + U(0, 1))``
    (a cable that slipped or snagged); their row labels say ``(outlier)``.

    ``simulator`` (:class:`Simulator`): another arm, sensor or truth (the scenarios of other robots);
    ``robot`` is then the kinematics calibrated, which may be another parameterisation than the truth's."""
    if not 0 <= outlier_share < 0.5:
        raise ValueError(f"the outlier share must be in [0, 0.5), got {outlier_share}")
    generator = torch.Generator().manual_seed(10_000 + seed)
    if simulator is not None:
        return simulator.dataset(robot, generator, rows, noise_mm, name)
    truth = random_truth(robot, generator)
    ranges = ROBOTCALI_JOINT_RANGES_DEG if robot.n_joints == 6 else [(-90, 90)] * robot.n_joints
    q = random_joint_angles(rows, ranges, generator)
    lengths = simulate_cable_lengths(robot, q, truth, noise_mm, generator)
    labels = [f"row {i}" for i in range(rows)]
    outliers = round(outlier_share * rows)
    if outliers:
        where = torch.randperm(rows, generator=generator)[:outliers]
        sign = torch.randint(0, 2, (outliers,), generator=generator, dtype=torch.float64) * 2 - 1
        size = outlier_mm * (1 + torch.rand(outliers, generator=generator, dtype=torch.float64))
        lengths = lengths.index_add(0, where, sign * size)
        for i in where.tolist():
            labels[i] += " (outlier)"
    xyz = nominal_positions(PoseSet.from_angles(robot, q))
    return Dataset(
        name=name, q=q, lengths=lengths, robot=robot, xyz=xyz, path=None, sha256=None,
        row_labels=tuple(labels), truth=truth, noise_mm=noise_mm,
    )


@dataclass(frozen=True)
class Simulator:
    """A synthetic data source beyond the IRB 120 cable default.

    ``truth_robot``: the kinematics the truth is drawn in and the data made with (``None``: the robot
    calibrated); ``measurement``: ``"cable"`` (port ``anchor``, mm), ``"position"`` (a tracker reading the
    tool point, noise per coordinate) or ``"pose"`` (a 6-DoF probe: the point and the tool frame's rotation,
    ``orientation_noise_deg`` per axis); ``ranges_deg``: each joint's range of motion; ``frame``: truth
    parameters set outright (mm, rad; e.g. where the tracker stands)."""

    truth_robot: Any = None
    measurement: str = CABLE
    ranges_deg: tuple[tuple[float, float], ...] = ()
    anchor: tuple[float, float, float] = ROBOTCALI_ANCHOR_MM
    frame: tuple[tuple[str, float], ...] = ()
    orientation_noise_deg: float = 0.01  # a 6-DoF probe's orientation noise per axis (the pose model)

    def dataset(self, robot: DHTable, generator: torch.Generator, rows: int, noise_mm: float, name: str) -> Dataset:
        true_robot = robot if self.truth_robot is None else self.truth_robot
        cable = self.measurement == CABLE
        truth = random_truth(true_robot, generator, anchor=self.anchor if cable else None, frame=dict(self.frame))
        ranges = self.ranges_deg or [(-90, 90)] * robot.n_joints
        q = random_joint_angles(rows, ranges, generator)
        simulate = simulate_cable_lengths if cable else simulate_positions
        readings = simulate(true_robot, q, truth, noise_mm, generator)
        rotations = (simulate_rotations(true_robot, q, truth, math.radians(self.orientation_noise_deg), generator)
                     if self.measurement == POSE else None)
        if self.truth_robot is not None:
            truth = replace(truth, robot=true_robot)
        return Dataset(name=name, q=q, lengths=readings if cable else None, robot=robot,
                       measured=None if cable else readings, orientations=rotations,
                       row_labels=tuple(f"row {i}" for i in range(rows)), truth=truth, noise_mm=noise_mm)


def load_dataset(spec: str, robot: DHTable = IRB120, sheet: str | None = None, seed: int = 0,
                 min_rows: int = 1, options: DataOptions = DataOptions(), truth: str | Path | None = None) -> Dataset:
    """``"synthetic"`` or a path to an ``.xlsx``/``.csv`` file (:func:`load_table`), with the known
    truth of a ``truth`` file if given (:func:`kinematics.truth.load_truth`).

    The synthetic set has no file and its own truth, so a sheet, units other than the defaults or
    a truth file are an error there."""
    if spec == "synthetic":
        if sheet is not None or (options.angle_unit, options.length_unit) != ("deg", "mm") or truth is not None:
            raise DataError("--sheet, --angle-unit, --length-unit and --truth apply to data files, not to the "
                            "synthetic set (which has its own truth)")
        return synthetic_dataset(seed=seed, robot=robot)
    dataset = load_table(spec, robot=robot, sheet=sheet, min_rows=min_rows, options=options)
    if truth is None:
        return dataset
    from kinematics.truth import load_truth

    return replace(dataset, truth=load_truth(truth, robot))
