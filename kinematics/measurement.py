"""Measurement models: what a calibration instrument reads, as residuals of the parameters.

* :class:`CableModel`: a cable (draw-wire) encoder reads the distance from a fixed
  port ``P_E`` to the flange, paper eq. 1 and 8: ``ΔL = ||P(q; D + X) − P_E|| − L``.
  The port is not measured, so it is part of the parameter vector (the last three
  entries, absolute coordinates in the base frame).
* :class:`PositionModel`: a laser tracker reads the flange position, beyond the
  paper: ``r = P(q; D + X) − p_measured``, flattened to ``(B, 3N)``.

Both expose ``layout`` (names, kinds, bounds), ``residuals(x: (B, p)) -> (B, m)``
and ``jacobian(x: (B, p)) -> (B, m, p)``, the latter in closed form from
:func:`kinematics.fk.flange_jacobian` (``torch.func`` autodiff,
:func:`kinematics.jacobian.batched_jacobian`, is the cross-check in the tests).
The cable residuals of a DH arm, the hot loop of the population methods, run through
:data:`~kinematics.cable_kernels.CABLE_RESIDUALS`, and their linearisation, the filters' and the LM family's,
through :data:`~kinematics.cable_kernels.CABLE_LINEARIZATION` (compiled ahead of time or eager,
:mod:`kinematics.ahead_of_time`).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from typing import Protocol

import torch

from kinematics.ahead_of_time import COMPILE_MODES, Runner
from kinematics.cable_kernels import CABLE_LINEARIZATION, CABLE_RESIDUALS, cable_kernel, cable_linearization
from kinematics.chain import Chain, chain_frame, chain_pose_jacobian
from kinematics.fk import (
    CHUNK_ELEMENTS,
    JACOBIAN_CHUNK_ELEMENTS,
    CandidateTerms,
    PoseSet,
    flange_components,
    flange_jacobian,
    frames_jacobian,
    map_chunks,
    nominal_positions,
)
from kinematics.frame_fit import TOOL_POINT, base_deviations, ends_in_tool_point, flange_chain, prefit
from kinematics.robot import DHTable, ParameterLayout

PLANAR_SPREAD_RATIO = 1e-9
"""Flange positions whose smallest spread (singular value about the centroid) is at most this
share of the largest lie in a plane to rounding: the port's sphere fit is singular there."""


def sphere_port(p: torch.Tensor, lengths: torch.Tensor, iterations: int = 20) -> torch.Tensor:
    """The least-squares port ``(3,)`` of cable ``lengths: (N,)`` read at points ``p: (N, 3)`` (mm): a linear sphere
    fit (``2 P·P_E − c = |P|² − L²``, about the points' centroid) as the start, Gauss–Newton on the true residual
    ``||P − P_E|| − L`` from there (:meth:`CableModel.fit_anchor`, which checks first that the points span 3-D
    space)."""
    centroid = p.mean(dim=0)
    pc = p - centroid  # (N, 3)
    design = torch.cat([2 * pc, -torch.ones(len(p), 1, dtype=p.dtype, device=p.device)], dim=1)  # (N, 4)
    target = (pc * pc).sum(1) - lengths**2
    anchor = centroid + _normal_solve(design, target)[:3]
    for _ in range(iterations):
        diff = p - anchor  # (N, 3)
        dist = diff.norm(dim=1)
        r = dist - lengths
        jac = -diff / dist[:, None]  # ∂r/∂P_E  (N, 3)
        step = _normal_solve(jac, -r)
        anchor = anchor + step
        if step.norm() < 1e-10:
            break
    return anchor


def _normal_solve(design: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Least squares ``min ||A z − b||`` of a small, full-rank ``A: (N, k)``, ``b: (N,)`` → ``(k,)``."""
    return torch.linalg.solve(design.T @ design, design.T @ target)


@dataclass(frozen=True)
class CableModel:
    """Cable-length residuals, paper eq. 1/8.

    ``poses``: N joint configurations; ``lengths: (N,)`` measured cable lengths, mm;
    ``compile_mode``: ``"auto"`` or ``"off"`` for :data:`CABLE_RESIDUALS`,
    ``None`` to follow ``CALBENCH_COMPILE`` (:mod:`kinematics.ahead_of_time`).
    """

    poses: PoseSet
    lengths: torch.Tensor
    compile_mode: str | None = None
    layout: ParameterLayout = field(init=False)

    def __post_init__(self) -> None:
        if self.lengths.shape != (len(self.poses),):
            raise ValueError(f"need one cable length per pose: {tuple(self.lengths.shape)} vs {len(self.poses)} poses")
        if self.compile_mode not in (None, *COMPILE_MODES):
            raise ValueError(
                f"compile_mode must be None or one of {', '.join(COMPILE_MODES)}, got {self.compile_mode!r}"
            )
        object.__setattr__(self, "layout", ParameterLayout.of(self.poses.robot, with_anchor=True))

    def residuals(self, x: torch.Tensor) -> torch.Tensor:
        """``x: (B, p)`` → ``(B, N)`` mm: compiled, as a stack of one (:meth:`as_stack`, so that a lone problem
        rounds as it does in a stack), or eagerly in row blocks of bounded size (:func:`kinematics.fk.map_chunks`)."""
        robot, n_kinematic, n_poses = self.poses.robot, self.layout.n_kinematic, len(self.poses)
        if not isinstance(robot, DHTable):  # a chain (kinematics.chain): its own element-wise kernel
            px, py, pz = flange_components(self.poses, x)  # (B, N) each
            anchor = x[:, n_kinematic:]
            dx, dy, dz = px - anchor[:, 0:1], py - anchor[:, 1:2], pz - anchor[:, 2:3]
            return (dx * dx + dy * dy + dz * dz).sqrt() - self.lengths
        if CABLE_RESIDUALS.runner_for((x, self.poses.cos_theta, self.lengths), robot.n_joints,
                                      self.compile_mode) is not None:
            return self.as_stack().residuals(x[None])[0]

        def block(xb: torch.Tensor) -> torch.Tensor:
            terms = CandidateTerms.of(robot, xb)  # (n, b, 1): the kernel's trigonometry is of (b, n) only
            return cable_kernel(terms, self.poses.cos_theta, self.poses.sin_theta, xb[:, n_kinematic:], self.lengths)

        return map_chunks(block, x, n_poses)

    def as_stack(self) -> StackedCableModel:
        """This model (of a DH arm) as a :class:`StackedCableModel` of one problem: what its compiled paths run."""
        if not isinstance(self.poses.robot, DHTable):
            raise ValueError(f"a stack of cable models needs a DH arm, not a {type(self.poses.robot).__name__}")
        return StackedCableModel(self.poses.robot, self.poses.cos_theta[:, None, None],
                                 self.poses.sin_theta[:, None, None], self.lengths[None, None], self.layout,
                                 self.compile_mode)

    def jacobian(self, x: torch.Tensor) -> torch.Tensor:
        """``x: (B, p)`` → ``(B, N, p)``, closed form.

        With ``u = (P − P_E)/||P − P_E||``: ``∂r/∂x_DH = uᵀ ∂P/∂x_DH`` and ``∂r/∂P_E = −u``.
        """
        return self.linearize(x)[1]

    def linearize(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Residuals and Jacobian in one pass: ``x: (B, p)`` → ``(B, N)``, ``(B, N, p)``.

        For row-wise filters, which need both at a new point for every measurement; the
        residuals come from the Jacobian's own flange positions (equal to :meth:`residuals`
        to rounding). Compiled as a stack of one (:meth:`as_stack`), or eagerly.
        """
        robot = self.poses.robot
        if isinstance(robot, DHTable) and CABLE_LINEARIZATION.runner_for(
                (x, self.poses.cos_theta, self.lengths), robot.n_joints, self.compile_mode) is not None:
            r, jac = self.as_stack().linearize(x[None])
            return r[0], jac[0]
        flange, dp = flange_jacobian(self.poses, x)  # (B, N, 3), (B, N, 3, n_kinematic)
        return cable_linearization(flange, dp, x[..., self.layout.n_kinematic :], self.lengths)

    def subset(self, rows) -> CableModel:
        """The model of a subset of the poses (``rows``: index or slice)."""
        return CableModel(self.poses.subset(rows), self.lengths[rows], self.compile_mode)

    def fit_anchor(self, iterations: int = 20) -> torch.Tensor:
        """Least-squares port position for the *nominal* robot, ``(3,)`` mm.

        A linear sphere fit (``2 P·P_E − c = |P|² − L²``, about the poses' centroid) gives the
        start, Gauss–Newton on the true residual ``||P − P_E|| − L`` refines it. Both solve
        their (4×4, 3×3) normal equations with ``torch.linalg.solve``: ``torch.linalg.lstsq``'s
        default CPU driver (gelsy) returns results that differ in the last bits from one
        process to the next, which would make seeded runs irreproducible across processes.

        Raises ``ValueError`` when the port is not identifiable: fewer than 4 poses, or flange
        positions in a plane or on a line (a 1-joint robot, a planar arm, poses that move one
        joint only), which cable lengths cannot tell from their mirror image.

        The fit is a pure function of the nominal flange positions and the lengths, and every cell of a run
        starts from it (:func:`bench.experiment.cells.setup_case` builds each cell afresh): it is kept per process,
        keyed by their bytes (:func:`_anchor_key`), and handed out as a copy.
        """
        p = nominal_positions(self.poses)  # (N, 3)
        key = _anchor_key(p, self.lengths, iterations)
        if key in _ANCHOR_FITS:
            return _ANCHOR_FITS[key].clone()
        anchor = self._fit_anchor(p, iterations)
        if key is not None:
            if len(_ANCHOR_FITS) >= ANCHOR_CACHE_SIZE:
                _ANCHOR_FITS.clear()
            _ANCHOR_FITS[key] = anchor.clone()
        return anchor

    def _fit_anchor(self, p: torch.Tensor, iterations: int) -> torch.Tensor:
        """:meth:`fit_anchor` from the nominal flange positions ``p: (N, 3)``."""
        self._check_anchor_identifiable(p - p.mean(dim=0))
        return sphere_port(p, self.lengths, iterations)

    def start(self) -> torch.Tensor:
        """``(p,)`` the start of a calibration (the paper's "before"): zero DH deviation and the
        port fitted with the nominal robot (:meth:`fit_anchor`)."""
        return self.layout.x0(self.fit_anchor())

    def _check_anchor_identifiable(self, centred: torch.Tensor) -> None:
        """``centred: (N, 3)`` nominal flange positions about their centroid must span 3-D space."""
        robot, n_poses = self.poses.robot, len(self.poses)
        if n_poses < 4:
            raise ValueError(f"fitting the cable-encoder port needs at least 4 poses, got {n_poses}")
        spread = torch.linalg.svdvals(centred)  # (3,) descending
        if float(spread[2]) <= PLANAR_SPREAD_RATIO * float(spread[0]):
            raise ValueError(
                f"the cable-encoder port cannot be fitted: the {n_poses} flange positions of robot {robot.name!r} "
                f"({robot.n_joints} joint{'s' if robot.n_joints != 1 else ''}) lie in a plane or on a line, and cable "
                f"lengths cannot tell the port from its mirror image; cable calibration needs a robot whose flange "
                f"moves in 3-D (at least 2 joints with non-parallel axes) and poses that span that space"
            )


ANCHOR_CACHE_SIZE = 1024
"""Port fits kept per process (:meth:`CableModel.fit_anchor`); the store is emptied when it is full."""
_ANCHOR_FITS: dict[tuple, torch.Tensor] = {}


def _anchor_key(p: torch.Tensor, lengths: torch.Tensor, iterations: int) -> tuple | None:
    """The key of a port fit: a digest of the nominal positions ``p: (N, 3)`` and ``lengths: (N,)`` with their
    dtype and the iteration cap; ``None`` (not kept) for tensors on another device or under autograd."""
    if p.device.type != "cpu" or p.requires_grad or lengths.requires_grad:
        return None
    digest = hashlib.sha256(p.detach().contiguous().numpy().tobytes())
    digest.update(lengths.detach().to(p.dtype).contiguous().numpy().tobytes())
    return (digest.hexdigest(), str(p.dtype), iterations)


@dataclass(frozen=True, eq=False)
class StackedCableModel:
    """``K`` cable models of one DH arm with ``N`` poses each, evaluated as one: the stack of problems of
    DESIGN.md ("One torch path, batched across problems"), e.g. the ten cases of a table.

    ``cos_theta, sin_theta: (n, K, 1, N)`` each problem's joint trigonometry (:class:`PoseSet`'s, a problem
    axis and a candidate axis added); ``lengths: (K, 1, N)``. :meth:`residuals` and :meth:`linearize` take
    ``x: (K, B, p)`` (each problem its own ``B`` candidates) and run the kernels of :class:`CableModel` once for
    all of them, so problem ``k``'s slice is :class:`CableModel`'s result on its own to rounding. ``compile_mode``
    as :class:`CableModel`'s (the models' own).
    """

    robot: DHTable
    cos_theta: torch.Tensor
    sin_theta: torch.Tensor
    lengths: torch.Tensor
    layout: ParameterLayout
    compile_mode: str | None = None

    @classmethod
    def of(cls, models: list) -> StackedCableModel | None:
        """The stack of ``models``, or ``None`` unless each is a plain :class:`CableModel` (no extension) of one
        DH table with the same number of poses and the same ``compile_mode``."""
        if not models or any(type(model) is not CableModel for model in models):
            return None
        robot, size, mode = models[0].poses.robot, len(models[0].poses), models[0].compile_mode
        if not isinstance(robot, DHTable) or any(m.poses.robot != robot or len(m.poses) != size
                                                 or m.compile_mode != mode for m in models):
            return None
        cos = torch.stack([m.poses.cos_theta for m in models], dim=1)[:, :, None, :]  # (n, K, 1, N)
        sin = torch.stack([m.poses.sin_theta for m in models], dim=1)[:, :, None, :]
        lengths = torch.stack([m.lengths for m in models])[:, None, :]  # (K, 1, N)
        return cls(robot, cos, sin, lengths, models[0].layout, mode)

    def residuals(self, x: torch.Tensor) -> torch.Tensor:
        """``x: (K, B, p)`` → ``(K, B, N)`` mm, compiled (:data:`CABLE_RESIDUALS`) or :func:`cable_kernel` eagerly,
        in blocks of whole problems (or of one problem's candidates) of at most
        :data:`kinematics.fk.CHUNK_ELEMENTS` pose evaluations, as :meth:`CableModel.residuals` bounds its
        temporaries: a stack of 50 swarms of 100 on 96 poses evaluated in one block runs at a third of the speed
        per pose eagerly (its temporaries leave the cache)."""
        compiled = CABLE_RESIDUALS.runner_for((x, self.cos_theta, self.lengths), self.robot.n_joints,
                                              self.compile_mode)
        size, batch = x.shape[:2]
        poses = self.lengths.shape[-1]
        problems = max(1, CHUNK_ELEMENTS // max(1, batch * poses))  # whole problems per block
        candidates = max(1, CHUNK_ELEMENTS // max(1, poses))  # one problem's candidates per block
        if problems >= size and batch <= candidates:
            return self._block(x, slice(None), compiled)
        blocks = []
        for first in range(0, size, problems):
            members = slice(first, first + problems)
            if batch <= candidates:
                blocks.append(self._block(x[members], members, compiled))
            else:
                blocks.append(torch.cat([self._block(x[members, start : start + candidates], members, compiled)
                                         for start in range(0, batch, candidates)], dim=1))
        return torch.cat(blocks)

    def _block(self, x: torch.Tensor, members: slice, compiled: Runner | None) -> torch.Tensor:
        """:meth:`residuals` of ``x: (k, b, p)``, the candidates of the problems ``members``, through ``compiled``
        (``None``: eagerly)."""
        terms = CandidateTerms.of(self.robot, x)  # (n, k, b, 1)
        tensors = (self.cos_theta[:, members], self.sin_theta[:, members], x[..., self.layout.n_kinematic :],
                   self.lengths[members])
        return cable_kernel(terms, *tensors) if compiled is None else compiled([*terms, *tensors])[0]

    def linearize(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``x: (K, B, p)`` → residuals ``(K, B, N)`` and Jacobian ``(K, B, N, p)`` (:meth:`CableModel.linearize`),
        compiled (:data:`CABLE_LINEARIZATION`) or eagerly."""
        compiled = CABLE_LINEARIZATION.runner_for((x, self.cos_theta, self.lengths), self.robot.n_joints,
                                                  self.compile_mode)
        anchor = x[..., self.layout.n_kinematic :]
        if compiled is not None:
            r, jac = compiled([*CandidateTerms.of(self.robot, x), self.cos_theta, self.sin_theta, anchor, self.lengths])
            return r, jac
        flange, dp = frames_jacobian(self.robot, self.cos_theta, self.sin_theta, x)
        return cable_linearization(flange, dp, anchor, self.lengths)

    def rows(self, index) -> StackedCableModel:
        """The stack of the poses ``index`` (an index tensor, a list or a slice) of every problem."""
        return StackedCableModel(self.robot, self.cos_theta[..., index], self.sin_theta[..., index],
                                 self.lengths[..., index], self.layout, self.compile_mode)

    def problems(self, index: torch.Tensor) -> StackedCableModel:
        """The stack of the problems ``index: (K',)`` (e.g. those still running)."""
        return StackedCableModel(self.robot, self.cos_theta[:, index], self.sin_theta[:, index], self.lengths[index],
                                 self.layout, self.compile_mode)


BASE_FRAME = ("base_x", "base_y", "base_z", "base_rz", "base_ry", "base_rx")
"""The base-frame parameters of a chain (:mod:`kinematics.chain`), translation then yaw, pitch, roll."""


@dataclass(frozen=True)
class PositionModel:
    """3-D position residuals (laser tracker), ``measured: (N, 3)`` mm: ``r = P(q; x) − p_measured``.

    With a chain that has the base group (:func:`kinematics.chain.dh_chain` ``base=True``), the base
    frame is the tracker's frame in the robot's base and ``P`` the tool point (``tool`` group, e.g. the
    reflector) in the tracker's frame: the frame is identified with the geometry, as the cable model
    identifies its port, and :meth:`start` pre-fits it with the nominal robot.
    """

    poses: PoseSet
    measured: torch.Tensor
    layout: ParameterLayout = field(init=False)

    def __post_init__(self) -> None:
        if self.measured.shape != (len(self.poses), 3):
            raise ValueError(f"need one 3-D point per pose: {tuple(self.measured.shape)} vs {len(self.poses)} poses")
        object.__setattr__(self, "layout", ParameterLayout.of(self.poses.robot, with_anchor=False))

    def start(self) -> torch.Tensor:
        """``(p,)`` the start of a calibration: zero deviation but for the base frame, fitted rigidly
        (:meth:`fit_frame`) when the robot has one, and the tool point, fitted with it (:meth:`fit_frame_and_tool`)
        where its nominal is the flange (no ``--tool``)."""
        x = self.layout.x0()
        names = self.layout.names
        if all(name in names for name in BASE_FRAME):
            base = [names.index(name) for name in BASE_FRAME]
            x[base] = self.fit_frame()  # also refuses poses too few or on a line for a frame
            if self._tool_unset():
                x[base], x[[names.index(name) for name in TOOL_POINT]] = self.fit_frame_and_tool()
        return x

    def _tool_unset(self) -> bool:
        """Whether the robot is a tracker chain (:func:`kinematics.chain.with_frames`) whose tool point is the
        flange: the three tool steps last, at a zero nominal."""
        robot = self.poses.robot
        return isinstance(robot, Chain) and ends_in_tool_point(robot) and all(s.value == 0.0 for s in robot.steps[-3:])

    def fit_frame_and_tool(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The base group's deviations ``(6,)`` and the tool point ``(3,)`` mm in the flange frame fitted together
        on the nominal arm: :func:`kinematics.frame_fit.prefit` with one reflector (Kabsch for the frame, linear
        least squares for the point, alternately). A reflector a decimetre off the flange, given no start, then
        starts within millimetres of it, so that the fit does not spend the arm's ±5 mm box on it (the first steps
        from the flange load it onto ``dd6``, ``da4``, ``da5``, ``dθ6``, which end on their bounds)."""
        robot = self.poses.robot
        assert not isinstance(robot, DHTable)  # _tool_unset
        flange = flange_chain(robot)
        origin, rotation = chain_frame(flange, self.poses, self.measured.new_zeros(1, len(flange.order)))
        base_rotation, base, offsets = prefit(origin[0], rotation[0], self.measured[:, None, :],
                                              self.measured.new_zeros(1, 3), fit_offsets=True)
        return base_deviations(base_rotation, base), offsets[0]

    def fit_frame(self) -> torch.Tensor:
        """The rigid motion that best carries the nominal tool points onto the measured ones (Kabsch, through
        ``scipy.spatial.transform.Rotation.align_vectors``), as the base group's deviations ``(6,)``: translation
        mm, then yaw, pitch, roll (rad) of ``R = Rz Ry Rx``. Needs 3 poses whose points are not on a line."""
        # deferred: scipy.spatial only where rotations are used; the cells start without it (test_processes)
        from scipy.spatial.transform import Rotation

        if len(self.poses) < 3:
            raise ValueError(f"fitting the tracker frame needs at least 3 poses, got {len(self.poses)}")
        robot = self.poses.robot
        if not isinstance(robot, DHTable) and any(step.value != 0.0 for step in robot.steps
                                                  if step.parameter in BASE_FRAME):
            raise ValueError(f"robot {robot.name!r}: the base group of a tracker chain must have a zero nominal "
                             f"(its start is fitted)")
        nominal = torch.stack(flange_components(self.poses, self.layout.x0()[None]), dim=-1)[0]  # (N, 3), base at 0
        source, target = nominal.numpy(), self.measured.numpy()
        source_c, target_c = source - source.mean(axis=0), target - target.mean(axis=0)
        spread = torch.linalg.svdvals(torch.from_numpy(source_c))  # (3,) descending
        if float(spread[1]) <= PLANAR_SPREAD_RATIO * float(spread[0]):
            raise ValueError("the tracker frame cannot be fitted: the tool points lie on a line")
        rotation, _ = Rotation.align_vectors(target_c, source_c)  # target ≈ R · source
        translation = target.mean(axis=0) - rotation.apply(source.mean(axis=0))
        roll, pitch, yaw = rotation.as_euler("xyz")
        return torch.tensor([*translation, yaw, pitch, roll], dtype=torch.float64, device="cpu")  # fitted on the CPU

    def residuals(self, x: torch.Tensor) -> torch.Tensor:
        """``x: (B, p)`` → ``(B, 3N)`` mm, ordered pose-major (x, y, z of pose 0 first)."""
        px, py, pz = flange_components(self.poses, x)
        r = torch.stack([px, py, pz], dim=-1) - self.measured  # (B, N, 3)
        return r.reshape(x.shape[0], -1)

    def jacobian(self, x: torch.Tensor) -> torch.Tensor:
        """``x: (B, p)`` → ``(B, 3N, p)``, closed form (:func:`kinematics.fk.flange_jacobian`)."""
        _, dp = flange_jacobian(self.poses, x)  # (B, N, 3, p)
        return dp.reshape(x.shape[0], -1, dp.shape[-1])

    def subset(self, rows) -> PositionModel:
        """The model of a subset of the poses (``rows``: index or slice)."""
        return PositionModel(self.poses.subset(rows), self.measured[rows])

    def linearize(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`residuals` and :meth:`jacobian` (the position model has no cheaper joint pass)."""
        return self.residuals(x), self.jacobian(x)

    def residual_rows(self, rows: torch.Tensor) -> ResidualRows:
        """The model of a subset of the residual rows, ``rows: (k,)`` into the ``3N`` (pose-major): what
        :meth:`optimizers.Problem.restricted` needs for filters that update one measurement at a time."""
        return ResidualRows.of(self, rows, 3)


class PointModel(Protocol):
    """A model with several residuals per pose (the position, pose and reflector models): what
    :class:`ResidualRows` needs of it."""

    @property
    def measured(self) -> torch.Tensor: ...
    def subset(self, rows) -> PointModel: ...
    def residuals(self, x: torch.Tensor) -> torch.Tensor: ...
    def jacobian(self, x: torch.Tensor) -> torch.Tensor: ...
    def linearize(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]: ...


@dataclass(frozen=True)
class ResidualRows:
    """Some residual rows of a model with ``per_pose`` residuals per pose (:class:`PositionModel`: x, y, z;
    :class:`PoseModel`: and the weighted rotation vector; :class:`kinematics.reflectors.ReflectorsModel`: x, y, z of
    each reflector): component ``components[j]`` of pose ``j`` of ``model`` (``components: (k,)``, one per pose of
    ``model``)."""

    model: PointModel
    components: torch.Tensor
    per_pose: int

    @classmethod
    def of(cls, model: PointModel, rows: torch.Tensor, per_pose: int) -> ResidualRows:
        """Rows ``rows: (k,)`` into the model's ``per_pose·N`` (pose-major)."""
        rows = torch.as_tensor(rows, dtype=torch.long, device=model.measured.device).reshape(-1)
        return cls(model.subset(rows // per_pose), rows % per_pose, per_pose)

    def _pick(self, values: torch.Tensor) -> torch.Tensor:
        """``(B, per_pose·k[, p])`` → ``(B, k[, p])``: each pose's chosen component."""
        grouped = values.reshape(values.shape[0], -1, self.per_pose, *values.shape[2:])  # (B, k, per_pose[, p])
        return grouped[:, torch.arange(len(self.components), device=values.device), self.components]

    def residuals(self, x: torch.Tensor) -> torch.Tensor:
        """``x: (B, p)`` → ``(B, k)`` mm."""
        return self._pick(self.model.residuals(x))

    def jacobian(self, x: torch.Tensor) -> torch.Tensor:
        """``x: (B, p)`` → ``(B, k, p)``."""
        return self._pick(self.model.jacobian(x))

    def linearize(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Both, through the model's :meth:`linearize`."""
        r, jac = self.model.linearize(x)
        return self._pick(r), self._pick(jac)


ORIENTATION_MM_PER_RAD = 100.0
"""The pose model's weight of an orientation error against a position error: 100 mm per radian, so 0.01°
(1.75e-4 rad, a 6-DoF tracker probe's orientation accuracy) weighs as 0.017 mm, about a tracker's position
accuracy: the literature's rule of weighting each reading by its sensor's noise (here the ratio of the two
accuracies, not tuned on any case)."""


def rotation_log(rotation: torch.Tensor) -> torch.Tensor:
    """The rotation vector ``φ`` of rotations ``(..., 3, 3)`` (``R = exp([φ]×)``, ``|φ| < π``) → ``(..., 3)``:
    ``θ = atan2(|v|, (tr R − 1)/2)`` with ``v = vee(R − Rᵀ)/2 = sin θ·n``, so no cancellation at small angles."""
    skew = rotation - rotation.transpose(-1, -2)
    v = 0.5 * torch.stack([skew[..., 2, 1], skew[..., 0, 2], skew[..., 1, 0]], dim=-1)  # (..., 3)
    sin = torch.linalg.vector_norm(v, dim=-1, keepdim=True)
    cos = 0.5 * (rotation.diagonal(dim1=-2, dim2=-1).sum(-1, keepdim=True) - 1.0)
    theta = torch.atan2(sin, cos)
    small = sin < 1e-12
    factor = torch.where(small, torch.ones_like(theta), theta / torch.where(small, torch.ones_like(sin), sin))
    return factor * v


def inverse_left_jacobian(phi: torch.Tensor) -> torch.Tensor:
    """``J_l⁻¹(φ)`` of SO(3), ``(..., 3)`` → ``(..., 3, 3)``: ``d log(exp([δ]×) R) = J_l⁻¹(log R) δ``;
    ``I − ½[φ]× + (1/θ² − (1 + cos θ)/(2θ sin θ))[φ]×²`` (the coefficient tends to 1/12 at 0)."""
    theta = torch.linalg.vector_norm(phi, dim=-1)[..., None, None]
    zero = torch.zeros_like(phi[..., 0])
    k = torch.stack([zero, -phi[..., 2], phi[..., 1], phi[..., 2], zero, -phi[..., 0], -phi[..., 1], phi[..., 0], zero],
                    dim=-1).unflatten(-1, (3, 3))
    small = theta < 1e-6
    safe = torch.where(small, torch.ones_like(theta), theta)
    coefficient = torch.where(small, torch.full_like(theta, 1.0 / 12.0),
                              1.0 / safe**2 - (1.0 + torch.cos(safe)) / (2.0 * safe * torch.sin(safe)))
    eye = torch.eye(3, dtype=phi.dtype, device=phi.device)
    return eye - 0.5 * k + coefficient * (k @ k)


@dataclass(frozen=True)
class PoseModel:
    """Full-pose residuals (a 6-DoF tracker probe): position ``P − p_measured`` (mm) and orientation
    ``w·log(R Rᵀ_measured)`` (the rotation vector, weighted by ``w =`` :data:`ORIENTATION_MM_PER_RAD`), six per
    pose, flattened pose-major to ``(B, 6N)``. ``measured: (N, 3)`` mm, ``rotations: (N, 3, 3)`` of the tool
    frame in the tracker's frame. The robot must be a :class:`kinematics.chain.Chain` (the frame of its tool);
    the tracker's frame is pre-fitted from the positions as in :class:`PositionModel`."""

    poses: PoseSet
    measured: torch.Tensor
    rotations: torch.Tensor
    mm_per_rad: float = ORIENTATION_MM_PER_RAD
    layout: ParameterLayout = field(init=False)

    def __post_init__(self) -> None:
        if isinstance(self.poses.robot, DHTable):
            raise ValueError(f"robot {self.poses.robot.name!r}: the pose model needs a chain with the tool's frame "
                             f"(kinematics.chain.dh_chain), not a DH table")
        if self.measured.shape != (len(self.poses), 3) or self.rotations.shape != (len(self.poses), 3, 3):
            raise ValueError(f"need one point and one rotation per pose: {tuple(self.measured.shape)}, "
                             f"{tuple(self.rotations.shape)} vs {len(self.poses)} poses")
        object.__setattr__(self, "layout", ParameterLayout.of(self.poses.robot, with_anchor=False))

    @property
    def positions_only(self) -> PositionModel:
        return PositionModel(self.poses, self.measured)

    def start(self) -> torch.Tensor:
        """As :meth:`PositionModel.start`: zero deviation, the tracker frame fitted to the positions."""
        return self.positions_only.start()

    def linearize(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``x: (B, p)`` → residuals ``(B, 6N)`` and their closed-form Jacobian ``(B, 6N, p)``."""

        robot, p = self.poses.robot, self.layout.n_kinematic
        assert not isinstance(robot, DHTable)  # __post_init__
        outs = map_chunks(lambda xc: chain_pose_jacobian(robot, self.poses, xc), x[:, :p],
                          len(self.poses) * (len(robot.steps) + 2 * p) * 12, JACOBIAN_CHUNK_ELEMENTS)
        tip, dp, rotation, angular = outs  # (B, N, 3), (B, N, 3, p), (B, N, 3, 3), (B, N, 3, p)
        r, phi = self._residuals(tip, rotation)
        dphi = inverse_left_jacobian(phi) @ angular  # (B, N, 3, p)
        jac = torch.cat([dp, self.mm_per_rad * dphi], dim=-2)  # (B, N, 6, p)
        return r, jac.reshape(x.shape[0], -1, p)

    def residuals(self, x: torch.Tensor) -> torch.Tensor:
        """``x: (B, p)`` → ``(B, 6N)``: x, y, z (mm) then the weighted rotation vector of each pose in turn (the
        forward pass only: no derivatives for the population methods to pay for)."""

        robot, p = self.poses.robot, self.layout.n_kinematic
        assert not isinstance(robot, DHTable)  # __post_init__
        tip, rotation = map_chunks(lambda xc: chain_frame(robot, self.poses, xc), x[:, :p],
                                   len(self.poses) * len(robot.steps) * 12)
        return self._residuals(tip, rotation)[0]

    def _residuals(self, tip: torch.Tensor, rotation: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The tool points ``(B, N, 3)`` and frames ``(B, N, 3, 3)`` → residuals ``(B, 6N)`` and the unweighted
        rotation vectors ``(B, N, 3)``."""
        phi = rotation_log(rotation @ self.rotations.transpose(-1, -2))  # (B, N, 3)
        r = torch.cat([tip - self.measured, self.mm_per_rad * phi], dim=-1)  # (B, N, 6)
        return r.reshape(tip.shape[0], -1), phi

    def jacobian(self, x: torch.Tensor) -> torch.Tensor:
        """``x: (B, p)`` → ``(B, 6N, p)``, closed form."""
        return self.linearize(x)[1]

    def subset(self, rows) -> PoseModel:
        return PoseModel(self.poses.subset(rows), self.measured[rows], self.rotations[rows], self.mm_per_rad)

    def residual_rows(self, rows: torch.Tensor) -> ResidualRows:
        """The model of residual rows ``rows: (k,)`` into the ``6N`` (for the filters' row updates)."""
        return ResidualRows.of(self, rows, 6)
