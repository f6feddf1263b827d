"""Batched DH forward kinematics: ``B`` parameter sets × ``N`` poses in one call.

The hot loop of every population method. What makes it cheap on a CPU:

* Only the flange *position* is needed, so the chain is applied right to left to
  a point (``p = T1(T2(...Tn(0)))``): one rotation of a 3-vector per joint, no
  3×3 products.
* ``cos(q + off + δθ) = cos(q + off)·cos δθ − sin(q + off)·sin δθ``: the joint
  trigonometry is computed once per pose set (:class:`PoseSet`) and each
  candidate only pays for the trigonometry of its own ``(B, n)`` deviations.
* All the math is element-wise on ``(B, N)`` tensors (no small matmuls), joint-major
  so each joint's pose terms are one contiguous ``(N,)`` row; fused multiply-adds
  (``addcmul_``) cut the number of eager kernels and, in place on the temporaries
  just made, the allocations; the same code compiles to one fused loop ahead of time
  (:mod:`kinematics.ahead_of_time`). In-place only on fresh temporaries
  that nothing saves for a backward pass, so autograd and ``torch.func`` still apply.
* Large batches are cut into chunks of rows (:func:`row_chunks`) so the temporaries
  stay in cache and the memory stays bounded whatever ``B × N``.

:func:`flange_jacobian` gives ``∂P/∂(δa, δd, δα, δθ)`` in closed form from the frames
of the chain (the classical geometric Jacobian of the DH parameters).
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

import torch

from kinematics.robot import DHTable

CHUNK_ELEMENTS = 1 << 16
"""Rows of a batch are evaluated in blocks whose temporaries hold at most this many
elements each (512 KiB in float64): bounded memory, temporaries that stay in L2."""
JACOBIAN_CHUNK_ELEMENTS = 1 << 20
"""The same for the Jacobian, whose own output is already ``B × N × p``."""


@dataclass(frozen=True)
class PoseSet:
    """Joint configurations with their trigonometry precomputed.

    ``q: (N, n)`` joint angles in radians (without the DH offset);
    ``cos_theta, sin_theta: (n, N)`` of ``q + theta_offset``, joint-major (one
    contiguous row per joint, the layout the kernels read).
    """

    robot: DHTable
    q: torch.Tensor
    cos_theta: torch.Tensor
    sin_theta: torch.Tensor

    @classmethod
    def from_angles(cls, robot: DHTable, q: torch.Tensor) -> PoseSet:
        """``q: (N, n)`` radians."""
        q = (q.to(torch.float64) if isinstance(q, torch.Tensor)  # a tensor stays on its device, an array is on the CPU
             else torch.as_tensor(q, dtype=torch.float64, device="cpu"))
        if q.ndim != 2 or q.shape[1] != robot.n_joints:
            raise ValueError(
                f"joint angles must have shape (N, {robot.n_joints}) for {robot.name}, got {tuple(q.shape)}"
            )
        theta = robot.joint_angles(q)  # (n, N)
        return cls(robot, q, torch.cos(theta).contiguous(), torch.sin(theta).contiguous())

    def __len__(self) -> int:
        return self.q.shape[0]

    def subset(self, index) -> PoseSet:
        """The poses ``index`` (an index tensor, a list or a slice) of this set."""
        return PoseSet(
            self.robot, self.q[index], self.cos_theta[:, index].contiguous(), self.sin_theta[:, index].contiguous()
        )


class CandidateTerms(NamedTuple):
    """What the parameter sets contribute to the chain, joint-major: ``(n, B, 1)`` each (``(n, K, B, 1)`` for a
    stack of ``K`` problems).

    ``a, d`` the actual link lengths (nominal + deviation), ``cos_alpha, sin_alpha`` of
    the actual twists, ``cos_dtheta, sin_dtheta`` of the joint-angle deviations.
    """

    a: torch.Tensor
    d: torch.Tensor
    cos_alpha: torch.Tensor
    sin_alpha: torch.Tensor
    cos_dtheta: torch.Tensor
    sin_dtheta: torch.Tensor

    @classmethod
    def of(cls, robot: DHTable, x: torch.Tensor) -> CandidateTerms:
        """``x: (..., B, ≥4n)``, DH deviations ``δa, δd, δα, δθ`` first (extra columns ignored) → terms of shape
        ``(n, ..., B, 1)``: leading dimensions (a stack of problems, :class:`StackedPoses`) are kept."""
        n = robot.n_joints
        actual = x[..., : 4 * n] + deviation_base(robot, x.dtype, x.device)  # (..., B, 4n): a, d, α, δθ
        columns = actual.movedim(-1, 0).unflatten(0, (4, n))[..., None]  # (4, n, ..., B, 1)
        angles = columns[2:]  # α and δθ
        cos, sin = torch.cos(angles), torch.sin(angles)  # (2, n, ..., B, 1)
        return cls(columns[0], columns[1], cos[0], sin[0], cos[1], sin[1])


@functools.lru_cache(maxsize=32)
def deviation_base(robot: DHTable, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """``(4n,)`` what the deviations are added to: nominal ``a, d, α`` and 0 for ``δθ``
    (the θ offset is in :class:`PoseSet`), on ``device``. Cached per robot, dtype and device (no copy to a GPU per
    kinematics call): read only."""
    base = robot.nominal(dtype, device)
    base[3] = 0.0
    return base.flatten()


def add_angles(
    cos_q: torch.Tensor, sin_q: torch.Tensor, cos_d: torch.Tensor, sin_d: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """``cos(q + d), sin(q + d)`` from the cosines and sines of ``q`` and ``d`` (shapes that
    broadcast to the result's): the pose's joint angle plus the candidate's deviation."""
    return (cos_q * cos_d).addcmul_(sin_q, sin_d, value=-1.0), (sin_q * cos_d).addcmul_(cos_q, sin_d)


def flange_kernel(
    terms: CandidateTerms, cos_q: torch.Tensor, sin_q: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The flange position, right to left: ``p = T1(T2(...Tn(0)))``, three ``(B, N)`` tensors.

    ``T_i = Rz(θ_i) Tz(d_i) Tx(a_i) Rx(α_i)`` (paper eq. 2); ``cos_q, sin_q: (n, N)`` of
    ``q + offset`` (:class:`PoseSet`). Written for eager torch and ``torch.export``
    alike: fourteen element-wise ``(B, N)`` kernels per joint eagerly (seven of them in
    place), one fused loop compiled.
    """
    a, d, ca, sa = terms.a, terms.d, terms.cos_alpha, terms.sin_alpha  # (n, B, 1)
    cd, sd = terms.cos_dtheta, terms.sin_dtheta  # (n, B, 1)
    last = cos_q.shape[0] - 1  # the flange origin: T_n · 0 = (a cθ, a sθ, d)
    ct, st = add_angles(cos_q[last], sin_q[last], cd[last], sd[last])  # (B, N)
    px, py = a[last] * ct, a[last] * st  # (B, N)
    pz = d[last].expand_as(px)
    for i in reversed(range(last)):
        ct, st = add_angles(cos_q[i], sin_q[i], cd[i], sd[i])  # (B, N)
        u_y = (py * ca[i]).addcmul_(pz, sa[i], value=-1.0)  # Rx(α)  (B, N)
        u_z = (py * sa[i]).addcmul_(pz, ca[i])
        w_x = px + a[i]  # Tx(a)
        px = (ct * w_x).addcmul_(st, u_y, value=-1.0)  # Rz(θ)
        py = (st * w_x).addcmul_(ct, u_y)
        pz = u_z.add_(d[i])  # Tz(d)
    return px, py, pz


def point_kernel(
    terms: CandidateTerms, cos_q: torch.Tensor, sin_q: torch.Tensor, point: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """A point fixed in the flange frame, in the base frame: ``p = T1(T2(...Tn(point)))``.

    As :func:`flange_kernel` (which is the case ``point = 0``, one joint cheaper), with
    ``point: (B, 3)`` mm, e.g. a tool offset. The ``terms`` may carry per-pose joint-angle
    deviations (``cos_dtheta, sin_dtheta: (n, B, N)``, e.g. joint compliance). Three ``(B, N)``.
    """
    a, d, ca, sa = terms.a, terms.d, terms.cos_alpha, terms.sin_alpha  # (n, B, 1)
    cd, sd = terms.cos_dtheta, terms.sin_dtheta  # (n, B, 1) or (n, B, N)
    shape = (point.shape[0], cos_q.shape[1])
    px, py, pz = (point[:, k : k + 1].expand(shape) for k in range(3))  # (B, N)
    for i in reversed(range(cos_q.shape[0])):
        ct, st = add_angles(cos_q[i], sin_q[i], cd[i], sd[i])  # (B, N)
        u_y = py * ca[i] - pz * sa[i]  # Rx(α)  (B, N)
        u_z = py * sa[i] + pz * ca[i]
        w_x = px + a[i]  # Tx(a)
        px = ct * w_x - st * u_y  # Rz(θ)
        py = st * w_x + ct * u_y
        pz = u_z + d[i]  # Tz(d)
    return px, py, pz


def row_chunks(x: torch.Tensor, row_cost: int, budget: int | None = None) -> tuple[torch.Tensor, ...]:
    """``x: (B, p)`` cut into blocks of rows costing at most ``budget`` elements in all
    (``row_cost`` elements per row; at least one row per block; default budget
    :data:`CHUNK_ELEMENTS`)."""
    rows = max(1, (CHUNK_ELEMENTS if budget is None else budget) // max(1, row_cost))
    return x.split(rows) if x.shape[0] > rows else (x,)


def map_chunks(fn: Callable, x: torch.Tensor, row_cost: int, budget: int | None = None):
    """``fn`` (a tensor or a tuple of tensors out) over :func:`row_chunks` of ``x: (B, p)``,
    outputs concatenated along dim 0."""
    chunks = row_chunks(x, row_cost, budget)
    if len(chunks) == 1:
        return fn(x)
    outs = [fn(chunk) for chunk in chunks]
    if isinstance(outs[0], tuple):
        return tuple(torch.cat(parts) for parts in zip(*outs))
    return torch.cat(outs)


def flange_components(poses: PoseSet, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Flange position components of every candidate at every pose.

    ``x: (B, ≥4n)`` with DH deviations ``δa, δd, δα, δθ`` first (extra columns, such
    as the anchor, are ignored). Returns three ``(B, N)`` tensors ``px, py, pz`` in mm.
    """
    robot = poses.robot
    if not isinstance(robot, DHTable):
        return robot.components(poses, x)  # a kinematics.chain.Chain
    kernel = lambda xc: flange_kernel(CandidateTerms.of(robot, xc), poses.cos_theta, poses.sin_theta)
    return map_chunks(kernel, x, len(poses))


def kinematic_size(robot) -> int:
    """The number of kinematic parameters of ``robot``: ``4n`` for a DH table, a chain's own count."""
    return 4 * robot.n_joints if isinstance(robot, DHTable) else len(robot.order)


def positions(poses: PoseSet, x: torch.Tensor) -> torch.Tensor:
    """Flange positions, ``x: (B, ≥4n)`` → ``(B, N, 3)`` mm."""
    return torch.stack(flange_components(poses, x), dim=-1)


def nominal_positions(poses: PoseSet) -> torch.Tensor:
    """Flange positions of the nominal robot, ``(N, 3)`` mm."""
    zero = poses.cos_theta.new_zeros(1, kinematic_size(poses.robot))
    return positions(poses, zero)[0]


def point_jacobian(poses: PoseSet, x: torch.Tensor,
                   point: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """A point fixed in the flange frame (``point: (B, 3)`` mm, a tool offset), in the base frame, and
    its closed-form Jacobians: ``P: (B, N, 3)``, ``∂P/∂(δa, δd, δα, δθ): (B, N, 3, 4n)`` and
    ``∂P/∂point: (B, N, 3, 3)`` (the flange frame's axes as columns). The formulas of
    :func:`flange_jacobian` with ``P = o_n + R_n·point``."""
    robot = poses.robot
    row_cost = len(poses) * robot.n_joints * 3 * 4 * 3
    return map_chunks(lambda xc: _point_jacobian_block(robot, poses, xc[:, :-3], xc[:, -3:]),
                      torch.cat([x[:, : 4 * robot.n_joints], point], dim=1), row_cost, JACOBIAN_CHUNK_ELEMENTS)


def _point_jacobian_block(robot: DHTable, poses: PoseSet, x: torch.Tensor,
                          point: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    terms = CandidateTerms.of(robot, x)
    origins, steps, frames, previous = chain_frames(terms, poses.cos_theta[:, None, :], poses.sin_theta[:, None, :])
    tip = origins[-1] + (frames[-1] @ point[:, None, :, None])[..., 0]  # (B, N, 3)
    x_axes, z_prev = frames[..., 0], previous[..., 2]  # (n, B, N, 3)
    d_alpha = torch.linalg.cross(x_axes, tip - origins, dim=-1)
    d_theta = torch.linalg.cross(z_prev, tip - (origins - steps), dim=-1)
    dp = torch.cat([x_axes, z_prev, d_alpha, d_theta]).permute(1, 2, 3, 0)  # (B, N, 3, 4n)
    return tip, dp, frames[-1]


def chain_frames(terms: CandidateTerms, cq: torch.Tensor, sq: torch.Tensor):
    """The origins ``o_1..o_n``, the steps ``o_i − o_{i−1}``, the rotations ``R_1..R_n`` and
    ``R_0..R_{n−1}`` of the chain, each ``(n, ..., B, N, 3[, 3])``, for the :class:`CandidateTerms` of
    ``x: (..., B, p)`` and the joint trigonometry ``cq, sq: (n, ..., 1, N)``. Element-wise throughout
    (:func:`matrix_product`, the origins summed joint by joint), so that compiled
    (:data:`kinematics.cable_kernels.CABLE_LINEARIZATION`) every entry rounds alike whatever the batch around it."""
    ct, st = add_angles(cq, sq, terms.cos_dtheta, terms.sin_dtheta)  # (n, ..., B, N)
    ca, sa = terms.cos_alpha.expand_as(ct), terms.sin_alpha.expand_as(ct)
    n, shape = ct.shape[0], ct.shape[1:]
    rz_rx = torch.stack(  # Rz(θ) Rx(α), row-major, every (..., B, N) point in one batch  (n, M, 3, 3)
        [ct, -st * ca, st * sa, st, ct * ca, -ct * sa, torch.zeros_like(ct), sa, ca], dim=-1
    ).reshape(n, -1, 3, 3)
    chain = [rz_rx[0]]  # R_1 .. R_n  (M, 3, 3)
    for i in range(1, n):
        chain.append(matrix_product(chain[-1], rz_rx[i]))
    frames = torch.stack(chain)  # (n, M, 3, 3)
    identity = torch.eye(3, dtype=ct.dtype, device=ct.device)  # made here: no constant for torch.export to capture
    previous = torch.cat([identity.expand_as(frames[:1]), frames[:-1]])  # R_0 .. R_{n-1}
    link = torch.stack([terms.a * ct, terms.a * st, terms.d.expand_as(ct)], dim=-1)  # in frame i-1  (n, ..., B, N, 3)
    steps = matrix_product(previous, link.reshape(n, -1, 3, 1)).reshape(link.shape)  # o_i − o_{i−1}
    frames, previous = frames.reshape(n, *shape, 3, 3), previous.reshape(n, *shape, 3, 3)
    origins = [steps[0]]
    for i in range(1, n):
        origins.append(origins[-1] + steps[i])
    return torch.stack(origins), steps, frames, previous


def matrix_product(left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
    """``left @ right`` of stacks of ``(3, 3)`` by ``(3, k)`` matrices as three element-wise products summed in a
    fixed order (a batched matmul rounds by its batch's size and memory alignment)."""
    return (left[..., :, 0:1] * right[..., 0:1, :] + left[..., :, 1:2] * right[..., 1:2, :]
            + left[..., :, 2:3] * right[..., 2:3, :])


def flange_jacobian(poses: PoseSet, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Flange positions and their closed-form Jacobian in the DH deviations.

    ``x: (B, ≥4n)`` → ``P: (B, N, 3)`` mm and ``∂P/∂(δa, δd, δα, δθ): (B, N, 3, 4n)``
    (columns in the parameter order; a view of a parameter-major tensor).

    The frames of the chain, base to flange: ``R_i = R_{i−1} Rz(θ_i) Rx(α_i)``,
    ``o_i = o_{i−1} + R_{i−1} (a_i cos θ_i, a_i sin θ_i, d_i)``. Joint ``i`` rotates about
    the axis ``z_{i−1}`` of frame ``i−1`` by ``θ_i``, slides along it by ``d_i``, along
    the axis ``x_i`` of frame ``i`` by ``a_i`` and rotates about ``x_i`` by ``α_i``, so::

        ∂P/∂a_i = x_i,   ∂P/∂d_i = z_{i−1},
        ∂P/∂α_i = x_i × (P − o_i),   ∂P/∂θ_i = z_{i−1} × (P − o_{i−1}).

    Batched over joints where it can be (a handful of kernels: the Jacobian's users
    call it with ``B = 1``), chunked over ``B`` to bound the memory.
    """
    robot = poses.robot
    if not isinstance(robot, DHTable):
        return robot.jacobian(poses, x)  # a kinematics.chain.Chain
    row_cost = len(poses) * robot.n_joints * 3 * 4 * 3  # the (n, N, 3, 3) frames and (4n, N, 3) columns of a row
    cq, sq = poses.cos_theta[:, None, :], poses.sin_theta[:, None, :]  # (n, 1, N)
    return map_chunks(lambda xc: frames_jacobian(robot, cq, sq, xc), x, row_cost, JACOBIAN_CHUNK_ELEMENTS)


def frames_jacobian(robot: DHTable, cq: torch.Tensor, sq: torch.Tensor,
                    x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`flange_jacobian` of ``x: (..., B, p)`` at the poses of the joint trigonometry ``cq, sq: (n, ..., 1,
    N)``: ``(..., B, N, 3)`` and ``(..., B, N, 3, 4n)`` (a view of a parameter-major tensor). Leading dimensions
    are a stack of problems (:class:`kinematics.measurement.StackedCableModel`), each with its own poses."""
    return terms_jacobian(CandidateTerms.of(robot, x), cq, sq)


def terms_jacobian(terms: CandidateTerms, cq: torch.Tensor, sq: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`frames_jacobian` from the candidates' :class:`CandidateTerms` (what a compiled kernel takes)."""
    origins, steps, frames, previous = chain_frames(terms, cq, sq)  # o_1 .. o_n, ...
    flange = origins[-1]  # (..., B, N, 3)
    x_axes, z_prev = frames[..., 0], previous[..., 2]  # x_i, z_{i−1}  (n, ..., B, N, 3)
    d_alpha = torch.linalg.cross(x_axes, flange - origins, dim=-1)
    d_theta = torch.linalg.cross(z_prev, flange - (origins - steps), dim=-1)
    return flange, torch.cat([x_axes, z_prev, d_alpha, d_theta]).movedim(0, -1)  # (..., B, N, 3, 4n)
