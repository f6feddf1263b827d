"""The data rows outside the robot's joint limits: a warning, not a refusal.

A robot with joint limits (a URDF's ``<limit>``, a robot file's ``lower``/``upper``: :mod:`kinematics.limits`) cannot
have been measured beyond them, so rows outside say that something is off: a joint zero or direction other than the
robot file's, joint columns in another order or unit, the data of another robot. Yet a limit in a description may be
a conservative software limit the arm was driven past, so the rows are kept and fitted; the note
(:func:`limit_notes`, one line in ``Dataset.warnings``, printed to stderr by the CLI) says how many rows and which
joints, with the first rows by their place in the file (``row 12``: the header is row 1) and the file's column name.
"""

from __future__ import annotations

import math

import numpy as np

from kinematics.limits import limits_of, outside_limits

SHOWN_ROWS = 5
"""Rows the note names before ``...`` (as :data:`bench.data.datasets.SHOWN_ROWS`)."""


def _column_names(dataset) -> list[str]:
    """Each joint's column as the file names it: ``q3``, or ``q3 (elbow_joint)`` where ``--columns`` renamed it."""
    renamed = {target: name for name, target in (dataset.options.columns if dataset.options else ())}
    return [f"q{j} ({renamed[f'q{j}']})" if f"q{j}" in renamed else f"q{j}"
            for j in range(1, dataset.robot.n_joints + 1)]


def limit_notes(dataset) -> list[str]:
    """One note on the rows of ``dataset`` (a :class:`bench.data.datasets.Dataset` read from a file) whose joint
    angles lie outside its robot's limits (:func:`kinematics.limits.outside_limits`), ``[]`` when none are or the
    robot has no limits. Values are shown in the file's angle unit."""
    limits = limits_of(dataset.robot)
    outside = outside_limits(dataset.q.numpy(), limits)  # (N, n)
    rows = np.flatnonzero(outside.any(axis=1))
    if len(rows) == 0:
        return []
    unit = dataset.options.angle_unit if dataset.options is not None else "rad"
    scale, symbol = (180.0 / math.pi, "°") if unit == "deg" else (1.0, " rad")
    names = _column_names(dataset)
    per_joint = outside.sum(axis=0)
    joints = ", ".join(f"{names[j]} in {int(per_joint[j])}" for j in np.flatnonzero(per_joint))
    shown = []
    for i in rows[:SHOWN_ROWS]:
        j = int(np.argmax(outside[i]))
        low, high = limits[j]
        shown.append(f"{dataset.row_labels[i]} {names[j]} = {float(dataset.q[i, j]) * scale:.6g}{symbol} "
                     f"(limits {low * scale:.6g}..{high * scale:.6g})")
    more = ", ..." if len(rows) > SHOWN_ROWS else ""
    return [f"{dataset.path}: {len(rows)} of {len(dataset)} rows have joint angles outside the joint limits of robot "
            f"{dataset.robot.name!r} ({joints}): {', '.join(shown)}{more}; the rows are kept and fitted (a joint zero, "
            f"direction or unit other than the robot file's, or the data of another robot?)"]
