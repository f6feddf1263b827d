"""Joint limits: the range of motion of each joint, as robot files give it, and what is drawn or checked within it.

A robot's ``joint_limits`` (:class:`kinematics.robot.DHTable`, :class:`kinematics.chain.Chain`) is ``()`` when its
file gives none (the presets, a DH table without limits), else one ``(lower, upper)`` pair per joint in **radians**
(files hold degrees; a URDF holds radians). A joint without limits (a URDF ``continuous`` joint, ``inf`` in a robot
TOML file) is ``(-inf, inf)``: unbounded. Limits describe the arm, not its kinematics: two robots that differ only in
their limits compare equal and describe themselves alike (run folders, cache keys and sweep cells are unchanged by
them).

Where they are used:

* simulated poses (:func:`bench.data.datasets.simulated_joint_ranges`): each limited joint is drawn within its
  limits, every other joint within the range drawn without limits (:func:`ranges_within_limits`);
* random plan candidates (``calbench plan``), in the same way around its default of ±170°;
* a data file's rows: those outside the limits (by more than :data:`LIMIT_TOLERANCE_RAD`) are named in a warning
  (:func:`outside_limits`); the rows are kept.

The module imports without torch (:mod:`kinematics.robot` reads limits from robot files with it).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

LIMIT_TOLERANCE_RAD = math.radians(1e-3)
"""A reading counts as outside a limit when it is beyond it by more than this (0.001°): a controller that rounds to
a thousandth of a degree may report a joint held at its limit just past it."""

Limits = tuple[tuple[float, float], ...]
"""One ``(lower, upper)`` pair per joint, radians; ``()``: none known."""


def limits_of(robot) -> Limits:
    """``robot``'s joint limits (radians, one pair per joint), ``()`` when it has none."""
    return tuple(getattr(robot, "joint_limits", ()) or ())


def is_bounded(pair: tuple[float, float]) -> bool:
    """Whether a joint's ``(lower, upper)`` limits it (both finite); ``(-inf, inf)`` is an unbounded joint."""
    return math.isfinite(pair[0]) and math.isfinite(pair[1])


def check_limits(limits: Sequence[tuple[float, float]], joints: int, where: str) -> Limits:
    """``limits`` as a tuple of float pairs, checked: one pair per joint, each ``lower ≤ upper`` and either both
    finite or ``(-inf, inf)`` (an unbounded joint); else a ``ValueError`` naming ``where`` and the joint (1-based)."""
    pairs = tuple((float(low), float(high)) for low, high in limits)
    if pairs and len(pairs) != joints:
        raise ValueError(f"{where}: {len(pairs)} joint limits for {joints} joints")
    for j, (low, high) in enumerate(pairs, 1):
        if any(math.isnan(v) for v in (low, high)) or low > high:
            raise ValueError(f"{where}: joint {j}'s limits {low:g}..{high:g} are not a range (lower ≤ upper)")
        if not is_bounded((low, high)) and (low, high) != (-math.inf, math.inf):
            raise ValueError(f"{where}: joint {j}'s limits {low:g}..{high:g} are bounded on one side only; give "
                             f"both (or -inf and inf for a joint without limits)")
    return pairs


def limits_from_degrees(lower: Sequence[float], upper: Sequence[float], joints: int, where: str) -> Limits:
    """The limits of a robot file's ``lower`` and ``upper`` lists (degrees, ``±inf`` for an unbounded joint) in
    radians, checked as :func:`check_limits` checks them."""
    if len(lower) != len(upper):
        raise ValueError(f"{where}: 'lower' has {len(lower)} entries, 'upper' {len(upper)}")
    return check_limits([(math.radians(low), math.radians(high)) for low, high in zip(lower, upper)], joints, where)


def limits_in_degrees(limits: Limits) -> tuple[list[float], list[float]]:
    """The ``lower`` and ``upper`` lists of a robot file (degrees; ``±inf`` stays infinite)."""
    return [math.degrees(low) for low, _ in limits], [math.degrees(high) for _, high in limits]


def ranges_within_limits(robot, default_deg: Sequence[tuple[float, float]]) -> tuple[tuple[float, float], ...]:
    """The joint ranges (degrees) to draw poses of ``robot`` from: each bounded joint's limits, every other joint's
    range in ``default_deg`` (all of ``default_deg`` when the robot has no limits, so that what was drawn without
    limits is drawn as before)."""
    limits = limits_of(robot)
    if not limits:
        return tuple((float(low), float(high)) for low, high in default_deg)
    return tuple((math.degrees(pair[0]), math.degrees(pair[1])) if is_bounded(pair) else (float(low), float(high))
                 for pair, (low, high) in zip(limits, default_deg))


def outside_limits(q, limits: Limits):
    """``(N, n)`` bool: where the joint angles ``q: (N, n)`` (radians, a numpy array or tensor) lie outside
    ``limits`` by more than :data:`LIMIT_TOLERANCE_RAD` (all ``False`` without limits)."""
    # deferred: numpy only where rows are checked (the module is read with robot files)
    import numpy as np

    values = np.asarray(q, dtype=float)
    if not limits:
        return np.zeros(values.shape, dtype=bool)
    lower = np.array([low for low, _ in limits]) - LIMIT_TOLERANCE_RAD
    upper = np.array([high for _, high in limits]) + LIMIT_TOLERANCE_RAD
    return (values < lower) | (values > upper)


def describe_limits(limits: Limits) -> str:
    """The limits in words, degrees: ``q1 -170..170°, q2 unbounded, …``."""
    return ", ".join(f"q{j} {math.degrees(low):g}..{math.degrees(high):g}°" if is_bounded((low, high))
                     else f"q{j} unbounded" for j, (low, high) in enumerate(limits, 1))
