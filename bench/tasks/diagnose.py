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

It then scores the measurement-model extensions (:mod:`kinematics.extensions`) four ways, each
held-out row predicted by the model fitted without it:

* ``k``-fold cross-validated RMSE on **random folds** (seeded): every session in training and
  validation alike, so a per-session term is fitted on rows of the very sessions it predicts;
* ``k``-fold CV RMSE on **session folds** (whole sessions held out, at most one fold per session;
  a held-out session's offset is the mean of the fitted ones): how the model does in a new session;
* the **paper's protocol**: the mean validation RMSE over ``PROTOCOL_CASES`` seeded cases of 120
  rows (96 train, 24 validate) drawn at random (``calbench table``, :func:`make_cases`), which put
  most validation rows in sessions that training rows share;
* the **leave-sessions-out protocol** (``calbench table --split sessions``): the same number of
  cases from :func:`make_cases` with ``split = "sessions"``, no session holding rows of both kinds.
  Its case size is the paper's 120 rows (at most all rows) or, where these sessions cannot make
  cases that large (one of them too big to leave the other sessions 96 training rows), the largest
  size at which they can (the case must still train on more rows than the plain model has
  parameters); the report names it (``--case-size``).

AIC and BIC of the fit on all rows (``n·ln(RSS/n) + 2k`` and ``+ k·ln n``, with ``k`` the rank of
the model's Jacobian at that fit: the parameters the data can separate) are shown beside.

Two choices, each by the one-standard-error rule (Hastie, Tibshirani & Friedman, *The Elements of
Statistical Learning*, §7.10): the candidate with the fewest parameters whose score is within one
standard error (over the folds or cases) of the best score, provided it improves on the plain
model's by at least ``MIN_GAIN`` (5 %), else the plain model; "parameters" counts the rank, as
for AIC. For a calibration on the file's rows (``calbench calibrate --model``) the score is the CV
RMSE, for the paper's experiment (``calbench table --model``) the protocol score. With at least two
sessions both choices use the **session** protocol (session folds; leave-sessions-out cases), since
a calibration is used in sessions it has not seen; the random-row scores stay in the table as
information. Without sessions (fewer than two) they use the random folds and the paper's cases.
(Where the sessions admit no leave-sessions-out case of any size the experiment's choice falls back
on the paper's cases, and the report says so.)

A candidate that beats the plain model by the ``MIN_GAIN`` rule on random folds but not on session
folds **only helps inside known sessions** (:attr:`CandidateScore.helps_only_inside_sessions`): its
random-fold gain measures interpolation inside sessions the fit has seen, not accuracy in a new one.
"""

from __future__ import annotations

import dataclasses
import math
import operator
from dataclasses import dataclass

import numpy as np
import pandas as pd
import torch
from scipy import stats

from bench.data.datasets import Dataset
from bench.experiment.case_models import case_models
from bench.experiment.protocol import SESSION_SPLIT, Case, Protocol, make_cases
from bench.reporting.tables import markdown_table
from kinematics import DHTable
from kinematics.extensions import BASE_MODEL
from kinematics.identifiability import model_identifiability
from optimizers import Problem
from optimizers.bounded import solve_bounded

ALPHA = 0.01
PROTOCOL_CASES = 10
PAPER_CASE_SIZE = 120
MIN_GAIN = 0.05
LJUNG_BOX_LAGS = 10
CANDIDATES = ("cable", "cable+tool", "cable+group", "cable+drift", "cable+scale", "cable+compliance",
              "cable+tool+group", "cable+tool+group+scale+compliance")
FTOL, MAX_ITER = 1e-10, 200
ONLY_INSIDE = "only helps inside known sessions"
"""The report's words for :attr:`CandidateScore.helps_only_inside_sessions`."""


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
    on random and on session folds (± the standard error over the folds), the mean validation RMSE on
    the paper's cases and on the leave-sessions-out cases (± over the cases), and whether it
    :data:`ONLY_INSIDE` (module docstring). Session scores are NaN without sessions. The fields after
    ``bic`` came later: a reader of an older ``diagnose.json`` finds them missing."""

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
    cv_rmse_grouped_se: float = math.nan
    session_protocol_rmse: float = math.nan
    session_protocol_rmse_se: float = math.nan
    helps_only_inside_sessions: bool = False


def gains(score: float, plain: float) -> bool:
    """Whether ``score`` improves on the plain model's ``plain`` by at least :data:`MIN_GAIN`."""
    return score <= (1 - MIN_GAIN) * plain


def only_inside_sessions(candidate: CandidateScore, plain: CandidateScore) -> bool:
    """Beats the plain model by :func:`gains` on random folds but not on session folds (False without them)."""
    if math.isnan(candidate.cv_rmse_grouped):
        return False
    return gains(candidate.cv_rmse, plain.cv_rmse) and not gains(candidate.cv_rmse_grouped, plain.cv_rmse_grouped)


@dataclass(frozen=True)
class Diagnosis:
    """The residual tests and the candidates' scores of :func:`diagnose`, and its two choices.

    ``session_folds``: how many session folds the CV had (0 without sessions); ``session_case_size``: the rows of
    a leave-sessions-out case (None where there are none)."""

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
    session_folds: int = 0
    session_case_size: int | None = None

    @property
    def by_sessions(self) -> bool:
        """Whether the choices use the session protocol: at least two sessions (module docstring)."""
        return self.session_folds >= 2

    def basis(self) -> dict[str, tuple[str, str]]:
        """Each choice's score (a :class:`CandidateScore` field) and the protocol it comes from, in words."""
        random_cv = ("cv_rmse", f"the CV RMSE on {self.folds} random folds")
        paper = ("protocol_rmse", f"the mean validation RMSE on {PROTOCOL_CASES} cases of the paper's protocol, "
                                  f"{min(PAPER_CASE_SIZE, self.rows)} rows drawn at random")
        if not self.by_sessions:
            return {"chosen": random_cv, "chosen_for_protocol": paper}
        grouped = ("cv_rmse_grouped", f"the CV RMSE on {self.session_folds} session folds, whole sessions held out")
        if self.session_case_size is None:
            return {"chosen": grouped, "chosen_for_protocol": paper}
        size = "" if self.session_case_size == PAPER_CASE_SIZE else \
            f" --case-size {self.session_case_size}"
        held = (f"the mean validation RMSE on {PROTOCOL_CASES} leave-sessions-out cases of {self.session_case_size} "
                f"rows, those of `calbench table --split sessions{size}`")
        return {"chosen": grouped, "chosen_for_protocol": ("session_protocol_rmse", held)}

    def describe(self) -> dict:
        """diagnose.json's body. ``chosen_by`` names each choice's score and protocol; ``session_protocol`` the
        leave-sessions-out cases (null without); the keys of older files keep their meaning, except that with
        sessions ``chosen`` and ``chosen_for_protocol`` are now chosen by the session protocol."""
        session_protocol = None if self.session_case_size is None else {
            "cases": PROTOCOL_CASES, "case_size": self.session_case_size, "split": SESSION_SPLIT}
        return {"rows": self.rows, "sessions": {"count": self.sessions, "source": self.session_source},
                "alpha": ALPHA, "folds": self.folds, "seed": self.seed, "chosen": self.chosen,
                "chosen_for_protocol": self.chosen_for_protocol, "protocol_cases": PROTOCOL_CASES,
                "chosen_by": {key: {"score": score, "protocol": words} for key, (score, words) in self.basis().items()},
                "session_folds": self.session_folds, "session_protocol": session_protocol,
                "helps_only_inside_sessions": [c.model for c in self.candidates if c.helps_only_inside_sessions],
                "baseline_rmse": self.candidates[0].rmse,
                "tests": [{**t.__dict__, "finds_structure": t.finds_structure} for t in self.tests],
                "candidates": [c.__dict__ for c in self.candidates]}

    def scores_table(self) -> str:
        """The candidates, best first by the experiment's score; the session columns only with sessions."""
        base = self.candidates[0]
        key = self.basis()["chosen_for_protocol"][0]
        rows = []
        for c in sorted(self.candidates, key=lambda c: getattr(c, key)):
            row = {"model": c.model, "parameters (effective)": f"{c.parameters} ({c.effective})",
                   "RMSE, all rows (mm)": f"{c.rmse:.3f}",
                   f"CV RMSE, {self.folds} random folds (mm)": f"{c.cv_rmse:.3f} ± {c.cv_rmse_se:.3f}",
                   "change (random folds)": f"{100 * (c.cv_rmse / base.cv_rmse - 1):+.1f} %"}
            if self.by_sessions:
                row[f"CV RMSE, {self.session_folds} session folds (mm)"] = \
                    f"{c.cv_rmse_grouped:.3f} ± {c.cv_rmse_grouped_se:.3f}"
                row["change (session folds)"] = f"{100 * (c.cv_rmse_grouped / base.cv_rmse_grouped - 1):+.1f} %"
            row[f"paper's protocol, {PROTOCOL_CASES} random cases (mm)"] = \
                f"{c.protocol_rmse:.3f} ± {c.protocol_rmse_se:.3f}"
            if self.session_case_size is not None:
                row[f"leave-sessions-out, {PROTOCOL_CASES} cases of {self.session_case_size} rows (mm)"] = \
                    f"{c.session_protocol_rmse:.3f} ± {c.session_protocol_rmse_se:.3f}"
            row |= {"AIC": f"{c.aic:.1f}", "BIC": f"{c.bic:.1f}"}
            if self.by_sessions:
                row["note"] = ONLY_INSIDE if c.helps_only_inside_sessions else ""
            rows.append(row)
        return markdown_table(pd.DataFrame(rows))

    def choice_text(self) -> str:
        """The two choices, the protocol each comes from, and the candidates that only help inside sessions."""
        basis = self.basis()
        text = (f"**Chosen for a calibration on these rows: `{self.chosen}`** (by {basis['chosen'][1]}; "
                f"`calbench calibrate --model {self.chosen}`). **Chosen for the paper's experiment: "
                f"`{self.chosen_for_protocol}`** (by {basis['chosen_for_protocol'][1]}; `calbench table --model "
                f"{self.chosen_for_protocol}`). Each choice is the model with the fewest parameters within one "
                f"standard error (±) of the best score, if it beats the plain model by at least "
                f"{100 * MIN_GAIN:.0f} %; else the plain model.")
        if not self.by_sessions:
            return text
        text += (" With sessions in the data both choices are by the session protocol, since a calibration is used "
                 "in sessions it has not seen; the random-row scores (random folds, the paper's random cases) are "
                 "information: they validate inside sessions that training rows share.")
        if self.session_case_size is None:
            text += (" These sessions make no leave-sessions-out case of any size, so the experiment's choice is by "
                     "the paper's random cases.")
        base = self.candidates[0]
        inside = [f"`{c.model}` (CV RMSE {100 * (c.cv_rmse / base.cv_rmse - 1):+.1f} % on random folds, "
                  f"{100 * (c.cv_rmse_grouped / base.cv_rmse_grouped - 1):+.1f} % on session folds)"
                  for c in self.candidates if c.helps_only_inside_sessions]
        if inside:
            text += (f"\n\n{ONLY_INSIDE.capitalize()}: " + ", ".join(inside) + ". A gain on random folds that "
                     "session folds do not confirm measures interpolation inside sessions the fit has seen, not "
                     "accuracy in a new session.")
            flagged = {c.model for c in self.candidates if c.helps_only_inside_sessions}
            if self.chosen_for_protocol in flagged and self.session_case_size is not None:
                validating = self.session_case_size - Protocol(case_size=self.session_case_size).n_train
                text += (f" `{self.chosen_for_protocol}`, the experiment's choice, is among them: the "
                         f"leave-sessions-out cases (each validating {validating} rows of a few sessions) and the "
                         f"session folds disagree on it.")
        else:
            text += f"\n\nNo candidate {ONLY_INSIDE}."
        return text

    def markdown(self, name: str) -> str:
        found = [t for t in self.tests if t.finds_structure]
        tests = pd.DataFrame([{"against": t.against, "test": t.test, "statistic": f"{t.statistic:.4g}",
                               "p": f"{t.p_value:.3g}", "structure": "yes" if t.finds_structure else "no",
                               "reading": t.detail} for t in self.tests])
        base = self.candidates[0]
        folds = ("random folds: every session in training and validation alike; session folds: whole sessions held "
                 "out, predicted with the mean session offset" if self.by_sessions else "random folds")
        cases = "the paper's protocol (random rows)" + (
            " and the leave-sessions-out protocol (no session in training and validation alike)"
            if self.session_case_size is not None else "")
        lines = [f"# Model adequacy: {name}", "",
                 f"The paper's cable model (24 DH deviations and the port) fitted on all {self.rows} rows inside the "
                 f"default box leaves {base.rmse:.3f} mm RMS. Sessions: {self.sessions} "
                 f"({self.session_source}). Tests of its residuals (structure at p < {ALPHA}):", "",
                 markdown_table(tests), "",
                 "Structure found: " + ("; ".join(f"{t.against} ({t.test}, p = {t.p_value:.2g})" for t in found)
                                        if found else "none") + ".", "",
                 f"Candidate models, best first by {self.basis()['chosen_for_protocol'][1]}. Each score ± its "
                 f"standard error over its folds or cases: the cross-validated RMSE ({folds}), the mean validation "
                 f"RMSE on {PROTOCOL_CASES} cases of {cases}, and AIC and BIC of the fit on all rows; changes are "
                 f"against the plain model on the same folds:", "", self.scores_table(), "",
                 self.choice_text(), "",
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


def cases_rmse(dataset: Dataset, spec: str, cases: list[Case]) -> tuple[float, float]:
    """Mean validation RMSE of ``spec`` over ``cases`` (each fitted on its training rows), and its standard error;
    NaN for no cases."""
    if not cases:
        return math.nan, math.nan
    values = [float(held_out_squares(dataset, spec, case.train, case.validation).mean().sqrt()) for case in cases]
    return float(np.mean(values)), standard_error(values)


def paper_cases(dataset: Dataset, seed: int) -> list[Case]:
    """:data:`PROTOCOL_CASES` cases of the paper's protocol (random rows; on a data set smaller than a case, each
    case draws all its rows)."""
    protocol = Protocol(cases=PROTOCOL_CASES, case_size=min(PAPER_CASE_SIZE, len(dataset)), seed=seed)
    return make_cases(len(dataset), protocol)


def session_cases(dataset: Dataset, seed: int, parameters: int) -> list[Case]:
    """:data:`PROTOCOL_CASES` leave-sessions-out cases (``calbench table --split sessions``, :func:`make_cases`) of
    the paper's size, or of the largest size these sessions allow whose training rows outnumber ``parameters``
    (module docstring); ``[]`` with fewer than two sessions or where no size serves."""
    if len(set(dataset.groups)) < 2:
        return []
    for size in range(min(PAPER_CASE_SIZE, len(dataset)), 1, -1):
        protocol = Protocol(cases=PROTOCOL_CASES, case_size=size, seed=seed, split=SESSION_SPLIT)
        try:
            protocol.check(len(dataset), parameters=parameters)
            return make_cases(len(dataset), protocol, dataset.groups)
        except ValueError:  # too large for these sessions (or, at the bottom, too small to train on)
            continue
    return []


def score(dataset: Dataset, spec: str, folds: tuple[list[torch.Tensor], list[torch.Tensor]],
          cases: tuple[list[Case], list[Case]]) -> tuple[CandidateScore, np.ndarray]:
    """``spec``'s :class:`CandidateScore` on the (random, session) ``folds`` and the (paper's, leave-sessions-out)
    ``cases``, and its residuals on all rows (fitted on all)."""
    everything = torch.arange(len(dataset))
    n = len(dataset)
    model, _ = case_models(dataset, everything, everything[:1], spec)
    x, loss = fit(model)
    k = model_identifiability(model, x).rank  # what the data can separate: a scale or a tool offset that
    rss = loss * n  # trades with the DH lengths is not a parameter more
    cv, cv_se = cross_validated_rmse(dataset, spec, folds[0])
    grouped, grouped_se = cross_validated_rmse(dataset, spec, folds[1])
    paper, paper_se = cases_rmse(dataset, spec, cases[0])
    held, held_se = cases_rmse(dataset, spec, cases[1])
    candidate = CandidateScore(spec, model.layout.size, k, math.sqrt(loss), cv, cv_se, grouped, paper, paper_se,
                               n * math.log(rss / n) + 2 * k, n * math.log(rss / n) + k * math.log(n),
                               grouped_se, held, held_se)
    return candidate, model.residuals(x[None])[0].numpy()


def choose(scores: list[CandidateScore], key: str) -> str:
    """The one-standard-error rule on the field ``key`` (its standard error ``key + "_se"``), module docstring;
    ``scores[0]`` is the plain model."""
    value = operator.attrgetter(key)
    best = min(scores, key=value)
    near = [c for c in scores if value(c) <= value(best) + getattr(best, f"{key}_se")]
    simplest = min(near, key=lambda c: (c.effective, value(c)))
    return simplest.model if gains(value(simplest), value(scores[0])) else BASE_MODEL


def check_diagnosable(dataset: Dataset) -> None:
    """Refuses a data set the diagnosis cannot compare models on: tracker readings, or a chain (MDH, Hayati, URDF)."""
    if dataset.measurement != BASE_MODEL or not isinstance(dataset.robot, DHTable):
        what = "tracker positions" if dataset.measurement != BASE_MODEL else "a kinematic chain (MDH, Hayati, URDF)"
        raise ValueError(f"'calbench diagnose' compares extensions of the cable model on a standard DH table; data "
                         f"set {dataset.name!r} has {what}")


def diagnose(dataset: Dataset, folds: int = 5, seed: int = 0, candidates: tuple[str, ...] = CANDIDATES,
             on_step=None) -> Diagnosis:
    """The diagnosis of ``dataset`` (module docstring); ``on_step(model)`` after each candidate."""
    if folds < 2:
        raise ValueError(f"--folds must be at least 2, got {folds}")
    check_diagnosable(dataset)
    candidates = (BASE_MODEL, *[c for c in candidates if c != BASE_MODEL])
    everything = torch.arange(len(dataset))
    plain_parameters = case_models(dataset, everything, everything[:1], BASE_MODEL)[0].layout.size
    both_folds = (fold_rows(dataset, folds, seed, grouped=False), fold_rows(dataset, folds, seed, grouped=True))
    both_cases = (paper_cases(dataset, seed), session_cases(dataset, seed, plain_parameters))
    scores, residuals = [], np.zeros(0)
    for spec in candidates:
        candidate, r = score(dataset, spec, both_folds, both_cases)
        scores.append(candidate)
        if spec == BASE_MODEL:
            residuals = r
        if on_step is not None:
            on_step(spec)
    scores = [dataclasses.replace(c, helps_only_inside_sessions=only_inside_sessions(c, scores[0])) for c in scores]
    found = Diagnosis(len(dataset), len(set(dataset.groups)) if dataset.groups else 0, dataset.group_source,
                      residuals, dataset.groups, tuple(structure_tests(dataset, residuals)), tuple(scores),
                      BASE_MODEL, BASE_MODEL, folds, seed, len(both_folds[1]),
                      len(both_cases[1][0].train) + len(both_cases[1][0].validation) if both_cases[1] else None)
    basis = found.basis()
    return dataclasses.replace(found, chosen=choose(scores, basis["chosen"][0]),
                               chosen_for_protocol=choose(scores, basis["chosen_for_protocol"][0]))
