"""bench.reporting.stats against hand-computed Wilcoxon, Holm and Friedman results."""

import math

import numpy as np
import pandas as pd
import pytest
from scipy.stats import norm, wilcoxon

from bench.reporting import stats


def test_ten_cases_all_in_favour_of_the_reference_give_the_papers_55_over_0():
    reference = np.full(10, 0.3)
    other = reference + np.arange(1, 11) * 0.01  # the other method is worse in every case
    result = stats.signed_rank(reference, other)
    assert (result.r_plus, result.r_minus) == (55.0, 0.0)
    assert result.p == pytest.approx(2 / 1024, abs=1e-15)
    assert result.p_method == stats.EXACT
    assert result.n_pairs == result.n_nonzero == 10


def test_reference_worse_everywhere_puts_all_ranks_in_r_minus():
    result = stats.signed_rank(np.arange(1, 6) * 0.1 + 1.0, np.ones(5))
    assert (result.r_plus, result.r_minus) == (0.0, 15.0)
    assert result.median_difference == pytest.approx(-0.3)


def test_mixed_signs_by_hand():
    # d = other - reference = 1.5, -0.5, 2, 3, -1 -> ranks of |d|: 3, 1, 4, 5, 2.
    # R+ = 3 + 4 + 5 = 12, R- = 1 + 2 = 3; P(W <= 3) = #{{}, {1}, {2}, {3}, {1,2}} / 2^5 = 5/32.
    result = stats.signed_rank(np.zeros(5), np.array([1.5, -0.5, 2.0, 3.0, -1.0]))
    assert (result.r_plus, result.r_minus) == (12.0, 3.0)
    assert result.p == pytest.approx(10 / 32)
    assert result.p_method == stats.EXACT
    assert result.median_difference == pytest.approx(1.5)
    # scipy's own statistics: the smaller sum two-sided, the sum of the positive ranks one-sided
    d = np.array([1.5, -0.5, 2.0, 3.0, -1.0])
    assert wilcoxon(d).statistic == min(result.r_plus, result.r_minus)
    assert wilcoxon(d, alternative="greater").statistic == result.r_plus


def test_ties_use_mid_ranks_and_the_exact_permutation_distribution():
    # d = 1, -1, 2, 3 -> ranks 1.5, 1.5, 3, 4: R+ = 8.5, R- = 1.5. Over the 16 sign flips,
    # R+ <= 1.5 three times ({}, {1.5a}, {1.5b}) and R+ >= 8.5 three times: p = 6/16.
    result = stats.signed_rank(np.zeros(4), np.array([1.0, -1.0, 2.0, 3.0]))
    assert (result.r_plus, result.r_minus) == (8.5, 1.5)
    assert result.p == pytest.approx(6 / 16)
    assert result.p_method == stats.PERMUTATION


def test_zero_differences_are_dropped_before_ranking_but_kept_in_the_median():
    result = stats.signed_rank(np.ones(5), np.ones(5) + np.array([0.0, 1.0, 2.0, 3.0, 4.0]))
    assert (result.n_pairs, result.n_nonzero) == (5, 4)
    assert (result.r_plus, result.r_minus) == (10.0, 0.0)
    assert result.p == pytest.approx(2 / 16)
    assert result.p_method == "exact, 1 zero difference(s) dropped"
    assert result.median_difference == pytest.approx(2.0)


def test_round_off_differences_count_as_zero():
    reference = np.array([0.1 + 0.2, 0.5, 0.7])
    other = np.array([0.3, 0.9, 1.0])  # 0.1 + 0.2 - 0.3 = 5.6e-17
    assert stats.signed_rank(reference, other).n_nonzero == 2


def test_ties_beyond_the_permutation_limit_use_the_tie_corrected_normal():
    d = np.array([1.0, 1.0, *range(3, 15)])  # n = 14, one tie of two, all positive
    result = stats.signed_rank(np.zeros(14), d)
    assert result.p_method == stats.ASYMPTOTIC
    n = 14
    variance = n * (n + 1) * (2 * n + 1) / 24 - (2**3 - 2) / 48
    z = (0.0 - n * (n + 1) / 4) / math.sqrt(variance)
    assert result.p == pytest.approx(2 * norm.cdf(z), rel=1e-9)


def test_no_nonzero_difference_has_no_p():
    result = stats.signed_rank(np.ones(3), np.ones(3))
    assert math.isnan(result.p) and result.n_nonzero == 0 and result.p_method.startswith("undefined")


def test_unpaired_or_nonfinite_samples_are_refused():
    with pytest.raises(ValueError, match="one length"):
        stats.signed_rank(np.ones(3), np.ones(4))
    with pytest.raises(ValueError, match="finite"):
        stats.signed_rank(np.ones(3), np.array([1.0, np.nan, 2.0]))


def test_published_rank_sums_to_exact_p():
    assert stats.signed_rank_p_from_sums(55, 0) == pytest.approx(2 / 1024)
    # R- = 4 with n = 10: subsets of 1..10 summing to <= 4 are {}, 1, 2, 3, 4, {1,2}, {1,3}: p = 2*7/1024.
    assert stats.signed_rank_p_from_sums(51, 4) == pytest.approx(14 / 1024)
    # ... and R- = 6 has 14 such subsets: p = 28/1024 = 0.0273, the value the paper prints for 51/4.
    assert stats.signed_rank_p_from_sums(49, 6) == pytest.approx(28 / 1024)
    with pytest.raises(ValueError):
        stats.signed_rank_p_from_sums(50, 4)


def test_holm_by_hand():
    # sorted: 0.005*4 = 0.02, 0.01*3 = 0.03, 0.03*2 = 0.06, 0.04*1 = 0.04 -> running max 0.06.
    adjusted = stats.holm([0.01, 0.04, np.nan, 0.03, 0.005])
    np.testing.assert_allclose(adjusted, [0.03, 0.06, np.nan, 0.06, 0.02])
    np.testing.assert_allclose(stats.holm([0.5, 0.6]), [1.0, 1.0])  # 0.5*2 = 1 caps the family
    np.testing.assert_allclose(stats.holm([0.02, 0.02, 0.9]), [0.06, 0.06, 0.9])
    assert stats.holm([]).shape == (0,)


def test_family_pairs_by_case_on_common_successes_and_adjusts_over_the_family():
    table = pd.DataFrame(
        {"ref": [0.30, 0.31, 0.29, 0.32, 0.30], "a": [0.40, 0.41, np.nan, 0.42, 0.43],
         "b": [0.20, 0.35, 0.28, 0.33, 0.31]},
        index=pd.Index(range(5), name="case"),
    )
    family = stats.wilcoxon_family(table, "ref").set_index("other")
    assert list(family.index) == ["a", "b"]
    assert family.loc["a", "n_pairs"] == 4 and family.loc["a", "r_plus"] == 10.0
    assert family.loc["a", "p"] == pytest.approx(2 / 16)
    # b - ref = -0.10, 0.04, -0.01, 0.01, 0.01 -> |d| ranks 5, 4, 2, 2, 2: R+ = 8, R- = 7.
    assert (family.loc["b", "r_plus"], family.loc["b", "r_minus"]) == (8.0, 7.0)
    np.testing.assert_allclose(family["p_holm"], stats.holm(family["p"]))
    with pytest.raises(ValueError, match="reference"):
        stats.wilcoxon_family(table, "missing")


def test_friedman_on_a_tiny_table_by_hand():
    # ranks per case: (1,2,3), (2,3,1), (3,1,2), (1,2,3): sums 7, 8, 9 -> average 1.75, 2, 2.25.
    # chi2 = 12/(n k (k+1)) * sum R_j^2 - 3 n (k+1) = 12/48 * 194 - 48 = 0.5; p = exp(-0.5/2) for 2 dof.
    table = pd.DataFrame({"a": [1, 2, 3, 4.0, 9.0], "b": [2, 3, 1, 5.0, np.nan], "c": [3, 1, 2, 6.0, 1.0]})
    result = stats.friedman(table)
    assert result.average_ranks.to_dict() == {"a": 1.75, "b": 2.0, "c": 2.25}
    assert result.statistic == pytest.approx(0.5)
    assert result.p == pytest.approx(math.exp(-0.25))
    assert (result.dof, result.n_cases, result.excluded_cases) == (2, 4, (4,))
    assert "case 4" in result.note


def test_friedman_needs_three_methods_and_two_cases():
    two_methods = stats.friedman(pd.DataFrame({"a": [1.0, 2.0, 3.0], "b": [2.0, 1.0, 4.0]}))
    assert math.isnan(two_methods.statistic) and "at least 3 methods" in two_methods.note
    assert two_methods.average_ranks.to_dict() == {"a": 4 / 3, "b": 5 / 3}
    one_case = stats.friedman(pd.DataFrame({"a": [1.0], "b": [2.0], "c": [3.0]}))
    assert math.isnan(one_case.p)


def test_the_exact_permutation_p_is_scipys_wilcoxon_permutation_p():
    """The vectorised permutation test gives scipy's ``wilcoxon(method=PermutationMethod(n_resamples=inf))`` p to
    1e-12, on tied differences of 2 to 13 values (half-integers, so ties are common); ten draws (scipy's exact
    enumeration of 2^13 sign flips is what this test spends its time on)."""
    from scipy.stats import PermutationMethod

    rng = np.random.default_rng(7)
    compared = 0
    while compared < 10:
        n = int(rng.integers(2, stats.MAX_PERMUTATION_N + 1))
        d = rng.integers(1, 5, size=n) * 0.5 * rng.choice([-1.0, 1.0], size=n)
        if np.unique(np.abs(d)).size == n:
            continue  # untied: the exact distribution, not the permutation test
        result = stats.signed_rank(np.zeros(n), d)
        assert result.p_method == stats.PERMUTATION
        assert result.p == pytest.approx(wilcoxon(d, method=PermutationMethod(n_resamples=np.inf)).pvalue, rel=1e-12)
        compared += 1
