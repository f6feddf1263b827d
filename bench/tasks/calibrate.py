"""Calibrating one robot: fit a method on a data set and write the calibrated DH table.

For the engineer who wants the parameters of their own arm rather than a comparison:
:func:`calibrate` holds out a seeded share of the rows (to say how well the result
predicts measurements it did not see), fits the method on the rest from the nominal
model with the anchor pre-fitted, and returns the calibrated :class:`DHTable`, which
``calibrated.toml`` stores in the format ``--robot`` reads.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from bench.data.datasets import Dataset
from bench.experiment.case_models import case_models, unseen_sessions
from bench.experiment.cells import residual_metrics
from bench.experiment.identify import Finding, solution_warnings
from bench.experiment.parameters import ParameterSelection, fixed_names
from kinematics import DHTable, ParameterLayout
from kinematics.extensions import BASE_MODEL
from kinematics.identifiability import Identifiability, model_identifiability
from optimizers import ParameterMask, Problem, Result, StopRule, make
from optimizers.robust import RobustLoss
from optimizers.run import CellLimits, run_one


@dataclass(frozen=True)
class Calibration:
    """The outcome: the calibrated robot, the anchor (mm), the method's result (over the free
    parameters of ``mask``), ``x`` the whole calibrated vector, metrics (mm), the identifiability at
    the solution (with the noise of its training residuals) and the findings for the engineer."""

    robot: DHTable  # or a kinematics.chain.Chain
    anchor: tuple[float, ...]  # the cable port, mm (() for the position model)
    result: Result
    problem: Problem
    mask: ParameterMask
    x: torch.Tensor
    identifiability: Identifiability
    findings: tuple[Finding, ...]
    layout: ParameterLayout
    model: str
    unseen_session_rows: int
    sessions: int  # the data's measurement sessions (0 without)
    train_rows: int
    holdout_rows: int
    before: dict  # holdout (or training, without a holdout) metrics of the nominal model
    after: dict  # the same for the calibrated model
    box_scale: float = 1.0  # the default box's scale (--box-scale)
    robust: RobustLoss = RobustLoss()  # the fit's loss (--loss, --loss-scale); before/after stay plain RMSEs

    def summary(self) -> dict:
        layout = self.layout
        params = dict(zip(layout.names, layout.to_display(self.x).tolist()))
        return {"robot": self.robot.name, "anchor_mm": list(self.anchor), "train_rows": self.train_rows,
                "holdout_rows": self.holdout_rows, "evaluated_on": "holdout" if self.holdout_rows else "training",
                "before": self.before, "after": self.after, "status": self.result.status,
                "message": self.result.message, "iterations": self.result.iterations, "parameters": params,
                "fixed": fixed_names(layout.names, self.mask).split(),
                "warnings": [{"kind": f.kind, "parameters": list(f.parameters), "text": f.text}
                             for f in self.findings],
                "model": self.model, "unseen_session_rows": self.unseen_session_rows,
                "holdout_protocol": self.holdout_protocol(), "improved": self.improved, "box_scale": self.box_scale,
                **({} if self.robust.is_linear else self.robust.describe()),
                "identifiability": self.identifiability.describe()}

    @property
    def improved(self) -> bool:
        """Whether the calibrated model predicts the held-out rows (the training rows without a hold-out) better than
        the nominal one: a result that does not is written, but not called calibrated (``"improved": false``)."""
        return self.after["rmse"] < self.before["rmse"]

    def cautions(self) -> list[str]:
        """What the command warns of beyond the identifiability findings: a fit that made the prediction worse, and
        a nominal error too large for geometric errors (:data:`PLAUSIBLE_NOMINAL_MM`)."""
        out = []
        if not self.improved:
            out.append(f"the calibrated model predicts the {self.evaluated_on()} rows worse than the nominal one "
                       f"(RMSE {self.before['rmse']:.3f} -> {self.after['rmse']:.3f} mm): the files are written with "
                       f'"improved": false; do not load this table on the controller')
        if self.before["rmse"] > PLAUSIBLE_NOMINAL_MM:
            out.append(f"the nominal model misses the measurements by {self.before['rmse']:.1f} mm RMS, more than an "
                       f"arm's geometric errors make ({PLAUSIBLE_NOMINAL_MM:g} mm): check the units (--angle-unit, "
                       f"--length-unit), the joint zeros and signs of the robot file against the controller's, the "
                       f"base and tool frames, and the tool link (--tool-link) before trusting a fit")
        return out

    def evaluated_on(self) -> str:
        return "held-out" if self.holdout_rows else "training"


    def holdout_protocol(self) -> str:
        """Which protocol the held-out RMSE comes from, in words (calibration.json and the command's output): rows
        drawn at random, and how many of them lie in sessions the fit has not seen (``sessions``: the data's)."""
        if not self.holdout_rows:
            return "no rows held out: the RMSE is on the training rows"
        words = f"{self.holdout_rows} rows held out at random"
        if self.sessions < 2:
            return words
        inside = self.holdout_rows - self.unseen_session_rows
        return (f"{words}, {inside} of them in sessions with training rows (accuracy inside known sessions) and "
                f"{self.unseen_session_rows} in sessions the fit has not seen")


PLAUSIBLE_NOMINAL_MM = 20.0
"""A nominal model that misses the measurements by more than this (RMS) has more than geometric errors against it:
the IRB 120 data sets miss by 0.6–2.6 mm, an industrial arm's DH deviations make a few mm; tens of mm are a unit, a
joint zero, a frame or a tool (issue 28's UR example missed by 76 mm)."""


def calibrate(dataset: Dataset, spec: str, stop: StopRule, holdout: float = 0.2, seed: int = 0,
              limits: CellLimits = CellLimits(), params: ParameterSelection = ParameterSelection(),
              model: str = BASE_MODEL, box_scale: float = 1.0, robust: RobustLoss = RobustLoss()) -> Calibration:
    """Fits ``spec`` on ``1 − holdout`` of the rows (seeded draw) and reports on the rest; the fit
    runs as every cell of a run does (:func:`optimizers.run.run_one`, within ``limits``), over the
    parameters ``params`` selects (:mod:`bench.experiment.parameters`). The identifiability at the solution and
    :func:`bench.experiment.identify.solution_warnings` say what the table is worth on a controller. ``model``
    is the measurement model (:mod:`bench.experiment.case_models`); its extra parameters are in ``parameters`` and
    calibration.json, and the port and the DH table are the calibrated robot's. ``box_scale`` scales the default box
    around the start (:meth:`optimizers.Problem.widened`; ``--box-scale``). ``robust``: the loss the fit minimises
    (``--loss``, :func:`optimizers.robust.robust_problem`); the metrics are of plain residuals."""
    if not math.isfinite(holdout) or not 0.0 <= holdout < 1.0:
        raise ValueError(f"--holdout must be in [0, 1), got {holdout}")
    optimizer = make(spec)
    order = torch.randperm(len(dataset), generator=torch.Generator().manual_seed(seed))
    n_holdout = round(holdout * len(dataset))
    train_rows, holdout_rows = order[n_holdout:], order[:n_holdout]
    train, check = case_models(dataset, train_rows, holdout_rows if n_holdout else train_rows, model)
    parameters = train.layout.size
    if len(train_rows) < 2 * parameters:
        raise ValueError(f"{len(train_rows)} training rows are too few for {parameters} parameters "
                         f"(at least {2 * parameters}); lower --holdout or measure more poses")
    x0 = train.start()
    if not (math.isfinite(box_scale) and box_scale > 0):
        raise ValueError(f"--box-scale must be a positive finite number, got {box_scale}")
    full = Problem.from_model(train, x0)
    full = full if box_scale == 1.0 else full.widened(box_scale)
    params.check(train.layout.names)
    mask = ParameterMask.everything(x0) if params.is_all else params.mask(train, x0)
    problem = robust.problem(full if mask.is_full else full.masked(mask))
    outcome = run_one(optimizer, problem, stop, seed, limits)
    if not outcome.usable or outcome.result is None:
        raise ValueError(f"{spec} {outcome.status}: {outcome.message}")
    result = outcome.result
    x = mask.embed(result.x)
    free = list(mask.free_indices)
    ident = model_identifiability(train, x, with_residuals=True, free=mask.free)  # the estimated parameters
    n_kinematic = train.layout.n_kinematic
    return Calibration(
        robot=dataset.robot.calibrated(x, name=f"{dataset.robot.name} calibrated by {spec}"),
        anchor=tuple(x[n_kinematic:n_kinematic + 3].tolist()) if train.layout.with_anchor else (),
        result=result, problem=problem, mask=mask, x=x,
        layout=train.layout, model=model, unseen_session_rows=unseen_sessions(dataset, train_rows, holdout_rows),
        sessions=len(set(dataset.groups)) if dataset.groups else 0,
        identifiability=ident, findings=tuple(solution_warnings(ident, x[free], x0[free], full.lower[free],
                                                                full.upper[free])),
        train_rows=len(train_rows), holdout_rows=n_holdout,
        before=residual_metrics(check.residuals(x0[None])[0]),
        after=residual_metrics(check.residuals(x[None])[0]), box_scale=box_scale, robust=robust,
    )
