"""Beyond the paper's table: does the ranking survive the stop rule, do second stages act, how far
from the best known optimum does each method stop. Pure functions of a run's records.

* :func:`best_known` — per case the smallest training objective known: the reference optimum
  (``optimum.csv``, :mod:`bench.experiment.reference_optimum`) or any method's own result under any stop rule.
* :func:`with_objective_ratio` — adds ``objective_ratio = f / f*`` (training mean squared
  residual over the best known; 1 is optimal) to records.
* :func:`rankings` — per stop rule and method: mean validation RMSE, mean objective ratio
  and the average rank over cases (rank 1 = lowest validation RMSE in the case, ties share
  their mid-rank; cases where every method succeeded), with Kendall's τ of each rule's
  ranking against the primary rule's.
* :func:`verdicts` — per stop rule the Wilcoxon verdicts of the reference method against each
  other (Holm-adjusted p < ``alpha``: better, worse or no difference) and whether they agree
  with the primary rule's.
* :func:`second_stages` — per two-stage method: in how many cases the second stage changed the
  answer (``stage2_gain > 0``, the training objective fell) and its mean relative fall.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from bench.records import BEFORE, REPORTED_STATUSES, reported_mask
from bench.reporting import stats

ALPHA = 0.05


def _usable(records: pd.DataFrame) -> pd.DataFrame:
    return records[reported_mask(records)]


def best_known(records: pd.DataFrame, optimum: pd.DataFrame) -> pd.Series:
    """Per case (index) the smallest known training objective, mm²."""
    usable = _usable(records)
    own = (usable["train_rmse"].astype(float) ** 2).groupby(usable["case"]).min()
    if len(optimum):
        reference = optimum.set_index("case")["loss"].astype(float)
        own = pd.concat([own, reference], axis=1).min(axis=1)
    return own


def with_objective_ratio(records: pd.DataFrame, best: pd.Series) -> pd.DataFrame:
    """``records`` with ``objective_ratio``: training objective over the case's best known."""
    ratio = records["train_rmse"].astype(float) ** 2 / records["case"].map(best)
    return records.assign(objective_ratio=ratio.where(records["status"].isin(REPORTED_STATUSES)))


def average_ranks(records: pd.DataFrame, methods: list[str]) -> pd.Series:
    """Average rank by validation RMSE over the cases where every method of ``methods`` succeeded."""
    table = _usable(records).pivot(index="case", columns="method", values="rmse").reindex(columns=methods).dropna()
    if table.empty:
        return pd.Series(np.nan, index=methods)
    return table.rank(axis=1).mean()


def rankings(all_records: pd.DataFrame, rules: list[str], methods: list[str]) -> pd.DataFrame:
    """One row per method: for each rule ``<rule>_rmse``, ``<rule>_ratio`` and ``<rule>_rank``."""
    out = pd.DataFrame(index=methods)
    for rule in rules:
        records = _usable(all_records[all_records["stop_rule"] == rule])
        means = records.groupby("method")[["rmse", "objective_ratio"]].mean()
        out[f"{rule}_rmse"] = means["rmse"].reindex(methods)
        out[f"{rule}_ratio"] = means["objective_ratio"].reindex(methods)
        out[f"{rule}_rank"] = average_ranks(records, methods)
    return out.rename_axis("method").reset_index()


def rank_agreement(table: pd.DataFrame, primary: str, rule: str) -> float:
    """Kendall's τ between the average ranks under ``primary`` and under ``rule`` (NaN if undefined)."""
    both = table[[f"{primary}_rank", f"{rule}_rank"]].dropna()
    if len(both) < 2:
        return float("nan")
    # deferred: scipy.stats (0.5 s) only when a test is computed; the tables load without it (test_report)
    from scipy import stats as sps  # here: importing bench.reporting.tables does not import scipy.stats

    return float(sps.kendalltau(both.iloc[:, 0], both.iloc[:, 1]).statistic)


def verdicts(all_records: pd.DataFrame, rules: list[str], reference: str, methods: list[str]) -> pd.DataFrame:
    """Per other method and rule: ``better`` (the reference wins), ``worse`` or ``no difference``
    by the Holm-adjusted Wilcoxon p of :func:`bench.reporting.stats.wilcoxon_family` at ``ALPHA``."""
    others = [m for m in methods if m != reference]
    out = pd.DataFrame(index=others)
    for rule in rules:
        records = _usable(all_records[all_records["stop_rule"] == rule])
        table = records.pivot(index="case", columns="method", values="rmse").reindex(columns=methods)
        if reference not in table or table[reference].isna().all():
            out[rule] = "reference failed"
            continue
        family = stats.wilcoxon_family(table, reference, others).set_index("other")
        verdict = np.where(family["p_holm"] < ALPHA,
                           np.where(family["median_difference"] > 0, "better", "worse"), "no difference")
        out[rule] = pd.Series(verdict, index=family.index).where(family["p_holm"].notna(), "undefined")
    return out.rename_axis("other").reset_index()


def second_stages(records: pd.DataFrame) -> pd.DataFrame:
    """Per method with a second stage (a finite ``stage2_gain`` somewhere): cases, cases where the
    second stage lowered the training objective, and the mean and largest relative fall."""
    if "stage2_gain" not in records.columns:
        return pd.DataFrame(columns=["method", "cases", "changed", "mean_gain", "max_gain"])
    usable = _usable(records[records["method"] != BEFORE])
    gains = usable.dropna(subset=["stage2_gain"]).groupby("method", sort=False)["stage2_gain"]
    return pd.DataFrame({
        "cases": gains.size(), "changed": gains.apply(lambda g: int((g > 0).sum())),
        "mean_gain": gains.mean(), "max_gain": gains.max(),
    }).rename_axis("method").reset_index()
