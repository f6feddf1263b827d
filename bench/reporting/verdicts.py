"""Verdicts at a practical margin: which method is better, worse, equivalent or undecided, with the seeds counted.

A p-value answers whether two methods differ at all; with ten cases and differences of a micrometre it can say
"significant" about a difference no arm would notice, or "not significant" about one that matters. The verdicts
here answer the calibration question instead: is the difference larger than a margin ``δ`` that matters, and is
that decided by the data? Everything is a pure function of a run's records (all repeats of the primary stop rule)
and its reference optimum, with a fixed bootstrap seed, so the same folder gives the same report.

- **The case's value is the median over its repeats** (:func:`case_medians`): a stochastic method run under
  ``--repeats R`` has R records per case, a deterministic one has one. The seeds' own spread is reported beside it
  (:func:`seed_spread`: the standard deviation over a case's repeats, its median and largest over the cases).
- **The margin** ``δ`` (:func:`practical_margin`): ``--margin`` when given, else the larger of
  :data:`MIN_MARGIN_MM` and :data:`NOISE_SHARE` of the data's noise floor (:func:`noise_floor`): the simulated
  noise of a synthetic data set, else the median over the cases of the reference optimum's training RMSE (what the
  model cannot explain on the training rows, noise and model error together; for RobotCali-new about 1.8 mm, so
  ``δ`` ≈ 0.09 mm). 10 µm is the repeatability of the arms calibrated here: a difference below it is not a
  difference in the arm. The literature has no standard margin for this; this one is chosen before looking at any
  comparison and stated in every report.
- **A pair** (:func:`pairwise_verdicts`): the per-case differences ``d = A − B`` of the case values (validation
  RMSE, mm; negative when A is the more accurate), their mean with a percentile bootstrap 95 % interval over the
  cases (scipy.stats.bootstrap), and the decision of that interval against ``[−δ, δ]`` (the interval-and-region
  rule of Kruschke's ROPE, a TOST at 2.5 % per side): entirely below ``−δ`` better, entirely above ``δ`` worse,
  entirely inside equivalent, anything else undecided.
- **How many cases would decide it** (:func:`cases_needed`): for an undecided pair, the normal-approximation sample
  size at which the observed mean difference and its standard deviation would put the 95 % interval beyond the
  margin (80 % power) or, when the difference is smaller than the margin, inside it.
- **Average ranks with intervals** (:func:`rank_intervals`): ranks within a case (1 = lowest RMSE, ties shared),
  averaged over the cases where every method succeeded; the interval is a bootstrap over cases and repeats (a
  resample draws cases with replacement and, for each drawn case, one of each method's repeats at random).
- **The top group** (:func:`top_group`): the method with the lowest mean case value and every method that is not
  decided worse than it.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from bench.reporting.tables import BEFORE, markdown_table, method_order, number, successful

MIN_MARGIN_MM = 0.010
"""The smallest margin: 10 µm, the order of the repeatability of the industrial arms calibrated here."""

NOISE_SHARE = 0.05
"""The margin's share of the data's noise floor (:func:`noise_floor`)."""

CONFIDENCE = 0.95
POWER = 0.80
BOOTSTRAP_RESAMPLES = 9999
BOOTSTRAP_SEED = 0
"""The bootstrap's generator seed: fixed, so that a report is a function of its records."""

BETTER, WORSE, EQUIVALENT, UNDECIDED = "better", "worse", "equivalent", "undecided"


@dataclass(frozen=True)
class Margin:
    """The practical margin ``mm`` and where it comes from: ``noise_floor_mm`` and its ``source``, or ``given``."""

    mm: float
    noise_floor_mm: float
    source: str
    given: bool = False

    def reason(self) -> str:
        """One sentence for report.md: the margin and why."""
        if self.given:
            return f"δ = {self.mm * 1000:.1f} µm, as given (`--margin`)."
        floor = f"{self.noise_floor_mm:.3f} mm" if math.isfinite(self.noise_floor_mm) else "unknown"
        return (f"δ = {self.mm * 1000:.1f} µm: the larger of {MIN_MARGIN_MM * 1000:g} µm (the order of the arm's "
                f"repeatability) and {NOISE_SHARE:.0%} of the data's noise floor, {floor} ({self.source}). A "
                f"difference smaller than δ is not one an engineer would choose a method by.")


def noise_floor(env: dict, optimum: pd.DataFrame, records: pd.DataFrame) -> tuple[float, str]:
    """The data's noise floor in mm and its source: the simulated noise (``env["data"]["noise_mm"]``), else the
    median over the cases of the reference optimum's training RMSE (``optimum.csv``), else the median over the cases
    of the lowest training RMSE any method reached; ``(nan, "unknown")`` when none is known."""
    noise = (env.get("data") or {}).get("noise_mm")
    if noise is not None and math.isfinite(float(noise)) and float(noise) > 0:
        return float(noise), "the simulated measurement noise"
    if "train_rmse" in optimum.columns and optimum["train_rmse"].notna().any():
        return float(optimum["train_rmse"].median()), "the median training RMSE of the reference optimum"
    fitted = successful(records)
    fitted = fitted[fitted["method"] != BEFORE]
    if len(fitted) and fitted["train_rmse"].notna().any():
        return float(fitted.groupby("case")["train_rmse"].min().median()), "the median best training RMSE"
    return math.nan, "unknown"


def practical_margin(env: dict, optimum: pd.DataFrame, records: pd.DataFrame, given: float | None = None) -> Margin:
    """The margin of the module docstring; ``given`` (mm, > 0) overrides it."""
    floor, source = noise_floor(env, optimum, records)
    if given is not None:
        if not given > 0:
            raise ValueError(f"--margin must be a positive length in mm, got {given}")
        return Margin(float(given), floor, source, given=True)
    scaled = NOISE_SHARE * floor if math.isfinite(floor) else 0.0
    return Margin(max(MIN_MARGIN_MM, scaled), floor, source)


def calibrated(records: pd.DataFrame) -> list[str]:
    """The methods of ``records`` in report order, the uncalibrated baseline left out."""
    return [m for m in method_order(records) if m != BEFORE]


def case_medians(records: pd.DataFrame, metric: str = "rmse") -> pd.DataFrame:
    """``(cases, methods)``: each method's median of ``metric`` over its successful repeats of a case; NaN where
    none succeeded. ``records``: every repeat of one stop rule."""
    table = successful(records).groupby(["case", "method"])[metric].median().unstack()
    return table.reindex(index=sorted(records["case"].unique()), columns=calibrated(records))


def seed_spread(records: pd.DataFrame, metric: str = "rmse") -> pd.DataFrame:
    """Per method: ``repeats`` (the most successful repeats of a case), ``sd_median`` and ``sd_max`` (the standard
    deviation, ddof 1, of ``metric`` over a case's repeats: median and largest over the cases; NaN with one repeat)
    and ``case_range`` (the largest minus the smallest case median: the spread between cases)."""
    ok = successful(records)
    grouped = ok.groupby(["method", "case"])[metric]
    sd = grouped.std(ddof=1).groupby("method")
    counts = grouped.size().groupby("method").max()
    medians = grouped.median().groupby("method")
    frame = pd.DataFrame({"repeats": counts, "sd_median": sd.median(), "sd_max": sd.max(),
                          "case_range": medians.max() - medians.min()})
    return frame.reindex([m for m in calibrated(records) if m in frame.index])


@dataclass(frozen=True)
class PairVerdict:
    """``method`` against ``other`` on ``cases`` paired cases: the mean of ``method − other`` (mm; negative when
    ``method`` is the more accurate), its bootstrap interval ``[low_mm, high_mm]``, the standard deviation of the
    differences, the verdict at ``margin_mm``, and, when undecided, the cases that would decide it."""

    method: str
    other: str
    cases: int
    mean_difference_mm: float
    low_mm: float
    high_mm: float
    sd_mm: float
    margin_mm: float
    verdict: str
    cases_needed: float = math.nan


def decide(low: float, high: float, margin: float) -> str:
    """The verdict of an interval ``[low, high]`` of ``A − B`` against the region ``[−margin, margin]``."""
    if high < -margin:
        return BETTER
    if low > margin:
        return WORSE
    if -margin < low and high < margin:
        return EQUIVALENT
    return UNDECIDED


def cases_needed(mean: float, sd: float, margin: float, confidence: float = CONFIDENCE,
                 power: float = POWER) -> float:
    """Paired cases at which a mean difference ``mean`` with standard deviation ``sd`` would be decided with
    probability ``power`` (normal approximation): beyond the margin when ``|mean| > margin``, inside it (two
    one-sided tests) when ``|mean| < margin``; ``inf`` when ``|mean| = margin``, 1 when ``sd = 0``."""
    # deferred: scipy.stats (0.5 s) only when a verdict is computed; the tables load without it (test_report)
    from scipy.stats import norm

    gap = abs(abs(mean) - margin)
    if gap == 0.0:
        return math.inf
    if sd == 0.0:
        return 1.0
    tail = norm.ppf(1 - (1 - confidence) / 2)
    beta = norm.ppf(power) if abs(mean) > margin else norm.ppf(1 - (1 - power) / 2)
    return float(math.ceil(((tail + beta) * sd / gap) ** 2))


def mean_interval(differences: np.ndarray, seed: int = BOOTSTRAP_SEED) -> tuple[float, float]:
    """The percentile bootstrap interval (:data:`CONFIDENCE`) of the mean of ``differences: (n,)`` over its
    entries (scipy.stats.bootstrap); a degenerate sample (one value, or all equal) is its own interval."""
    # deferred: scipy.stats (0.5 s) only when a verdict is computed; the tables load without it (test_report)
    from scipy.stats import bootstrap

    if differences.size < 2 or np.ptp(differences) == 0.0:
        value = float(differences.mean()) if differences.size else math.nan
        return value, value
    result = bootstrap((differences,), np.mean, confidence_level=CONFIDENCE, n_resamples=BOOTSTRAP_RESAMPLES,
                       method="percentile", rng=np.random.default_rng(seed))
    return float(result.confidence_interval.low), float(result.confidence_interval.high)


def pairwise_verdicts(medians: pd.DataFrame, margin: float) -> pd.DataFrame:
    """Every pair of methods of ``medians`` (:func:`case_medians`), each once in column order (``method`` before
    ``other``), on the cases both succeeded in: the columns of :class:`PairVerdict`."""
    rows = []
    methods = list(medians.columns)
    for i, method in enumerate(methods):
        for other in methods[i + 1:]:
            pair = medians[[method, other]].dropna()
            d = (pair[method] - pair[other]).to_numpy()
            if d.size == 0:
                continue
            low, high = mean_interval(d)
            mean, sd = float(d.mean()), float(d.std(ddof=1)) if d.size > 1 else math.nan
            verdict = decide(low, high, margin)
            needed = cases_needed(mean, sd, margin) if verdict == UNDECIDED and math.isfinite(sd) else math.nan
            rows.append(asdict(PairVerdict(method, other, int(d.size), mean, low, high, sd, margin, verdict, needed)))
    return pd.DataFrame(rows, columns=list(PairVerdict.__dataclass_fields__))


def verdict_of(verdicts: pd.DataFrame, method: str, other: str) -> str:
    """The verdict of ``method`` against ``other`` from :func:`pairwise_verdicts`, whichever way it was stored."""
    flip = {BETTER: WORSE, WORSE: BETTER}
    forward = verdicts[(verdicts["method"] == method) & (verdicts["other"] == other)]
    if len(forward):
        return str(forward["verdict"].iloc[0])
    backward = verdicts[(verdicts["method"] == other) & (verdicts["other"] == method)]
    if len(backward):
        value = str(backward["verdict"].iloc[0])
        return flip.get(value, value)
    return UNDECIDED


def top_group(medians: pd.DataFrame, verdicts: pd.DataFrame) -> list[str]:
    """The method of lowest mean case value, then every other method not decided worse than it, by mean."""
    means = medians.mean().dropna().sort_values()
    if means.empty:
        return []
    best = str(means.index[0])
    return [best] + [str(m) for m in means.index[1:] if verdict_of(verdicts, str(m), best) != WORSE]


def rank_intervals(records: pd.DataFrame, metric: str = "rmse", resamples: int = 2000,
                   seed: int = BOOTSTRAP_SEED) -> pd.DataFrame:
    """Per method: ``rank`` (the average over the cases where every method succeeded of the rank of its case median,
    1 = lowest) and its bootstrap interval ``low, high`` over cases and repeats (module docstring); ``cases``."""
    # deferred: scipy.stats (0.5 s) only when a verdict is computed; the tables load without it (test_report)
    from scipy.stats import rankdata

    medians = case_medians(records, metric).dropna()
    methods, cases = list(medians.columns), list(medians.index)
    if not cases or not methods:
        return pd.DataFrame(columns=["rank", "low", "high", "cases"])
    ok = successful(records)
    ok = ok[ok["case"].isin(cases) & ok["method"].isin(methods)]
    values = ok.groupby(["case", "method"])[metric].apply(lambda v: v.to_numpy())
    depth = int(values.map(len).max())
    draws = np.full((len(cases), len(methods), depth), np.nan)  # (cases, methods, repeats), NaN-padded
    for (case, method), v in values.items():
        draws[cases.index(case), methods.index(method), : len(v)] = v
    counts = (~np.isnan(draws)).sum(axis=-1)  # (cases, methods)
    rng = np.random.default_rng(seed)
    picked_cases = rng.integers(0, len(cases), size=(resamples, len(cases)))  # (R, n)
    picked_repeats = np.floor(rng.random((resamples, len(cases), len(methods))) * counts[picked_cases]).astype(int)
    sample = np.take_along_axis(draws[picked_cases], picked_repeats[..., None], axis=-1)[..., 0]  # (R, n, M)
    boot = rankdata(sample, axis=-1).mean(axis=1)  # (R, M)
    alpha = (1 - CONFIDENCE) / 2
    return pd.DataFrame({"rank": rankdata(medians.to_numpy(), axis=1).mean(axis=0),
                         "low": np.quantile(boot, alpha, axis=0), "high": np.quantile(boot, 1 - alpha, axis=0),
                         "cases": len(cases)}, index=pd.Index(methods, name="method"))


@dataclass(frozen=True)
class Verdicts:
    """Everything the verdict section of report.md shows, computed once from a run (:meth:`of`); ``pairs`` is
    written as ``verdicts.csv`` and ``ranks`` as ``ranks.csv`` beside the report."""

    margin: Margin
    repeats: int  # the most repeats of a case any method has
    medians: pd.DataFrame  # (cases, methods) case medians
    spread: pd.DataFrame  # seed_spread
    pairs: pd.DataFrame  # pairwise_verdicts
    ranks: pd.DataFrame  # rank_intervals
    top: list[str]

    @classmethod
    def of(cls, run, given: float | None = None) -> Verdicts:
        """The verdicts of ``run`` (a :class:`bench.reporting.tables.Run`) at the margin ``given`` (mm), else the
        run's ``--margin`` (``env.json``'s ``margin_mm``), else the default of :func:`practical_margin`."""
        records = run.repeats
        margin = practical_margin(run.env, run.optimum, records, given if given is not None
                                  else run.env.get("margin_mm"))
        medians = case_medians(records)
        pairs = pairwise_verdicts(medians, margin.mm)
        spread = seed_spread(records)
        repeats = int(spread["repeats"].max()) if len(spread) else 1
        return cls(margin, repeats, medians, spread, pairs, rank_intervals(records), top_group(medians, pairs))

    def write(self, out_dir: str | Path) -> None:
        """``verdicts.csv`` (one row per pair, :class:`PairVerdict`'s columns) and ``ranks.csv`` into ``out_dir``."""
        self.pairs.to_csv(Path(out_dir) / "verdicts.csv", index=False)
        self.ranks.reset_index().to_csv(Path(out_dir) / "ranks.csv", index=False)

    def markdown(self, names: dict[str, str]) -> str:
        """The section of report.md: the margin and its reason, the seed spread, the ranks with their intervals,
        the top group, the verdict of every pair and, for the undecided ones, the cases that would decide them."""
        if self.medians.dropna(how="all").empty:
            return "No calibrated method succeeded: there is nothing to compare."
        label = lambda m: str(names.get(m, m))  # noqa: E731
        if self.repeats > 1:
            basis = (f"Each case's value is a method's median validation RMSE over its repeats (up to "
                     f"{self.repeats} seeds per case for the stochastic methods, one run for the deterministic "
                     f"ones); the paper's Tables 6 and 7 above read repeat 0.")
        else:
            basis = ("Each case's value is a method's validation RMSE; this run has one seed per case "
                     "(`--repeats` gives the stochastic methods more, and their seed spread).")
        counts = self.pairs["verdict"].value_counts()
        tally = ", ".join(f"{int(counts.get(v, 0))} {v}" for v in (BETTER, WORSE, EQUIVALENT, UNDECIDED))
        undecided = self.pairs[self.pairs["verdict"] == UNDECIDED]
        best = label(self.top[0]) if self.top else ""
        return "\n\n".join([
            basis + " " + self.margin.reason(),
            "For each pair, the per-case differences of those values (row minus column), their mean and its "
            "percentile bootstrap 95 % interval over the cases: **better** or **worse** when the interval lies "
            "beyond −δ or δ, **≈ equivalent** when it lies inside (−δ, δ), **? undecided** otherwise "
            "(`bench.reporting.verdicts`; every pair in `verdicts.csv`).",
            "**The seeds' spread beside the differences between methods.**",
            markdown_table(self.spread_table(label)),
            "**Average ranks** (1 = lowest RMSE; cases where every method succeeded) with their bootstrap interval "
            "over cases and repeats (`ranks.csv`):",
            markdown_table(self.rank_table(label)),
            f"**Top group at δ = {self.margin.mm * 1000:.1f} µm:** {', '.join(label(m) for m in self.top)} — "
            f"{best} has the lowest mean, and no other method of the group is decided worse than it.",
            f"**Verdicts** ({len(self.pairs)} pairs: {tally}):",
            markdown_table(self.verdict_matrix(label)),
            *(("**The undecided pairs**, and how many paired cases would decide each at its observed mean "
               "difference and spread (80 % power, normal approximation):",
               markdown_table(undecided_table(undecided, label))) if len(undecided) else ()),
        ])

    def spread_table(self, label: Callable[[str], str]) -> pd.DataFrame:
        """Per method: its repeats, the mean of its case medians, the seeds' spread and the cases' spread."""
        means = self.medians.mean()
        return pd.DataFrame({
            "Method": [label(m) for m in self.spread.index],
            "repeats": self.spread["repeats"].astype(int).to_numpy(),
            "mean of case medians (mm)": [number(means.get(m, math.nan), 4) for m in self.spread.index],
            "seed SD per case, median (mm)": self.spread["sd_median"].map(lambda x: number(x, 4)).to_numpy(),
            "largest (mm)": self.spread["sd_max"].map(lambda x: number(x, 4)).to_numpy(),
            "range of case medians (mm)": self.spread["case_range"].map(lambda x: number(x, 3)).to_numpy(),
        })

    def rank_table(self, label: Callable[[str], str]) -> pd.DataFrame:
        """Per method: its average rank and the rank's bootstrap interval."""
        return pd.DataFrame({
            "Method": [label(m) for m in self.ranks.index],
            "average rank": self.ranks["rank"].map(lambda x: number(x, 2)).to_numpy(),
            "95 % interval (cases and repeats)": [f"{number(lo, 2)}–{number(hi, 2)}"
                                                   for lo, hi in zip(self.ranks["low"], self.ranks["high"])],
        })

    def verdict_matrix(self, label: Callable[[str], str]) -> pd.DataFrame:
        """Method × method: the verdict of the row against the column."""
        symbol = {BETTER: "better", WORSE: "worse", EQUIVALENT: "≈", UNDECIDED: "?"}
        methods = [str(m) for m in self.medians.columns]
        matrix = pd.DataFrame({"Method": [label(m) for m in methods]})
        for other in methods:
            matrix[label(other)] = ["" if m == other else symbol[verdict_of(self.pairs, m, other)] for m in methods]
        return matrix


def undecided_table(undecided: pd.DataFrame, label: Callable[[str], str]) -> pd.DataFrame:
    """The undecided pairs of :func:`pairwise_verdicts`: the mean difference, its interval, the cases needed."""
    return pd.DataFrame({
        "Pair": [f"{label(a)} − {label(b)}" for a, b in zip(undecided["method"], undecided["other"])],
        "mean difference (mm)": undecided["mean_difference_mm"].map(lambda x: f"{x:+.4f}").to_numpy(),
        "95 % interval (mm)": [f"{lo:+.4f} to {hi:+.4f}" for lo, hi in zip(undecided["low_mm"], undecided["high_mm"])],
        "cases that would decide it": undecided["cases_needed"].map(
            lambda x: "—" if not math.isfinite(x) else f"{int(x)}").to_numpy(),
    })
