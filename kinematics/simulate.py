"""Simulated measurements with a known truth, for the synthetic data set and the conformance kit."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import torch

from kinematics.chain import chain_frame
from kinematics.fk import PoseSet, positions
from kinematics.reflectors import flange_chain
from kinematics.robot import ANCHOR, ANGLE, LENGTH, DHTable, ParameterLayout

# Joint ranges (degrees) of the RobotCali IRB 120 data set (min/max of its 1042 rows,
# rounded outwards): wide on q1–q3 and q6, narrow on the wrist joints q4 and q5.
ROBOTCALI_JOINT_RANGES_DEG = ((-103, -37), (-7, 56), (-43, 14), (-18, -7), (65, 83), (-73, 69))
# A cable-encoder port like RobotCali's (its nominal-model least-squares fit, data README).
ROBOTCALI_ANCHOR_MM = (242.8, -454.5, 9.1)


@dataclass(frozen=True)
class Truth:
    """A known calibration truth: ``x: (p,)`` true deviations + anchor, in the layout's order.

    ``robot``: the kinematics ``x`` is for, when it is not the one calibrated (a truth simulated with
    Hayati's parameterisation and calibrated with standard DH); ``None``: the data set's robot."""

    layout: ParameterLayout
    x: torch.Tensor
    robot: Any = None


def random_truth(
    robot: DHTable,
    generator: torch.Generator,
    length_sigma: float = 0.8,
    angle_sigma_deg: float = 0.2,
    anchor=ROBOTCALI_ANCHOR_MM,
    frame: dict[str, float] | None = None,
) -> Truth:
    """Realistic deviations: ``N(0, length_sigma)`` mm, ``N(0, angle_sigma_deg)`` degrees,
    clipped to three sigma (machining and assembly tolerances of an industrial arm give
    nominal-model errors of a few mm, as on the real IRB 120), for a :class:`DHTable` or a
    :class:`kinematics.chain.Chain` (``robot``). ``anchor``: the cable port (``None``: a model without
    one, the laser tracker's); ``frame``: parameters set outright (mm, rad), e.g. the tracker's frame."""
    layout = ParameterLayout.of(robot, with_anchor=anchor is not None)
    noise = torch.randn(layout.size, generator=generator, dtype=torch.float64).clamp(-3, 3)
    sigma = torch.tensor(
        [{LENGTH: length_sigma, ANGLE: math.radians(angle_sigma_deg), ANCHOR: 0.0}[k] for k in layout.kinds],
        dtype=torch.float64,
    )
    x = noise * sigma
    if anchor is not None:
        x[layout.n_kinematic :] = torch.tensor(anchor, dtype=torch.float64)
    for name, value in (frame or {}).items():
        x[layout.names.index(name)] = value
    return Truth(layout, x)


def random_joint_angles(n: int, ranges_deg, generator: torch.Generator) -> torch.Tensor:
    """``(n, len(ranges_deg))`` radians, uniform in each joint's range."""
    lo = torch.tensor([r[0] for r in ranges_deg], dtype=torch.float64)
    hi = torch.tensor([r[1] for r in ranges_deg], dtype=torch.float64)
    u = torch.rand(n, len(ranges_deg), generator=generator, dtype=torch.float64)
    return torch.deg2rad(lo + u * (hi - lo))


def simulate_cable_lengths(
    robot: DHTable, q: torch.Tensor, truth: Truth, noise_sigma: float, generator: torch.Generator
) -> torch.Tensor:
    """Cable lengths ``(N,)`` mm that the true robot gives at ``q: (N, n)``, with Gaussian noise."""
    p = positions(PoseSet.from_angles(robot, q), truth.x[None])[0]  # (N, 3)
    anchor = truth.x[truth.layout.n_kinematic :]
    lengths = (p - anchor).norm(dim=1)
    return lengths + noise_sigma * torch.randn(len(lengths), generator=generator, dtype=torch.float64)


def simulate_rotations(robot, q: torch.Tensor, truth: Truth, noise_rad: float,
                       generator: torch.Generator) -> torch.Tensor:
    """A 6-DoF probe's readings ``(N, 3, 3)`` of the true tool frame's rotation at ``q: (N, n)`` (``robot`` a
    :class:`kinematics.chain.Chain`), each turned by a random rotation vector of ``N(0, noise_rad)`` per axis."""
    # deferred: scipy.spatial only where rotations are used; the cells start without it (test_processes)
    from scipy.spatial.transform import Rotation


    poses = PoseSet.from_angles(robot, q)
    rotation = chain_frame(robot, poses, truth.x[None, : len(robot.order)])[1][0]  # (N, 3, 3)
    noise = noise_rad * torch.randn(len(q), 3, generator=generator, dtype=torch.float64)
    return torch.from_numpy(Rotation.from_rotvec(noise.numpy()).as_matrix()) @ rotation


def simulate_positions(
    robot: DHTable, q: torch.Tensor, truth: Truth, noise_sigma: float, generator: torch.Generator
) -> torch.Tensor:
    """Tracker readings ``(N, 3)`` mm of the true robot's tool point at ``q: (N, n)``, with isotropic
    Gaussian noise of ``noise_sigma`` per coordinate."""
    p = positions(PoseSet.from_angles(robot, q), truth.x[None])[0]  # (N, 3)
    return p + noise_sigma * torch.randn(p.shape, generator=generator, dtype=torch.float64)


def simulate_reflectors(robot, q: torch.Tensor, truth: Truth, offsets: torch.Tensor, noise_sigma: float,
                        generator: torch.Generator) -> torch.Tensor:
    """Tracker readings ``(N, K, 3)`` mm of ``K`` reflectors at ``offsets: (K, 3)`` mm in the true flange frame
    (``robot`` a tracker chain, :func:`kinematics.chain.with_frames`; its tool point, the truth's ``tool_*``, is not
    used: the offsets are the true ones), at ``q: (N, n)``, with isotropic Gaussian noise of ``noise_sigma``."""
    flange = flange_chain(robot)
    poses = PoseSet.from_angles(robot, q)
    origin, rotation = chain_frame(flange, poses, truth.x[None, : len(flange.order)])  # (1, N, 3), (1, N, 3, 3)
    points = origin[0, :, None, :] + (rotation[0, :, None] * offsets[None, :, None, :]).sum(-1)  # (N, K, 3)
    return points + noise_sigma * torch.randn(points.shape, generator=generator, dtype=torch.float64)
