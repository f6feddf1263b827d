"""A laser tracker reading ``K ≥ 2`` reflectors (SMRs) fixed to the flange at every pose, in two forms.

* :class:`ReflectorsModel`, each point its own residuals (``--model position``): reflector ``k`` sits at ``t_k``
  in the flange frame (three parameters each, ``tool_x{k}, tool_y{k}, tool_z{k}``, mm, bounded as the one tool
  point of :class:`kinematics.measurement.PositionModel`: the tool group's ±200 mm around the start,
  :class:`kinematics.robot.ParameterLayout`), the tracker's
  frame (the base group) is shared, and every pose gives ``3K`` residuals ``T_base·F(q)·t_k − p_k`` (``F`` the
  flange frame), pose-major then reflector then x, y, z.
* :func:`frame_model`, three positions → a frame (``--model pose`` with ``K = 3``): each pose's measured frame is
  built from the three points, origin at reflector 1, ``e1`` toward reflector 2, ``e2`` the part of the direction to
  reflector 3 orthogonal to ``e1`` (Gram–Schmidt), ``e3 = e1 × e2`` (:func:`points_frame`), and fitted by the pose
  model (:class:`kinematics.measurement.PoseModel`: position and weighted orientation residuals, six per pose). Its
  tool is reflector 1's point (``tool_x, tool_y, tool_z``) followed by the layout's rotation in the flange frame
  (``tool_rz, tool_ry, tool_rx``, yaw-pitch-roll), both fitted; their start is the layout the three offsets give
  (``--tool`` or the pre-fit below). The form uses six of the nine coordinates (the reflectors' distances are not
  compared): the point form is the one that uses all the data; the frame form is there for tools that describe an
  SMR nest by a frame.

The parameter vector starts with the tracker chain's own (:func:`kinematics.chain.with_frames`: the geometry, the
base group, reflector 1 as its tool point), so the calibrated chain of the first entries is the arm with reflector 1
as its tool, and a truth of the chain (:mod:`kinematics.truth`) compares those entries.

Starts: ``--tool x,y,z;x,y,z;...`` gives one offset per reflector (``Chain.tool_points``), and only the tracker's
frame is pre-fitted (Kabsch on all ``K`` nominal points). Without it the offsets and the frame are pre-fitted
together on the nominal arm (:func:`prefit`: alternate the frame, by Kabsch, and the offsets, by linear least
squares, :data:`PREFIT_ITERATIONS` times): a reflector a decimetre off the flange starts within the box.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import torch

from kinematics.chain import TOOL_STEPS, Chain, Step, chain_frame, chain_pose_jacobian
from kinematics.fk import JACOBIAN_CHUNK_ELEMENTS, PoseSet, map_chunks
from kinematics.frame_fit import PREFIT_ITERATIONS, base_deviations, flange_chain, prefit  # noqa: F401 (their API)
from kinematics.measurement import BASE_FRAME, PoseModel, ResidualRows
from kinematics.robot import LENGTH, DHTable, ParameterLayout

TOOL_ROTATION = (("rz", "tool_rz"), ("ry", "tool_ry"), ("rx", "tool_rx"))
"""The frame form's layout rotation in the flange frame, after reflector 1's point: yaw, pitch, roll (rad)."""


def reflector_parameters(count: int) -> tuple[str, ...]:
    """``tool_x1, tool_y1, tool_z1, …, tool_z{count}``: reflector ``k``'s offset in the flange frame, mm (the names
    follow the file's ``x1, y1, z1`` columns)."""
    return tuple(f"tool_{axis}{k}" for k in range(1, count + 1) for axis in "xyz")


def tool_starts(chain: Chain, count: int) -> tuple[torch.Tensor, bool]:
    """The nominal offsets ``(count, 3)`` mm of the reflectors and whether they were given: ``Chain.tool_points``
    (``--tool x,y,z;…``, one per reflector), else zeros to be pre-fitted. A single ``--tool`` point (the chain's
    tool steps off zero) for several reflectors is refused: which reflector would it be?"""
    given = chain.tool_points
    if given and len(given) != count:
        raise ValueError(f"--tool gives {len(given)} points, the data have {count} reflectors: give one x,y,z per "
                         f"reflector, separated by ';', or none (the offsets are then pre-fitted)")
    if not given and any(s.value != 0.0 for s in chain.steps[-3:]):
        raise ValueError(f"--tool gives one point, the data have {count} reflectors: give one x,y,z per reflector, "
                         f"separated by ';' (x1,y1,z1;x2,y2,z2;...), or none (the offsets are then pre-fitted)")
    return torch.tensor(given or [(0.0, 0.0, 0.0)] * count, dtype=torch.float64), bool(given)


def _nominal_frames(flange: Chain, poses: PoseSet) -> tuple[torch.Tensor, torch.Tensor]:
    """The nominal flange origins ``(N, 3)`` and rotations ``(N, 3, 3)``, the tracker's frame at zero."""
    origin, rotation = chain_frame(flange, poses, poses.q.new_zeros(1, len(flange.order)))
    return origin[0], rotation[0]


def _check_base(flange: Chain) -> bool:
    """Whether the chain has the base group (the tracker's frame), which must then have a zero nominal."""
    if not all(name in flange.order for name in BASE_FRAME):
        return False
    if any(step.value != 0.0 for step in flange.steps if step.parameter in BASE_FRAME):
        raise ValueError(f"robot {flange.name!r}: the base group of a tracker chain must have a zero nominal "
                         f"(its start is fitted)")
    return True


@dataclass(frozen=True)
class ReflectorsModel:
    """Each reflector its own residuals (module docstring): ``poses`` of the tracker chain, ``measured: (N, K, 3)``
    mm, the points of the ``K`` reflectors in the tracker's frame. ``x: (B, p)`` is the flange chain's parameters
    (the tracker chain's but its tool point) then ``K`` offsets, reflector ``k``'s at ``nominal_k + x``, the
    nominal being ``--tool``'s (reflector 1's: the tracker chain's tool point) or zero."""

    poses: PoseSet
    measured: torch.Tensor
    layout: ParameterLayout = field(init=False)
    flange: Chain = field(init=False, repr=False, compare=False)
    nominal: tuple[float, ...] = field(init=False, repr=False, compare=False)  # (3K,) the offsets' nominal, mm

    def __post_init__(self) -> None:
        n, count = len(self.poses), self.measured.shape[1] if self.measured.ndim == 3 else 0
        if self.measured.ndim != 3 or self.measured.shape[0] != n or self.measured.shape[2] != 3 or count < 1:
            raise ValueError(f"need K points per pose, (N, K, 3): {tuple(self.measured.shape)} vs {n} poses")
        robot = self.poses.robot
        flange = flange_chain(robot)
        assert isinstance(robot, Chain)  # flange_chain refuses a DH table
        kinematic = (*flange.parameters, *((name, LENGTH) for name in reflector_parameters(count)))
        object.__setattr__(self, "flange", flange)
        object.__setattr__(self, "nominal", tuple(tool_starts(robot, count)[0].reshape(-1).tolist()))
        object.__setattr__(self, "layout", ParameterLayout(flange.n_joints, with_anchor=False, kinematic=kinematic))

    @property
    def count(self) -> int:
        return self.measured.shape[1]

    def _offsets(self, x: torch.Tensor) -> torch.Tensor:
        """``(B, K, 3)`` the reflectors' offsets in the flange frame, mm."""
        nominal = x.new_tensor(self.nominal).reshape(self.count, 3)
        return nominal + x[:, len(self.flange.order):].reshape(x.shape[0], self.count, 3)

    def _points(self, origin: torch.Tensor, rotation: torch.Tensor, x: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """The reflectors' points ``(B, N, K, 3)`` and their lever arms ``R t_k (B, N, K, 3)`` of flange frames
        ``origin: (B, N, 3)``, ``rotation: (B, N, 3, 3)`` (element-wise sums: no batched matmul's rounding)."""
        arms = (rotation[:, :, None] * self._offsets(x)[:, None, :, None, :]).sum(-1)  # (B, N, K, 3)
        return origin[:, :, None, :] + arms, arms

    def residuals(self, x: torch.Tensor) -> torch.Tensor:
        """``x: (B, p)`` → ``(B, 3KN)`` mm, pose-major, then reflector, then x, y, z."""
        p = len(self.flange.order)

        def block(xc: torch.Tensor) -> torch.Tensor:
            origin, rotation = chain_frame(self.flange, self.poses, xc[:, :p])
            return (self._points(origin, rotation, xc)[0] - self.measured).reshape(xc.shape[0], -1)

        return map_chunks(block, x, len(self.poses) * (len(self.flange.steps) + self.count) * 12)

    def linearize(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``x: (B, p)`` → residuals ``(B, 3KN)`` and the closed-form Jacobian ``(B, 3KN, p)``: for the flange
        chain's parameters ``∂P_k/∂v = ∂o/∂v + ω_v × R t_k`` (``ω_v`` the tool frame's angular Jacobian, zero for a
        translation), for reflector ``k``'s own offset ``R``, zero for the others'."""
        p = len(self.flange.order)

        def block(xc: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
            origin, dp, rotation, angular = chain_pose_jacobian(self.flange, self.poses, xc[:, :p])
            points, arms = self._points(origin, rotation, xc)  # (B, N, K, 3) each
            spin = torch.linalg.cross(angular[:, :, None].expand(-1, -1, self.count, -1, -1),
                                      arms[..., None].expand(*arms.shape, p), dim=-2)  # (B, N, K, 3, p)
            jac = xc.new_zeros(*arms.shape, self.layout.size)  # (B, N, K, 3, p + 3K)
            jac[..., :p] = dp[:, :, None] + spin
            for k in range(self.count):
                jac[:, :, k, :, p + 3 * k : p + 3 * k + 3] = rotation
            batch = xc.shape[0]
            return (points - self.measured).reshape(batch, -1), jac.reshape(batch, -1, self.layout.size)

        cost = len(self.poses) * (len(self.flange.steps) + 2 * p) * 12 * self.count
        outs = map_chunks(block, x, cost, JACOBIAN_CHUNK_ELEMENTS)
        return outs[0], outs[1]

    def jacobian(self, x: torch.Tensor) -> torch.Tensor:
        """``x: (B, p)`` → ``(B, 3KN, p)``, closed form (:meth:`linearize`)."""
        return self.linearize(x)[1]

    def start(self) -> torch.Tensor:
        """``(p,)`` the start: zero deviation, the tracker's frame and (without ``--tool``) the offsets pre-fitted
        on the nominal arm (:func:`prefit`)."""
        x = self.layout.x0()
        nominal = torch.tensor(self.nominal, dtype=torch.float64).reshape(self.count, 3)
        given = bool(getattr(self.poses.robot, "tool_points", ()))
        if not _check_base(self.flange):
            return x.to(self.measured.device)
        origin, rotation = _nominal_frames(self.flange, self.poses)
        base_rotation, base, offsets = prefit(origin, rotation, self.measured, nominal, fit_offsets=not given)
        names = self.layout.names
        x[[names.index(name) for name in BASE_FRAME]] = base_deviations(base_rotation, base)
        x[len(self.flange.order):] = (offsets - nominal).reshape(-1)
        return x.to(self.measured.device)

    def subset(self, rows) -> ReflectorsModel:
        """The model of a subset of the poses (``rows``: index or slice)."""
        return ReflectorsModel(self.poses.subset(rows), self.measured[rows])

    def residual_rows(self, rows: torch.Tensor) -> ResidualRows:
        """The model of residual rows ``rows: (k,)`` into the ``3KN`` (for the filters' row updates)."""
        return ResidualRows.of(self, rows, 3 * self.count)


def points_frame(points: torch.Tensor) -> torch.Tensor:
    """The frame of three points ``(..., 3, 3)`` (rows: reflectors 1, 2, 3) → rotations ``(..., 3, 3)`` whose columns
    are ``e1`` (toward reflector 2), ``e2`` (toward reflector 3, orthogonal to ``e1``) and ``e3 = e1 × e2``."""
    first = points[..., 1, :] - points[..., 0, :]
    e1 = first / torch.linalg.vector_norm(first, dim=-1, keepdim=True)
    other = points[..., 2, :] - points[..., 0, :]
    other = other - (other * e1).sum(-1, keepdim=True) * e1
    e2 = other / torch.linalg.vector_norm(other, dim=-1, keepdim=True)
    return torch.stack([e1, e2, torch.linalg.cross(e1, e2, dim=-1)], dim=-1)


def frame_spans(points: torch.Tensor) -> torch.Tensor:
    """``(N,)`` mm: per pose the smaller of reflector 2's distance from reflector 1 and reflector 3's from the line
    through them (``points: (N, 3, 3)``), the lever arm of the frame's orientation."""
    first = points[:, 1] - points[:, 0]
    other = points[:, 2] - points[:, 0]
    height = torch.linalg.vector_norm(torch.linalg.cross(first, other, dim=-1), dim=-1)
    length = torch.linalg.vector_norm(first, dim=-1)
    return torch.minimum(length, height / length.clamp_min(1e-12))


MIN_FRAME_SPAN_MM = 1.0
"""Three reflectors closer than this to a line (or reflectors 1 and 2 closer than this) give no frame."""


def frame_chain(chain: DHTable | Chain) -> Chain:
    """The tracker chain with the layout's rotation after its tool point (:data:`TOOL_ROTATION`, zero nominal)."""
    flange_chain(chain)  # the tool point must be last
    assert isinstance(chain, Chain)  # flange_chain refuses a DH table
    steps = tuple(Step(op, 0.0, name) for op, name in TOOL_ROTATION)
    return replace(chain, steps=(*chain.steps, *steps), order=(*chain.order, *(name for _, name in TOOL_ROTATION)))


@dataclass(frozen=True)
class ReflectorFrameModel(PoseModel):
    """The pose model of frames built from three reflectors (module docstring): ``poses`` of
    :func:`frame_chain`, ``measured: (N, 3)`` reflector 1, ``rotations: (N, 3, 3)`` :func:`points_frame`, and
    ``points: (N, 3, 3)`` the three points (for the start)."""

    points: torch.Tensor | None = None

    def start(self) -> torch.Tensor:
        """Zero deviation; the tracker's frame, reflector 1's point and the layout's rotation from the pre-fit of
        the three points (:func:`prefit`; the offsets from ``--tool`` where given)."""
        assert self.points is not None
        chain = self.poses.robot
        assert isinstance(chain, Chain)
        tracker = replace(chain, steps=chain.steps[:-3], order=chain.order[:-3])
        flange = flange_chain(tracker)
        nominal, given = tool_starts(tracker, 3)
        x = self.layout.x0()
        if not _check_base(flange):
            return x.to(self.measured.device)
        origin, rotation = _nominal_frames(flange, self.poses)
        base_rotation, base, offsets = prefit(origin, rotation, self.points, nominal, fit_offsets=not given)
        names = self.layout.names
        x[[names.index(name) for name in BASE_FRAME]] = base_deviations(base_rotation, base)
        x[[names.index(name) for _, name in TOOL_STEPS]] = offsets[0] - nominal[0]
        layout = base_deviations(points_frame(offsets), offsets.new_zeros(3))[3:]  # yaw, pitch, roll
        x[[names.index(name) for _, name in TOOL_ROTATION]] = layout
        return x.to(self.measured.device)

    def subset(self, rows) -> ReflectorFrameModel:
        assert self.points is not None
        return ReflectorFrameModel(self.poses.subset(rows), self.measured[rows], self.rotations[rows],
                                   self.mm_per_rad, self.points[rows])


def frame_model(tracker: DHTable | Chain, q: torch.Tensor, points: torch.Tensor,
                mm_per_rad: float | None = None) -> ReflectorFrameModel:
    """The frame form of three reflectors ``points: (N, 3, 3)`` mm at joint angles ``q: (N, n)`` on the tracker
    chain. ``mm_per_rad``: the orientation's weight; ``None``: ``d/√2`` with ``d`` the median lever arm
    (:func:`frame_spans`), since a frame built from points ``d`` apart, each with noise ``σ`` per coordinate, turns
    by about ``σ·√2/d`` rad (so a weighted orientation error counts as a position error of the same noise)."""
    if points.ndim != 3 or points.shape[1:] != (3, 3):
        raise ValueError(f"a frame needs exactly three reflectors per pose, got points of shape {tuple(points.shape)}")
    spans = frame_spans(points)
    flat = torch.nonzero(spans < MIN_FRAME_SPAN_MM).flatten().tolist()
    if flat:
        raise ValueError(f"data row {flat[0]}: its three reflectors lie within {MIN_FRAME_SPAN_MM:g} mm of a line "
                         f"({float(spans[flat[0]]):.3g} mm): they give no frame (--model position fits the points)")
    weight = float(spans.median()) / math.sqrt(2.0) if mm_per_rad is None else mm_per_rad
    chain = frame_chain(tracker)
    poses = PoseSet.from_angles(chain, q)  # type: ignore[arg-type]  # a chain, as kinematics.fk takes it
    return ReflectorFrameModel(poses, points[:, 0], points_frame(points), weight, points)
