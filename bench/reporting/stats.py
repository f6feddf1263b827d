"""Significance tests on per-case validation RMSEs (paper, Table 7, and beyond it).

The inputs are wide tables ``(cases, methods)`` of one metric: index the case,
one column per method, NaN where the method failed on that case.

Wilcoxon signed-rank, one reference method against each other method, paired by
case on the cases where both succeeded. With ``d = other − reference`` per case:

- ``R+`` is the sum of the ranks of ``|d|`` over the cases with ``d > 0``, i.e. where
  the OTHER method's RMSE is larger and the REFERENCE is better; ``R−`` the sum over
  ``d < 0``. This is the paper's Table 7 convention ("M9 versus M1: 55 / 0" means M9
  was better in all ten cases).
- Zero differences are dropped before ranking (Wilcoxon's convention, scipy's
  ``zero_method="wilcox"``); ties share their mid-rank. Differences are rounded to
  ``decimals`` (1e-9 mm by default) first, so that values equal up to float round-off
  are treated as equal, as scipy's documentation advises.
- The two-sided p comes from :func:`scipy.stats.wilcoxon`: ``"exact"`` (the exact
  null distribution of the signed-rank statistic) when no ties remain; with ties,
  ``"exact permutation"`` (all ``2^n`` sign flips of the mid-ranks) for ``n ≤ 13`` and
  ``"asymptotic"`` (normal, tie-corrected, no continuity correction) above. The method
  used is reported with every p. The exact permutation p is
  :func:`scipy.stats.permutation_test` of the signed-rank statistic ``R+``, the test
  ``wilcoxon(..., method=PermutationMethod(n_resamples=inf))`` runs, with the statistic
  vectorised over the flips (:func:`positive_rank_sum`): the same null distribution and p,
  bit for bit, in a twentieth of the time (scipy's own call evaluates ``R+`` one flip at a
  time, 0.4 s per comparison at ``n = 13``).
- ``p_holm``: Holm's step-down adjustment over the family of comparisons.
- ``median_difference``: the median of ``d`` over the paired cases (mm; positive
  means the reference is better).

Friedman test over all given methods on the cases where every one succeeded
(:func:`scipy.stats.friedmanchisquare`), with each method's average rank
(rank 1 = lowest RMSE in the case, ties share their mid-rank).

scipy.stats is imported where a test is computed: a process that only reads the tables (the ``calbench table``
main process, whose report a figure worker writes, :class:`bench.experiment.processes.FigureWorkers`) does not import it
(0.5 s of CPU).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields

import numpy as np
import pandas as pd

EXACT, PERMUTATION, ASYMPTOTIC = "exact", "exact permutation", "asymptotic"
MAX_PERMUTATION_N = 13
"""Largest number of non-zero differences for which, with ties, all 2^n sign flips are enumerated."""


@dataclass(frozen=True)
class SignedRank:
    """One Wilcoxon signed-rank comparison (see the module docstring for the conventions)."""

    n_pairs: int
    n_nonzero: int
    r_plus: float
    r_minus: float
    p: float
    p_method: str
    median_difference: float


def signed_rank(reference: np.ndarray, other: np.ndarray, decimals: int = 9) -> SignedRank:
    """Wilcoxon signed-rank test of ``other − reference``; ``reference, other: (n,)`` paired values."""
    reference, other = np.asarray(reference, dtype=float), np.asarray(other, dtype=float)
    if reference.shape != other.shape or reference.ndim != 1:
        raise ValueError(f"paired samples must be two 1-d arrays of one length, got {reference.shape} and "
                         f"{other.shape}")
    difference = other - reference
    if not np.isfinite(difference).all():
        raise ValueError("paired samples must be finite (drop the failed cases first)")
    median = float(np.median(difference)) if difference.size else math.nan
    nonzero = np.round(difference, decimals)
    nonzero = nonzero[nonzero != 0.0]
    n = int(nonzero.size)
    if n == 0:
        return SignedRank(int(difference.size), 0, 0.0, 0.0, math.nan, "undefined (no non-zero difference)", median)
    r_plus, r_minus = float(positive_rank_sum(nonzero)), float(positive_rank_sum(-nonzero))
    # deferred: scipy.stats (0.5 s) only when a test is computed; the tables load without it (test_report)
    from scipy import stats as sps

    if np.unique(np.abs(nonzero)).size == n:
        method, p = EXACT, sps.wilcoxon(nonzero, alternative="two-sided", method="exact").pvalue
    elif n <= MAX_PERMUTATION_N:
        method, p = PERMUTATION, sps.permutation_test((nonzero,), positive_rank_sum, permutation_type="samples",
                                                      n_resamples=np.inf, alternative="two-sided",
                                                      vectorized=True).pvalue
    else:
        method, p = ASYMPTOTIC, sps.wilcoxon(nonzero, alternative="two-sided", method="asymptotic").pvalue
    if n < difference.size:
        method += f", {difference.size - n} zero difference(s) dropped"
    return SignedRank(int(difference.size), n, r_plus, r_minus, float(p), method, median)


def positive_rank_sum(differences: np.ndarray, axis: int = -1) -> np.ndarray:
    """``R+`` of each row of ``differences: (..., n)`` along ``axis``: the sum of the mid-ranks of ``|d|`` where
    ``d > 0`` (scipy's signed-rank statistic, ``_wilcoxon_statistic``); returns ``(...)``."""
    # deferred: scipy.stats (0.5 s) only when a test is computed; the tables load without it (test_report)
    from scipy import stats as sps

    ranks = sps.rankdata(np.abs(differences), axis=axis)
    return np.sum((differences > 0) * ranks, axis=axis)


def signed_rank_p_from_sums(r_plus: int, r_minus: int) -> float:
    """Exact two-sided p of integer rank sums without ties (``n`` from ``R+ + R− = n(n+1)/2``).

    Recomputes a published ``R+ / R−`` pair: builds signed ranks ``1..n`` whose negative
    ones sum to ``R−`` and asks :func:`scipy.stats.wilcoxon` for the exact p.
    """
    total = r_plus + r_minus
    n = int(round((math.sqrt(8 * total + 1) - 1) / 2))
    if n * (n + 1) // 2 != total or min(r_plus, r_minus) < 0:
        raise ValueError(f"R+ = {r_plus}, R- = {r_minus} are not the rank sums of n untied differences")
    signs = np.ones(n)
    remaining = r_minus
    for rank in range(n, 0, -1):  # greedy: any 0 <= R- <= n(n+1)/2 is a sum of distinct ranks
        if rank <= remaining:
            signs[rank - 1] = -1.0
            remaining -= rank
    # deferred: scipy.stats (0.5 s) only when a test is computed; the tables load without it (test_report)
    from scipy import stats as sps

    return float(sps.wilcoxon(signs * np.arange(1, n + 1), method="exact").pvalue)


def holm(p_values) -> np.ndarray:
    """Holm's step-down adjusted p-values, in the input order; NaN entries are left out of the family.

    Sorted ascending, ``p̃_(i) = max_{j ≤ i} min(1, (m − j + 1) · p_(j))`` with ``m`` the number of non-NaN
    p-values: ``statsmodels.stats.multitest.multipletests(method="holm")`` on the non-NaN ones.
    """
    # deferred: statsmodels (0.4 s) only when a test is computed; the tables load without it (test_report)
    from statsmodels.stats.multitest import multipletests

    p = np.asarray(p_values, dtype=float)
    adjusted = np.full(p.shape, math.nan)
    valid = ~np.isnan(p)
    if valid.any():
        adjusted[valid] = multipletests(p[valid], method="holm")[1]
    return adjusted


def wilcoxon_family(table: pd.DataFrame, reference: str, others: list[str] | None = None) -> pd.DataFrame:
    """The reference method against every other column of ``table: (cases, methods)``.

    Returns one row per other method (in the order of ``others``, default the table's
    columns) with ``n_pairs, n_nonzero, r_plus, r_minus, p, p_method, p_holm,
    median_difference``; Holm's adjustment runs over all rows with a p.
    """
    if reference not in table.columns:
        raise ValueError(f"reference method {reference!r} is not among {list(table.columns)}")
    others = [m for m in (others if others is not None else table.columns) if m != reference]
    rows = []
    for other in others:
        paired = table[[reference, other]].dropna()
        result = signed_rank(paired[reference].to_numpy(), paired[other].to_numpy())
        rows.append({"reference": reference, "other": other, **asdict(result)})
    family = pd.DataFrame(rows, columns=["reference", "other", *(f.name for f in fields(SignedRank))])
    family["p_holm"] = holm(family["p"].to_numpy())
    return family


@dataclass(frozen=True)
class Friedman:
    """Friedman test over ``methods`` on ``n_cases`` complete cases; ``average_ranks`` indexed by method."""

    statistic: float
    p: float
    dof: int
    n_cases: int
    average_ranks: pd.Series
    excluded_cases: tuple
    note: str


def friedman(table: pd.DataFrame) -> Friedman:
    """Friedman χ² of ``table: (cases, methods)`` on the cases where every method succeeded.

    The test needs at least three methods and two complete cases; otherwise the
    statistic and p are NaN and ``note`` says why (the average ranks are still given).
    """
    complete = table.dropna()
    excluded = tuple(table.index.difference(complete.index))
    k, n = complete.shape[1], complete.shape[0]
    average_ranks = complete.rank(axis=1, method="average").mean(axis=0).rename("average_rank")
    if k < 3 or n < 2:
        note = f"not computed: needs at least 3 methods and 2 complete cases, has {k} and {n}"
        return Friedman(math.nan, math.nan, max(k - 1, 0), n, average_ranks, excluded, note)
    # deferred: scipy.stats (0.5 s) only when a test is computed; the tables load without it (test_report)
    from scipy import stats as sps

    result = sps.friedmanchisquare(*(complete[c].to_numpy() for c in complete.columns))
    note = f"{k} methods on {n} complete cases"
    if excluded:
        note += f"; left out (a method failed there): case {', '.join(str(c) for c in excluded)}"
    return Friedman(float(result.statistic), float(result.pvalue), k - 1, n, average_ranks, excluded, note)
