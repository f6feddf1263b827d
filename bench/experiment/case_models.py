"""The measurement models of a case: the paper's cable model, or it with extensions, or the laser tracker's
position model (``--model``, which must be the one the data set's readings support).

:func:`case_models` builds the training and the validation model of one split of a data set from
a model spec (``"cable"`` or ``"cable+<extension>[+…]"``, :mod:`kinematics.extensions`). With
extensions, the per-session parameters are those of the sessions that have training rows
(``Dataset.groups``: the file's ``session``/``group`` column or the detected runs); a validation
row of another session is predicted with the mean of their offsets (:func:`unseen_sessions` counts
such rows).
"""

from __future__ import annotations

import torch

from bench.data.datasets import Dataset
from kinematics import CableModel, DHTable, PositionModel
from kinematics.extensions import BASE_MODEL, POSE_MODEL, POSITION_MODEL, ExtendedCableModel, RowContext, parse_model
from kinematics.measurement import PoseModel
from kinematics.reflectors import ReflectorsModel, frame_model

Model = CableModel | ExtendedCableModel | PositionModel | PoseModel | ReflectorsModel


def session_labels(dataset: Dataset, rows: torch.Tensor) -> tuple[str, ...]:
    """The session of each of ``rows: (k,)`` (``()`` when the data set has none)."""
    if not dataset.groups:
        return ()
    return tuple(dataset.groups[i] for i in rows.tolist())


def case_models(dataset: Dataset, train_rows: torch.Tensor, check_rows: torch.Tensor,
                spec: str = BASE_MODEL) -> tuple[Model, Model]:
    """The models of the training rows and of the rows that check them (validation, hold-out)."""
    names = parse_model(spec)
    wanted = spec.strip() if spec.strip() in (POSITION_MODEL, POSE_MODEL) else BASE_MODEL
    if wanted not in dataset.models:
        frame = (f" (a frame needs 3 reflectors per pose, it has {dataset.reflectors.shape[1]})"
                 if dataset.reflectors is not None and wanted == POSE_MODEL else "")
        raise ValueError(f"data set {dataset.name!r} holds {dataset.measurement} readings: it supports the "
                         f"{' and the '.join(dataset.models)} model, not --model {spec}{frame}")
    if dataset.reflectors is not None:
        return _reflector_models(dataset, train_rows, check_rows, wanted)
    if wanted == POSE_MODEL:
        assert dataset.measured is not None and dataset.orientations is not None
        return (PoseModel(dataset.poses(train_rows), dataset.measured[train_rows], dataset.orientations[train_rows]),
                PoseModel(dataset.poses(check_rows), dataset.measured[check_rows], dataset.orientations[check_rows]))
    if names and not isinstance(dataset.robot, DHTable):
        raise ValueError(f"robot {dataset.robot.name!r}: the cable model's extensions work with standard DH tables; "
                         f"a chain (MDH, Hayati, URDF) takes the plain cable model")
    if dataset.measured is not None:
        return (PositionModel(dataset.poses(train_rows), dataset.measured[train_rows]),
                PositionModel(dataset.poses(check_rows), dataset.measured[check_rows]))
    assert dataset.lengths is not None
    if not names:
        return (CableModel(dataset.poses(train_rows), dataset.lengths[train_rows]),
                CableModel(dataset.poses(check_rows), dataset.lengths[check_rows]))
    train_labels = session_labels(dataset, train_rows)
    sessions = tuple(dict.fromkeys(train_labels)) if train_labels else ("all",)

    def model(rows: torch.Tensor) -> ExtendedCableModel:
        poses = dataset.poses(rows)
        context = RowContext.of(poses, session_labels(dataset, rows), rows, len(dataset), sessions)
        assert dataset.lengths is not None
        return ExtendedCableModel(poses, dataset.lengths[rows], names, context)

    return model(train_rows), model(check_rows)


def unseen_sessions(dataset: Dataset, train_rows: torch.Tensor, check_rows: torch.Tensor) -> int:
    """How many of ``check_rows`` belong to a session without training rows."""
    seen = set(session_labels(dataset, train_rows))
    return sum(label not in seen for label in session_labels(dataset, check_rows))


def _reflector_models(dataset: Dataset, train_rows: torch.Tensor, check_rows: torch.Tensor,
                      wanted: str) -> tuple[Model, Model]:
    """The models of a tracker file with several reflectors (:mod:`kinematics.reflectors`): each point its own
    residuals (``position``), or for three the frame they make (``pose``; the check rows weighted as the training
    rows)."""
    points = dataset.reflectors
    assert points is not None
    if wanted == POSE_MODEL:
        robot = dataset.robot  # a tracker chain (kinematics.chain.with_frames), else frame_model says so
        train = frame_model(robot, dataset.q[train_rows], points[train_rows])
        return train, frame_model(robot, dataset.q[check_rows], points[check_rows], train.mm_per_rad)
    return (ReflectorsModel(dataset.poses(train_rows), points[train_rows]),
            ReflectorsModel(dataset.poses(check_rows), points[check_rows]))
