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
  onto the row space of the true model's Jacobian at those poses (scaled by the search box, the
  rank of :func:`kinematics.identifiability.analyse`), RMS by kind: the part of the error the
  data could have seen at all;
* ``noise_free_rmse_mm`` (validation poses) and the raw ``param_err_*`` as before.

"Recovered" claims (the conformance kit, results/README.md) use only the gauge-free ones. The
bench attaches these metrics to every record (:func:`bench.experiment.cells.truth_metrics`).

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

from kinematics.fk import PoseSet, positions
from kinematics.identifiability import analyse
from kinematics.measurement import CableModel, PositionModel
from kinematics.robot import ANGLE, LENGTH, DHTable, ParameterLayout, finite_list, read_document
from kinematics.simulate import Truth

WORKSPACE_POSES = 2000
WORKSPACE_SEED = 20_261_216


def aligned_rmse(moving: np.ndarray, target: np.ndarray) -> float:
    """RMS distance of ``moving: (N, 3)`` to ``target: (N, 3)`` after the best rigid motion of
    ``moving`` (least squares, proper rotation, no scale)."""
    # deferred: scipy.spatial only where rotations are used; the cells start without it (test_processes)
    from scipy.spatial.transform import Rotation  # here, as elsewhere: a run without a truth never imports it

    moving_c, target_c = moving - moving.mean(axis=0), target - target.mean(axis=0)
    rotation, _ = Rotation.align_vectors(target_c, moving_c)  # target ≈ R · moving
    residual = target_c - rotation.apply(moving_c)  # (N, 3)
    return float(np.sqrt(np.square(residual).sum(axis=1).mean()))


@dataclass(frozen=True, eq=False)
class TruthReference:
    """What the truth metrics of one data set share: the workspace poses ``(W,)`` of the calibrated robot,
    the true tool positions ``(W, 3)`` and, for the cable model, distances ``(W,)``, and the row-space
    projector ``(p, p)`` (scaled; ``None`` when the truth is of another parameterisation, whose parameter
    errors are then not defined: only the position errors are)."""

    truth: Truth
    layout: ParameterLayout
    poses: PoseSet
    flange: torch.Tensor
    distances: torch.Tensor | None
    projector: np.ndarray | None
    scale: np.ndarray

    @classmethod
    def of(cls, robot: DHTable, truth: Truth, q: torch.Tensor) -> TruthReference:
        """The reference of ``truth`` for the calibrated ``robot`` over the joint ranges of ``q: (N, n)``
        (radians). ``truth.robot`` (when set) gives the true kinematics."""
        low, high = q.min(dim=0).values, q.max(dim=0).values
        u = torch.rand(WORKSPACE_POSES, q.shape[1], generator=torch.Generator().manual_seed(WORKSPACE_SEED),
                       dtype=torch.float64, device="cpu").to(q.device)  # the same poses on every device
        angles = low + u * (high - low)
        poses = PoseSet.from_angles(robot, angles)
        true_robot = robot if truth.robot is None else truth.robot
        true_poses = poses if truth.robot is None else PoseSet.from_angles(true_robot, angles)
        with_anchor = truth.layout.with_anchor
        layout = ParameterLayout.of(robot, with_anchor=with_anchor)
        flange = positions(true_poses, truth.x[None])[0]  # (W, 3)
        n_kinematic = truth.layout.n_kinematic
        distances = (flange - truth.x[n_kinematic:]).norm(dim=1) if with_anchor else None  # (W,)
        scale = truth.layout.search_scale(truth.x)  # the identifiability's scaling
        projector = None
        if layout.names == truth.layout.names:
            model = CableModel(true_poses, distances) if distances is not None else PositionModel(true_poses, flange)
            ident = analyse(model.jacobian(truth.x[None])[0], model.layout.names, model.layout.kinds, scale)
            basis = ident.row_basis  # (p, r), scaled coordinates
            projector = basis @ basis.T
        return cls(truth, layout, poses, flange, distances, projector, scale.numpy())

    def metrics(self, x: torch.Tensor) -> dict:
        """The truth metrics of parameters ``x: (≥p,)`` (module docstring) but ``noise_free_rmse_mm``; entries
        beyond the kinematics and the anchor (model extensions) are not compared."""
        x = x[: self.layout.size]
        flange = positions(self.poses, x[None])[0]  # (W, 3)
        metrics = {
            "pos_err_rmse_mm": float((flange - self.flange).norm(dim=1).square().mean().sqrt()),
            "pos_err_aligned_mm": aligned_rmse(flange.numpy(), self.flange.numpy()),
            "dist_err_workspace_mm": math.nan,
            **dict.fromkeys(("param_err_length_mm", "param_err_angle_deg", "param_err_ident_length_mm",
                             "param_err_ident_angle_deg"), math.nan),
        }
        if self.distances is not None:
            distances = (flange - x[self.layout.n_kinematic:]).norm(dim=1)
            metrics["dist_err_workspace_mm"] = float((distances - self.distances).square().mean().sqrt())
        if self.projector is None:
            return metrics
        kinds = self.layout.kinds
        error = (x - self.truth.x).detach().numpy()
        projected = self.scale * (self.projector @ (error / self.scale))  # (p,)

        def rms(values: np.ndarray, kind: str) -> float:
            chosen = values[[k == kind for k in kinds]]
            return float(np.sqrt(np.square(chosen).mean())) if chosen.size else math.nan

        return {**metrics, "param_err_length_mm": rms(error, LENGTH),
                "param_err_angle_deg": math.degrees(rms(error, ANGLE)),
                "param_err_ident_length_mm": rms(projected, LENGTH),
                "param_err_ident_angle_deg": math.degrees(rms(projected, ANGLE))}


_REFERENCES: dict[tuple, TruthReference] = {}


def truth_reference(robot: DHTable, truth: Truth, q: torch.Tensor) -> TruthReference:
    """:meth:`TruthReference.of`, computed once per robot, truth and joint ranges in a process."""
    key = (robot, truth.robot, tuple(truth.x.tolist()), tuple(q.min(dim=0).values.tolist()),
           tuple(q.max(dim=0).values.tolist()))
    if key not in _REFERENCES:
        _REFERENCES[key] = TruthReference.of(robot, truth, q)
    return _REFERENCES[key]


def load_truth(path: str | Path, robot: DHTable) -> Truth:
    """The truth of a truth file (module docstring) for the nominal ``robot``."""
    path = Path(path)
    if not isinstance(robot, DHTable):
        raise ValueError(f"{path}: a truth file holds a DH table, but robot {robot.name!r} is a "
                         f"{robot.parameterisation} chain; --truth works with DH robots")
    doc = read_document(path, "truth file")
    if "port" not in doc:
        raise ValueError(f"{path}: missing key 'port' (the true cable-encoder port [x, y, z], mm)")
    true_robot = DHTable.from_document(doc, path, extra=("port",))
    port = finite_list(doc["port"], path, "port", length=3)
    if true_robot.n_joints != robot.n_joints:
        raise ValueError(f"{path}: the true arm has {true_robot.n_joints} joints, the robot "
                         f"{robot.name!r} {robot.n_joints}")
    deviations = true_robot.nominal() - robot.nominal()  # (4, n): δa, δd, δα, δθ
    layout = ParameterLayout.of(robot, with_anchor=True)
    x = torch.cat([deviations.reshape(-1), torch.tensor(port, dtype=torch.float64)])
    lower, upper = layout.bounds(x.new_zeros(layout.size))
    outside = [name for name, value, low, high, kind in zip(layout.names, x.tolist(), lower.tolist(), upper.tolist(),
                                                            layout.kinds)
               if kind != "anchor" and not low <= value <= high]
    if outside:
        raise ValueError(f"{path}: the true arm differs from robot {robot.name!r} beyond the bounds (±5 mm, ±8°) in "
                         f"{', '.join(outside)}: is it the same arm, with the same DH convention?")
    return Truth(layout, x)
