"""The comparison beyond the paper's table, checked by hand on small records."""

import math

import numpy as np
import pandas as pd
import pytest
import torch

from bench.experiment.cells import stage2_gain
from bench.reporting.stop_rule_robustness import (
    best_known,
    rank_agreement,
    rankings,
    second_stages,
    verdicts,
    with_objective_ratio,
)
from optimizers import StopRule, make
from optimizers.testing import synthetic_problem


def records(rows):
    frame = pd.DataFrame(rows, columns=["method", "case", "stop_rule", "rmse", "train_rmse", "stage2_gain"])
    return frame.assign(status="converged")


def test_best_known_is_the_reference_or_a_method_that_beats_it():
    frame = records([("a", 0, "paper", 1.0, 2.0, np.nan), ("b", 0, "budget", 1.0, 1.0, np.nan),
                     ("a", 1, "paper", 1.0, 3.0, np.nan)])
    optimum = pd.DataFrame({"case": [0, 1], "loss": [2.0, 4.0]})
    best = best_known(frame, optimum)
    assert best.to_dict() == {0: 1.0, 1: 4.0}  # case 0: method b's 1.0² beats the reference's 2.0
    ratio = with_objective_ratio(frame, best)["objective_ratio"].tolist()
    assert ratio == [4.0, 1.0, 9.0 / 4.0]


def test_rankings_and_agreement_by_hand():
    rows = []
    for case in range(4):
        rows += [("a", case, "paper", 1.0, 1.0, np.nan), ("b", case, "paper", 2.0, 1.0, np.nan),
                 ("c", case, "paper", 3.0, 1.0, np.nan)]
        rows += [("a", case, "budget", 3.0, 1.0, np.nan), ("b", case, "budget", 2.0, 1.0, np.nan),
                 ("c", case, "budget", 1.0, 1.0, np.nan)]
    frame = with_objective_ratio(records(rows), pd.Series(1.0, index=range(4)))
    table = rankings(frame, ["paper", "budget"], ["a", "b", "c"])
    assert table["paper_rank"].tolist() == [1.0, 2.0, 3.0]
    assert table["budget_rank"].tolist() == [3.0, 2.0, 1.0]
    assert rank_agreement(table, "paper", "budget") == pytest.approx(-1.0)


def test_verdicts_follow_holm_adjusted_wilcoxon():
    rng = np.random.default_rng(0)
    rows = []
    for case in range(10):
        base = 1.0 + 0.1 * rng.random()
        rows += [("ref", case, "paper", base, 1.0, np.nan), ("worse", case, "paper", base + 0.5, 1.0, np.nan),
                 ("same", case, "paper", base + (0.01 if case % 2 else -0.01), 1.0, np.nan)]
        rows += [("ref", case, "budget", base + 0.5, 1.0, np.nan), ("worse", case, "budget", base, 1.0, np.nan),
                 ("same", case, "budget", base + 0.5, 1.0, np.nan)]
    table = verdicts(records(rows), ["paper", "budget"], "ref", ["ref", "worse", "same"]).set_index("other")
    assert table.loc["worse", "paper"] == "better"  # the reference wins all ten
    assert table.loc["worse", "budget"] == "worse"
    assert table.loc["same", "paper"] == "no difference"
    assert table.loc["same", "budget"] == "undefined"  # no non-zero difference


def test_second_stage_counts():
    frame = records([("m", 0, "paper", 1.0, 1.0, 0.0), ("m", 1, "paper", 1.0, 1.0, 0.02),
                     ("m", 2, "paper", 1.0, 1.0, 0.01), ("single", 0, "paper", 1.0, 1.0, np.nan)])
    table = second_stages(frame).set_index("method")
    assert list(table.index) == ["m"]
    assert table.loc["m", "changed"] == 2 and table.loc["m", "cases"] == 3
    assert table.loc["m", "mean_gain"] == pytest.approx(0.01) and table.loc["m", "max_gain"] == pytest.approx(0.02)


def test_stage2_gain_is_the_fall_after_the_hand_over():
    problem, _, _ = synthetic_problem(noise=0.05)
    result = make("pso>lm").minimize(problem.fresh(), problem.x0, StopRule(max_iter=20), torch.Generator())
    handed_over = float(result.loss_trace[result.stages[0]])
    assert stage2_gain(result) == pytest.approx((handed_over - float(result.loss_trace[-1])) / handed_over)
    assert stage2_gain(result) > 0.5  # lm after a short swarm removes most of what is left
    single = make("lm").minimize(problem.fresh(), problem.x0, StopRule(), torch.Generator())
    assert math.isnan(stage2_gain(single))
