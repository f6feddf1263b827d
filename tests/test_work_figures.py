"""Figs. 6 and 7 against the work counted as the budget rule counts it (issue 30, item 4): the optimality gap of the
best-so-far objective and COCO's runtime ECDF, from the traces; Fig. 8's groups are the verdicts'."""

from __future__ import annotations

import math

import pandas as pd
import pytest

from bench.reporting import figures
from bench.reporting.figures import GAP_FLOOR, GAP_TARGETS, best_so_far_gaps, target_runtimes
from bench.reporting.verdicts import EQUIVALENT, UNDECIDED, WORSE


def _records(methods=("before", "lm", "pso"), cases=(0, 1)):
    return pd.DataFrame([{"method": m, "case": c, "status": "reference" if m == "before" else "converged",
                          "rmse": 1.0, "paper_id": ""} for m in methods for c in cases])


def _traces():
    rows = []
    for case in (0, 1):
        # lm: 2.0 → 1.001 → 1.0000001 of f* = 1; pso: 3 → 4 (a worse step: the best so far holds) → 1.5
        for k, (loss, cost) in enumerate([(2.0, 0), (1.001, 1000), (1.0000001, 3000)]):
            rows.append({"method": "lm", "case": case, "iteration": k, "train_loss": loss, "cost": cost,
                         "seconds": 0.1 * k, "val_rmse": 1.0})
        for k, (loss, cost) in enumerate([(3.0, 0), (4.0, 500), (1.5, 900)]):
            rows.append({"method": "pso", "case": case, "iteration": k, "train_loss": loss, "cost": cost,
                         "seconds": 0.1 * k, "val_rmse": 1.0})
    return pd.DataFrame(rows)


def test_the_gap_is_that_of_the_best_so_far_objective_over_the_best_known():
    gaps = best_so_far_gaps(_traces(), _records(), pd.Series({0: 1.0, 1: 1.0}))
    pso = gaps[(gaps["method"] == "pso") & (gaps["case"] == 0)]["gap"].tolist()
    assert pso == pytest.approx([2.0, 2.0, 0.5])  # the worse step at iteration 1 keeps the best so far
    lm = gaps[(gaps["method"] == "lm") & (gaps["case"] == 1)]["gap"].tolist()
    assert lm == pytest.approx([1.0, 1e-3, 1e-7], rel=1e-6)
    assert (gaps["gap"] >= GAP_FLOOR).all()


def test_a_target_is_reached_at_the_first_cost_whose_gap_is_within_it():
    runtimes = target_runtimes(best_so_far_gaps(_traces(), _records(), pd.Series({0: 1.0, 1: 1.0})))
    assert len(runtimes) == 2 * 2 * len(GAP_TARGETS)
    lm = runtimes[(runtimes["method"] == "lm") & (runtimes["case"] == 0)].set_index("target")["cost"]
    assert lm[1.0] == 0 and lm[0.1] == lm[1e-3] == 1000 and lm[1e-4] == lm[1e-6] == 3000
    pso = runtimes[(runtimes["method"] == "pso") & (runtimes["case"] == 1)].set_index("target")["cost"]
    assert pso[1.0] == 900 and math.isinf(pso[0.1])  # never within 10 % of f*


def test_a_failed_case_leaves_the_traces_and_the_ecdf_pairs_it_never_reached():
    records = _records()
    records.loc[(records["method"] == "lm") & (records["case"] == 1), "status"] = "failed"
    runtimes = target_runtimes(best_so_far_gaps(_traces(), records, pd.Series({0: 1.0, 1: 1.0})))
    assert set(runtimes.loc[runtimes["method"] == "lm", "case"]) == {0}
    fig = figures.figure_runtime_ecdf(_traces(), records, pd.Series({0: 1.0, 1: 1.0}))
    shares = [line.get_ydata() for line in fig.axes[0].get_lines() if len(line.get_ydata()) > 2]
    assert max(max(y) for y in shares) <= 0.5 + 1e-12  # lm reaches every target in 1 of its 2 cases at most


def test_the_critical_difference_groups_are_the_pairs_no_verdict_decides():
    class Made:  # the three fields of a Verdicts the figure reads
        ranks = pd.DataFrame({"rank": [1.0, 2.0, 3.0]}, index=["a", "b", "c"])
        pairs = pd.DataFrame([{"method": "a", "other": "b", "verdict": EQUIVALENT},
                              {"method": "a", "other": "c", "verdict": WORSE},
                              {"method": "b", "other": "c", "verdict": UNDECIDED}])

    ranks, joined = figures._verdict_groups(Made(), ["a", "b", "c"], {"a": "A", "b": "B", "c": "C"})
    assert ranks.to_dict() == {"A": 1.0, "B": 2.0, "C": 3.0}
    assert joined.loc["A", "B"] == joined.loc["B", "C"] == 1.0 and joined.loc["A", "C"] == joined.loc["C", "A"] == 0.0
