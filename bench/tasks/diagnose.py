"""Model adequacy: what the residuals of the fitted cable model hold, and which extension removes it.

``calbench diagnose`` fits the paper's model (24 DH deviations + port, paper eq. 1) on every row
inside the default box with the reference solver (:func:`optimizers.bounded.solve_bounded`, the
bounded LM to tight convergence) and tests its residuals for structure:

* **sample order**: the lag-1 autocorrelation, the Ljung–Box ``Q`` over lags 1–10 (``χ²₁₀``) and
  the Wald–Wolfowitz runs test of the residuals' signs about their median (normal approximation);
* **joint angles and length**: Spearman's rank correlation of the residual with each ``q_i`` and
  with ``L`` (``scipy.stats.spearmanr``);
* **sessions** (``Dataset.groups``: a ``session``/``group`` column, or the runs of consecutive
  rows that share their wrist joints): Kruskal–Wallis ``H`` and one-way ANOVA ``F``
  (``scipy.stats``), and ``η²``, the share of the residual variance the session means explain.

A test *finds structure* at ``p < ALPHA`` (0.01; about 0.002 after Bonferroni over the ~10 tests,
which the reported p-values clear by far where they matter).

It then ranks the measurement-model extensions (:mod:`kinematics.extensions`) by ``k``-fold
cross-validated RMSE (each fold's rows predicted by the model fitted on the others): on random
folds (seeded), the case of the paper's protocol, whose random draws put most sessions in
training and validation alike; and on grouped folds (whole sessions held out, whose offsets are
then the mean: how the model transfers to a new session). AIC and BIC of the fit on all rows
(``n·ln(RSS/n) + 2k`` and ``+ k·ln n``, with ``k`` the rank of the model's Jacobian at that fit:
the parameters the data can separate) are shown beside. Because a model with many parameters
that pays on all rows may not on the paper's small cases, each candidate is also scored on the
paper's protocol itself: the mean validation RMSE over ``PROTOCOL_CASES`` seeded cases of 120
rows (96 train, 24 validate), each fitted by the same solver.

Two choices, each by the one-standard-error rule (Hastie, Tibshirani & Friedman, *The Elements of
Statistical Learning*, §7.10): the candidate with the fewest parameters whose score is within one
standard error (over the folds or cases) of the best score, provided it improves on the plain
model's by at least ``MIN_GAIN`` (5 %), else the plain model; "parameters" counts the rank, as
for AIC. For a calibration on the file's rows
(``calbench calibrate --model``) the score is the random-fold CV RMSE, for the paper's experiment
(``calbench table --model``) the protocol score.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pandas as pd
import torch
from scipy import stats

from bench.data.datasets import Dataset
from bench.experiment.case_models import case_models
from bench.experiment.protocol import Protocol, make_cases
from bench.reporting.tables import markdown_table
from kinematics import DHTable
from kinematics.extensions import BASE_MODEL
from kinematics.identifiability import model_identifiability
from optimizers import Problem
from optimizers.bounded import solve_bounded

ALPHA = 0.01
PROTOCOL_CASES = 10
MIN_GAIN = 0.05
LJUNG_BOX_LAGS = 10
CANDIDATES = ("cable", "cable+tool", "cable+group", "cable+drift", "cable+scale", "cable+compliance",
              "cable+tool+group", "cable+tool+group+scale+compliance")
FTOL, MAX_ITER = 1e-10, 200


@dataclass(frozen=True)
class StructureTest:
    """One test of the residuals: what it looks at, its statistic and p-value, and a reading."""

    against: str
    test: str
    statistic: float
    p_value: float
    detail: str

    @property
    def finds_structure(self) -> bool:
        return self.p_value < ALPHA


@dataclass(frozen=True)
class CandidateScore:
    """One model: parameters (all, and ``effective``: the rank of its Jacobian at the fit on all rows,
    which AIC, BIC and the one-standard-error rule count), RMSE on all rows (fitted on all), CV RMSE
    on random and on grouped folds, the paper's protocol score."""

    model: str
    parameters: int
    effective: int
    rmse: float
    cv_rmse: float
    cv_rmse_se: float
    cv_rmse_grouped: float
    protocol_rmse: float
    protocol_rmse_se: float
    aic: float
    bic: float


@dataclass(frozen=True)
class Diagnosis:
    rows: int
    sessions: int
    session_source: str
    residuals: np.ndarray  # (N,) of the plain model fitted on all rows
    session_labels: tuple[str, ...]
    tests: tuple[StructureTest, ...]
    candidates: tuple[CandidateScore, ...]
    chosen: str
    chosen_for_protocol: str
    folds: int
    seed: int

    def describe(self) -> dict:
        return {"rows": self.rows, "sessions": {"count": self.sessions, "source": self.session_source},
                "alpha": ALPHA, "folds": self.folds, "seed": self.seed, "chosen": self.chosen,
                "chosen_for_protocol": self.chosen_for_protocol, "protocol_cases": PROTOCOL_CASES,
                "baseline_rmse": self.candidates[0].rmse,
                "tests": [{**t.__dict__, "finds_structure": t.finds_structure} for t in self.tests],
                "candidates": [c.__dict__ for c in self.candidates]}

    def markdown(self, name: str) -> str:
        found = [t for t in self.tests if t.finds_structure]
        tests = pd.DataFrame([{"against": t.against, "test": t.test, "statistic": f"{t.statistic:.4g}",
                               "p": f"{t.p_value:.3g}", "structure": "yes" if t.finds_structure else "no",
                               "reading": t.detail} for t in self.tests])
        ranked = sorted(self.candidates, key=lambda c: c.protocol_rmse)
        base = self.candidates[0]
        scores = pd.DataFrame([{"model": c.model, "parameters (effective)": f"{c.parameters} ({c.effective})",
                                "RMSE, all rows (mm)": f"{c.rmse:.3f}",
                                f"CV RMSE, {self.folds} random folds (mm)": f"{c.cv_rmse:.3f} ± {c.cv_rmse_se:.3f}",
                                "change": f"{100 * (c.cv_rmse / base.cv_rmse - 1):+.1f} %",
                                f"CV RMSE, {self.folds} session folds (mm)": f"{c.cv_rmse_grouped:.3f}",
                                f"paper's protocol, {PROTOCOL_CASES} cases (mm)":
                                    f"{c.protocol_rmse:.3f} ± {c.protocol_rmse_se:.3f}",
                                "AIC": f"{c.aic:.1f}", "BIC": f"{c.bic:.1f}"} for c in ranked])

        lines = [f"# Model adequacy: {name}", "",
                 f"The paper's cable model (24 DH deviations and the port) fitted on all {self.rows} rows inside the "
                 f"default box leaves {base.rmse:.3f} mm RMS. Sessions: {self.sessions} "
                 f"({self.session_source}). Tests of its residuals (structure at p < {ALPHA}):", "",
                 markdown_table(tests), "",
                 "Structure found: " + ("; ".join(f"{t.against} ({t.test}, p = {t.p_value:.2g})" for t in found)
                                        if found else "none") + ".", "",
                 "Candidate models, best first on the paper's protocol (the mean validation RMSE ± its standard "
                 "error over its cases), with the cross-validated RMSE (random folds: every session in training "
                 "and validation alike; session folds: whole sessions held out, predicted with the mean session "
                 "offset) and AIC and BIC of the fit on all rows:", "", markdown_table(scores), "",
                 f"**Chosen for a calibration on these rows: `{self.chosen}`** (by the random-fold CV RMSE; "
                 f"`calbench calibrate --model {self.chosen}`). **Chosen for the paper's experiment: "
                 f"`{self.chosen_for_protocol}`** (by the mean validation RMSE on {PROTOCOL_CASES} cases of the "
                 f"paper's protocol; `calbench table --model {self.chosen_for_protocol}`). Each choice is the model "
                 f"with the fewest parameters within one standard error (±) of the best score, if it beats the plain "
                 f"model by at least {100 * MIN_GAIN:.0f} %; else the plain model.", "",
                 "![residuals against sample order](diagnose-order.png)", "",
                 "![residuals against each joint and the length](diagnose-joints.png)", ""]
        return "\n".join(lines)


def fit(model) -> tuple[torch.Tensor, float]:
    """The bounded LM to tight convergence from the model's start (nominal, fitted port, zero extensions)."""
    x0 = model.start()
    return solve_bounded(Problem.from_model(model, x0), x0, ftol=FTOL, max_iter=MAX_ITER)


def ljung_box(r: np.ndarray, lags: int = LJUNG_BOX_LAGS) -> tuple[float, float, float]:
    """``(Q, p, ρ₁)`` of the Ljung–Box test on ``r: (N,)``."""
    x = r - r.mean()
    denominator = float(x @ x)
    n = len(x)
    rho = np.array([float(x[k:] @ x[:-k]) / denominator for k in range(1, lags + 1)])
    q = n * (n + 2) * float(np.sum(rho**2 / (n - np.arange(1, lags + 1))))
    return q, float(stats.chi2.sf(q, lags)), float(rho[0])


def runs_test(r: np.ndarray) -> tuple[float, float, int]:
    """``(z, p, runs)`` of the Wald–Wolfowitz runs test on the signs of ``r`` about its median
    (values equal to the median are dropped, the usual practice for ties)."""
    median = np.median(r)
    signs = r[r != median] > median
    n1, n2 = int(signs.sum()), int((~signs).sum())
    runs = 1 + int((signs[1:] != signs[:-1]).sum())
    n = n1 + n2
    mean = 2 * n1 * n2 / n + 1
    var = 2 * n1 * n2 * (2 * n1 * n2 - n) / (n**2 * (n - 1))
    z = (runs - mean) / math.sqrt(var) if var > 0 else 0.0
    return z, float(2 * stats.norm.sf(abs(z))), runs


def structure_tests(dataset: Dataset, r: np.ndarray) -> list[StructureTest]:
    """The tests of the module docstring on residuals ``r: (N,)`` in file order."""
    ljung = ljung_box(r)
    out = [StructureTest("sample order", f"Ljung–Box Q({LJUNG_BOX_LAGS})", ljung[0], ljung[1],
                         f"lag-1 autocorrelation {ljung[2]:+.3f}")]
    z, p, runs = runs_test(r)
    out.append(StructureTest("sample order", "runs test z", z, p, f"{runs} runs of signs"))
    angles = np.degrees(dataset.q.numpy())
    for j in range(angles.shape[1]):
        rho, p = stats.spearmanr(angles[:, j], r)
        out.append(StructureTest(f"q{j + 1}", "Spearman ρ", float(rho), float(p), ""))
    assert dataset.lengths is not None  # diagnose() refuses tracker data
    rho, p = stats.spearmanr(dataset.lengths.numpy(), r)
    out.append(StructureTest("L", "Spearman ρ", float(rho), float(p), ""))
    if dataset.groups:
        frame = pd.DataFrame({"r": r, "session": dataset.groups})
        groups = [g["r"].to_numpy() for _, g in frame.groupby("session", sort=False) if len(g) > 1]
        if len(groups) > 1:
            h, p = stats.kruskal(*groups)
            means = frame.groupby("session")["r"].transform("mean").to_numpy()
            eta = float(np.square(means - r.mean()).sum() / np.square(r - r.mean()).sum())
            out.append(StructureTest("session", "Kruskal–Wallis H", float(h), float(p),
                                     f"session means explain {100 * eta:.0f} % of the variance (η²)"))
            f, p = stats.f_oneway(*groups)
            out.append(StructureTest("session", "one-way ANOVA F", float(f), float(p), ""))
    return out


def fold_rows(dataset: Dataset, folds: int, seed: int, grouped: bool) -> list[torch.Tensor]:
    """The held-out rows of each fold: a seeded permutation cut in ``folds`` parts, or (``grouped``)
    the sessions shuffled and dealt round-robin (one session's rows stay together) into at most as
    many folds as there are sessions; ``[]`` when there are fewer than two sessions."""
    generator = torch.Generator().manual_seed(seed)
    n = len(dataset)
    if not grouped:
        order = torch.randperm(n, generator=generator)
        return [part.sort().values for part in order.chunk(folds)]
    sessions = list(dict.fromkeys(dataset.groups))  # () without sessions
    if len(sessions) < 2:
        return []
    folds = min(folds, len(sessions))
    shuffled = [sessions[i] for i in torch.randperm(len(sessions), generator=generator).tolist()]
    fold_of = {s: k % folds for k, s in enumerate(shuffled)}
    labels = np.array([fold_of[g] for g in dataset.groups])
    return [torch.from_numpy(np.nonzero(labels == k)[0]) for k in range(folds)]


def cross_validated_rmse(dataset: Dataset, spec: str, held_out: list[torch.Tensor]) -> tuple[float, float]:
    """RMSE over all rows of the predictions of models fitted without their fold, and the standard
    error of the folds' RMSEs (NaN for no folds)."""
    if not held_out:
        return math.nan, math.nan
    everything = torch.arange(len(dataset))
    squared, per_fold = 0.0, []
    for test in held_out:
        keep = torch.ones(len(dataset), dtype=torch.bool)
        keep[test] = False
        fold = held_out_squares(dataset, spec, everything[keep], test)
        squared += float(fold.sum())
        per_fold.append(math.sqrt(float(fold.mean())))
    return math.sqrt(squared / len(dataset)), standard_error(per_fold)


def held_out_squares(dataset: Dataset, spec: str, train_rows: torch.Tensor, test_rows: torch.Tensor) -> torch.Tensor:
    """``(k,)`` squared residuals of ``test_rows`` predicted by ``spec`` fitted on ``train_rows``."""
    train, check = case_models(dataset, train_rows, test_rows, spec)
    x, _ = fit(train)
    return check.residuals(x[None])[0].square()


def standard_error(values: list[float]) -> float:
    return float(np.std(values, ddof=1) / math.sqrt(len(values))) if len(values) > 1 else 0.0


def protocol_rmse(dataset: Dataset, spec: str, seed: int) -> tuple[float, float]:
    """Mean validation RMSE over :data:`PROTOCOL_CASES` cases of the paper's protocol, and its standard
    error (on a data set smaller than a case, each case draws all its rows)."""

    size = min(120, len(dataset))
    protocol = Protocol(cases=PROTOCOL_CASES, case_size=size, seed=seed)
    values = []
    for case in make_cases(len(dataset), protocol):
        values.append(float(held_out_squares(dataset, spec, case.train, case.validation).mean().sqrt()))
    return float(np.mean(values)), standard_error(values)


def diagnose(dataset: Dataset, folds: int = 5, seed: int = 0, candidates: tuple[str, ...] = CANDIDATES,
             on_step=None) -> Diagnosis:
    """The diagnosis of ``dataset`` (module docstring); ``on_step(model)`` after each candidate."""
    if folds < 2:
        raise ValueError(f"--folds must be at least 2, got {folds}")
    if dataset.measurement != BASE_MODEL or not isinstance(dataset.robot, DHTable):
        what = "tracker positions" if dataset.measurement != BASE_MODEL else "a kinematic chain (MDH, Hayati, URDF)"
        raise ValueError(f"'calbench diagnose' compares extensions of the cable model on a standard DH table; data "
                         f"set {dataset.name!r} has {what}")
    candidates = (BASE_MODEL, *[c for c in candidates if c != BASE_MODEL])
    everything = torch.arange(len(dataset))
    random_folds = fold_rows(dataset, folds, seed, grouped=False)
    session_folds = fold_rows(dataset, folds, seed, grouped=True)
    scores, residuals = [], np.zeros(0)
    n = len(dataset)
    for spec in candidates:
        model, _ = case_models(dataset, everything, everything[:1], spec)
        x, loss = fit(model)
        if spec == BASE_MODEL:
            residuals = model.residuals(x[None])[0].numpy()
        k = model_identifiability(model, x).rank  # what the data can separate: a scale or a tool offset that
        rss = loss * n  # trades with the DH lengths is not a parameter more
        cv, cv_se = cross_validated_rmse(dataset, spec, random_folds)
        on_protocol, on_protocol_se = protocol_rmse(dataset, spec, seed)
        scores.append(CandidateScore(spec, model.layout.size, k, math.sqrt(loss), cv, cv_se,
                                     cross_validated_rmse(dataset, spec, session_folds)[0], on_protocol,
                                     on_protocol_se, n * math.log(rss / n) + 2 * k,
                                     n * math.log(rss / n) + k * math.log(n)))
        if on_step is not None:
            on_step(spec)

    def choose(score, error) -> str:
        best = min(scores, key=score)
        near = [c for c in scores if score(c) <= score(best) + error(best)]
        simplest = min(near, key=lambda c: (c.effective, score(c)))
        return simplest.model if score(simplest) <= (1 - MIN_GAIN) * score(scores[0]) else BASE_MODEL

    return Diagnosis(n, len(set(dataset.groups)) if dataset.groups else 0, dataset.group_source, residuals,
                     dataset.groups, tuple(structure_tests(dataset, residuals)), tuple(scores),
                     choose(lambda c: c.cv_rmse, lambda c: c.cv_rmse_se),
                     choose(lambda c: c.protocol_rmse, lambda c: c.protocol_rmse_se), folds, seed)
