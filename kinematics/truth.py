"""Errors against a known truth, raw and gauge-free, and truth files.

A cable encoder reads distances from a port that is itself identified, so moving the whole arm
and the port together by a rigid motion changes no measurement: such data fix the model only up
to that motion (and up to the other unobservable directions of :mod:`kinematics.identifiability`).
An error that lives in those directions is not a calibration error. So wherever a truth is known
(the synthetic default, or a data file given with ``--truth``), every record carries

* ``pos_err_rmse_mm``: the RMS flange-position error of the calibrated model against the true one
  over :data:`WORKSPACE_POSES` poses drawn uniformly within the data's joint ranges (seeded,
  the same for every record), *raw*: in the calibrated model's own base frame;
* ``pos_err_aligned_mm``: the same after the best rigid alignment of the calibrated positions
  onto the true ones (rotation and translation, no scale; Kabsch through
  ``scipy.spatial.transform.Rotation.align_vectors``): what is left once the motion a distance
  sensor cannot see is taken out;
* ``dist_err_workspace_mm``: the RMS error of the distances the calibrated model predicts (with
  its own port) against the true distances, over the same poses: what the sensor would read;
* ``param_err_ident_length_mm`` / ``param_err_ident_angle_deg``: the parameter error projected
  onto the row space of the true model's Jacobian at those poses (scaled by the bounds, the
  rank of :func:`kinematics.identifiability.analyse`), RMS by kind: the part of the error the
  data could have seen at all;
* ``noise_free_rmse_mm`` (validation poses) and the raw ``param_err_*`` as before.

"Recovered" claims (the conformance kit, results/README.md) use only the gauge-free ones. The
bench attaches these metrics to every record (:func:`bench.harness.truth_metrics`).

Truth files (``--truth``, TOML or JSON): a robot file's keys (:meth:`DHTable.from_toml`: ``a``,
``d``, ``alpha``, ``theta_offset`` of the *true* arm, mm and degrees, ``name`` optional) and
``port = [x, y, z]``, the true cable-encoder port in the base frame, mm. The truth is the true
table minus the nominal ``--robot``, joint for joint, and the port.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from kinematics.fk import PoseSet, positions
from kinematics.identifiability import analyse
from kinematics.measurement import CableModel
from kinematics.robot import ANGLE, LENGTH, DHTable, ParameterLayout, finite_list, read_document
from kinematics.simulate import Truth

WORKSPACE_POSES = 2000
WORKSPACE_SEED = 20_261_216


def aligned_rmse(moving: np.ndarray, target: np.ndarray) -> float:
    """RMS distance of ``moving: (N, 3)`` to ``target: (N, 3)`` after the best rigid motion of
    ``moving`` (least squares, proper rotation, no scale)."""
    moving_c, target_c = moving - moving.mean(axis=0), target - target.mean(axis=0)
    rotation, _ = Rotation.align_vectors(target_c, moving_c)  # target ≈ R · moving
    residual = target_c - rotation.apply(moving_c)  # (N, 3)
    return float(np.sqrt(np.square(residual).sum(axis=1).mean()))


@dataclass(frozen=True, eq=False)
class TruthReference:
    """What the truth metrics of one data set share: the workspace poses ``(W,)``, the true flange
    positions ``(W, 3)`` and distances ``(W,)``, and the row-space projector ``(p, p)`` (scaled)."""

    truth: Truth
    poses: PoseSet
    flange: torch.Tensor
    distances: torch.Tensor
    projector: np.ndarray
    scale: np.ndarray

    @classmethod
    def of(cls, robot: DHTable, truth: Truth, q: torch.Tensor) -> TruthReference:
        """The reference of ``truth`` for ``robot`` over the joint ranges of ``q: (N, n)`` (radians)."""
        low, high = q.min(dim=0).values, q.max(dim=0).values
        u = torch.rand(WORKSPACE_POSES, q.shape[1], generator=torch.Generator().manual_seed(WORKSPACE_SEED),
                       dtype=torch.float64)
        poses = PoseSet.from_angles(robot, low + u * (high - low))
        n_dh = truth.layout.n_dh
        flange = positions(poses, truth.x[None])[0]  # (W, 3)
        distances = (flange - truth.x[n_dh:]).norm(dim=1)  # (W,)
        model = CableModel(poses, distances)
        lower, upper = model.layout.bounds(truth.x)
        scale = (upper - lower) / 2
        ident = analyse(model.jacobian(truth.x[None])[0], model.layout.names, model.layout.kinds, scale)
        basis = ident.row_basis  # (p, r), scaled coordinates
        return cls(truth, poses, flange, distances, basis @ basis.T, scale.numpy())

    def metrics(self, x: torch.Tensor) -> dict:
        """The truth metrics of parameters ``x: (p,)`` (module docstring) but ``noise_free_rmse_mm``."""
        layout = self.truth.layout
        kinds = layout.kinds
        error = (x - self.truth.x).detach().numpy()
        projected = self.scale * (self.projector @ (error / self.scale))  # (p,)
        flange = positions(self.poses, x[None])[0]  # (W, 3)
        distances = (flange - x[layout.n_dh:]).norm(dim=1)

        def rms(values: np.ndarray, kind: str) -> float:
            chosen = values[[k == kind for k in kinds]]
            return float(np.sqrt(np.square(chosen).mean())) if chosen.size else math.nan

        return {
            "param_err_length_mm": rms(error, LENGTH),
            "param_err_angle_deg": math.degrees(rms(error, ANGLE)),
            "param_err_ident_length_mm": rms(projected, LENGTH),
            "param_err_ident_angle_deg": math.degrees(rms(projected, ANGLE)),
            "pos_err_rmse_mm": float((flange - self.flange).norm(dim=1).square().mean().sqrt()),
            "pos_err_aligned_mm": aligned_rmse(flange.numpy(), self.flange.numpy()),
            "dist_err_workspace_mm": float((distances - self.distances).square().mean().sqrt()),
        }


_REFERENCES: dict[tuple, TruthReference] = {}


def truth_reference(robot: DHTable, truth: Truth, q: torch.Tensor) -> TruthReference:
    """:meth:`TruthReference.of`, computed once per robot, truth and joint ranges in a process."""
    key = (robot, tuple(truth.x.tolist()), tuple(q.min(dim=0).values.tolist()), tuple(q.max(dim=0).values.tolist()))
    if key not in _REFERENCES:
        _REFERENCES[key] = TruthReference.of(robot, truth, q)
    return _REFERENCES[key]


def load_truth(path: str | Path, robot: DHTable) -> Truth:
    """The truth of a truth file (module docstring) for the nominal ``robot``."""
    path = Path(path)
    doc = read_document(path, "truth file")
    if "port" not in doc:
        raise ValueError(f"{path}: missing key 'port' (the true cable-encoder port [x, y, z], mm)")
    true_robot = DHTable.from_document(doc, path, extra=("port",))
    port = finite_list(doc["port"], path, "port", length=3)
    if true_robot.n_joints != robot.n_joints:
        raise ValueError(f"{path}: the true arm has {true_robot.n_joints} joints, the robot "
                         f"{robot.name!r} {robot.n_joints}")
    deviations = true_robot.nominal() - robot.nominal()  # (4, n): δa, δd, δα, δθ
    layout = ParameterLayout(robot.n_joints, with_anchor=True)
    x = torch.cat([deviations.reshape(-1), torch.tensor(port, dtype=torch.float64)])
    lower, upper = layout.bounds(x.new_zeros(layout.size))
    outside = [name for name, value, low, high, kind in zip(layout.names, x.tolist(), lower.tolist(), upper.tolist(),
                                                            layout.kinds)
               if kind != "anchor" and not low <= value <= high]
    if outside:
        raise ValueError(f"{path}: the true arm differs from robot {robot.name!r} beyond the bounds (±5 mm, ±8°) in "
                         f"{', '.join(outside)}: is it the same arm, with the same DH convention?")
    return Truth(layout, x)
