"""Kinematic chains of elementary transforms: modified DH, Hayati, prismatic joints, base and tool frames, URDF.

Standard DH (paper eq. 2, :class:`kinematics.robot.DHTable`) keeps its own fused kernel. Every other
parameterisation is a :class:`Chain`: the product, base to tool, of elementary transforms
(:class:`Step`), each a translation along or a rotation about one axis of the current frame::

    T(q) = S_1 · S_2 · … · S_K,   S = Tx(v) | Ty(v) | Tz(v) | Rx(v) | Ry(v) | Rz(v)

with ``v = nominal + deviation (+ sign·q_j if the step carries joint j)``. A step with a parameter
name contributes one entry to the parameter vector (its deviation, mm or rad); a step without one is
fixed. The builders:

* :func:`mdh_chain`: modified DH (Craig 1986), ``T_i = Rx(α_{i−1}) Tx(a_{i−1}) Rz(θ_i) Tz(d_i)``. It is
  built from a standard table by regrouping the same product, so its nominal kinematics are the
  table's exactly; the last link's ``a_n, α_n`` become the tool steps ``Tx(a_n) Rx(α_n)``. Names follow
  Craig's indices: ``da0..da{n}``, ``dalpha0..dalpha{n}`` (``da0 = dalpha0`` of the base are zero and
  fixed), ``dd1..``, ``dtheta1..``.
* :func:`dh_chain` with ``hayati``: Hayati & Mirmirani (1985) for a link whose two joint axes are
  (near) parallel (nominal ``|sin α_i| <`` :data:`PARALLEL_SIN`): ``T_i = Rz(θ_i) Tz(d_i) Tx(a_i) Rx(α_i)
  Ry(β_i)`` with ``d_i`` fixed at its nominal and the tilt ``β_i`` (nominal 0) identified instead
  (``dbeta{i}``). Standard DH describes a tilt of the next axis in the plane of the common normal by
  moving the common normal along the axis, by about ``a_i/β`` (hundreds of mm per 0.1°); Hayati's
  ``β`` is small where the tilt is. Joints of other links keep standard DH.
* :func:`dh_chain` with ``prismatic`` joints: ``q_j`` adds to ``d_j`` instead of ``θ_j``.
* ``base``: six steps ``Tx Ty Tz Rz Ry Rx`` before joint 1 (``base_x, base_y, base_z`` mm,
  ``base_rz, base_ry, base_rx`` rad, yaw-pitch-roll about the moving axes: URDF's fixed-axis ``rpy``),
  e.g. the laser tracker's frame in the robot's base frame; ``tool``: a point ``Tx Ty Tz`` fixed in
  the flange frame (``tool_x, tool_y, tool_z``), e.g. a tracker's reflector. The two groups have bounds of
  their own (:class:`kinematics.robot.ParameterLayout`, by the names' prefixes ``base_`` and ``tool_``): the
  frame ±200 mm and ±180° around its pre-fit, the tool point ±200 mm around its start (``--tool`` or a pre-fit),
  not the arm's ±5 mm, ±8°, which stays their search box (the scale of the swarms and filters).
* :func:`urdf_chain`: a URDF's serial chain (:class:`kinematics.urdf.UrdfChain`) with each moving
  joint's origin as six parameters (``dx{j} dy{j} dz{j}`` mm, ``dyaw{j} dpitch{j} droll{j}`` rad,
  ``origin = T(xyz) Rz(yaw) Ry(pitch) Rx(roll)``) followed by the joint's rotation about its axis
  (an axis off the coordinate axes is rotated onto ``z`` by fixed steps before and after). A
  joint-origin parameterisation is not minimal (six per joint against DH's four): the redundant
  directions are the data's unidentifiable combinations (:mod:`kinematics.identifiability`), which
  damped least squares and the filters handle as they handle the cable model's.

:func:`chain_components` evaluates ``B`` parameter sets at ``N`` poses element-wise on ``(B, N)``
tensors, right to left on the tool point, as the DH kernel does (a rotation costs four fused
products on two components; components still zero are skipped). :func:`chain_jacobian` is the
closed form: with ``R, o`` the frame before a step, ``∂P/∂v = R e_k`` for a translation along ``k``
and ``∂P/∂v = R e_k × (P − o)`` for a rotation about ``k``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import torch

from kinematics.fk import JACOBIAN_CHUNK_ELEMENTS, add_angles, map_chunks
from kinematics.robot import ANGLE, LENGTH, DHTable

OPERATIONS = ("tx", "ty", "tz", "rx", "ry", "rz")
PARAMETERISATIONS = ("dh", "mdh", "hayati")
"""What :func:`parameterise` builds from a standard DH table."""
PARALLEL_SIN = 1e-3
"""A link whose nominal ``|sin α|`` is below this has (near) parallel joint axes: Hayati's ``β`` replaces ``d``."""
BASE_STEPS = (("tx", "base_x"), ("ty", "base_y"), ("tz", "base_z"),
              ("rz", "base_rz"), ("ry", "base_ry"), ("rx", "base_rx"))
ORIGIN_OPS = ("tx", "ty", "tz", "rz", "ry", "rx")
"""A URDF origin as steps: ``T(xyz) Rz(yaw) Ry(pitch) Rx(roll)``."""
TOOL_STEPS = (("tx", "tool_x"), ("ty", "tool_y"), ("tz", "tool_z"))


@dataclass(frozen=True)
class Step:
    """One elementary transform: ``op`` (``tx ty tz`` translations, mm; ``rx ry rz`` rotations, rad) by
    ``value`` (nominal) plus the deviation named ``parameter`` (``None``: fixed) plus ``sign·q_joint``
    when it carries joint ``joint`` (0-based)."""

    op: str
    value: float
    parameter: str | None = None
    joint: int | None = None
    sign: float = 1.0

    def __post_init__(self) -> None:
        if self.op not in OPERATIONS:
            raise ValueError(f"a chain step is one of {', '.join(OPERATIONS)}, got {self.op!r}")

    @property
    def axis(self) -> int:
        return "xyz".index(self.op[1])

    @property
    def is_rotation(self) -> bool:
        return self.op[0] == "r"


@dataclass(frozen=True)
class Chain:
    """A serial arm as a product of :class:`Step` (module docstring).

    ``order``: the parameter names in the order of the parameter vector (each named step's exactly
    once); ``parameterisation``: what built it (``mdh``, ``hayati``, ``dh`` for a DH chain with prismatic
    joints or frames, ``urdf``). Every joint is carried by exactly one step. ``joint_limits``: the joints' range of
    motion (:mod:`kinematics.limits`: radians, ``()`` when unknown), not compared: it is not kinematics.
    ``tool_points``: a tracker's several reflectors' start offsets in the flange frame (mm; ``--tool x,y,z;x,y,z``,
    :func:`with_frames`; the first is the tool point's nominal), ``()`` for one; not compared either.
    """

    name: str
    steps: tuple[Step, ...]
    order: tuple[str, ...]
    parameterisation: str
    joint_names: tuple[str, ...] = ()
    joint_limits: tuple[tuple[float, float], ...] = field(default=(), compare=False)
    tool_points: tuple[tuple[float, float, float], ...] = field(default=(), compare=False)
    index: dict = field(init=False, repr=False, compare=False, hash=False)
    plan: tuple = field(init=False, repr=False, compare=False, hash=False)
    _constants: dict = field(init=False, repr=False, compare=False, hash=False)

    def __post_init__(self) -> None:
        named = [s.parameter for s in self.steps if s.parameter is not None]
        if sorted(named) != sorted(self.order) or len(set(named)) != len(named):
            raise ValueError(f"chain {self.name!r}: the parameter order {self.order} does not name each "
                             f"parameter step once ({named})")
        joints = sorted(s.joint for s in self.steps if s.joint is not None)
        if joints != list(range(len(joints))) or not joints:
            raise ValueError(f"chain {self.name!r}: every joint 0..n-1 must be carried by exactly one step, "
                             f"got {joints}")
        if self.joint_names and len(self.joint_names) != len(joints):
            raise ValueError(f"chain {self.name!r}: {len(self.joint_names)} joint names for {len(joints)} joints")
        if self.joint_limits and len(self.joint_limits) != len(joints):
            raise ValueError(f"chain {self.name!r}: {len(self.joint_limits)} joint limits for {len(joints)} joints")
        object.__setattr__(self, "index", {name: k for k, name in enumerate(self.order)})
        object.__setattr__(self, "plan", _plan(self))
        object.__setattr__(self, "_constants", {})

    def constants(self, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The steps' nominal values ``(K,)``, each step's parameter column (``−1``: none) ``(K,)`` and the
        static rotations' steps ``(R,)``, cached per dtype and device of ``like`` (read only)."""
        key = (like.dtype, like.device)
        if key not in self._constants:
            nominal = torch.tensor([s.value for s in self.steps], dtype=like.dtype, device=like.device)
            index = torch.tensor([k for _, k, _, _, _ in self.plan], device=like.device)
            static = torch.tensor([i for i, (_, _, _, slot, _) in enumerate(self.plan) if slot >= 0],
                                  dtype=torch.long, device=like.device)
            self._constants[key] = (nominal, index, static)
        return self._constants[key]

    @property
    def n_joints(self) -> int:
        return sum(s.joint is not None for s in self.steps)

    @property
    def reach(self) -> float:
        """``Σ|translation|``, mm: a bound on the tool's distance from the base origin (nominal)."""
        return sum(abs(s.value) for s in self.steps if not s.is_rotation)

    @property
    def parameters(self) -> tuple[tuple[str, str], ...]:
        """``(name, kind)`` of every parameter, in vector order."""
        kinds = {s.parameter: ANGLE if s.is_rotation else LENGTH for s in self.steps if s.parameter is not None}
        return tuple((name, kinds[name]) for name in self.order)

    def joint_steps(self) -> list[Step]:
        """The step of each joint, joint order."""
        by_joint = {s.joint: s for s in self.steps if s.joint is not None}
        return [by_joint[j] for j in range(len(by_joint))]

    def joint_angles(self, q: torch.Tensor) -> torch.Tensor:
        """``q: (N, n)`` → ``(n, N)`` the angle each joint step turns by (``sign·q + nominal``; prismatic
        joints' rows are unused)."""
        steps = self.joint_steps()
        sign = q.new_tensor([s.sign for s in steps])
        offset = q.new_tensor([s.value if s.is_rotation else 0.0 for s in steps])
        return (q * sign + offset).T

    def calibrated(self, deviations: torch.Tensor, name: str | None = None) -> Chain:
        """The chain with ``deviations: (≥p,)`` (vector order; extra entries such as an anchor ignored)
        added to the nominal values."""
        values = deviations[: len(self.order)].tolist()
        steps = tuple(s if s.parameter is None else replace(s, value=s.value + values[self.index[s.parameter]])
                      for s in self.steps)
        return replace(self, name=name or f"{self.name} (calibrated)", steps=steps)

    def describe(self) -> dict:
        """The chain as plain data (run folders): every step's operation, nominal, parameter and joint."""
        return {"name": self.name, "parameterisation": self.parameterisation, "joint_names": list(self.joint_names),
                "steps": [[s.op, s.value, s.parameter, s.joint, s.sign] for s in self.steps]}

    def components(self, poses, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``x: (B, ≥p)`` → the tool point's ``px, py, pz: (B, N)`` mm at ``poses`` (:class:`kinematics.fk.PoseSet`)."""
        p = len(self.order)
        return map_chunks(lambda xc: chain_components(self, poses, xc), x[:, :p], len(poses) * 4)

    def jacobian(self, poses, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``x: (B, ≥p)`` → ``P: (B, N, 3)`` and ``∂P/∂x: (B, N, 3, p)``, closed form."""
        p = len(self.order)
        row_cost = len(poses) * (len(self.steps) + p) * 12
        out = map_chunks(lambda xc: chain_jacobian(self, poses, xc)[:2], x[:, :p], row_cost, JACOBIAN_CHUNK_ELEMENTS)
        return out[0], out[1]


def _plan(chain: Chain) -> tuple[tuple[int, int, int, int, bool], ...]:
    """Per step: ``(axis, parameter index or −1, joint or −1, rotation slot or −1, is_rotation)``; rotation
    slots number the static rotations (their trigonometry is computed in one call)."""
    plan, slot = [], 0
    for s in chain.steps:
        k = -1 if s.parameter is None else chain.index[s.parameter]
        j = -1 if s.joint is None else s.joint
        static_rotation = s.is_rotation and j < 0
        plan.append((s.axis, k, j, slot if static_rotation else -1, s.is_rotation))
        slot += static_rotation
    return tuple(plan)


def _static_terms(chain: Chain, x: torch.Tensor):
    """The candidates' step values: ``values: (B, K)`` (nominal + deviation, no joint variable) and the
    cosines and sines of the static rotations ``(B, R)``, and of the joint steps' deviations ``(B, K)``."""
    nominal, index, static = chain.constants(x)  # (K,), (K,), (R,)
    padded = torch.cat([x, x.new_zeros(x.shape[0], 1)], dim=1)  # (B, p + 1): column −1 is zero
    deviation = padded[:, index]  # (B, K)
    values = deviation + nominal  # (B, K)
    angles = values[:, static]  # (B, R)
    return values, deviation, torch.cos(angles), torch.sin(angles), torch.cos(deviation), torch.sin(deviation)


def _rotate(u, v, c, s):
    """``(u, v) → (c u − s v, s u + c v)``, components ``None`` meaning zero."""
    if u is None:
        return -s * v, c * v
    if v is None:
        return c * u, s * u
    return torch.addcmul(c * u, s, v, value=-1.0), torch.addcmul(s * u, c, v)  # u, v may differ in shape


def chain_components(chain: Chain, poses, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The tool point of ``x: (B, p)`` at every pose, right to left: three ``(B, N)`` tensors, mm."""
    values, deviation, cos_r, sin_r, cos_d, sin_d = _static_terms(chain, x)
    q = poses.q  # (N, n)
    point: list[torch.Tensor | None] = [None, None, None]
    for i in reversed(range(len(chain.steps))):
        axis, k, j, slot, rotation = chain.plan[i]
        if not rotation:
            t = values[:, i : i + 1]  # (B, 1)
            if j >= 0:
                t = t + chain.steps[i].sign * q[:, j]  # (B, N)
            point[axis] = t if point[axis] is None else point[axis] + t
            continue
        u, v = (axis + 1) % 3, (axis + 2) % 3
        if point[u] is None and point[v] is None:
            continue
        if j >= 0:
            c, s = add_angles(poses.cos_theta[j], poses.sin_theta[j], cos_d[:, i : i + 1],
                              sin_d[:, i : i + 1])  # (B, N)
        else:
            c, s = cos_r[:, slot : slot + 1], sin_r[:, slot : slot + 1]  # (B, 1)
        point[u], point[v] = _rotate(point[u], point[v], c, s)
    shape = (x.shape[0], len(poses))
    return tuple(x.new_zeros(shape) if c is None else c.expand(shape) for c in point)  # type: ignore[return-value]


def chain_jacobian(chain: Chain, poses, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``x: (B, p)`` → the tool point ``P: (B, N, 3)``, ``∂P/∂x: (B, N, 3, p)`` and the tool frame's rotation
    ``(B, N, 3, 3)``: a forward pass keeps the frame ``(R, o)`` before each step (module docstring)."""
    tip, derivative, rotation, _ = chain_pose_jacobian(chain, poses, x)
    return tip, derivative, rotation


def chain_pose_jacobian(chain: Chain, poses,
                        x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """:func:`chain_jacobian` and the tool frame's angular Jacobian ``(B, N, 3, p)``: the base-frame angular
    velocity of the tool frame per unit of each parameter (``R e_k`` for a rotation about ``k``, zero for a
    translation), i.e. ``R(x + dx) = exp([ω dx]×) R(x)``."""
    tip, columns, recorded = _forward(chain, poses, x, record=True)
    derivative = x.new_zeros(x.shape[0], len(poses), 3, len(chain.order))
    angular = x.new_zeros(x.shape[0], len(poses), 3, len(chain.order))
    for k, direction, at in recorded:
        derivative[..., k] = direction if at is None else torch.linalg.cross(direction, tip - at, dim=-1)
        if at is not None:
            angular[..., k] = direction
    return tip, derivative, torch.stack(columns, dim=-1), angular


def chain_frame(chain: Chain, poses, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``x: (B, p)`` → the tool point ``(B, N, 3)`` and the tool frame's rotation ``(B, N, 3, 3)``: the forward
    pass of :func:`chain_pose_jacobian` without the derivatives (the same numbers)."""
    tip, columns, _ = _forward(chain, poses, x, record=False)
    return tip, torch.stack(columns, dim=-1)


def _forward(chain: Chain, poses, x: torch.Tensor, record: bool):
    """Base to tool: the tool point ``(B, N, 3)``, the tool frame's columns (three ``(B, N, 3)``) and, with
    ``record``, per parameter step ``(column, the step's axis before it, the origin before it or None for a
    translation)``."""
    values, _, cos_r, sin_r, cos_d, sin_d = _static_terms(chain, x)
    batch, n_poses = x.shape[0], len(poses)
    columns = [x.new_zeros(batch, n_poses, 3) for _ in range(3)]  # R's columns  (B, N, 3)
    for k in range(3):
        columns[k][..., k] = 1.0
    origin = x.new_zeros(batch, n_poses, 3)  # (B, N, 3)
    recorded: list[tuple[int, torch.Tensor, torch.Tensor | None]] = []
    for i, (axis, k, j, slot, rotation) in enumerate(chain.plan):
        step = chain.steps[i]
        if record and k >= 0:
            recorded.append((k, columns[axis], origin if rotation else None))
        if not rotation:
            t = values[:, i : i + 1].expand(batch, n_poses)  # (B, N)
            if j >= 0:
                t = t + step.sign * poses.q[:, j]
            origin = origin + columns[axis] * t[..., None]
            continue
        if j >= 0:
            c, s = add_angles(poses.cos_theta[j], poses.sin_theta[j], cos_d[:, i : i + 1], sin_d[:, i : i + 1])
            c, s = c[..., None], s[..., None]  # (B, N, 1)
        else:
            c, s = cos_r[:, None, slot : slot + 1], sin_r[:, None, slot : slot + 1]  # (B, 1, 1)
        u, v = (axis + 1) % 3, (axis + 2) % 3
        columns[u], columns[v] = c * columns[u] + s * columns[v], c * columns[v] - s * columns[u]
    return origin, columns, recorded


# ------------------------------------------------------------------------------------------- builders


def _frame_steps(base: bool, tool: tuple[float, float, float] | None) -> tuple[list[Step], list[Step], list[str]]:
    head = [Step(op, 0.0, name) for op, name in BASE_STEPS] if base else []
    tail = [Step(op, value, name) for (op, name), value in zip(TOOL_STEPS, tool)] if tool is not None else []
    return head, tail, [s.parameter for s in (*head, *tail) if s.parameter is not None]


def parallel_joints(table: DHTable) -> list[tuple[int, int]]:
    """The 1-based pairs ``(i, i + 1)`` of consecutive joints whose axes are (near) parallel (nominal
    ``|sin α_i| <`` :data:`PARALLEL_SIN`): the links whose ``d`` Hayati's ``β`` replaces."""
    return [(i + 1, i + 2) for i in range(table.n_joints - 1) if abs(math.sin(table.alpha[i])) < PARALLEL_SIN]


def dh_chain(table: DHTable, hayati: bool = False, prismatic: tuple[int, ...] = (), base: bool = False,
             tool: tuple[float, float, float] | None = None, name: str | None = None) -> Chain:
    """Standard DH as a chain (module docstring): with Hayati's ``β`` on the parallel links if ``hayati``,
    joints ``prismatic`` (0-based) sliding along ``z`` (``q`` adds to ``d``), and the optional base and tool
    groups. Nominally the kinematics are the table's (plus the tool point)."""
    n = table.n_joints
    if any(not 0 <= j < n for j in prismatic):
        raise ValueError(f"robot {table.name!r}: prismatic joint(s) {prismatic} out of 1..{n} (0-based given)")
    pairs = parallel_joints(table)
    parallel = [hayati and (i + 1, i + 2) in pairs for i in range(n)]
    head, tail, frame_names = _frame_steps(base, tool)
    steps = list(head)
    for i in range(n):
        slides = i in prismatic
        steps += [Step("rz", table.theta_offset[i], f"dtheta{i + 1}", None if slides else i),
                  Step("tz", table.d[i], None if parallel[i] else f"dd{i + 1}", i if slides else None),
                  Step("tx", table.a[i], f"da{i + 1}"),
                  Step("rx", table.alpha[i], f"dalpha{i + 1}")]
        if parallel[i]:
            steps.append(Step("ry", 0.0, f"dbeta{i + 1}"))
    steps += tail
    symbols = ("a", "d", "alpha", "theta", "beta")
    named = {s.parameter for s in steps if s.parameter}
    order = [f"d{sym}{i + 1}" for sym in symbols for i in range(n) if f"d{sym}{i + 1}" in named] + frame_names
    kind = "hayati" if any(parallel) else "dh"
    return Chain(name or table.name, tuple(steps), tuple(order), kind, joint_limits=table.joint_limits)


def mdh_chain(table: DHTable, base: bool = False, tool: tuple[float, float, float] | None = None,
              name: str | None = None) -> Chain:
    """Modified DH (Craig) from a standard table, the same nominal kinematics (module docstring)."""
    n = table.n_joints
    head, tail, frame_names = _frame_steps(base, tool)
    steps = list(head)
    for i in range(n):
        if i:
            steps += [Step("rx", table.alpha[i - 1], f"dalpha{i}"), Step("tx", table.a[i - 1], f"da{i}")]
        steps += [Step("rz", table.theta_offset[i], f"dtheta{i + 1}", i), Step("tz", table.d[i], f"dd{i + 1}")]
    steps += [Step("tx", table.a[n - 1], f"da{n}"), Step("rx", table.alpha[n - 1], f"dalpha{n}")] + tail
    order = ([f"da{i}" for i in range(1, n + 1)] + [f"dd{i}" for i in range(1, n + 1)]
             + [f"dalpha{i}" for i in range(1, n + 1)] + [f"dtheta{i}" for i in range(1, n + 1)] + frame_names)
    return Chain(name or table.name, tuple(steps), tuple(order), "mdh", joint_limits=table.joint_limits)


def with_frames(robot: DHTable | Chain,
                tool: tuple[float, float, float] | tuple[tuple[float, float, float], ...] = (0.0, 0.0, 0.0)) -> Chain:
    """``robot`` measured by a tracker: its chain with the base group (the tracker's frame, zero nominal) before
    the first step and a tool point (``tool``, mm in the flange frame) after the last, unless it has them. Several
    points (one per reflector, :mod:`kinematics.reflectors`): the first is the tool point, all are ``tool_points``."""
    points = tuple((float(p[0]), float(p[1]), float(p[2])) for p in tool if isinstance(p, tuple))
    if not points:
        return _with_frame_point(robot, (float(tool[0]), float(tool[1]), float(tool[2])))  # type: ignore[arg-type]
    chain = _with_frame_point(robot, points[0])
    return replace(chain, tool_points=points) if len(points) > 1 else chain


def _with_frame_point(robot: DHTable | Chain, tool: tuple[float, float, float]) -> Chain:
    """:func:`with_frames` of one tool point."""
    if isinstance(robot, DHTable):
        return dh_chain(robot, base=True, tool=tool)
    names = set(robot.order)
    head, tail, _ = _frame_steps(not names & {name for _, name in BASE_STEPS},
                                 None if names & {name for _, name in TOOL_STEPS} else tool)
    extra = tuple(s.parameter for s in (*head, *tail) if s.parameter is not None)
    return replace(robot, steps=(*head, *robot.steps, *tail), order=(*robot.order, *extra))


def parameterise(table: DHTable, parameterisation: str, base: bool = False,
                 tool: tuple[float, float, float] | None = None) -> DHTable | Chain:
    """The robot a scenario calibrates: the table itself for plain ``dh`` (the fused kernel), else its chain,
    with the base and tool groups of :func:`dh_chain` when asked for."""
    if parameterisation == "dh" and not base and tool is None:
        return table
    if parameterisation in ("dh", "hayati"):
        return dh_chain(table, hayati=parameterisation == "hayati", base=base, tool=tool)
    if parameterisation == "mdh":
        return mdh_chain(table, base=base, tool=tool)
    raise ValueError(f"unknown parameterisation {parameterisation!r} (expected {', '.join(PARAMETERISATIONS)})")


def rpy(matrix: torch.Tensor) -> tuple[float, float, float]:
    """URDF ``rpy`` (roll, pitch, yaw; ``R = Rz(yaw) Ry(pitch) Rx(roll)``) of a rotation ``(3, 3)``."""
    # deferred: scipy.spatial only where rotations are used; the cells start without it (test_processes)
    from scipy.spatial.transform import Rotation

    roll, pitch, yaw = Rotation.from_matrix(matrix.numpy()).as_euler("xyz")
    return float(roll), float(pitch), float(yaw)


def _axis_steps(axis: torch.Tensor, joint: int) -> tuple[list[Step], Step, list[Step]]:
    """The joint's rotation about the unit ``axis: (3,)``: a coordinate axis (either sign) is one step;
    another axis is rotated onto ``z`` (``A = Rz(φ) Ry(ϑ)``, ``A e_z = axis``) by fixed steps around it."""
    for k in range(3):
        if abs(abs(float(axis[k])) - 1.0) < 1e-12:
            return [], Step("r" + "xyz"[k], 0.0, None, joint, math.copysign(1.0, float(axis[k]))), []
    tilt, heading = math.acos(max(-1.0, min(1.0, float(axis[2])))), math.atan2(float(axis[1]), float(axis[0]))
    return ([Step("rz", heading), Step("ry", tilt)], Step("rz", 0.0, None, joint),
            [Step("ry", -tilt), Step("rz", -heading)])


def urdf_chain(urdf, name: str | None = None) -> Chain:
    """A :class:`kinematics.urdf.UrdfChain` as a chain whose joint origins are the parameters (module docstring).
    The fixed transform after the last joint (``tip``) is kept as fixed steps."""
    steps: list[Step] = []
    symbols = ("x", "y", "z", "yaw", "pitch", "roll")
    for j in range(urdf.n_joints):
        origin = urdf.origins[j]
        roll, pitch, yaw = rpy(origin[:3, :3])
        values = [*origin[:3, 3].tolist(), yaw, pitch, roll]
        steps += [Step(op, v, f"d{sym}{j + 1}") for op, v, sym in zip(ORIGIN_OPS, values, symbols)]
        before, joint, after = _axis_steps(urdf.axes[j], j)
        steps += [*before, joint, *after]
    tip = urdf.tip
    roll, pitch, yaw = rpy(tip[:3, :3])
    steps += [Step(op, v) for op, v in zip(ORIGIN_OPS, [*tip[:3, 3].tolist(), yaw, pitch, roll])]
    order = tuple(f"d{sym}{j + 1}" for sym in symbols for j in range(urdf.n_joints))
    return Chain(name or urdf.name, tuple(steps), order, "urdf", tuple(urdf.joint_names),
                 tuple(getattr(urdf, "joint_limits", ())))


def urdf_joint_origins(chain: Chain) -> list[torch.Tensor]:
    """The joint origins ``(4, 4)`` (translation mm) of a chain of :func:`urdf_chain`, calibrated or not: for each
    joint the product of its origin steps ``dx{j} … droll{j}`` (the origin read from the file, the fixed joints
    before it folded in), in the joint frames of the file (before an axis is rotated onto ``z``)."""
    steps = {s.parameter: s for s in chain.steps if s.parameter is not None}
    origins = []
    for j in range(1, chain.n_joints + 1):
        matrix = torch.eye(4, dtype=torch.float64)
        for symbol in ("x", "y", "z", "yaw", "pitch", "roll"):
            step = steps[f"d{symbol}{j}"]
            matrix = matrix @ _elementary(step.op, step.value)
        origins.append(matrix)
    return origins


def chain_origins(chain: Chain) -> tuple[list[torch.Tensor], list[Step], torch.Tensor]:
    """The chain as URDF joints: each joint's origin ``(4, 4)`` (translation mm; the fixed steps since the
    previous joint), its step (axis and sign), and the fixed transform after the last joint."""
    pending = torch.eye(4, dtype=torch.float64)
    origins, joints = [], []
    for step in chain.steps:
        if step.joint is not None:
            if not step.is_rotation:
                raise ValueError(f"chain {chain.name!r}: joint {step.joint + 1} is prismatic; URDF export writes "
                                 f"revolute joints only")
            # a revolute joint step of nominal v: R(v + sign q) = R(v) R(sign q): v goes into the origin
            origins.append(pending @ _elementary(step.op, step.value))
            joints.append(step)
            pending = torch.eye(4, dtype=torch.float64)
        else:
            pending = pending @ _elementary(step.op, step.value)
    return origins, joints, pending


def _elementary(op: str, value: float) -> torch.Tensor:
    """The ``(4, 4)`` homogeneous transform of one step by ``value`` (mm or rad)."""
    matrix = torch.eye(4, dtype=torch.float64)
    k = "xyz".index(op[1])
    if op[0] == "t":
        matrix[k, 3] = value
        return matrix
    u, v = (k + 1) % 3, (k + 2) % 3
    c, s = math.cos(value), math.sin(value)
    matrix[u, u], matrix[u, v], matrix[v, u], matrix[v, v] = c, -s, s, c
    return matrix
