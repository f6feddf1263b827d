"""Tracker files with several reflectors (SMRs) per pose: the columns ``x1, y1, z1, x2, y2, z2, …, xK, yK, zK``
(mm, or the unit of ``--length-unit``), reflector ``k``'s point in the tracker's frame, each row one pose. Any file
names reach them through ``--columns`` (``smr2_x=x2``). Reflector 1 is what the single-reflector checks and models
read (``Dataset.measured``); all ``K`` are ``Dataset.reflectors`` (:mod:`kinematics.reflectors`).

A header's reflector columns must be complete: every reflector from 1 to ``K`` with all three coordinates, no plain
``x, y, z`` beside them, no cable length ``L`` and no orientation columns (a 6-DoF probe reads one frame, not several
points). Each refusal is a :class:`bench.data.files.DataError` naming the file and the columns.
"""

from __future__ import annotations

import re

REFLECTOR_COLUMN = re.compile(r"([xyz])(\d+)")
"""A reflector's coordinate column: ``x``, ``y`` or ``z`` and the reflector's number, 1-based."""


def is_reflector_column(name: str) -> bool:
    return REFLECTOR_COLUMN.fullmatch(name) is not None


def reflector_names(count: int) -> list[str]:
    """``x1, y1, z1, …, x{count}, y{count}, z{count}``: the format's columns of ``count`` reflectors, in order."""
    return [f"{axis}{k}" for k in range(1, count + 1) for axis in "xyz"]


def reflector_problem(names: list[str], cable: bool, orientation: list[str]) -> tuple[list[str], str | None]:
    """The reflector columns of a header's (renamed) column ``names``, in the order of :func:`reflector_names`, and
    what is wrong with them (``None``: nothing). ``cable``: the header has ``L``; ``orientation``: its orientation
    columns."""
    numbers = sorted({int(m.group(2)) for name in names if (m := REFLECTOR_COLUMN.fullmatch(name))})
    if not numbers:
        return [], None
    found = [name for name in names if is_reflector_column(name)]
    if cable:
        return [], (f"reflector column(s) {', '.join(found)}, but the file has L (a cable file reads one cable, and "
                    f"its x, y, z are the controller's flange)")
    if any(name in names for name in ("x", "y", "z")):
        return [], (f"both x, y, z and reflector columns ({', '.join(found)}): a file with several reflectors names "
                    f"them x1, y1, z1, x2, ... only (--columns maps other names onto them)")
    if orientation:
        return [], (f"reflector columns ({', '.join(found)}) and orientation columns ({', '.join(orientation)}): a "
                    f"6-DoF probe reads one frame, several reflectors give points; keep one of the two")
    if numbers[0] == 0:
        return [], "reflector columns number from 1 (x1, y1, z1), not 0"
    wanted = reflector_names(numbers[-1])
    missing = [name for name in wanted if name not in names]
    if missing:
        return [], (f"the reflector columns are incomplete: missing {', '.join(missing)} (found {', '.join(found)}); "
                    f"each of reflectors 1..{numbers[-1]} needs its x, y and z")
    return wanted, None


def file_spelling(column: str, renamed: tuple[tuple[str, str], ...]) -> str:
    """How a refusal names a format column: ``'z2'``, with the file's own name when ``--columns`` renamed it
    (``'z2' (file column 'smr2_z')``)."""
    spelled = {target: old for old, target in renamed}.get(column)
    return f"{column!r}" + (f" (file column {spelled!r})" if spelled is not None and spelled != column else "")
