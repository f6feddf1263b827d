"""Pre-fits of a tracker's frame and its reflectors' offsets on the nominal arm: the starts of the position models.

A tracker reads points in its own frame, metres from the robot, and a reflector sits centimetres to decimetres off the
flange: neither is near zero, and a fit started at zero spends the arm's ±5 mm, ±8° box on them. :func:`prefit` gives
both from the data and the nominal arm (Kabsch for the frame, linear least squares for the offsets, alternately);
:class:`kinematics.measurement.PositionModel` (one reflector, no ``--tool``) and
:class:`kinematics.reflectors.ReflectorsModel` (several) start there.
"""

from __future__ import annotations

from dataclasses import replace

import torch

from kinematics.chain import TOOL_STEPS, Chain
from kinematics.robot import DHTable

PREFIT_ITERATIONS = 50
"""Rounds of the alternating pre-fit of the tracker's frame and the reflector offsets (:func:`prefit`)."""


TOOL_POINT = tuple(name for _, name in TOOL_STEPS)
"""The tool point's parameters, ``tool_x, tool_y, tool_z``."""


def ends_in_tool_point(chain: DHTable | Chain) -> bool:
    """Whether ``chain`` is a tracker chain (:func:`kinematics.chain.with_frames`) ending in the tool point: its last
    three steps carry ``tool_x, tool_y, tool_z``, last in the parameter order too."""
    return (not isinstance(chain, DHTable) and tuple(s.parameter for s in chain.steps[-3:]) == TOOL_POINT
            and chain.order[-3:] == TOOL_POINT)


def flange_chain(chain: DHTable | Chain) -> Chain:
    """The tracker chain (:func:`kinematics.chain.with_frames`) without its tool point (:func:`ends_in_tool_point`:
    its last three steps, translations)."""
    if not ends_in_tool_point(chain):
        raise ValueError(f"robot {chain.name!r}: several reflectors need the tracker chain, ending in the tool point "
                         f"{', '.join(TOOL_POINT)} (kinematics.chain.with_frames)")
    assert isinstance(chain, Chain)
    return replace(chain, steps=chain.steps[:-3], order=chain.order[:-3])


def kabsch(source: torch.Tensor, target: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The rigid motion ``target ≈ R·source + b`` of points ``(M, 3)`` (scipy's ``align_vectors``): ``R (3, 3)``,
    ``b (3,)``, on the CPU."""
    # deferred: scipy.spatial only where rotations are used; the cells start without it (test_processes)
    from scipy.spatial.transform import Rotation

    s, t = source.detach().cpu().numpy(), target.detach().cpu().numpy()
    rotation, _ = Rotation.align_vectors(t - t.mean(axis=0), s - s.mean(axis=0))
    matrix = torch.from_numpy(rotation.as_matrix())
    return matrix, torch.from_numpy(t.mean(axis=0)) - matrix @ torch.from_numpy(s.mean(axis=0))


def prefit(origin: torch.Tensor, rotation: torch.Tensor, measured: torch.Tensor, offsets: torch.Tensor,
           fit_offsets: bool) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The tracker's frame ``R_b (3, 3), b (3,)`` and the offsets ``(K, 3)`` that best carry the nominal flange
    frames (``origin: (N, 3)``, ``rotation: (N, 3, 3)``) with reflectors at ``offsets (K, 3)`` onto the measured
    points ``(N, K, 3)``: the frame by Kabsch on all ``N·K`` points; with ``fit_offsets``, alternately the offsets
    by least squares (``t_k = mean_i R_iᵀ (R_bᵀ(p_ik − b) − o_i)``) until they move by less than 1 nm. CPU."""
    origin, rotation, measured = origin.cpu(), rotation.cpu(), measured.cpu()
    offsets = offsets.cpu().clone()
    for _ in range(PREFIT_ITERATIONS if fit_offsets else 1):
        points = origin[:, None, :] + (rotation[:, None] * offsets[None, :, None, :]).sum(-1)  # (N, K, 3)
        base_rotation, base = kabsch(points.reshape(-1, 3), measured.reshape(-1, 3))
        if not fit_offsets:
            break
        local = ((measured - base)[..., :, None] * base_rotation).sum(-2) - origin[:, None, :]  # R_bᵀ(p − b) − o
        new = (rotation.transpose(-1, -2)[:, None] * local[..., None, :]).sum(-1).mean(dim=0)  # (K, 3)
        moved = float((new - offsets).abs().max())
        offsets = new
        if moved < 1e-6:
            break
    return base_rotation, base, offsets


def base_deviations(rotation: torch.Tensor, translation: torch.Tensor) -> torch.Tensor:
    """The base group's deviations ``(6,)`` of a frame: translation (mm), then yaw, pitch, roll (rad) of
    ``R = Rz Ry Rx`` (the order of :data:`kinematics.measurement.BASE_FRAME`)."""
    # deferred: scipy.spatial only where rotations are used; the cells start without it (test_processes)
    from scipy.spatial.transform import Rotation

    roll, pitch, yaw = Rotation.from_matrix(rotation.numpy()).as_euler("xyz")
    return torch.tensor([*translation.tolist(), yaw, pitch, roll], dtype=torch.float64)
