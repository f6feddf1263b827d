"""Robots as data: a DH table and the layout of the identified parameter vector.

A robot is a :class:`DHTable` (nominal ``a, d, alpha, theta_offset`` per joint,
paper eq. 2). The IRB 120 preset is the paper's Table 2; any serial arm can be
read from a TOML file (see :meth:`DHTable.from_toml`). Nothing here is
hard-wired to six joints.

Parameter vector (DESIGN.md, paper eq. 7): ``δa1..δan, δd1..δdn, δα1..δαn,
δθ1..δθn`` followed, for the cable model, by the absolute encoder-port
position ``PEx, PEy, PEz`` in the base frame. Lengths in mm, angles in radians.

The module imports without torch (the methods that make tensors import it), so that a report built where torch
is not loaded (a figure worker, :mod:`bench.experiment.processes`) reads the names, kinds and bounds of the parameters.
"""

from __future__ import annotations

import json
import math
import unicodedata
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING

import tomli_w

from kinematics.limits import check_limits, limits_from_degrees, limits_in_degrees

if TYPE_CHECKING:
    import torch

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

LENGTH, ANGLE, ANCHOR = "length", "angle", "anchor"
BASE_PREFIX, TOOL_PREFIX = "base_", "tool_"
"""The kinematic parameters of the base group (``base_x .. base_rx``, :data:`kinematics.chain.BASE_STEPS`) and of
the tool group (``tool_x, tool_y, tool_z``, :data:`kinematics.chain.TOOL_STEPS`, and the reflectors' ``tool_x{k}``,
``tool_rz ..``) begin so; their bounds are their own (:class:`ParameterLayout`)."""


@dataclass(frozen=True)
class DHTable:
    """Nominal DH parameters of a serial arm, paper eq. 2 convention.

    ``T_i = Rz(θ_i) Tz(d_i) Tx(a_i) Rx(α_i)`` with ``θ_i = q_i + theta_offset_i``.
    Lengths in mm; angles stored in radians (the TOML file and reports use degrees).
    ``joint_limits``: each joint's ``(lower, upper)`` range of motion in radians, ``()`` when unknown
    (:mod:`kinematics.limits`); not compared and not in :meth:`describe`: it is not kinematics.
    """

    name: str
    a: tuple[float, ...]
    d: tuple[float, ...]
    alpha: tuple[float, ...]
    theta_offset: tuple[float, ...]
    joint_limits: tuple[tuple[float, float], ...] = field(default=(), compare=False)

    def __post_init__(self) -> None:
        n = len(self.a)
        if n == 0:
            raise ValueError(f"robot {self.name!r}: the DH table has no joints")
        for column in ("d", "alpha", "theta_offset"):
            if len(getattr(self, column)) != n:
                raise ValueError(
                    f"robot {self.name!r}: column {column!r} has {len(getattr(self, column))} "
                    f"entries, column 'a' has {n}"
                )
        object.__setattr__(self, "joint_limits", check_limits(self.joint_limits, n, f"robot {self.name!r}"))

    @property
    def n_joints(self) -> int:
        return len(self.a)

    @property
    def reach(self) -> float:
        """``Σ|a| + Σ|d|``, mm: a bound on the flange's distance from the base origin."""
        return sum(abs(v) for v in self.a) + sum(abs(v) for v in self.d)

    def describe(self) -> dict:
        """The table as plain data (run folders, sweep cell ids): lengths mm, angles radians."""
        return {"name": self.name, "a": list(self.a), "d": list(self.d), "alpha": list(self.alpha),
                "theta_offset": list(self.theta_offset)}

    def joint_angles(self, q: torch.Tensor) -> torch.Tensor:
        """``q: (N, n)`` joint angles → ``(n, N)`` the DH ``θ = q + offset``, joint-major."""
        return (q + self.nominal(q.dtype, q.device)[3]).T

    def nominal(self, dtype: torch.dtype | None = None, device: torch.device | str = "cpu") -> torch.Tensor:
        """Returns the nominal table as a ``(4, n)`` tensor (float64 unless ``dtype``, on ``device``), rows
        ``a, d, α, θ-offset``."""
        # deferred: kinematics.robot imports without torch (a figure worker reads robot files)
        import torch

        return torch.tensor([self.a, self.d, self.alpha, self.theta_offset], dtype=dtype or torch.float64,
                            device=device)

    @classmethod
    def from_degrees(cls, name: str, a, d, alpha_deg, theta_offset_deg) -> DHTable:
        return cls(
            name=name,
            a=tuple(float(v) for v in a),
            d=tuple(float(v) for v in d),
            alpha=tuple(math.radians(v) for v in alpha_deg),
            theta_offset=tuple(math.radians(v) for v in theta_offset_deg),
        )

    def calibrated(self, deviations: torch.Tensor, name: str | None = None) -> DHTable:
        """The table with DH deviations added: ``deviations: (≥4n,)`` ordered ``δa, δd, δα, δθ``
        (radians; extra entries such as the anchor are ignored). ``δθ`` joins the offset."""
        n = self.n_joints
        dev = [float(v) for v in deviations[: 4 * n]]
        column = lambda base, k: tuple(b + v for b, v in zip(base, dev[k * n : (k + 1) * n]))
        return DHTable(name or f"{self.name} (calibrated)", column(self.a, 0), column(self.d, 1),
                       column(self.alpha, 2), column(self.theta_offset, 3), self.joint_limits)

    def to_toml(self) -> str:
        """The table in the format :meth:`from_toml` reads (lengths mm, angles degrees, full
        precision), written by a TOML writer: any name reads back as it was."""
        lower, upper = limits_in_degrees(self.joint_limits)
        return tomli_w.dumps({
            "name": self.name, "a": [float(v) for v in self.a], "d": [float(v) for v in self.d],
            "alpha": [math.degrees(v) for v in self.alpha],
            "theta_offset": [math.degrees(v) for v in self.theta_offset],
            **({"lower": lower, "upper": upper} if self.joint_limits else {}),
        })

    @classmethod
    def from_toml(cls, path: str | Path) -> DHTable:
        """Reads a robot from a TOML file.

        Format (lengths in mm, angles in degrees)::

            name = "my-arm"
            a = [0, 270, 70, 0, 0, 0]
            d = [290, 0, 0, 302, 0, 72]
            alpha = [-90, 0, -90, 90, -90, 0]
            theta_offset = [0, -90, 0, 0, 0, 0]
            lower = [-165, -110, -110, -160, -120, -400]   # optional: joint limits, degrees
            upper = [165, 110, 70, 160, 120, 400]

        ``name`` is optional (the file's stem); ``lower`` and ``upper`` (both or neither) are the joint
        limits (:mod:`kinematics.limits`; ``-inf`` and ``inf`` for a joint without limits). Every error
        is a ``ValueError`` naming the file and, where there is one, the key: a directory, a file
        that is not UTF-8 text or not TOML, a missing or unknown key (a typo is not silently
        ignored), a value that is not a list of finite numbers, columns of different lengths, limits
        that are no range.
        """
        path = Path(path)
        return cls.from_document(read_document(path, "robot file"), path)

    @classmethod
    def from_document(cls, doc: dict, path: Path, extra: tuple[str, ...] = ()) -> DHTable:
        """The table of a parsed robot file ``doc`` (read from ``path``, named in errors); keys
        beyond the table's are refused unless listed in ``extra`` (they are the caller's)."""
        columns = ("a", "d", "alpha", "theta_offset")
        missing = [k for k in columns if k not in doc]
        if missing:
            raise ValueError(f"{path}: missing key(s) {', '.join(missing)}")
        unknown = sorted(set(doc) - set(columns) - {"name", *LIMIT_KEYS, *extra})
        if unknown:
            expected = ", ".join(("name", *columns, *LIMIT_KEYS, *extra))
            raise ValueError(f"{path}: unknown key(s) {', '.join(unknown)} (expected {expected})")
        if not isinstance(doc.get("name", ""), str):
            raise ValueError(f"{path}: key 'name' must be a string")
        for key in columns:
            finite_list(doc[key], path, key)
        check_table_units(doc, path)
        try:
            table = cls.from_degrees(doc.get("name", path.stem), *(doc[k] for k in columns))
        except ValueError as err:
            raise ValueError(f"{path}: {err}") from None
        return replace(table, joint_limits=_file_limits(doc, path, table.n_joints))


LIMIT_KEYS = ("lower", "upper")
"""A robot file's optional joint limits: one lower and one upper bound per joint, degrees."""


def _file_limits(doc: dict, path: Path, joints: int) -> tuple[tuple[float, float], ...]:
    """The joint limits (radians) of a robot file's ``lower`` and ``upper`` keys, ``()`` without them; a
    ``ValueError`` naming the file and key for one key without the other, a value that is not a list of numbers
    (``±inf`` allowed), the wrong count or a bound pair that is no range."""
    given = [key for key in LIMIT_KEYS if key in doc]
    if not given:
        return ()
    if len(given) == 1:
        raise ValueError(f"{path}: key {given[0]!r} without {'upper' if given[0] == 'lower' else 'lower'}: joint "
                         f"limits need both (degrees, one per joint)")
    for key in LIMIT_KEYS:
        values = doc[key]
        if not isinstance(values, list) or not all(
                isinstance(v, (int, float)) and not isinstance(v, bool) and not math.isnan(v) for v in values):
            raise ValueError(f"{path}: key {key!r} must be a list of numbers (degrees; -inf or inf for no limit)")
        if len(values) != joints:
            raise ValueError(f"{path}: key {key!r} must hold {joints} numbers, got {len(values)}")
    return limits_from_degrees(doc["lower"], doc["upper"], joints, str(path))


def read_document(path: Path, what: str) -> dict:
    """A TOML file (or JSON, by its ``.json`` suffix) as a dict; every failure a ``ValueError``
    naming the file: a directory, missing, unreadable, not UTF-8, not TOML/JSON, not a table."""
    if path.is_dir():
        raise ValueError(f"{path}: is a directory, not a {what} (give a .toml file)")
    try:
        text = path.read_bytes().decode("utf-8-sig")
        doc = json.loads(text) if path.suffix.lower() == ".json" else tomllib.loads(text)
    except FileNotFoundError:
        raise ValueError(f"{path}: {what} not found") from None
    except OSError as err:
        raise ValueError(f"{path}: cannot read the {what} ({err.strerror})") from None
    except UnicodeDecodeError as err:
        raise ValueError(f"{path}: not UTF-8 text (byte {err.start}); a {what} is UTF-8 TOML or JSON") from None
    except tomllib.TOMLDecodeError as err:
        raise ValueError(f"{path}: not valid TOML ({err})") from None
    except json.JSONDecodeError as err:
        raise ValueError(f"{path}: not valid JSON ({err})") from None
    if not isinstance(doc, dict):
        raise ValueError(f"{path}: a {what} holds a table of keys, not {type(doc).__name__}")
    return doc


def finite_list(values, path: Path, key: str, length: int | None = None) -> list[float]:
    """``values`` as a list of finite numbers (of ``length`` entries when given), else a ``ValueError``
    naming the file and the key."""
    if not isinstance(values, list) or not all(
        isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in values
    ):
        raise ValueError(f"{path}: key {key!r} must be a list of finite numbers")
    if length is not None and len(values) != length:
        raise ValueError(f"{path}: key {key!r} must hold {length} numbers, got {len(values)}")
    return [float(v) for v in values]


def robot_toml(robot: DHTable, comment: str) -> str:
    """A robot file: ``comment`` as a header of ``#`` lines, then :meth:`DHTable.to_toml`.

    Every line of ``comment`` (split at any line break, ``\\r`` and ``\\u2028`` included)
    becomes one comment line, and the other control characters, which a TOML comment may
    not hold, are written as their escapes (``\\x00``): no text, such as a data file name
    with a line break, can end the comment early or make the file unreadable.
    """
    lines = ("".join(ch.encode("unicode_escape").decode("ascii") if _control(ch) else ch for ch in line)
             for line in comment.splitlines() or [""])
    return "".join(f"# {line}".rstrip() + "\n" for line in lines) + robot.to_toml()


def _control(ch: str) -> bool:
    """A control character other than tab (not allowed in a TOML comment)."""
    return ch != "\t" and unicodedata.category(ch) == "Cc"


IRB120 = DHTable.from_degrees(
    "ABB IRB 120",
    a=(0, 270, 70, 0, 0, 0),
    d=(290, 0, 0, 302, 0, 72),
    alpha_deg=(-90, 0, -90, 90, -90, 0),
    theta_offset_deg=(0, -90, 0, 0, 0, 0),
)
"""The paper's Table 2."""


UR5 = DHTable.from_degrees(
    "UR5",
    a=(0, -425, -392.25, 0, 0, 0),
    d=(89.159, 0, 0, 109.15, 94.65, 82.3),
    alpha_deg=(90, 0, 0, 90, -90, 0),
    theta_offset_deg=(0, 0, 0, 0, 0, 0),
)
"""Universal Robots' published DH table of the UR5: joint axes 2, 3 and 4 are parallel (α2 = α3 = 0)."""

PRESETS = {"irb120": IRB120, "abbirb120": IRB120, "ur5": UR5}
RADIAN_LIKE = (math.pi / 2, math.pi)
"""α or θ-offset values that a table in radians holds where one in degrees holds 90 and 180."""
METRE_LIKE_REACH_MM = 50.0
"""A robot file whose Σ|a| + Σ|d| is below this many millimetres is an arm of metres written in metres."""


def check_table_units(doc: dict, path: Path) -> None:
    """Refuses a robot file whose angles look like radians (some α or θ offset within 1e-3 of ±π/2 or ±π: no arm is
    built with a twist of 1.571° or 3.142°) or whose lengths look like metres (Σ|a| + Σ|d| below
    :data:`METRE_LIKE_REACH_MM`), naming the key: the format is degrees and millimetres, and a table in other units
    gave a held-out RMSE of 1e16 mm or a linear-algebra traceback."""
    angles = {key: [float(v) for v in doc[key]] for key in ("alpha", "theta_offset")}
    for key, values in angles.items():
        radian_like = [v for v in values if any(abs(abs(v) - r) < 1e-3 for r in RADIAN_LIKE)]
        if radian_like:
            raise ValueError(f"{path}: key {key!r} holds {', '.join(f'{v:g}' for v in radian_like)}, which look like "
                             f"radians (π/2, π); the format is degrees (write 90, 180)")
    reach = sum(abs(float(v)) for v in doc["a"]) + sum(abs(float(v)) for v in doc["d"])
    if 0 < reach < METRE_LIKE_REACH_MM:
        raise ValueError(f"{path}: keys 'a' and 'd' add up to {reach:g}, which looks like metres (an arm that "
                         f"reaches {reach * 1000:g} mm); the format is millimetres")


@dataclass(frozen=True)
class ParameterLayout:
    """Names, kinds and default bounds of the identified parameter vector.

    Bounds, per group, around the start (``center`` of :meth:`bounds`, usually x0):

    * the arm's deviations (DH, MDH, Hayati or URDF joint origins; paper, "Experimental verifications";
      DESIGN.md): ±``length_bound`` mm on lengths, ±``angle_bound_deg`` on angles;
    * the anchor (cable port), when it is part of the vector: ±``anchor_bound`` mm around its pre-fit;
    * the base group (:data:`BASE_PREFIX`: ``base_x .. base_rx``, a tracker's frame in the robot's base, pre-fitted
      from the data): ±``base_length_bound`` mm (200) and ±``base_angle_bound_deg`` (180°) around the pre-fit. The
      group is a rigid motion the data determine (with the joint-1 deviations it combines with, which keep their
      box), not a machining tolerance: the box only fences off a divergent fit (a frame metres away), so translations
      may move two decimetres and rotations all the way round; ±180° on yaw-pitch-roll covers every rotation;
    * the tool group (:data:`TOOL_PREFIX`: ``tool_x, tool_y, tool_z``, a tracker's reflector or probe in the
      flange frame; ``tool_x{k}..`` of several reflectors; ``tool_rz .. tool_rx`` of an SMR nest's frame):
      ±``tool_length_bound`` mm (200) and ±``tool_angle_bound_deg`` (180°) around its start (``--tool``, a
      pre-fit, or the flange): a reflector or a probe tip sits within two decimetres of the flange on a tracker
      setup, so one given no start is still inside the box.

    The frame groups' boxes are not a search scale: a population method that spread its swarm or clamped its
    velocity by a ±200 mm, ±180° box would search nine directions 20–40 times wider than the arm's. The *search box*
    (:meth:`search_bounds`, :attr:`optimizers.Problem.search_lower`) is the arm's box on every kinematic parameter,
    frames included (the pre-fitted frame's and a given tool's error is of the order of the arm's deviations), the
    port's on the anchor and an extension's own: the swarms' spread and moves, the filters' priors, the
    identifiability's column scaling and the reference optimum's starts use it, the bounds only bound.

    ``kinematic``: the ``(name, kind)`` of the kinematic parameters of a :class:`kinematics.chain.Chain`
    (``()``: the ``4n`` DH deviations). ``extra``: named parameters appended after the anchor
    (measurement-model extensions, :mod:`kinematics.extensions`), each ``(name, kind, half_width)`` with
    the half-width of its bounds (and search box) around the start in internal units (mm, rad) and a start of zero.
    """

    n_joints: int
    with_anchor: bool = True
    length_bound: float = 5.0
    angle_bound_deg: float = 8.0
    anchor_bound: float = 5.0
    base_length_bound: float = 200.0
    base_angle_bound_deg: float = 180.0
    tool_length_bound: float = 200.0
    tool_angle_bound_deg: float = 180.0
    extra: tuple[tuple[str, str, float], ...] = ()
    kinematic: tuple[tuple[str, str], ...] = ()
    names: tuple[str, ...] = field(init=False)
    kinds: tuple[str, ...] = field(init=False)

    def __post_init__(self) -> None:
        n = self.n_joints
        names, kinds = [name for name, _ in self.kinematic], [kind for _, kind in self.kinematic]
        if not self.kinematic:
            for symbol, kind in (("a", LENGTH), ("d", LENGTH), ("alpha", ANGLE), ("theta", ANGLE)):
                names += [f"d{symbol}{i + 1}" for i in range(n)]
                kinds += [kind] * n
        if self.with_anchor:
            names += ["PEx", "PEy", "PEz"]
            kinds += [ANCHOR] * 3
        names += [name for name, _, _ in self.extra]
        kinds += [kind for _, kind, _ in self.extra]
        if len(set(names)) != len(names):
            raise ValueError(f"parameter names repeat: {', '.join(sorted({n for n in names if names.count(n) > 1}))}")
        object.__setattr__(self, "names", tuple(names))
        object.__setattr__(self, "kinds", tuple(kinds))

    @classmethod
    def of(cls, robot, with_anchor: bool, extra: tuple[tuple[str, str, float], ...] = ()) -> ParameterLayout:
        """The layout of ``robot`` (a :class:`DHTable` or a :class:`kinematics.chain.Chain`)."""
        kinematic = () if isinstance(robot, DHTable) else robot.parameters
        return cls(robot.n_joints, with_anchor=with_anchor, extra=extra, kinematic=kinematic)

    @property
    def size(self) -> int:
        return len(self.names)

    @property
    def n_kinematic(self) -> int:
        """The kinematic parameters (DH deviations or a chain's), first in the vector."""
        return len(self.kinematic) if self.kinematic else 4 * self.n_joints

    @property
    def n_base(self) -> int:
        """The DH deviations and the anchor: the entries before the extensions'."""
        return self.size - len(self.extra)

    def kind_mask(self, kind: str, device: torch.device | str = "cpu") -> torch.Tensor:
        """``(p,)`` bool mask of the parameters of one kind, on ``device``."""
        # deferred: kinematics.robot imports without torch (a figure worker reads robot files)
        import torch

        return torch.tensor([k == kind for k in self.kinds], device=device)

    def x0(self, anchor: torch.Tensor | None = None) -> torch.Tensor:
        """``(p,)`` start: zero DH deviation and the given (pre-fitted) anchor, on the anchor's device."""
        # deferred: kinematics.robot imports without torch (a figure worker reads robot files)
        import torch

        x = torch.zeros(self.size, dtype=torch.float64,
                        device=anchor.device if isinstance(anchor, torch.Tensor) else "cpu")
        if self.with_anchor:
            if anchor is None:
                raise ValueError("the cable model needs an anchor (encoder port) to start from")
            x[self.n_kinematic : self.n_kinematic + 3] = torch.as_tensor(anchor, dtype=torch.float64, device=x.device)
        return x

    def half_width(self, name: str, kind: str) -> float:
        """The half-width of the bounds of the kinematic parameter or anchor coordinate ``name`` of ``kind``, in
        internal units (mm, rad): its group's (class docstring)."""
        if name.startswith(BASE_PREFIX):
            return self._by_kind(kind, self.base_length_bound, self.base_angle_bound_deg)
        if name.startswith(TOOL_PREFIX):
            return self._by_kind(kind, self.tool_length_bound, self.tool_angle_bound_deg)
        return self.search_half_width(kind)

    def search_half_width(self, kind: str) -> float:
        """The half-width of the search box of a kinematic parameter or anchor coordinate of ``kind`` (internal
        units): the arm's box, the port's for the anchor."""
        return self._by_kind(kind, self.length_bound, self.angle_bound_deg)

    def _by_kind(self, kind: str, lengths: float, angles_deg: float) -> float:
        """``lengths`` mm for a length, ``angles_deg`` in radians for an angle, the port's half-width for the
        anchor."""
        return {LENGTH: lengths, ANGLE: math.radians(angles_deg), ANCHOR: self.anchor_bound}[kind]

    def bounds(self, center: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(p,), (p,)`` lower and upper bounds around ``center`` (usually x0), each group's own (class docstring)."""
        half = [self.half_width(name, kind) for name, kind in zip(self.names[: self.n_base], self.kinds)]
        return self._around(center, half)

    def search_bounds(self, center: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(p,), (p,)`` the search box around ``center`` (class docstring): the arm's box on every kinematic
        parameter, the port's on the anchor, an extension's own; the bounds themselves but for the frame groups."""
        return self._around(center, [self.search_half_width(kind) for kind in self.kinds[: self.n_base]])

    def search_scale(self, center: torch.Tensor) -> torch.Tensor:
        """``(p,)`` the half-widths of the search box around ``center``: the identifiability's column scale
        (:func:`kinematics.identifiability.model_identifiability`), also the pose planning's and the truth's."""
        lower, upper = self.search_bounds(center)
        return (upper - lower) / 2

    def _around(self, center: torch.Tensor, half: list[float]) -> tuple[torch.Tensor, torch.Tensor]:
        """``center ∓ half`` with the extensions' half-widths appended to ``half`` (the entries before them)."""
        # deferred: kinematics.robot imports without torch (a figure worker reads robot files)
        import torch

        width = torch.tensor(half + [w for _, _, w in self.extra], dtype=torch.float64, device=center.device)
        return center - width, center + width

    def to_display(self, x: torch.Tensor) -> torch.Tensor:
        """Converts angles to degrees for files and reports; ``x: (..., p)``."""
        return x * self._angle_scale(180.0 / math.pi, x)

    def from_display(self, x: torch.Tensor) -> torch.Tensor:
        """Inverse of :meth:`to_display`."""
        return x * self._angle_scale(math.pi / 180.0, x)

    def _angle_scale(self, factor: float, like: torch.Tensor) -> torch.Tensor:
        """``(p,)``: ``factor`` on angles, 1 elsewhere, in ``like``'s dtype and on its device (a float32 factor would
        cost 1e-8 relative on every angle)."""
        one = like.new_ones(self.size)
        return (one * factor).where(self.kind_mask(ANGLE, like.device), one)
