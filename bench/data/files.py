"""Reading data files as they come: CSV and workbooks (python-calamine), their columns matched to the robot's
joints, every cell checked, with errors that name the file, sheet, row and column (:class:`DataError`). What the
rows mean (units, sessions, the data set) is :mod:`bench.data.datasets`'."""

from __future__ import annotations

import hashlib
import math
import re
import zipfile
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Literal

import numpy as np
import pandas as pd

from bench.data.reflectors import file_spelling, is_reflector_column, reflector_problem
from kinematics import DHTable

ANGLE_UNITS = {"deg": math.pi / 180.0, "rad": 1.0}
"""Factor from each unit a file may hold joint angles in to radians."""


LENGTH_UNITS = {"mm": 1.0, "m": 1000.0}
"""Factor from each unit a file may hold lengths in to millimetres."""


ABSURD_ANGLE_RAD = 4 * math.pi
"""A joint angle beyond ±720° is no reading of a revolute joint (the IRB 120's axis 6 turns ±400°)."""


ABSURD_LENGTH_MM = 1e6
"""A cable length beyond 1 km is no reading of a cable encoder."""


BLOCK_ROWS = 100_000
"""Rows parsed (CSV) and checked against the nominal FK at a time, so that buffers stay small."""


_JOINT_COLUMN = re.compile(r"q(\d+)")


QUATERNION_COLUMNS = ("qw", "qx", "qy", "qz")
"""A tracker file's optional orientation of the tool frame (a 6-DoF probe), a unit quaternion, scalar first."""
ORIENTATION_COLUMNS = {"quat": QUATERNION_COLUMNS, "rotvec": ("rx", "ry", "rz"), "rpy": ("roll", "pitch", "yaw"),
                       "matrix": tuple(f"r{i}{j}" for i in (1, 2, 3) for j in (1, 2, 3))}
"""A tracker file's orientation in each form ``--orientation`` names: a unit quaternion (w first), a rotation vector
(axis × angle, in the file's angle unit), roll-pitch-yaw (ROS's fixed axes: roll about x, then pitch about y, then
yaw about z, ``R = Rz(yaw) Ry(pitch) Rx(roll)``, in the angle unit) or the rotation matrix by rows."""
ROTATION_MATRIX_TOLERANCE = 1e-3
"""A rotation matrix whose ``RᵀR`` is off the identity by more than this in some entry, or whose determinant is not
positive, is refused."""


UNIT_QUATERNION_TOLERANCE = 1e-3
"""A quaternion whose norm is off 1 by more than this is refused (rounding in a file is far smaller)."""


GROUP_COLUMNS = ("session", "group")
"""An optional column that names each row's measurement session (any text)."""
FORMAT_COLUMNS = ("L", "x", "y", "z", *(c for form in ORIENTATION_COLUMNS.values() for c in form), *GROUP_COLUMNS)
"""The format's columns besides the joints ``q1..qn`` (the targets of :attr:`DataOptions.columns`)."""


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
    ``allow_misfit``: accept a file in which many rows disagree with the nominal model (the share limits of
    :mod:`bench.data.datasets`: a nominal table far from the arm, a known bad session); still reported, and a row
    further off than the robot reaches is still refused.
    ``columns``: ``(name in the file, name in the format)`` pairs (``--columns``), e.g. a URDF's joint names to
    ``q1..qn``: the file is read as if its header said the format's names. ``orientation``: the form of a tracker
    file's orientation columns (:data:`ORIENTATION_COLUMNS`).
    """

    angle_unit: Literal["deg", "rad"] = "deg"
    length_unit: Literal["mm", "m"] = "mm"
    allow_duplicates: bool = False
    allow_misfit: bool = False
    columns: tuple[tuple[str, str], ...] = ()
    orientation: Literal["quat", "rotvec", "rpy", "matrix"] = "quat"

    def __post_init__(self) -> None:
        if self.orientation not in ORIENTATION_COLUMNS:
            raise ValueError(f"--orientation must be one of {', '.join(ORIENTATION_COLUMNS)}, got {self.orientation!r}")
        targets = [target for _, target in self.columns]
        repeated = sorted({t for t in targets if targets.count(t) > 1})
        if repeated:
            raise ValueError(f"--columns maps two file columns to {', '.join(repeated)}")
        unknown = [t for t in targets if not (_JOINT_COLUMN.fullmatch(t) or t in FORMAT_COLUMNS
                                              or is_reflector_column(t))]
        if unknown:
            raise ValueError(f"--columns maps to {', '.join(unknown)}, which the format does not have (its columns: "
                             f"q1..qn, {', '.join(FORMAT_COLUMNS)}, x1, y1, z1, ... of several reflectors)")
        if self.angle_unit not in ANGLE_UNITS:
            raise ValueError(f"angle_unit must be one of {', '.join(ANGLE_UNITS)}, got {self.angle_unit!r}")
        if self.length_unit not in LENGTH_UNITS:
            raise ValueError(f"length_unit must be one of {', '.join(LENGTH_UNITS)}, got {self.length_unit!r}")


def joint_columns(robot: DHTable) -> list[str]:
    return [f"q{i + 1}" for i in range(robot.n_joints)]


def file_sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as file:
        for block in iter(lambda: file.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


@dataclass(frozen=True)
class FileRows:
    """Checked rows, in the file's units: of one sheet (or block of a CSV file), or all of them."""

    labels: list[str]  # where each row is in the file, e.g. "Sheet1 row 952" (the header is row 1)
    q: np.ndarray  # (N, n)
    lengths: np.ndarray | None  # (N,); None: a tracker file, whose x, y, z are the readings
    xyz: np.ndarray | None  # (N, 3)
    groups: list[str] | None = None  # the file's session/group column, as text
    quaternions: np.ndarray | None = None  # (N, 4) w, x, y, z of a tracker file's orientations
    sheets: tuple[tuple[str, int], ...] = ()  # a workbook's: (where, row count) of each sheet read, in row order
    reflectors: np.ndarray | None = None  # (N, K, 3) the x1, y1, z1, ... of a tracker file with K reflectors

    @classmethod
    def joined(cls, parts: list[FileRows]) -> FileRows:
        """The rows of ``parts`` one after the other (``xyz`` and groups only if every part has them)."""
        has_xyz = all(part.xyz is not None for part in parts)
        has_groups = all(part.groups is not None for part in parts)
        has_quaternions = all(part.quaternions is not None for part in parts)
        return cls([label for part in parts for label in part.labels], np.concatenate([part.q for part in parts]),
                   np.concatenate([part.lengths for part in parts]) if parts[0].lengths is not None else None,
                   np.concatenate([part.xyz for part in parts]) if has_xyz else None,
                   [g for part in parts for g in (part.groups or [])] if has_groups else None,
                   np.concatenate([part.quaternions for part in parts]) if has_quaternions else None,
                   tuple(sheet for part in parts for sheet in part.sheets),
                   np.concatenate([part.reflectors for part in parts]) if parts[0].reflectors is not None else None)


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


def _orientation_columns(positions: dict, where: str, tracker: bool, orientation: str) -> list[str]:
    """The orientation columns of a header (``positions``: name → positions) in the form ``orientation`` names, all
    of them or none; ``[]`` without. Columns of another form, or some of the form, or any beside a cable file's ``L``
    are a :class:`DataError` that says which form the flag names."""
    form = ORIENTATION_COLUMNS[orientation]
    others = {name: [c for c in cols if c in positions]
              for name, cols in ORIENTATION_COLUMNS.items() if name != orientation}
    stray = next(((name, cols) for name, cols in others.items() if cols), None)
    if stray is not None:
        raise DataError(f"{where}: orientation column(s) {', '.join(stray[1])}, but --orientation is {orientation} "
                        f"({', '.join(form)}); for a {stray[0]} orientation give --orientation {stray[0]}")
    present = [c for c in form if c in positions]
    if present and (len(present) < len(form) or not tracker):
        missing = [c for c in form if c not in positions]
        why = f"missing {', '.join(missing)}" if missing else "a cable file (it has L) takes no orientations"
        raise DataError(f"{where}: orientation column(s) {', '.join(present)}, but {why} (a {orientation} "
                        f"orientation is {', '.join(form)} beside a tracker's x, y, z)")
    return list(form) if present else []


def _columns(header: list, where: str, robot: DHTable, renamed: tuple[tuple[str, str], ...] = (),
             orientation: str = "quat") -> dict[str, int]:
    """The 0-based positions of the columns to read, by name: ``q1..qn``, ``L`` and, when all
    three are present, ``x, y, z``. Names are stripped of surrounding spaces, then renamed by ``renamed``
    (:attr:`DataOptions.columns`). Raises :class:`DataError` for a name given twice, a missing column, a joint column
    the robot does not have and a renamed column the file lacks."""
    names = ["" if _blank(cell) else str(cell).strip() for cell in header]
    absent = [old for old, _ in renamed if old not in names]
    if absent:
        raise DataError(f"{where}: --columns names {', '.join(map(repr, absent))}, which the file does not have "
                        f"(found: {', '.join(n for n in names if n)})")
    mapping = dict(renamed)
    names = [mapping.get(name, name) for name in names]
    positions: dict[str, list[int]] = {}
    for position, name in enumerate(names):
        if name:
            positions.setdefault(name, []).append(position)
    for name, at in positions.items():
        if len(at) > 1:
            spelled = ", ".join(f"{i + 1} ({str(header[i])!r})" if str(header[i]) != name else str(i + 1) for i in at)
            raise DataError(f"{where}: column {name!r} appears {len(at)} times (columns {spelled}); "
                            f"rename or delete the copies so that it is clear which one holds the data")
    orientation_found = [c for c in ORIENTATION_COLUMNS[orientation] if c in positions]
    reflectors, problem = reflector_problem(list(positions), "L" in positions, orientation_found)
    if problem is not None:
        raise DataError(f"{where}: {problem}")
    tracker = "L" not in positions and (bool(reflectors) or all(c in positions for c in ("x", "y", "z")))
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
    used = needed + (["x", "y", "z"] if all(c in positions for c in ("x", "y", "z")) else []) + reflectors
    used += _orientation_columns(positions, where, tracker, orientation)
    group = [c for c in GROUP_COLUMNS if c in positions]
    if len(group) > 1:
        raise DataError(f"{where}: both a 'session' and a 'group' column; keep the one that names the sessions")
    return {name: positions[name][0] for name in used + group}


def _cell_text(cell: object) -> str:
    return "an empty cell" if _blank(cell) else f"{cell!r}, not a finite number"


def _numeric(frame: pd.DataFrame, columns: list[str], where: str, raw_column: Callable[[str], pd.Series],
             renamed: tuple[tuple[str, str], ...] = ()) -> np.ndarray:
    """``(N, k)``: the columns as float64, or an error naming the first bad cell.

    ``frame`` is indexed by file row; ``raw_column(name)`` gives a column's cells as the file
    spells them, indexed alike (read only on the error path, to quote the bad cell); ``renamed``
    (:attr:`DataOptions.columns`) adds the file's name of a renamed column to the error."""
    out = np.empty((len(frame), len(columns)))
    for j, column in enumerate(columns):
        cells = frame[column]
        numeric = pd.api.types.is_numeric_dtype(cells) and not pd.api.types.is_bool_dtype(cells)
        values = cells.to_numpy(dtype=float) if numeric else pd.to_numeric(cells, errors="coerce").to_numpy(dtype=float)
        bad = ~np.isfinite(values)
        if bad.any():
            row = frame.index[int(np.argmax(bad))]
            raise DataError(f"{where}, row {row}, column {file_spelling(column, renamed)}: "
                            f"{_cell_text(raw_column(column).loc[row])}")
        out[:, j] = values
    return out


def _checked_rows(frame: pd.DataFrame, columns: list[str], sheet: str, where: str,
                  raw_column: Callable[[str], pd.Series], options: DataOptions) -> FileRows:
    """The rows of one sheet as numbers, each cell checked: finite, ``|q| ≤ 720°``, ``0 < L ≤ 1 km``."""
    joints = [c for c in columns if _JOINT_COLUMN.fullmatch(c)]
    q = _numeric(frame, joints, where, raw_column, options.columns)
    lengths = (_numeric(frame, ["L"], where, raw_column, options.columns)[:, 0] if "L" in columns
               else np.ones(len(frame)))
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
    xyz = _numeric(frame, ["x", "y", "z"], where, raw_column, options.columns) if "x" in columns else None
    reflector_columns = [c for c in columns if is_reflector_column(c)]
    reflectors = None
    if reflector_columns:
        reflectors = _numeric(frame, reflector_columns, where, raw_column, options.columns).reshape(len(frame), -1, 3)
        xyz = reflectors[:, 0]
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
    form = ORIENTATION_COLUMNS[options.orientation]
    quaternions = (_quaternions(_numeric(frame, list(form), where, raw_column), rows, where, options)
                   if form[0] in columns else None)
    return FileRows([prefix + str(row) for row in rows.tolist()], q, lengths if "L" in columns else None, xyz, groups,
                    quaternions, reflectors=reflectors)


def _quaternions(values: np.ndarray, rows: np.ndarray, where: str, options: DataOptions) -> np.ndarray:
    """``(N, 4)`` unit quaternions (w, x, y, z) of orientation columns ``values: (N, k)`` in the form of
    ``options.orientation``; a quaternion off unit norm or a matrix that is no rotation is refused, naming its row."""
    # deferred: scipy.spatial only for a file with orientations
    from scipy.spatial.transform import Rotation

    form = options.orientation
    columns = ", ".join(ORIENTATION_COLUMNS[form])
    if form == "quat":
        norm = np.linalg.norm(values, axis=1)
        off = np.abs(norm - 1.0) > UNIT_QUATERNION_TOLERANCE
        if off.any():
            i = int(np.argmax(off))
            raise DataError(f"{where}, row {rows[i]}, columns {columns}: the orientation is no unit quaternion "
                            f"(norm {norm[i]:.6g})")
        return values / norm[:, None]
    if form == "matrix":
        matrices = values.reshape(-1, 3, 3)
        error = np.abs(matrices.transpose(0, 2, 1) @ matrices - np.eye(3)).max(axis=(1, 2))
        bad = (error > ROTATION_MATRIX_TOLERANCE) | (np.linalg.det(matrices) <= 0)
        if bad.any():
            i = int(np.argmax(bad))
            raise DataError(f"{where}, row {rows[i]}, columns {columns}: the orientation is no rotation matrix "
                            f"(|RᵀR − I| up to {error[i]:.3g}, det {np.linalg.det(matrices[i]):.6g})")
        rotation = Rotation.from_matrix(matrices)
    else:
        radians = values * ANGLE_UNITS[options.angle_unit]
        rotation = Rotation.from_rotvec(radians) if form == "rotvec" else Rotation.from_euler("xyz", radians)
    return rotation.as_quat()[:, [3, 0, 1, 2]]  # scipy's x, y, z, w → w first


def _group_text(cell: object) -> str:
    """A session/group cell as a label (``3.0`` read from a spreadsheet is ``"3"``)."""
    if isinstance(cell, float) and cell.is_integer():
        return str(int(cell))
    return str(cell).strip()


_CSV_READ = {"keep_default_na": False, "skipinitialspace": True, "skip_blank_lines": False}
"""How every CSV read parses: only an empty cell is missing, blank lines stay rows (so that
row ``i`` of a frame is line ``i + 2`` of the file)."""


def _read_csv(path: Path, robot: DHTable, options: DataOptions) -> list[FileRows]:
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
        columns = _columns(header, where, robot, options.columns, options.orientation)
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


def _read_xlsx(path: Path, robot: DHTable, sheet: str | None, options: DataOptions) -> list[FileRows]:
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
        columns = _columns(raw.iloc[0].tolist(), where, robot, options.columns, options.orientation)
        frame = raw.iloc[1:, list(columns.values())].set_axis(list(columns), axis=1)
        part = _checked_rows(frame, list(columns), name, where, frame.__getitem__, options)  # cells as read
        parts.append(replace(part, sheets=((where, len(part.labels)),)))
    return parts


def read_rows(path: Path, robot: DHTable, sheet: str | None, options: DataOptions) -> FileRows:
    """Every checked row of a data file (the checks of :func:`_check_file` and of each cell)."""
    _check_file(path, sheet)
    csv = path.suffix.lower() in _CSV_SUFFIXES
    parts = _read_csv(path, robot, options) if csv else _read_xlsx(path, robot, sheet, options)
    if not parts:
        raise DataError(f"{path}: no data rows (every sheet is empty)")
    return FileRows.joined(parts)
