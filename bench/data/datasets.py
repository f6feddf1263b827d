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
rows whose ``x, y, z`` disagree with the nominal FK, rows outside the robot's joint limits:
:mod:`bench.data.limits`) is one summarised note per kind in ``Dataset.warnings``, bounded in
size whatever the number of rows.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import asdict, dataclass, replace
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch

from bench.data.files import (
    ANGLE_UNITS,
    BLOCK_ROWS,
    LENGTH_UNITS,
    DataError,
    DataOptions,
    FileRows,
    file_sha256,
    read_rows,
)
from bench.data.limits import limit_notes
from kinematics import IRB120, DHTable, PoseSet, nominal_positions
from kinematics.limits import ranges_within_limits
from kinematics.measurement import CableModel, sphere_port
from kinematics.reflectors import flange_chain
from kinematics.simulate import (
    ROBOTCALI_ANCHOR_MM,
    ROBOTCALI_JOINT_RANGES_DEG,
    Truth,
    random_joint_angles,
    random_truth,
    simulate_cable_lengths,
    simulate_positions,
    simulate_reflectors,
    simulate_rotations,
)
from kinematics.truth import load_truth

# A row whose controller position disagrees with nominal FK(q) by more than this is
# reported (RobotCali: 0.4 mm RMS from 0.1° rounding, max 1.2 mm, one corrupt row at 99 mm).
SUSPICIOUS_POSITION_MM = 5.0
TRUTH_PORT_LIMIT_MM = 100.0
"""How far a truth file's port may be from the port its data imply: DH deviations of a few millimetres move the
nominal sphere fit by millimetres (RobotCali-new: the ports fitted on its ten cases span 6, 13 and 2.5 mm in x, y,
z), so a port decimetres off is not this data set's."""
MISFIT_SHARE_LIMIT = 0.5
"""A file in which more than this share of the rows have x, y, z beyond ``SUSPICIOUS_POSITION_MM`` of the nominal FK
is refused: the joint angles do not belong to the robot (RobotCali-new: 1 of 1042 rows; with q2 and q3 swapped,
1039)."""
SYNTHETIC_NOISE_MM = 0.05
SYNTHETIC_ROWS = 1042


LENGTH_MISFIT_MM = 50.0
"""A cable length further than this from the nominal model is off by more than an arm's geometric errors make it
(several mm; the nominal model's error on the real IRB 120 data is below 8 mm in every row): a row in another unit,
or a reading error."""
LENGTH_MISFIT_SHARE_LIMIT = 0.1
"""A cable file in which more than this share of the rows lie beyond ``LENGTH_MISFIT_MM`` is refused: a minority of
gross errors is a warning (the ``synthetic-outliers`` scenario has 2 % of them, 5–10 mm), a tenth is a broken file."""
SCALE_PAIRS, SCALE_LIMIT = 2000, 2.0
"""The tracker scale check's pairs of rows, and the ratio of moved distances (measured over nominal) outside
``(1 / SCALE_LIMIT, SCALE_LIMIT)`` that it refuses: a tool offset or a frame changes it by far less."""
PORT_TRIMS = 4
"""How often the row check refits the port to the rows within three median residuals of the last fit."""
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

MIN_DETECTED_GROUP = 3
"""Runs of rows that share their wrist joints count as sessions only if the median run has at
least this many rows (random poses make every row a run of its own)."""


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
    reflectors: torch.Tensor | None = None  # (N, K, 3) mm, K ≥ 2 reflectors per pose (measured: reflector 1's)

    def __post_init__(self) -> None:
        if (self.lengths is None) == (self.measured is None):
            raise ValueError(f"data set {self.name!r}: give cable lengths or tracker positions, one of the two")
        if self.orientations is not None and self.measured is None:
            raise ValueError(f"data set {self.name!r}: orientations come with tracker positions")
        if self.reflectors is not None and (self.measured is None or self.reflectors.shape[0] != len(self.q)):
            raise ValueError(f"data set {self.name!r}: reflectors (N, K, 3) come with tracker positions, one per row")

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
        if self.reflectors is not None:  # K points: their own residuals; three: also a frame (kinematics.reflectors)
            return (POSITION, POSE) if self.reflectors.shape[1] == 3 else (POSITION,)
        return (POSE, POSITION) if self.orientations is not None else (POSITION,)

    def poses(self, rows: torch.Tensor | None = None) -> PoseSet:
        """The poses of every row, or of ``rows: (k,)`` only (the same values: the joint trigonometry
        is element-wise, so a case need not build the whole set)."""
        return PoseSet.from_angles(self.robot, self.q if rows is None else self.q[rows])

    @cached_property
    def content_sha256(self) -> str:
        """The sha256 of the joint angles and lengths as float64 (what the fits see), computed once."""
        digest = hashlib.sha256(self.q.double().contiguous().numpy().data)  # the buffer itself, no copy
        for readings in (self.lengths, self.measured, self.orientations, self.reflectors):
            if readings is not None:
                digest.update(readings.double().contiguous().numpy().data)
        return digest.hexdigest()

    def describe(self) -> dict:
        """What a run folder records of the data (bounded in size: the warnings are summaries)."""
        return {"name": self.name, "path": self.path, "sha256": self.sha256, "rows": len(self),
                **({"measurement": self.measurement} if self.measured is not None else {}),
                **({"reflectors": self.reflectors.shape[1]} if self.reflectors is not None else {}),
                "noise_mm": self.noise_mm, "options": asdict(self.options) if self.options else None,
                "truth": None if self.truth is None else self.truth.x.tolist(),
                "sessions": {"source": self.group_source, "count": len(set(self.groups))},
                "warnings": list(self.warnings)}


def _check_sheet_units(path: Path, rows: FileRows, robot: DHTable, options: DataOptions) -> None:
    """:func:`_check_units` on the whole file, then on each sheet of a workbook, so that one sheet in other units
    than the rest is refused by its name (``rows.sheets``), then :func:`_check_unit_blocks` on its rows."""
    _check_units(str(path), rows.q, rows.lengths, robot, options)
    start = 0
    for where, count in rows.sheets if len(rows.sheets) > 1 else ():
        part = slice(start, start + count)
        _check_units(where, rows.q[part], None if rows.lengths is None else rows.lengths[part], robot, options)
        start += count
    _check_unit_blocks(path, rows, robot, options)


def _check_unit_blocks(path: Path, rows: FileRows, robot: DHTable, options: DataOptions) -> None:
    """Refuses a run of :data:`UNIT_CHECK_MIN_ROWS` or more consecutive rows that look like another unit than the
    rest of the file, naming its first and last rows: rows in degrees whose every ``|q|`` is at most 2π (radians:
    a degree row of a calibration pose has some joint beyond 6.3°), or cable lengths in millimetres shorter than
    twice the reach in metres (no cable reads a millimetre or two; twice the reach bounds any length in metres),
    among at least as many rows that look right. A few such rows scattered through a file are the row check's
    (:func:`_length_notes`)."""
    odd = {}
    if options.angle_unit == "deg":
        odd["the joint angles look like radians (every |q| ≤ 2π)"] = np.abs(rows.q).max(axis=1) <= 2 * math.pi
    if rows.lengths is not None and options.length_unit == "mm":
        odd["the cable lengths look like metres"] = rows.lengths < 2 * robot.reach / LENGTH_UNITS["m"]
    for what, looks_odd in odd.items():
        if (~looks_odd).sum() < UNIT_CHECK_MIN_ROWS:
            continue  # the whole file's check (_check_units) speaks of a file all in the other unit
        edges = np.flatnonzero(np.diff(np.concatenate([[0], looks_odd.astype(np.int8), [0]])))
        runs = [(start, stop) for start, stop in zip(edges[::2], edges[1::2]) if stop - start >= UNIT_CHECK_MIN_ROWS]
        if runs:
            start, stop = runs[0]
            raise DataError(f"{path}: {rows.labels[start]} to {rows.labels[stop - 1]} ({stop - start} rows): {what}, "
                            f"unlike the {int((~looks_odd).sum())} other rows"
                            f"{f' and {len(runs) - 1} more such block(s)' if len(runs) > 1 else ''}; convert those "
                            f"rows to the file's unit (or read each part with its own --angle-unit/--length-unit)")


def _check_units(path: str, q: np.ndarray, lengths: np.ndarray | None, robot: DHTable, options: DataOptions) -> None:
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


def _duplicate_rows(path: Path, rows: FileRows, options: DataOptions) -> list[str]:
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


def _nominal_flange(dataset: Dataset) -> torch.Tensor:
    """``(N, 3)`` the nominal FK of every row's joint angles, in blocks of ``BLOCK_ROWS`` poses (bounded memory)."""
    return torch.cat([nominal_positions(PoseSet.from_angles(dataset.robot, dataset.q[start:start + BLOCK_ROWS]))
                      for start in range(0, len(dataset), BLOCK_ROWS)])


def _length_notes(dataset: Dataset, flange: torch.Tensor) -> list[str]:
    """Refuses cable data whose rows disagree with the nominal model by more than any arm's geometric error, and
    notes a few such rows (``flange: (N, 3)``, :func:`_nominal_flange`). The port is fitted to the rows that agree
    (:func:`kinematics.measurement.sphere_port` on the lengths within a factor 10 of the median, refitted
    :data:`PORT_TRIMS` times to the rows within three median residuals), so a minority of bad rows cannot hide in
    it. Refused: a row further than the robot's reach (no pose
    gives it: a reading error or another unit), or more than :data:`LENGTH_MISFIT_SHARE_LIMIT` of the rows further
    than :data:`LENGTH_MISFIT_MM` (part of the file in another unit, the joints in another order, another robot)."""
    lengths = dataset.lengths
    if lengths is None or len(dataset) < UNIT_CHECK_MIN_ROWS:
        return []
    typical = float(lengths.median())
    kept = (lengths >= typical / 10) & (lengths <= 10 * typical)  # a length of another order cannot steer the start
    for _ in range(PORT_TRIMS):
        try:
            port = sphere_port(flange[kept], lengths[kept])
        except (RuntimeError, ValueError):  # a degenerate set of poses: the port check of the fit says why
            return []
        off = ((flange - port).norm(dim=1) - lengths).abs()  # (N,)
        kept = off <= max(3 * float(off.median()), 1.0)
    far = torch.nonzero(off > LENGTH_MISFIT_MM).flatten().tolist()
    if not far:
        return []
    examples = _shown([f"{dataset.row_labels[i]} (data row {i}) L = {float(lengths[i]):.6g} mm, "
                       f"{float(off[i]):.1f} mm off" for i in far[:SHOWN_ROWS]], len(far))
    reach = dataset.robot.reach
    impossible = [i for i in far if float(off[i]) > reach]
    allowed = dataset.options is not None and dataset.options.allow_misfit
    if impossible or (len(far) > LENGTH_MISFIT_SHARE_LIMIT * len(dataset) and not allowed):
        what = (f"{len(impossible)} row(s) further from the nominal model than robot {dataset.robot.name!r} reaches "
                f"({reach:.0f} mm)" if impossible else
                f"{len(far)} of {len(dataset)} rows further than {LENGTH_MISFIT_MM:g} mm from the nominal model")
        raise DataError(f"{dataset.path}: {what} (the cable length against the nominal FK of the row's joint angles, "
                        f"the port fitted to the rows that agree; median {float(off.median()):.2f} mm): {examples}. "
                        f"Are some rows in another unit (radians, metres, centimetres), the joint columns in another "
                        f"order, or the data of another robot (--robot)? Fix or drop those rows"
                        f"{'' if impossible else ', or pass --allow-misfit to fit them as they are'}")
    return [f"{dataset.path}: {len(far)} row(s) with a cable length more than {LENGTH_MISFIT_MM:g} mm from the nominal "
            f"model (typical: a few mm): {examples}; the rows are kept, and they weigh on every fit"]


def _check_tracker_scale(dataset: Dataset, flange: torch.Tensor) -> None:
    """Refuses a tracker file whose positions are on another scale than the robot's motion: the distances between
    measured points against those between the nominal flange positions of the same rows (a ratio no frame, tracker
    placement or tool offset of a decimetre moves far from 1), median over up to :data:`SCALE_PAIRS` seeded pairs.
    ``flange: (N, 3)``, :func:`_nominal_flange`."""
    measured = dataset.measured
    if measured is None or len(dataset) < UNIT_CHECK_MIN_ROWS:
        return
    generator = torch.Generator().manual_seed(0)
    pairs = torch.randint(0, len(dataset), (2, SCALE_PAIRS), generator=generator)
    robot_moves = (flange[pairs[0]] - flange[pairs[1]]).norm(dim=1)
    kept = robot_moves > 1.0  # pairs of (nearly) the same pose say nothing of scale
    if int(kept.sum()) < UNIT_CHECK_MIN_ROWS:
        return
    ratio = float(((measured[pairs[0]] - measured[pairs[1]]).norm(dim=1)[kept] / robot_moves[kept]).median())
    if not 1 / SCALE_LIMIT < ratio < SCALE_LIMIT:
        unit = dataset.options.length_unit if dataset.options is not None else "mm"
        hint = ("they look like metres: read them with --length-unit m" if ratio < 0.01 and unit == "mm" else
                "they look like millimetres: drop --length-unit m" if ratio > 100 and unit == "m" else
                "another length unit (cm, inches), or another robot (--robot)?")
        raise DataError(f"{dataset.path}: the tracker's x, y, z move {ratio:.4g} × as far as the robot's flange "
                        f"between the same rows (median over {int(kept.sum())} pairs of rows, read as "
                        f"{unit}): {hint}")


def _position_notes(dataset: Dataset, flange: torch.Tensor) -> list[str]:
    """One note on the rows whose ``x, y, z`` are more than ``SUSPICIOUS_POSITION_MM`` from the
    nominal FK (``flange: (N, 3)``, :func:`_nominal_flange`)."""
    if dataset.xyz is None:
        return []
    offset = (flange - dataset.xyz).norm(dim=1)  # (N,)
    far = torch.nonzero(offset > SUSPICIOUS_POSITION_MM).flatten().tolist()
    if not far:
        return []
    allowed = dataset.options is not None and dataset.options.allow_misfit
    if len(dataset) >= UNIT_CHECK_MIN_ROWS and len(far) > MISFIT_SHARE_LIMIT * len(dataset) and not allowed:
        raise DataError(f"{dataset.path}: {len(far)} of {len(dataset)} rows have x, y, z more than "
                        f"{SUSPICIOUS_POSITION_MM:g} mm from the nominal FK of their joint angles on "
                        f"{dataset.robot.name} (median {float(offset.median()):.1f} mm): the joint angles do not fit "
                        f"this robot. Is it another robot (--robot), are the joint columns in another order, or do "
                        f"the angles count from another zero? If x, y, z are of a tool point rather than the "
                        f"flange, drop those columns (calibration uses q and L only), or pass --allow-misfit")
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
    rows = read_rows(path, robot, sheet, options)
    _check_sheet_units(path, rows, robot, options)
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
        path=str(path), sha256=file_sha256(path), row_labels=tuple(rows.labels), options=options,
        reflectors=(torch.from_numpy(rows.reflectors * to_mm)  # x1, y1, z1 alone: one reflector, as x, y, z
                    if rows.reflectors is not None and rows.reflectors.shape[1] > 1 else None),
    )
    if rows.groups is not None:
        groups, source = tuple(rows.groups), "column"
    else:
        detected = detect_sessions(rows.q)
        groups, source = (detected, "detected") if detected else ((), "none")
    flange = _nominal_flange(dataset)
    _check_tracker_scale(dataset, flange)
    notes += limit_notes(dataset) + _position_notes(dataset, flange) + _length_notes(dataset, flange)
    return replace(dataset, warnings=tuple(notes), groups=groups, group_source=source)


def _rotations(quaternions: np.ndarray | None) -> torch.Tensor | None:
    """``(N, 4)`` unit quaternions (w, x, y, z) → ``(N, 3, 3)`` rotations (scipy's convention is x, y, z, w)."""
    if quaternions is None:
        return None
    # deferred: scipy.spatial only where rotations are used; the cells start without it (test_processes)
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


def simulated_joint_ranges(robot, ranges_deg: tuple[tuple[float, float], ...] = (),
                           simulator: bool = False) -> tuple[tuple[float, float], ...]:
    """The joint ranges (degrees, one ``(low, high)`` per joint) simulated poses of ``robot`` are drawn from:
    ``ranges_deg`` where given; else each joint's limits where the robot has them
    (:func:`kinematics.limits.ranges_within_limits`), and for the other joints RobotCali's for the six-joint synthetic
    default (not for a :class:`Simulator`'s other arms), else ±90°. A robot without limits (the presets, every
    built-in scenario's) draws what it drew before limits were read."""
    if ranges_deg:
        return tuple(ranges_deg)
    n_joints = robot.n_joints
    default = ROBOTCALI_JOINT_RANGES_DEG if not simulator and n_joints == 6 else ((-90.0, 90.0),) * n_joints
    return ranges_within_limits(robot, default)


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
    q = random_joint_angles(rows, simulated_joint_ranges(robot), generator)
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
    ``orientation_noise_deg`` per axis); ``ranges_deg``: each joint's range of motion (``()``: the robot's joint
    limits where it has them, else ±90°: :func:`simulated_joint_ranges`); ``frame``: truth
    parameters set outright (mm, rad; e.g. where the tracker stands); ``reflectors``: ``K ≥ 2`` reflectors' true
    offsets in the flange frame (mm; ``position`` on a tracker chain, :mod:`kinematics.reflectors`), the truth's tool
    point being reflector 1's."""

    truth_robot: Any = None
    measurement: str = CABLE
    ranges_deg: tuple[tuple[float, float], ...] = ()
    anchor: tuple[float, float, float] = ROBOTCALI_ANCHOR_MM
    frame: tuple[tuple[str, float], ...] = ()
    orientation_noise_deg: float = 0.01  # a 6-DoF probe's orientation noise per axis (the pose model)
    reflectors: tuple[tuple[float, float, float], ...] = ()

    def dataset(self, robot: DHTable, generator: torch.Generator, rows: int, noise_mm: float, name: str) -> Dataset:
        true_robot = robot if self.truth_robot is None else self.truth_robot
        cable = self.measurement == CABLE
        frame = dict(self.frame)
        if self.reflectors:  # the truth's tool point is reflector 1's offset
            flange_chain(true_robot)  # refuses a robot without the tracker chain's tool point
            nominal = {s.parameter: s.value for s in getattr(true_robot, "steps", ())}
            frame.update({f"tool_{a}": v - nominal[f"tool_{a}"] for a, v in zip("xyz", self.reflectors[0])})
        truth = random_truth(true_robot, generator, anchor=self.anchor if cable else None, frame=frame)
        ranges = simulated_joint_ranges(robot, self.ranges_deg, simulator=True)
        q = random_joint_angles(rows, ranges, generator)
        points = (simulate_reflectors(true_robot, q, truth, torch.tensor(self.reflectors, dtype=torch.float64),
                                      noise_mm, generator) if self.reflectors else None)
        simulate = simulate_cable_lengths if cable else simulate_positions
        readings = points[:, 0] if points is not None else simulate(true_robot, q, truth, noise_mm, generator)
        rotations = (simulate_rotations(true_robot, q, truth, math.radians(self.orientation_noise_deg), generator)
                     if self.measurement == POSE else None)
        if self.truth_robot is not None:
            truth = replace(truth, robot=true_robot)
        return Dataset(name=name, q=q, lengths=readings if cable else None, robot=robot,
                       measured=None if cable else readings, orientations=rotations, reflectors=points,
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
    known = load_truth(truth, robot)
    _check_truth_port(dataset, known.x[-3:], truth)
    return replace(dataset, truth=known)


def _check_truth_port(dataset: Dataset, port: torch.Tensor, path: str | Path) -> None:
    """Refuses a truth whose port ``(3,)`` is more than :data:`TRUTH_PORT_LIMIT_MM` from the port the cable data
    imply (the sphere fit of the nominal flange positions to the lengths, :meth:`CableModel.fit_anchor`): the truth
    of another data set or another unit, which would make every truth metric meaningless."""
    if dataset.lengths is None:
        return
    fitted = CableModel(PoseSet.from_angles(dataset.robot, dataset.q), dataset.lengths).fit_anchor()
    distance = float((port - fitted).norm())
    if distance > TRUTH_PORT_LIMIT_MM:
        shown = lambda v: "[" + ", ".join(f"{float(c):.1f}" for c in v) + "]"  # noqa: E731
        raise DataError(f"{path}: the truth's port {shown(port)} mm is {distance:.0f} mm from the port the data "
                        f"{dataset.path} imply, {shown(fitted)} mm (the sphere fit of the nominal flange positions "
                        f"to the lengths); is it the truth of another data set, or in another unit?")
