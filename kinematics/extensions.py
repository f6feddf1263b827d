"""Measurement-model extensions: what a cable reading holds beyond paper eq. 1, as plug-ins.

The cable model predicts the reading ``L = ||P(q) − P_E||``. An extension adds named parameters
(appended to the parameter vector after the port, each with a kind and bounds:
:class:`kinematics.robot.ParameterLayout` ``extra``) and changes one step of that prediction:

* ``tool`` (:class:`ToolOffset`): the cable is attached at a point ``t`` fixed in the flange
  frame, not at the flange centre: ``P = T(q)·t`` (``tool_x, tool_y, tool_z``, ±50 mm). Within
  the DH bounds ``t`` trades with ``δa6, δθ6, δd6`` (they move the same point); what it adds is
  the reach beyond them, and what is identified is the attachment point, not ``t`` alone.
* ``group`` (:class:`GroupOffset`): an encoder zero per measurement session: ``L = d + c_g``
  (``offset[<session>]``, ±20 mm). A row of a session without training rows is predicted with
  the mean of the sessions' offsets.
* ``drift`` (:class:`Drift`): a length zero that drifts linearly in sample order:
  ``L = d + c0 + c1·s`` with ``s`` the row's place in the file scaled to [−1, 1]
  (``length_zero``, ``length_drift``, ±10 mm).
* ``scale`` (:class:`Scale`): a length scale, ``L = d·(1 + k/1000)`` (``length_scale`` in mm per
  metre, ±5 mm/m). Scaling every reading is scaling the whole arm and the port, which the DH length
  deviations already do: with them free the scale is a combination (``calbench identify``), and it
  is identified only when the lengths are fixed (``--fix``) or known.
* ``compliance`` (:class:`Compliance`): joints 2 and 3 deflect in proportion to the gravity load
  on them: ``θ_i ← θ_i + c_i·τ_i(q)`` with ``τ_i = −∂P_z/∂θ_i`` at the nominal, the lever arm
  (m) of a unit weight at the flange about joint ``i``'s axis (gravity along −z of the base);
  ``compliance2, compliance3`` in rad per metre (±2°/m).

Extensions compose (``cable+tool+group``): the point first, then the joint angles, then the
length steps in the order given. :class:`ExtendedCableModel` is the model of such a spec; it has
the interface of :class:`kinematics.measurement.CableModel` (``layout``, ``residuals``,
``jacobian``: closed form but with compliance, which uses forward-mode autodiff; ``subset``, ``fit_anchor``),
so every method and every analysis sees it through the same :class:`optimizers.Problem`. Third parties add extensions
through the entry-point group ``calbench.extensions`` (a module that registers with
:func:`register_extension`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from importlib.metadata import entry_points

import torch

from kinematics.fk import CandidateTerms, PoseSet, add_angles, flange_jacobian, point_jacobian, point_kernel
from kinematics.jacobian import batched_jacobian
from kinematics.measurement import CableModel
from kinematics.robot import ANGLE, LENGTH, DHTable, ParameterLayout

BASE_MODEL = "cable"
POSITION_MODEL = "position"
"""The laser tracker's model (:class:`kinematics.measurement.PositionModel`), beside the cable's."""
POSE_MODEL = "pose"
"""A 6-DoF tracker probe's model, position and orientation (:class:`kinematics.measurement.PoseModel`)."""
ENTRY_POINT_GROUP = "calbench.extensions"
_EXTENSIONS: dict[str, type] = {}
_loaded = False


def register_extension(name: str):
    """Class decorator: registers a measurement-model extension under ``name`` (a clash raises)."""

    def decorate(cls):
        if name in _EXTENSIONS and _EXTENSIONS[name] is not cls:
            raise ValueError(f"a model extension named {name!r} is registered already")
        cls.name = name
        _EXTENSIONS[name] = cls
        return cls

    return decorate


def extensions() -> dict[str, type]:
    """Name → class of every registered extension (ours, then the entry points')."""
    global _loaded
    if not _loaded:
        _loaded = True
        for ep in entry_points(group=ENTRY_POINT_GROUP):
            ep.load()
    return dict(_EXTENSIONS)


def parse_model(spec: str) -> tuple[str, ...]:
    """``"cable"``, ``"position"`` or ``"cable+tool+group"`` → the extension names, checked (``()`` for a plain
    model)."""
    parts = [p.strip() for p in spec.split("+")]
    if parts in ([POSITION_MODEL], [POSE_MODEL]):
        return ()
    if parts and parts[0] in (POSITION_MODEL, POSE_MODEL):
        raise ValueError(f"--model {spec!r}: the extensions are of the cable model; the {parts[0]} model takes none")
    if not parts or parts[0] != BASE_MODEL:
        raise ValueError(f"--model must start with {BASE_MODEL!r} (e.g. cable+tool+group), got {spec!r}")
    names = tuple(parts[1:])
    known = extensions()
    unknown = [n for n in names if n not in known]
    if unknown or "" in names:
        raise ValueError(f"unknown model extension(s) {', '.join(repr(n) for n in unknown or [''])}; "
                         f"known: {', '.join(sorted(known))}")
    if len(set(names)) != len(names):
        raise ValueError(f"--model names an extension twice: {spec!r}")
    return names


@dataclass(frozen=True, eq=False)
class RowContext:
    """What extensions may know of each row besides its pose and reading: ``session: (N,)`` the
    index of its session in ``sessions`` (−1: a session without parameters, e.g. not in the
    training rows), ``order: (N,)`` its place in the file scaled to [−1, 1], ``lever: (n, N)``
    the gravity lever arms of :class:`Compliance` (m)."""

    sessions: tuple[str, ...]
    session: torch.Tensor
    order: torch.Tensor
    lever: torch.Tensor

    @classmethod
    def of(cls, poses: PoseSet, labels: tuple[str, ...], rows: torch.Tensor, total_rows: int,
           sessions: tuple[str, ...] | None = None) -> RowContext:
        """The context of ``poses`` (the data rows ``rows: (N,)`` of ``total_rows``), with session
        ``labels`` per row (``()``: one session) and the parameter ``sessions`` (default: those
        present, in order of appearance)."""
        labels = labels or ("all",) * len(rows)
        present = tuple(dict.fromkeys(labels))
        sessions = present if sessions is None else sessions
        index = {label: k for k, label in enumerate(sessions)}
        session = torch.tensor([index.get(label, -1) for label in labels], dtype=torch.long)
        order = rows.to(torch.float64) * (2.0 / max(1, total_rows - 1)) - 1.0
        zero = torch.zeros(1, 4 * poses.robot.n_joints, dtype=torch.float64)
        _, dp = flange_jacobian(poses, zero)  # (1, N, 3, 4n)
        n = poses.robot.n_joints
        lever = -dp[0, :, 2, 3 * n :].T / 1000.0  # (n, N): −∂P_z/∂θ_i, m
        return cls(sessions, session, order, lever)

    def subset(self, rows) -> RowContext:
        return RowContext(self.sessions, self.session[rows], self.order[rows], self.lever[:, rows])


class ToolOffset:
    """The cable attachment ``t`` in the flange frame (mm)."""

    def parameters(self, context: RowContext) -> tuple[tuple[str, str, float], ...]:
        return tuple((f"tool_{axis}", LENGTH, 50.0) for axis in "xyz")


class GroupOffset:
    """An encoder zero per session (mm); a session without a parameter gets the mean."""

    def parameters(self, context: RowContext) -> tuple[tuple[str, str, float], ...]:
        return tuple((f"offset[{label}]", LENGTH, 20.0) for label in context.sessions)

    def length(self, reading: torch.Tensor, values: torch.Tensor, context: RowContext) -> torch.Tensor:
        """``reading: (B, N)``, ``values: (B, G)`` → ``(B, N)``."""
        padded = torch.cat([values, values.mean(dim=1, keepdim=True)], dim=1)  # (B, G + 1): −1 → the mean
        index = torch.where(context.session < 0, values.shape[1], context.session)
        return reading + padded[:, index]

    def length_jacobian(self, reading, values, context):
        """``∂(new reading)/∂(reading)`` (a factor) and ``∂/∂values: (B, N, G)``."""
        columns = values.shape[1]
        own = torch.nn.functional.one_hot(context.session.clamp_min(0), columns).to(reading.dtype)  # (N, G)
        own = torch.where((context.session < 0)[:, None], own.new_full((), 1.0 / columns), own)
        return 1.0, own.expand(reading.shape[0], *own.shape)


class Drift:
    """A length zero ``c0`` and its linear drift ``c1`` over the file's sample order (mm)."""

    def parameters(self, context: RowContext) -> tuple[tuple[str, str, float], ...]:
        return (("length_zero", LENGTH, 10.0), ("length_drift", LENGTH, 10.0))

    def length(self, reading: torch.Tensor, values: torch.Tensor, context: RowContext) -> torch.Tensor:
        return reading + values[:, 0:1] + values[:, 1:2] * context.order  # (B, N)

    def length_jacobian(self, reading, values, context):
        own = torch.stack([torch.ones_like(context.order), context.order], dim=-1)  # (N, 2)
        return 1.0, own.expand(reading.shape[0], *own.shape)


class Scale:
    """A length scale, mm per metre of cable."""

    def parameters(self, context: RowContext) -> tuple[tuple[str, str, float], ...]:
        return (("length_scale", LENGTH, 5.0),)

    def length(self, reading: torch.Tensor, values: torch.Tensor, context: RowContext) -> torch.Tensor:
        return reading * (1.0 + values[:, 0:1] / 1000.0)

    def length_jacobian(self, reading, values, context):
        return (1.0 + values[:, 0:1] / 1000.0)[..., None], (reading / 1000.0)[..., None]  # (B, 1, 1), (B, N, 1)


class Compliance:
    """Gravity deflection of joints 2 and 3 (rad per metre of lever arm)."""

    joints = (1, 2)  # 0-based: joints 2 and 3

    def parameters(self, context: RowContext) -> tuple[tuple[str, str, float], ...]:
        if context.lever.shape[0] < 3:
            raise ValueError(f"the compliance extension models joints 2 and 3; this robot has "
                             f"{context.lever.shape[0]} joint(s)")
        return tuple((f"compliance{j + 1}", ANGLE, math.radians(2.0)) for j in self.joints)


for _name, _cls in (("tool", ToolOffset), ("group", GroupOffset), ("drift", Drift), ("scale", Scale),
                    ("compliance", Compliance)):
    register_extension(_name)(_cls)


@dataclass(frozen=True, eq=False)
class ExtendedCableModel:
    """The cable model with ``names`` extensions (:func:`parse_model`) over ``poses`` and
    ``lengths: (N,)``, with ``context`` per row. ``layout`` appends the extensions' parameters."""

    poses: PoseSet
    lengths: torch.Tensor
    names: tuple[str, ...]
    context: RowContext
    layout: ParameterLayout = field(init=False)
    parts: tuple = field(init=False)
    slices: tuple[slice, ...] = field(init=False)  # each part's columns in the parameter vector

    def __post_init__(self) -> None:
        if not isinstance(self.poses.robot, DHTable):
            raise ValueError(f"robot {self.poses.robot.name!r}: the cable model's extensions work with standard DH "
                             f"tables; a chain (MDH, Hayati, URDF) takes the plain cable model")
        known = extensions()
        parts = tuple(known[name]() for name in self.names)
        groups = [part.parameters(self.context) for part in parts]
        layout = ParameterLayout(self.poses.robot.n_joints, with_anchor=True, extra=tuple(p for g in groups for p in g))
        ends = [layout.n_base + sum(len(g) for g in groups[: k + 1]) for k in range(len(groups))]
        object.__setattr__(self, "parts", parts)
        object.__setattr__(self, "layout", layout)
        object.__setattr__(self, "slices", tuple(slice(end - len(g), end) for end, g in zip(ends, groups)))
        if self.lengths.shape != (len(self.poses),):
            raise ValueError(f"need one cable length per pose: {tuple(self.lengths.shape)} vs {len(self.poses)} poses")

    @property
    def base(self) -> CableModel:
        """The plain cable model of the same rows."""
        return CableModel(self.poses, self.lengths)

    def predicted(self, x: torch.Tensor) -> torch.Tensor:
        """``x: (B, p)`` → the predicted readings ``(B, N)`` mm."""
        reading = self.distance(x)
        for part, where in zip(self.parts, self.slices):
            if hasattr(part, "length"):
                reading = part.length(reading, x[:, where], self.context)
        return reading

    @property
    def moves_the_point(self) -> bool:
        """Whether an extension changes the geometry (the point or the joint angles)."""
        return any(isinstance(part, (ToolOffset, Compliance)) for part in self.parts)

    def geometry_columns(self) -> list[int]:
        """The parameters the distance depends on: the DH deviations, the port, tool and compliance."""
        columns = list(range(self.layout.n_base))
        for part, where in zip(self.parts, self.slices):
            if not hasattr(part, "length"):
                columns += list(range(where.start, where.stop))
        return columns

    def distance(self, x: torch.Tensor) -> torch.Tensor:
        """``x: (B, p)`` → ``(B, N)`` the distance from the port to the (tool) point, mm."""
        robot, n = self.poses.robot, self.poses.robot.n_joints
        terms = CandidateTerms.of(robot, x)
        point = x.new_zeros(x.shape[0], 3)
        for part, where in zip(self.parts, self.slices):
            if isinstance(part, ToolOffset):
                point = point + x[:, where]
            elif isinstance(part, Compliance):
                shape = (n, x.shape[0], len(self.poses))
                cos_d = list(terms.cos_dtheta.expand(shape).unbind(0))  # n × (B, N)
                sin_d = list(terms.sin_dtheta.expand(shape).unbind(0))
                for k, joint in enumerate(part.joints):
                    deflection = x[:, where][:, k : k + 1] * self.context.lever[joint]  # (B, N) rad
                    cos_d[joint], sin_d[joint] = add_angles(cos_d[joint], sin_d[joint], torch.cos(deflection),
                                                            torch.sin(deflection))
                terms = terms._replace(cos_dtheta=torch.stack(cos_d), sin_dtheta=torch.stack(sin_d))
        px, py, pz = point_kernel(terms, self.poses.cos_theta, self.poses.sin_theta, point)  # (B, N)
        anchor = x[:, self.layout.n_kinematic : self.layout.n_kinematic + 3]
        return ((px - anchor[:, 0:1]) ** 2 + (py - anchor[:, 1:2]) ** 2 + (pz - anchor[:, 2:3]) ** 2).sqrt()

    def residuals(self, x: torch.Tensor) -> torch.Tensor:
        """``x: (B, p)`` → ``(B, N)`` mm, predicted minus measured."""
        return self.predicted(x) - self.lengths

    def jacobian(self, x: torch.Tensor) -> torch.Tensor:
        """``x: (B, p)`` → ``(B, N, p)``. The distance's columns in closed form
        (:meth:`CableModel.linearize`, or :meth:`_tool_linearize` with a tool point), by forward-mode
        autodiff over the geometry's columns only with compliance (:func:`batched_jacobian`); the
        length steps' columns in closed form, chained through each step's factor."""
        geometry = self.geometry_columns()
        compliant = any(isinstance(part, Compliance) for part in self.parts)
        if self.moves_the_point and not compliant:  # a tool point: closed form too
            reading, jac_geometry = self._tool_linearize(x)
        elif self.moves_the_point:
            index = torch.tensor(geometry)

            def row_jacobian(row: torch.Tensor) -> torch.Tensor:  # (1, p) -> (1, N, k)
                return batched_jacobian(lambda xg: self.distance(row.detach().index_copy(1, index, xg)), row[:, index])

            reading = self.distance(x)
            jac_geometry = torch.cat([row_jacobian(x[b : b + 1]) for b in range(x.shape[0])])  # (B, N, k)
        else:
            r, jac_geometry = self.base.linearize(x[:, : self.layout.n_base])  # (B, N), (B, N, 27)
            reading = r + self.lengths
        jac = x.new_zeros(x.shape[0], len(self.poses), self.layout.size)
        jac[..., geometry] = jac_geometry
        for part, where in zip(self.parts, self.slices):
            if hasattr(part, "length"):
                factor, own = part.length_jacobian(reading, x[:, where], self.context)
                jac = jac * factor
                jac[..., where] = own
                reading = part.length(reading, x[:, where], self.context)
        return jac

    def _tool_linearize(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The distance to the tool point and its Jacobian in the geometry columns (DH, port, tool),
        closed form (:func:`kinematics.fk.point_jacobian`): ``(B, N)``, ``(B, N, 4n + 6)``."""
        where = next(w for part, w in zip(self.parts, self.slices) if isinstance(part, ToolOffset))
        n_kinematic = self.layout.n_kinematic
        tip, dp, dt = point_jacobian(self.poses, x, x[:, where])  # (B, N, 3), (B, N, 3, 4n), (B, N, 3, 3)
        offset = tip - x[:, None, n_kinematic : n_kinematic + 3]  # (B, N, 3)
        distance = torch.linalg.vector_norm(offset, dim=-1, keepdim=True)  # (B, N, 1)
        u = offset / distance  # (B, N, 3)
        along = lambda d: (d * u[..., None]).sum(dim=-2)  # noqa: E731  uᵀ ∂P  (B, N, k)
        return distance[..., 0], torch.cat([along(dp), -u, along(dt)], dim=-1)

    def subset(self, rows) -> ExtendedCableModel:
        return ExtendedCableModel(self.poses.subset(rows), self.lengths[rows], self.names, self.context.subset(rows))

    def fit_anchor(self, iterations: int = 20) -> torch.Tensor:
        """The port of the plain model's fit (:meth:`CableModel.fit_anchor`): the extensions start at zero."""
        return self.base.fit_anchor(iterations)

    def start(self) -> torch.Tensor:
        """``(p,)`` the start of a calibration: :meth:`CableModel.start`, the extensions at zero."""
        return self.layout.x0(self.fit_anchor())
