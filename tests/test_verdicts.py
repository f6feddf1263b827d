"""bench.reporting.verdicts: medians over repeats, the margin, the interval rule, the cases that would decide, the
ranks' intervals, and the section of report.md (recomputable from records.csv)."""

import json
import math

import numpy as np
import pandas as pd
import pytest
from scipy import stats

from bench.cli.main import main
from bench.reporting import verdicts as v


def records_of(values: dict[str, list[list[float]]]) -> pd.DataFrame:
    """Records of methods × cases × repeats: ``values[method][case]`` the RMSE of each repeat."""
    rows = [{"method": m, "paper_id": "", "case": c, "repeat": r, "status": "converged", "rmse": value,
             "train_rmse": value}
            for m, cases in values.items() for c, repeats in enumerate(cases) for r, value in enumerate(repeats)]
    return pd.DataFrame(rows)


def test_a_case_is_the_median_of_its_repeats_and_the_spread_is_over_them():
    records = records_of({"a": [[1.0, 2.0, 10.0], [3.0, 3.0, 3.0]], "b": [[2.5], [2.0]]})
    medians = v.case_medians(records)
    assert medians.loc[0, "a"] == 2.0 and medians.loc[1, "a"] == 3.0 and medians.loc[0, "b"] == 2.5
    spread = v.seed_spread(records)
    assert spread.loc["a", "repeats"] == 3 and spread.loc["b", "repeats"] == 1
    assert spread.loc["a", "sd_max"] == pytest.approx(np.std([1.0, 2.0, 10.0], ddof=1))
    assert spread.loc["a", "sd_median"] == pytest.approx(np.median([np.std([1.0, 2.0, 10.0], ddof=1), 0.0]))
    assert math.isnan(spread.loc["b", "sd_median"]) and spread.loc["b", "case_range"] == 0.5


@pytest.mark.parametrize(("low", "high", "verdict"), [
    (-0.5, -0.2, v.BETTER), (0.2, 0.5, v.WORSE), (-0.05, 0.05, v.EQUIVALENT),
    (-0.2, 0.05, v.UNDECIDED), (-0.2, -0.05, v.UNDECIDED), (-0.2, 0.2, v.UNDECIDED)])
def test_the_interval_is_decided_against_the_margin(low, high, verdict):
    assert v.decide(low, high, 0.1) == verdict


def test_the_interval_is_scipys_percentile_bootstrap_and_a_constant_sample_its_own():
    d = np.array([0.3, -0.1, 0.2, 0.5, 0.05, 0.15, -0.02, 0.4])
    low, high = v.mean_interval(d)
    expected = stats.bootstrap((d,), np.mean, method="percentile", n_resamples=v.BOOTSTRAP_RESAMPLES,
                               rng=np.random.default_rng(v.BOOTSTRAP_SEED)).confidence_interval
    assert (low, high) == pytest.approx((expected.low, expected.high), rel=1e-12)
    assert low < d.mean() < high
    assert v.mean_interval(np.zeros(10)) == (0.0, 0.0)


def test_the_cases_that_would_decide_follow_the_normal_sample_size():
    z = stats.norm.ppf(0.975)
    assert v.cases_needed(0.2, 0.1, 0.1) == math.ceil(((z + stats.norm.ppf(0.8)) * 0.1 / 0.1) ** 2)
    assert v.cases_needed(0.02, 0.1, 0.1) == math.ceil(((z + stats.norm.ppf(0.9)) * 0.1 / 0.08) ** 2)
    assert v.cases_needed(0.1, 0.1, 0.1) == math.inf and v.cases_needed(0.3, 0.0, 0.1) == 1.0
    # at the predicted number of cases, about 80 % of simulated studies decide the pair (normal intervals)
    n = int(v.cases_needed(0.2, 0.1, 0.1))
    rng = np.random.default_rng(1)
    d = rng.normal(0.2, 0.1, size=(4000, n))
    low = d.mean(axis=1) - z * d.std(axis=1, ddof=1) / math.sqrt(n)
    assert 0.7 < (low > 0.1).mean() < 0.9


def test_pairs_top_group_and_ranks_on_made_up_methods():
    rng = np.random.default_rng(0)
    base = rng.normal(2.0, 0.3, size=12)
    records = records_of({
        "good": [[b] for b in base],
        "twin": [[b + 1e-4 * s] for b, s in zip(base, rng.normal(size=12))],  # equal within 10 µm
        "noisy": [[b + 0.05 * s] for b, s in zip(base, rng.normal(size=12))],  # ±50 µm around it
        "bad": [[b + 0.5, b + 0.6, b + 0.7] for b in base],  # three repeats, 0.6 mm worse
    })
    medians = v.case_medians(records)
    pairs = v.pairwise_verdicts(medians, margin=0.01)
    assert len(pairs) == 6 and list(pairs.columns) == list(v.PairVerdict.__dataclass_fields__)
    assert v.verdict_of(pairs, "good", "twin") == v.EQUIVALENT
    assert v.verdict_of(pairs, "bad", "good") == v.WORSE and v.verdict_of(pairs, "good", "bad") == v.BETTER
    assert v.verdict_of(pairs, "noisy", "good") == v.UNDECIDED
    undecided = pairs[pairs["verdict"] == v.UNDECIDED]
    assert (undecided["cases_needed"] > 12).all()
    assert set(v.top_group(medians, pairs)) == {"good", "twin", "noisy"}
    ranks = v.rank_intervals(records)
    assert ranks.loc["bad", "rank"] == 4.0 and ranks.loc["bad", "low"] == ranks.loc["bad", "high"] == 4.0
    assert ranks.loc["good", "low"] < ranks.loc["good", "rank"] < ranks.loc["good", "high"]


def test_the_margin_is_the_noise_floors_share_or_ten_micrometres_or_given():
    records = records_of({"a": [[2.0]]})
    optimum = pd.DataFrame({"case": [0, 1, 2], "train_rmse": [1.6, 1.8, 2.0]})
    margin = v.practical_margin({"data": {"noise_mm": None}}, optimum, records)
    assert margin.mm == pytest.approx(0.05 * 1.8) and "reference optimum" in margin.reason()
    synthetic = v.practical_margin({"data": {"noise_mm": 0.05}}, optimum, records)
    assert synthetic.mm == v.MIN_MARGIN_MM and "simulated" in synthetic.source
    given = v.practical_margin({}, optimum, records, given=0.2)
    assert given.mm == 0.2 and "as given" in given.reason()
    with pytest.raises(ValueError, match="positive length"):
        v.practical_margin({}, optimum, records, given=-1.0)


@pytest.mark.slow
def test_a_run_with_repeats_reports_verdicts_recomputable_from_its_records(tmp_path):
    out = tmp_path / "run"
    argv = ["table", "--methods", "lm,pso:swarm_size=8,amlm", "--cases", "4", "--repeats", "3", "--max-iter", "6",
            "--rankings", "", "--margin", "0.002", "--out", str(out), "--quiet"]
    assert main(argv) == 0
    assert json.loads((out / "env.json").read_text())["margin_mm"] == 0.002
    report = (out / "report.md").read_text()
    section = report.split("## Verdicts at a practical margin")[1].split("\n## ")[0]
    assert "δ = 2.0 µm, as given" in section and "up to 3 seeds per case" in section and "Top group" in section
    records = pd.read_csv(out / "records.csv")
    records = records[(records["stop_rule"] == "paper") & (records["method"] != "before")]
    assert sorted(records.loc[records["method"] == "pso:swarm_size=8", "repeat"].unique()) == [0, 1, 2]
    medians = records.groupby(["case", "method"])["rmse"].median().unstack()
    pairs = pd.read_csv(out / "verdicts.csv")
    for row in pairs.itertuples():
        d = medians[row.method] - medians[row.other]
        assert row.mean_difference_mm == pytest.approx(d.mean(), rel=1e-9, abs=1e-12)
        assert row.verdict == v.decide(row.low_mm, row.high_mm, 0.002)
    counts = pairs["verdict"].value_counts()
    tally = ", ".join(f"{int(counts.get(k, 0))} {k}" for k in (v.BETTER, v.WORSE, v.EQUIVALENT, v.UNDECIDED))
    assert f"({len(pairs)} pairs: {tally})" in section  # the tally counts every pair, the worse ones too
    assert main(["report", str(out), "--margin", "5"]) == 0  # a margin given to the report overrides the run's
    rebuilt = pd.read_csv(out / "verdicts.csv")
    assert (rebuilt["margin_mm"] == 5.0).all() and (rebuilt["verdict"] != v.WORSE).all()


def test_a_margin_that_is_not_a_positive_length_is_a_usage_error(capsys):
    with pytest.raises(SystemExit):
        main(["report", "results/reference/robotcali-new", "--margin", "-3"])
    assert "must be a positive length in mm" in capsys.readouterr().err
