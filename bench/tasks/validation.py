"""How ``calbench calibrate`` says what its calibration is worth (``--validation``): a seeded hold-out, k-fold or
leave-one-out cross-validation.

A hold-out of 20 % of 25 poses is five poses: its RMSE says little, and those five poses are lost to the fit.
``kfold:K`` splits the rows into K seeded folds of random rows (the ``--seed``; fold sizes differ by one at most),
fits the method K times, each time on the other K − 1 folds, and pools the predictions of the held-out rows of all
folds: every row is predicted once, by a fit that did not see it. ``loo`` is K equal to the rows (leave one out).

Cross-validation estimates the error of the *procedure* (this method, these settings, this many rows), not of one
fitted table: the calibrated parameters ``calibrate`` writes are the fit on **all** rows, the standard practice
(the deliverable uses every measurement; it is at least as well determined as any fold's fit). The nominal model
is scored on the same folds, each with the start (the pre-fitted anchor or tracker frame) of its training rows, as
a hold-out's nominal is.

Folds are of random rows, not of sessions: a held-out row mostly shares a session with training rows, and the
output counts those that do not (accuracy inside known sessions; ``calbench run`` has the leave-sessions-out
protocol).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import torch

from bench.experiment.cells import residual_metrics

HOLDOUT, KFOLD, LOO = "holdout", "kfold", "loo"
DEFAULT_VALIDATION = "holdout:0.2"
LOO_MAX_ROWS = 200
"""Leave-one-out refits once per row: above this many rows ``kfold:K`` says nearly as much at a fraction of the
cost, and ``loo`` is refused."""

SYNTAX = "holdout:F (0 <= F < 1), kfold:K (K >= 2) or loo"


@dataclass(frozen=True)
class Validation:
    """One protocol: ``holdout`` with the ``share`` of rows held out, ``kfold`` with ``folds`` folds, or ``loo``.
    ``flag`` is the option the errors name (``--validation``, or ``--holdout``, its older spelling)."""

    protocol: str = HOLDOUT
    share: float = 0.2
    folds: int = 0
    flag: str = "--validation"

    @property
    def is_holdout(self) -> bool:
        return self.protocol == HOLDOUT

    def spelled(self) -> str:
        """The protocol as ``--validation`` spells it."""
        if self.protocol == HOLDOUT:
            return f"holdout:{self.share:g}"
        return LOO if self.protocol == LOO else f"kfold:{self.folds}"

    def fold_count(self, rows: int) -> int:
        """How many folds ``rows`` data rows make (0 for a hold-out); refuses a count the rows cannot serve."""
        if self.protocol == HOLDOUT:
            if not math.isfinite(self.share) or not 0.0 <= self.share < 1.0:
                raise ValueError(f"{self.flag} must be in [0, 1), got {self.share}" if self.flag == "--holdout"
                                 else f"--validation holdout:F needs 0 <= F < 1, got {self.share}")
            return 0
        if self.protocol == LOO:
            if rows > LOO_MAX_ROWS:
                raise ValueError(f"--validation loo refits once per row: {rows} rows are more than {LOO_MAX_ROWS}; "
                                 f"use --validation kfold:10")
            return rows
        if self.folds > rows:
            raise ValueError(f"--validation kfold:{self.folds} needs at least {self.folds} rows; the data set has "
                             f"{rows} (use kfold:{min(rows, 10)} or loo)")
        return self.folds

    def fold_rows(self, rows: int, seed: int) -> list[torch.Tensor]:
        """The held-out rows of each fold: the seeded permutation of the hold-out draw (:func:`seeded_order`), cut in
        :meth:`fold_count` near-equal parts (so a ``kfold:5`` fold 0 is about the rows ``holdout:0.2`` holds out)."""
        return list(torch.tensor_split(seeded_order(rows, seed), self.fold_count(rows)))


def seeded_order(rows: int, seed: int) -> torch.Tensor:
    """``(rows,)`` the rows in the seeded random order a hold-out takes its first rows from and k-fold cuts."""
    return torch.randperm(rows, generator=torch.Generator().manual_seed(seed))


def parse_validation(text: str) -> Validation:
    """``--validation``'s value: ``holdout:F``, ``kfold:K`` or ``loo``; a one-line error naming the option
    otherwise."""
    name, _, value = text.strip().lower().partition(":")
    if name == LOO and not value:
        return Validation(LOO)
    if name == HOLDOUT and value:
        try:
            share = float(value)
        except ValueError:
            share = math.nan
        if not (math.isfinite(share) and 0.0 <= share < 1.0):
            raise ValueError(f"--validation holdout:F needs 0 <= F < 1, got {text!r}")
        return Validation(HOLDOUT, share=share)
    if name == KFOLD and value:
        folds = int(value) if value.isdigit() else 0
        if folds < 2:
            raise ValueError(f"--validation kfold:K needs a whole K of at least 2 folds, got {text!r}")
        return Validation(KFOLD, folds=folds)
    raise ValueError(f"--validation must be {SYNTAX}, got {text!r}")


@dataclass(frozen=True)
class Fold:
    """One fold's held-out predictions: the residuals ``(m,)`` of its held-out rows under the nominal model
    (``before``) and under the fit on the other folds (``after``), and how many of those rows lie in sessions
    without training rows."""

    rows: int
    before: torch.Tensor
    after: torch.Tensor
    unseen_session_rows: int = 0


@dataclass(frozen=True)
class CrossValidation:
    """The folds of a ``kfold``/``loo`` validation and the pooled metrics of their held-out predictions."""

    validation: Validation
    folds: tuple[Fold, ...]
    seed: int
    sessions: int = 0

    @property
    def rows(self) -> int:
        return sum(fold.rows for fold in self.folds)

    @property
    def unseen_session_rows(self) -> int:
        return sum(fold.unseen_session_rows for fold in self.folds)

    def pooled(self, which: str) -> dict:
        """:func:`residual_metrics` of every fold's held-out residuals together (``which``: before or after)."""
        return residual_metrics(torch.cat([getattr(fold, which) for fold in self.folds]))

    def fold_rmse(self, which: str = "after") -> list[float]:
        return [float(getattr(fold, which).square().mean().sqrt()) for fold in self.folds]

    def standard_error(self, which: str = "after") -> float:
        """The standard error of the mean fold RMSE: their sample standard deviation over ``sqrt(K)``."""
        values = torch.tensor(self.fold_rmse(which), dtype=torch.float64)
        return float(values.std(correction=1) / math.sqrt(len(values))) if len(values) > 1 else math.nan

    def words(self) -> str:
        """The protocol in words (calibration.json's ``holdout_protocol`` and the command's output line)."""
        count = len(self.folds)
        name = "leave-one-out" if self.validation.protocol == LOO else f"{count}-fold"
        words = (f"{name} cross-validation over {self.rows} rows (seed {self.seed}; folds of random rows): each "
                 f"row predicted by the fit on the other folds; the written parameters are the fit on all rows")
        if self.sessions < 2:
            return words
        unseen = self.unseen_session_rows
        return (f"{words}; {self.rows - unseen} held-out rows in sessions with training rows (accuracy inside "
                f"known sessions) and {unseen} in sessions their fold's fit has not seen")

    def describe(self) -> dict:
        """calibration.json's ``validation`` block: per-fold RMSE, pooled RMSE and MAX, the RMSE's standard error
        over folds, for the fits and for the nominal model on the same folds (mm)."""
        after, before = self.pooled("after"), self.pooled("before")
        return {"protocol": self.validation.protocol, "spec": self.validation.spelled(), "folds": len(self.folds),
                "seed": self.seed, "assignment": "random rows", "fold_rows": [fold.rows for fold in self.folds],
                "fold_rmse": self.fold_rmse("after"), "rmse": after["rmse"], "max": after["max"],
                "rmse_standard_error": self.standard_error("after"),
                "nominal": {"fold_rmse": self.fold_rmse("before"), "rmse": before["rmse"], "max": before["max"],
                            "rmse_standard_error": self.standard_error("before")},
                "unseen_session_rows": self.unseen_session_rows,
                "final_fit": "all rows"}


def cross_validate(validation: Validation, rows: int, seed: int,
                   fit: Callable[[torch.Tensor, torch.Tensor], Fold], sessions: int = 0) -> CrossValidation:
    """Runs ``fit(train_rows, held_out_rows)`` once per fold of ``validation`` (``kfold`` or ``loo``) over ``rows``
    data rows and collects the folds."""
    held_out = validation.fold_rows(rows, seed)
    folds = []
    for k, check in enumerate(held_out):
        train = torch.cat([part for j, part in enumerate(held_out) if j != k])
        folds.append(fit(train, check))
    return CrossValidation(validation, tuple(folds), seed, sessions)
