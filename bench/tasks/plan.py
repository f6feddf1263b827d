"""Planning which poses to measure (``calbench plan``): ``N`` poses out of a candidate set that make the
identification of the base parameters best conditioned, written as a CSV for the controller.

* **Candidates.** Random poses drawn uniformly within joint limits (:func:`random_candidates`), or the rows of a
  data file (:func:`file_candidates`: any file ``--data`` reads, through :mod:`bench.data.datasets`, so the unit and
  column flags apply; its readings serve only to pre-fit the port or the tracker's frame). Random candidates lie
  within the joint limits given (``--limits``), else within the robot's own (a URDF's ``<limit>``, a robot file's
  ``lower``/``upper``: :mod:`kinematics.limits`) and within ±170° on every joint without limits
  (:data:`DEFAULT_LIMIT_DEG`, the range of most industrial axes 1, 4 and 6; the presets have none):
  :func:`candidate_ranges`. A simulated scenario's candidates lie within the joint ranges its simulator draws from
  (:func:`scenario_ranges`).
* **The nominal point.** The design is judged at the nominal parameters, which is all that is known before
  measuring: for the cable model with the port where it was mounted (:data:`DEFAULT_PORT_MM`, RobotCali's, unless
  given; a file: the port fitted to its lengths), for a tracker with its frame at zero (a file: fitted; a scenario:
  where its tracker stands).
* **Selection.** :mod:`kinematics.planning` over the base parameters at that point, columns scaled as
  ``calbench identify`` scales them: D-optimal (log det), greedy then Fedorov-style exchange, by default (the
  literature's default design; O1, O3 and I-optimal on request). The I criterion's reference is the candidates'
  gauge-free tool-position information (:func:`kinematics.planning.workspace_reference`); every plan reports its
  I value, ``trace((JᵀJ)⁻¹ M)``, beside the log det, O1 and O3, and the lower bound on the I value of any design
  of as many poses from the same candidates (:func:`kinematics.planning.i_lower_bound`): the plan's I efficiency
  is at least their ratio.
* **Output.** ``poses.csv``: one row per pose, ``pose`` (1..N, the order chosen), ``candidate`` (0-based index into
  the candidate set: a file's row order) and ``q1..qn`` in degrees (the data format's joint columns: add the
  readings, ``L`` or ``x, y, z``, and ``calbench run --data`` reads it); ``poses.json`` beside it: the criteria
  (log det, O1, O3, condition number, I) of the plan and of a random plan of the same ``N`` from the same candidates,
  the base parameters and the settings.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pandas as pd
import torch

from bench.data.datasets import CABLE, POSITION, Dataset, simulated_joint_ranges
from bench.data.scenarios import Scenario
from bench.experiment.case_models import case_models
from bench.storage.run_folder import write_atomically
from kinematics import CableModel, PoseSet, PositionModel, positions
from kinematics.limits import ranges_within_limits
from kinematics.planning import (
    CRITERIA,
    D_OPTIMAL,
    EXCHANGE,
    SELECTIONS,
    Design,
    base_design_matrix,
    design_values,
    i_lower_bound,
    plan,
    random_design,
    workspace_reference,
)
from kinematics.robot import ParameterLayout
from kinematics.simulate import ROBOTCALI_ANCHOR_MM, random_joint_angles

DEFAULT_LIMIT_DEG = 170.0
"""Random candidates lie within ±this on every joint without limits (none given, none in the robot's file)."""
DEFAULT_PORT_MM = ROBOTCALI_ANCHOR_MM
"""The cable-encoder port of random candidates when none is given: RobotCali's (the synthetic default's)."""
PLAN_MODELS = (CABLE, POSITION)
"""The measurement models a plan is made for: cable lengths and tracker positions."""


@dataclass(frozen=True)
class Candidates:
    """The poses to choose from: ``q: (C, n)`` radians, the measurement ``model`` over them and its nominal point
    ``x0: (P,)``; ``source`` in words; ``labels``: each candidate's row in its file (``()`` for random ones);
    ``ranges_deg``: the joint ranges random candidates were drawn in."""

    robot: Any
    q: torch.Tensor
    model: Any
    x0: torch.Tensor
    measurement: str
    source: str
    labels: tuple[str, ...] = ()
    ranges_deg: tuple[tuple[float, float], ...] = ()

    def __len__(self) -> int:
        return self.q.shape[0]


def nominal_model(robot, q: torch.Tensor, measurement: str, anchor=DEFAULT_PORT_MM,
                  frame: tuple[tuple[str, float], ...] = ()) -> tuple[Any, torch.Tensor]:
    """The ``measurement`` model of ``robot`` at the poses ``q: (C, n)`` with the nominal robot's readings, and its
    nominal point ``(P,)``: zero deviation, the port ``anchor`` (mm) for the cable, the parameters ``frame`` set
    (mm, rad; e.g. where the tracker stands) for a tracker."""
    if measurement not in PLAN_MODELS:
        raise ValueError(f"--model {measurement}: a plan is made for the {' or the '.join(PLAN_MODELS)} model")
    poses = PoseSet.from_angles(robot, q)
    layout = ParameterLayout.of(robot, with_anchor=measurement == CABLE)
    if measurement == CABLE:
        x0 = layout.x0(torch.tensor(anchor, dtype=torch.float64))
        lengths = (positions(poses, x0[None])[0] - x0[layout.n_kinematic:]).norm(dim=1)  # (C,)
        return CableModel(poses, lengths), x0
    x0 = layout.x0()
    for name, value in frame:
        x0[layout.names.index(name)] = value
    return PositionModel(poses, positions(poses, x0[None])[0]), x0


def random_candidates(robot, count: int, ranges_deg, seed: int, measurement: str = CABLE,
                      anchor=DEFAULT_PORT_MM, frame: tuple[tuple[str, float], ...] = ()) -> Candidates:
    """``count`` poses drawn uniformly within ``ranges_deg`` (one ``(low, high)`` per joint, degrees; seeded)."""
    if count < 1:
        raise ValueError(f"--candidates must be at least 1, got {count}")
    ranges = tuple((float(low), float(high)) for low, high in ranges_deg)
    if len(ranges) != robot.n_joints:
        raise ValueError(f"--limits gives {len(ranges)} joint ranges, robot {robot.name!r} has {robot.n_joints} "
                         f"joints")
    q = random_joint_angles(count, ranges, torch.Generator().manual_seed(seed))
    model, x0 = nominal_model(robot, q, measurement, anchor, frame)
    shown = ", ".join(f"q{j + 1} {low:g}..{high:g}°" for j, (low, high) in enumerate(ranges))
    return Candidates(robot, q, model, x0, measurement, f"{count} random poses (seed {seed}) within {shown}",
                      ranges_deg=ranges)


def file_candidates(dataset: Dataset, spec: str) -> Candidates:
    """The rows of a data set as candidates, with the nominal point fitted to its readings (the port, the frame)."""
    if spec not in PLAN_MODELS:
        raise ValueError(f"--model {spec}: a plan is made for the {' or the '.join(PLAN_MODELS)} model")
    rows = torch.arange(len(dataset))
    model, _ = case_models(dataset, rows, rows[:1], spec)
    where = dataset.path or dataset.name
    return Candidates(dataset.robot, dataset.q, model, model.start(), spec,
                      f"the {len(dataset)} rows of {where}", labels=dataset.row_labels)


def scenario_ranges(scenario: Scenario, robot) -> tuple[tuple[float, float], ...]:
    """The joint ranges a synthetic scenario's simulator draws from for ``robot`` (its kinematics;
    :func:`bench.data.datasets.simulated_joint_ranges`: its own, else the robot's joint limits where it has them and
    RobotCali's for the six-joint IRB 120 default, else ±90°)."""
    return simulated_joint_ranges(robot, tuple(scenario.joint_ranges_deg or ()), simulator=scenario.is_simulated)


def candidate_ranges(robot, given: tuple[tuple[float, float], ...] | None = None) -> tuple[tuple[float, float], ...]:
    """The joint ranges (degrees) random candidates of ``robot`` are drawn in: ``given`` (``--limits``) where given,
    else the robot's joint limits where it has them (a URDF's ``<limit>``, a robot file's ``lower``/``upper``) and
    ±:data:`DEFAULT_LIMIT_DEG` on every other joint (:func:`kinematics.limits.ranges_within_limits`)."""
    if given:
        return tuple(given)
    return ranges_within_limits(robot, ((-DEFAULT_LIMIT_DEG, DEFAULT_LIMIT_DEG),) * robot.n_joints)


def scenario_candidates(scenario: Scenario, count: int, seed: int, ranges_deg=None) -> Candidates:
    """A synthetic scenario's candidates: random within its joint ranges (or ``ranges_deg``), its robot as
    calibrated, its port, its tracker where it stands. A scenario of a real file: the file's rows."""
    if not scenario.is_synthetic:
        return file_candidates(scenario.dataset(seed), scenario.model)
    robot = scenario.kinematics()
    ranges = ranges_deg or scenario_ranges(scenario, robot)
    return random_candidates(robot, count, ranges, seed, scenario.model, scenario.anchor_mm, scenario.true_frame)


@dataclass(frozen=True)
class PosePlan:
    """A plan: the ``design`` (:class:`kinematics.planning.Design`) over ``candidates``, the random plan of the same
    size it is compared with (``random: (N,)`` indices) and its criteria, and the base parameters it is for."""

    candidates: Candidates
    design: Design
    random: torch.Tensor
    random_values: dict[str, float]
    base: tuple[str, ...]
    parameters: int
    seed: int
    i_bound: float = 0.0
    """No design of as many poses from these candidates has an I value below this (``φ_LB / N``)."""

    def table(self) -> pd.DataFrame:
        """The rows of poses.csv: ``pose`` (1..N), ``candidate`` (0-based) and ``q1..qn`` in degrees."""
        q = torch.rad2deg(self.candidates.q[self.design.indices]).numpy()  # (N, n)
        frame = pd.DataFrame(q, columns=[f"q{j + 1}" for j in range(q.shape[1])])
        frame.insert(0, "candidate", self.design.indices.tolist())
        frame.insert(0, "pose", range(1, len(frame) + 1))
        return frame

    def describe(self) -> dict:
        """poses.json: the criteria of the plan and of the random plan, and what they are of."""
        c, design = self.candidates, self.design
        doc: dict[str, Any] = {
            "robot": c.robot.name, "model": c.measurement, "candidates": len(c), "candidate_source": c.source,
            "poses": len(design.indices), "criterion": design.criterion, "criterion_words": CRITERIA[design.criterion],
            "selection": design.selection, "seed": self.seed,
            "base_parameters": list(self.base), "parameters": self.parameters,
            "scaling": "Jacobian columns scaled by the half-widths of the search box (5 mm, 8 degrees, port 5 mm; "
                       "the arm's on a tracker's frame and tool), as calbench identify; criteria of the stacked "
                       "base-parameter Jacobian at the nominal point",
            "plan": _finite(design.values), "random_plan": _finite(self.random_values),
            "random_candidates": self.random.tolist(), "exchange_swaps": design.swaps,
            "exchange_passes": design.passes,
            "I_lower_bound": self.i_bound, "I_efficiency_at_least": self.i_bound / design.values["I"],
        }
        if c.ranges_deg:
            doc["joint_ranges_deg"] = [list(r) for r in c.ranges_deg]
        if c.labels:
            doc["candidate_rows"] = [c.labels[i] for i in design.indices.tolist()]
        names = c.model.layout.names
        if c.measurement == CABLE:
            doc["port_mm"] = c.x0[c.model.layout.n_kinematic:].tolist()
        doc["nominal_point"] = {n: v for n, v in zip(names, c.model.layout.to_display(c.x0).tolist()) if v != 0.0}
        return doc

    def text(self) -> str:
        """The plan in a few lines (the command's output)."""
        plan, rand = self.design.values, self.random_values
        return (f"{len(self.design.indices)} poses of {self.candidates.source}\n"
                f"{self.design.criterion} criterion, {self.design.selection} selection over {len(self.base)} base "
                f"parameters of {self.parameters} ({self.candidates.measurement} model of {self.candidates.robot.name})"
                f"\n{'':10}{'log det':>10}{'O1':>10}{'O3':>10}{'condition':>12}{'I':>10}\n"
                + "\n".join(f"{label:10}{v['log_det']:>10.4g}{v['O1']:>10.4g}{v['O3']:>10.4g}{v['condition']:>12.4g}"
                            f"{v.get('I', math.nan):>10.4g}" for label, v in (("plan", plan), ("random", rand)))
                + f"\nno {len(self.design.indices)} of these candidates have an I below {self.i_bound:.4g}: the "
                  f"plan's I efficiency is at least {self.i_bound / plan['I']:.0%}")


def _finite(values: dict[str, float]) -> dict[str, float | None]:
    """JSON has no infinity: a singular design's log det and condition number are null."""
    return {k: (v if math.isfinite(v) else None) for k, v in values.items()}


def check_request(candidates: Candidates, poses: int, criterion: str, selection: str, rows_per_pose: int,
                  base: int) -> None:
    """Refuses, naming the flag, what :func:`kinematics.planning.check_design` would."""
    if criterion not in CRITERIA:
        raise ValueError(f"--criterion {criterion!r} is not a criterion; the criteria are "
                         + "; ".join(f"{name}: {words}" for name, words in CRITERIA.items()))
    if selection not in SELECTIONS:
        raise ValueError(f"--selection {selection!r} is not a selection; the selections are {', '.join(SELECTIONS)}")
    if poses > len(candidates):
        raise ValueError(f"--poses {poses} is more than the {len(candidates)} candidates ({candidates.source})")
    if poses * rows_per_pose < base:
        need = math.ceil(base / rows_per_pose)
        raise ValueError(f"--poses {poses}: {poses} poses give {poses * rows_per_pose} measurements, fewer than the "
                         f"{base} base parameters of the {candidates.measurement} model of {candidates.robot.name}; "
                         f"plan at least {need} poses")


def plan_poses(candidates: Candidates, poses: int = 30, criterion: str = D_OPTIMAL, selection: str = EXCHANGE,
               seed: int = 0) -> PosePlan:
    """The plan of ``poses`` poses over ``candidates`` (module docstring), and a random plan of as many."""
    jac, ident = base_design_matrix(candidates.model, candidates.x0)  # (C, m, p)
    check_request(candidates, poses, criterion, selection, jac.shape[1], jac.shape[2])
    reference = workspace_reference(candidates.model, candidates.x0, ident.base)  # (p, p), gauge-free
    design = plan(jac, poses, criterion, selection, reference)
    rand = random_design(len(candidates), poses, torch.Generator().manual_seed(seed + 1))
    return PosePlan(candidates, design, rand, design_values(jac[rand], reference),
                    tuple(ident.names[i] for i in ident.base), ident.p, seed, i_lower_bound(jac, reference) / poses)


def write_plan(plan: PosePlan, out: Path) -> tuple[Path, Path]:
    """poses.csv (``out``) and the companion JSON (``out`` with ``.json``), each written whole or not at all."""
    out.parent.mkdir(parents=True, exist_ok=True)
    companion = out.with_suffix(".json")
    if companion == out:
        raise ValueError(f"--out {out}: give the CSV a name that does not end in .json (the criteria go there)")
    write_atomically(out, plan.table().to_csv(index=False, float_format="%.6f").encode())
    write_atomically(companion, (json.dumps(plan.describe(), indent=2) + "\n").encode())
    return out, companion
