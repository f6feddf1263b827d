"""Calibrating one robot: fit a method on a data set and write the calibrated DH table.

For the engineer who wants the parameters of their own arm rather than a comparison:
:func:`calibrate` holds out a seeded share of the rows (to say how well the result
predicts measurements it did not see), fits the method on the rest from the nominal
model with the anchor pre-fitted, and returns the calibrated :class:`DHTable`, which
``calibrated.toml`` stores in the format ``--robot`` reads. On few rows, k-fold or
leave-one-out cross-validation (:mod:`bench.tasks.validation`) says the same without
losing rows to the hold-out: the folds' fits estimate the error, the written
parameters are the fit on all rows.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import torch

from bench.data.datasets import Dataset
from bench.experiment.case_models import Model, case_models, unseen_sessions
from bench.experiment.cells import residual_metrics
from bench.experiment.identify import Finding, solution_warnings
from bench.experiment.parameters import ParameterSelection, fixed_names
from bench.tasks.regularized import (
    RegularizationEffect,
    condition,
    distance_from_nominal,
    fit_summary,
    regularized_parameters,
)
from bench.tasks.validation import HOLDOUT, CrossValidation, Fold, Validation, cross_validate, seeded_order
from kinematics import DHTable, ParameterLayout
from kinematics.devices import moved
from kinematics.extensions import BASE_MODEL
from kinematics.identifiability import Identifiability, model_identifiability
from optimizers import ParameterMask, Problem, Result, StopRule, make
from optimizers.regularize import Tikhonov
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
    validation: Validation = Validation()  # --validation (before/after: the hold-out's, or the folds' pooled)
    cross_validation: CrossValidation | None = None  # kfold/loo: the folds' held-out predictions
    regularize: Tikhonov = Tikhonov()  # --regularize λ: the prior toward the nominal the fit minimised with
    regularization: RegularizationEffect | None = None  # λ > 0: the fit beside the same fit without the prior

    def summary(self) -> dict:
        layout = self.layout
        params = dict(zip(layout.names, layout.to_display(self.x).tolist()))
        return {"robot": self.robot.name, "anchor_mm": list(self.anchor), "train_rows": self.train_rows,
                "holdout_rows": self.holdout_rows, "evaluated_on": self._evaluated_on_key(),
                "before": self.before, "after": self.after, "status": self.result.status,
                "message": self.result.message, "iterations": self.result.iterations, "parameters": params,
                "fixed": fixed_names(layout.names, self.mask).split(),
                "warnings": [{"kind": f.kind, "parameters": list(f.parameters), "text": f.text}
                             for f in self.findings],
                "model": self.model, "unseen_session_rows": self.unseen_session_rows,
                "holdout_protocol": self.holdout_protocol(), "improved": self.improved, "box_scale": self.box_scale,
                **({} if self.robust.is_linear else self.robust.describe()),
                "validation": self.validation_block(), "identifiability": self.identifiability.describe(),
                **({} if self.regularization is None else {"regularization": self.regularization.describe()})}

    def validation_block(self) -> dict:
        """calibration.json's ``validation``: the protocol, and for kfold/loo the folds' RMSEs, the pooled RMSE and
        MAX and the RMSE's standard error over folds (:meth:`bench.tasks.validation.CrossValidation.describe`)."""
        if self.cross_validation is not None:
            return self.cross_validation.describe()
        return {"protocol": HOLDOUT, "spec": self.validation.spelled(), "share": self.validation.share,
                "rows": self.holdout_rows}

    def _evaluated_on_key(self) -> str:
        if self.cross_validation is not None:
            return "cross-validation"
        return "holdout" if self.holdout_rows else "training"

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
                       f"base and tool frames, the tool link (--tool-link) and that --robot is the arm that was "
                       f"measured before trusting a fit")
        return out

    def evaluated_on(self) -> str:
        if self.cross_validation is not None:
            return "cross-validated held-out"
        return "held-out" if self.holdout_rows else "training"


    def holdout_protocol(self) -> str:
        """Which protocol the held-out RMSE comes from, in words (calibration.json and the command's output): rows
        drawn at random, and how many of them lie in sessions the fit has not seen (``sessions``: the data's); for
        kfold/loo, the folds (:meth:`bench.tasks.validation.CrossValidation.words`)."""
        if self.cross_validation is not None:
            return self.cross_validation.words()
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



@dataclass(frozen=True)
class _Settings:
    """What every fit of one calibration shares (the final fit and each fold's)."""

    spec: str
    stop: StopRule
    seed: int
    limits: CellLimits
    params: ParameterSelection
    model: str
    box_scale: float
    robust: RobustLoss
    validation: Validation
    regularize: Tikhonov = Tikhonov()
    device: str = "cpu"  # where the method runs (--device): the problem it fits; the records stay on the CPU


@dataclass(frozen=True)
class _Fit:
    """One fit: the models of its training and checked rows, the start, the box, the mask and the result."""

    train: Model
    check: Model
    x0: torch.Tensor
    full: Problem
    mask: ParameterMask
    problem: Problem
    result: Result
    x: torch.Tensor


def _check_rows(rows: int, residuals: int, parameters: int, validation: Validation) -> None:
    """Refuses fewer training residuals than twice the parameters (a cable row gives one residual, a tracker's three,
    a 6-DoF probe's six), with what to change for ``validation``."""
    if residuals >= 2 * parameters:
        return
    if not validation.is_holdout:
        hint = "each fold trains on the rows of the others: use more folds (--validation kfold:K) or measure more poses"
    elif validation.flag == "--holdout":
        hint = "lower --holdout or measure more poses"
    else:
        hint = "lower the share of --validation holdout:F, use --validation kfold:K, or measure more poses"
    counted = "" if residuals == rows else f" ({residuals} residuals)"
    unit = "" if residuals == rows else " residuals"
    raise ValueError(f"{rows} training rows{counted} are too few for {parameters} parameters "
                     f"(at least {2 * parameters}{unit}); {hint}")


def _fit(dataset: Dataset, settings: _Settings, train_rows: torch.Tensor, check_rows: torch.Tensor) -> _Fit:
    """Fits ``settings.spec`` on ``train_rows`` from the nominal model (the anchor or tracker frame pre-fitted),
    as every cell of a run does (:func:`optimizers.run.run_one`); ``check_rows`` are the rows it is scored on."""
    optimizer = make(settings.spec)
    train, check = case_models(dataset, train_rows, check_rows, settings.model)
    layout = train.layout
    residuals = train.residuals(torch.zeros(1, layout.size, dtype=torch.float64)).shape[-1]
    _check_rows(len(train_rows), residuals, layout.size, settings.validation)
    x0 = train.start()
    settings.params.check(layout.names)
    mask = ParameterMask.everything(x0) if settings.params.is_all else settings.params.mask(train, x0)
    full, problem = _problem(train, x0, mask, settings, "cpu")
    fitted = problem if settings.device == "cpu" else _problem(train, x0, mask, settings, settings.device)[1]
    outcome = run_one(optimizer, fitted, settings.stop, settings.seed, settings.limits)
    if not outcome.usable or outcome.result is None:
        raise ValueError(f"{settings.spec} {outcome.status}: {outcome.message}")
    result = outcome.result.to("cpu")
    return _Fit(train, check, x0, full, mask, problem, result, mask.embed(result.x))


def _problem(train: Model, x0: torch.Tensor, mask: ParameterMask, settings: _Settings,
             device: str) -> tuple[Problem, Problem]:
    """The problem of every parameter in the box and the one the method fits (``mask``'s free parameters, the
    robust loss, the prior), on ``device``: the CPU's for the records, a copy of the model
    (:func:`kinematics.devices.moved`) for a method on a GPU."""
    full = Problem.from_model(moved(train, device), moved(x0, device))
    full = full if settings.box_scale == 1.0 else full.widened(settings.box_scale)
    problem = settings.robust.problem(full if mask.is_full else full.masked(moved(mask, device)))
    return full, settings.regularize.problem(problem, regularized_parameters(train.layout, mask))


def _fold(dataset: Dataset, settings: _Settings, train_rows: torch.Tensor, check_rows: torch.Tensor) -> Fold:
    """One fold of a cross-validation: the nominal's and the fit's residuals on the held-out rows."""
    fit = _fit(dataset, settings, train_rows, check_rows)
    return Fold(len(check_rows), fit.check.residuals(fit.x0[None])[0].detach(),
                fit.check.residuals(fit.x[None])[0].detach(), unseen_sessions(dataset, train_rows, check_rows))


def calibrate(dataset: Dataset, spec: str, stop: StopRule, holdout: float = 0.2, seed: int = 0,
              limits: CellLimits = CellLimits(), params: ParameterSelection = ParameterSelection(),
              model: str = BASE_MODEL, box_scale: float = 1.0, robust: RobustLoss = RobustLoss(),
              validation: Validation | None = None, regularize: Tikhonov = Tikhonov(),
              device: str = "cpu") -> Calibration:
    """Fits ``spec`` and says how well the result predicts rows it did not see, by ``validation``
    (:mod:`bench.tasks.validation`; ``None``: a hold-out of ``holdout``, the older ``--holdout``).

    A hold-out fits ``1 − share`` of the rows (seeded draw) and reports on the rest. ``kfold:K`` and ``loo`` fit
    the method once per fold on the other folds and report the pooled held-out predictions (``before``/``after``
    and calibration.json's ``validation`` block), while the calibrated parameters are the fit on **all** rows:
    cross-validation estimates the error of the procedure, the deliverable uses all the data. Every fit runs as a
    cell of a run does (:func:`optimizers.run.run_one`, within ``limits``, each), over the parameters ``params``
    selects (:mod:`bench.experiment.parameters`). The identifiability at the solution and
    :func:`bench.experiment.identify.solution_warnings` say what the table is worth on a controller. ``model``
    is the measurement model (:mod:`bench.experiment.case_models`); its extra parameters are in ``parameters`` and
    calibration.json, and the port and the DH table are the calibrated robot's. ``box_scale`` scales the default box
    around the start (:meth:`optimizers.Problem.widened`; ``--box-scale``). ``robust``: the loss the fit minimises
    (``--loss``, :func:`optimizers.robust.robust_problem`); the metrics are of plain residuals. ``regularize``: the
    prior toward the nominal (``--regularize λ``, :mod:`bench.tasks.regularized`); with ``λ > 0`` the same
    calibration is fitted without it as well, on the same rows and folds, and ``regularization`` sets the two
    side by side (the written parameters are the regularised fit's)."""
    validation = validation or Validation(HOLDOUT, share=holdout, flag="--holdout")
    validation.fold_count(len(dataset))  # refuses what the rows cannot serve, before any fit
    if not (math.isfinite(box_scale) and box_scale > 0):
        raise ValueError(f"--box-scale must be a positive finite number, got {box_scale}")
    settings = _Settings(spec, stop, seed, limits, params, model, box_scale, robust, validation, regularize, device)
    order = seeded_order(len(dataset), seed)
    n_holdout = round(validation.share * len(dataset)) if validation.is_holdout else 0
    train_rows, holdout_rows = order[n_holdout:], order[:n_holdout]
    fit = _fit(dataset, settings, train_rows, holdout_rows if n_holdout else train_rows)
    sessions = len(set(dataset.groups)) if dataset.groups else 0
    folds = None if validation.is_holdout else cross_validate(
        validation, len(dataset), seed, lambda train, check: _fold(dataset, settings, train, check), sessions)
    x, x0, mask, free = fit.x, fit.x0, fit.mask, list(fit.mask.free_indices)
    ident = model_identifiability(fit.train, x, with_residuals=True, free=mask.free)  # the estimated parameters
    layout = fit.train.layout
    n_kinematic = layout.n_kinematic
    before, after = ((folds.pooled("before"), folds.pooled("after")) if folds is not None else
                     (residual_metrics(fit.check.residuals(x0[None])[0]), residual_metrics(fit.check.residuals(
                         x[None])[0])))
    effect = None if regularize.is_off else _effect(dataset, settings, fit, after, train_rows, holdout_rows, sessions)
    return Calibration(
        robot=dataset.robot.calibrated(x, name=f"{dataset.robot.name} calibrated by {spec}"),
        anchor=tuple(x[n_kinematic:n_kinematic + 3].tolist()) if layout.with_anchor else (),
        result=fit.result, problem=fit.problem, mask=mask, x=x,
        layout=layout, model=model, unseen_session_rows=unseen_sessions(dataset, train_rows, holdout_rows),
        sessions=sessions, identifiability=ident,
        findings=tuple(solution_warnings(ident, x[free], x0[free], fit.full.lower[free], fit.full.upper[free])),
        train_rows=len(train_rows), holdout_rows=n_holdout, before=before, after=after, box_scale=box_scale,
        robust=robust, validation=validation, cross_validation=folds, regularize=regularize, regularization=effect,
    )


def _effect(dataset: Dataset, settings: _Settings, fit: _Fit, after: dict, train_rows: torch.Tensor,
            holdout_rows: torch.Tensor, sessions: int) -> RegularizationEffect:
    """The regularised ``fit`` (its held-out metrics ``after``) beside the same calibration without the prior: the
    final fit on ``train_rows`` scored on ``holdout_rows`` (the training rows without a hold-out), or for kfold/loo
    the same folds' pooled predictions (:mod:`bench.tasks.regularized`)."""
    plain_settings = replace(settings, regularize=Tikhonov())
    checked = holdout_rows if len(holdout_rows) else train_rows
    plain = _fit(dataset, plain_settings, train_rows, checked)
    if settings.validation.is_holdout:
        plain_after = residual_metrics(plain.check.residuals(plain.x[None])[0])
    else:
        folds = cross_validate(settings.validation, len(dataset), settings.seed,
                               lambda train, check: _fold(dataset, plain_settings, train, check), sessions)
        plain_after = folds.pooled("after")
    sides = []
    for one, metrics in ((fit, after), (plain, plain_after)):
        x_free = one.x[list(one.mask.free_indices)]
        sides.append(fit_summary(metrics, distance_from_nominal(one.x, one.x0, one.train.layout, one.mask),
                                 condition(one.problem, x_free)))
    return RegularizationEffect(settings.regularize.weight, sides[0], sides[1])
