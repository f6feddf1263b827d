"""The stop rules as a protocol choice: paper, relative, budget; the same for every method."""

import dataclasses

import pytest
import torch

from optimizers import Cascade, StopRule, make
from optimizers.problem import BUDGET, BUDGET_EVALS, BUDGET_RULES, BUDGET_SECONDS, CONVERGED, MAX_ITER, RELATIVE
from optimizers.run import run_one
from optimizers.testing import synthetic_problem


def test_the_paper_rule_is_absolute_so_its_verdict_depends_on_the_scale():
    falls = [10.0, 9.9995, 9.999]  # a fall of 5e-4 mm² per iteration
    assert StopRule().reason(falls) == CONVERGED
    scaled = [v * 1e-4 for v in falls]  # the same run on data 100 times more precise
    assert StopRule().reason(scaled[:2]) == CONVERGED  # stops on its first iteration whatever it achieved


@pytest.mark.parametrize("scale", [1e-6, 1.0, 1e6])
def test_the_relative_rule_gives_the_same_verdict_at_any_scale(scale):
    rule = StopRule.relative(rtol=1e-3, window=2)
    slow = [scale * v for v in (1.0, 0.9995, 0.9991, 0.9989)]  # falls 1.1e-3 over the last two
    fast = [scale * v for v in (1.0, 0.5, 0.25, 0.125)]
    assert rule.reason(slow[:3]) == CONVERGED  # 0.09 % over two iterations
    assert rule.reason(fast) is None
    assert StopRule.relative(rtol=1e-3, window=2, max_iter=3).reason(fast) == MAX_ITER


def test_the_relative_rule_ignores_a_methods_own_patience():
    rule = StopRule.relative(rtol=1e-2, window=1)
    assert rule.reason([1.0, 0.9999], patience=10) == CONVERGED
    assert StopRule(tol=1e-2).reason([1.0, 0.9999], patience=10) is None  # the paper rule honours it


def test_the_budget_rule_stops_on_the_spend_not_the_objective():
    rule = StopRule.fixed_budget(budget=1000)
    assert rule.reason([1.0, 1.0, 1.0], spent=999) is None
    assert rule.reason([1.0, 1.0], spent=1000) == MAX_ITER


@pytest.mark.parametrize("rule", [BUDGET, BUDGET_EVALS])
@pytest.mark.parametrize("spec", ["lm", "pso", "ekf", "lm>bipso"])
def test_every_method_spends_about_its_budget(spec, rule):
    """Under either count, a method stops within one iteration past its budget, the spend counted in the rule's
    unit: a Jacobian row its p columns (``budget``, the traces' ``cost``) or one (``budget-evals``)."""
    problem, _, _ = synthetic_problem(noise=0.05)
    budget = 20_000 if rule == BUDGET_EVALS else 200_000
    stop = StopRule.fixed_budget(budget=budget, rule=rule)
    outcome = run_one(make(spec), problem, stop, seed=0)
    assert outcome.usable, outcome.message
    counts = outcome.counts
    spent = stop.spend(counts.poses, counts.jacobian_rows, problem.p, 0.0)
    assert spent == (counts.cost if rule == BUDGET_EVALS else counts.poses + problem.p * counts.jacobian_rows)
    # stalled early (lm) is allowed; a cascade whose first stage stalled keeps only its second stage's share
    floor = budget if len(outcome.result.stages) == 1 else stop.split(0.5)[1].budget
    assert floor <= spent or outcome.result.status != MAX_ITER
    weighted = counts.poses + problem.p * counts.jacobian_rows  # the traces' cost: a Jacobian row as its p columns
    last = outcome.result.costs[-1] - outcome.result.costs[-2]  # in that unit, at least the rule's own
    assert spent <= budget + last + 10 * problem.p * 96  # at most one iteration past the budget
    assert outcome.result.costs[-1] <= weighted and outcome.result.costs[-1] >= 0.5 * weighted


def test_counting_a_jacobian_row_as_its_columns_charges_the_derivative_methods_not_the_swarm():
    """The same budget number in the two counts: the swarm, which evaluates residuals only, gets the same
    iterations; the LM, whose Jacobian rows now cost p each, fewer. The defaults give the swarm at least five times
    the iterations of the former count (:data:`optimizers.stop.WEIGHTED_BUDGET`)."""
    problem, _, _ = synthetic_problem(noise=0.05)
    iterations = {}
    for spec in ("pso", "lm"):
        for rule in (BUDGET, BUDGET_EVALS):
            stop = StopRule.fixed_budget(budget=40_000, rule=rule)
            iterations[spec, rule] = run_one(make(spec), problem.fresh(), stop, seed=0).result.iterations
    assert iterations["pso", BUDGET] == iterations["pso", BUDGET_EVALS]
    assert iterations["lm", BUDGET] < iterations["lm", BUDGET_EVALS]
    swarm = lambda rule: run_one(make("pso"), problem.fresh(), StopRule.fixed_budget(rule=rule), seed=0)  # noqa: E731
    assert swarm(BUDGET).result.iterations >= 5 * swarm(BUDGET_EVALS).result.iterations


def test_the_seconds_budget_stops_on_the_clock_and_every_rule_reads_back_its_description():
    seconds = StopRule.fixed_budget(rule=BUDGET_SECONDS, budget=0.5)
    assert seconds.reason([1.0, 0.5], spent=0.4) is None and seconds.reason([1.0, 0.5], spent=0.6) == MAX_ITER
    assert seconds.spend(10, 10, 27, 0.25) == 0.25 and "not reproducible" in seconds.sentence()
    for rule in (StopRule(), StopRule.relative(), *(StopRule.fixed_budget(rule=r) for r in BUDGET_RULES)):
        assert StopRule.from_description(rule.describe()) == rule
    assert StopRule.fixed_budget().describe()["unit"] == "jacobian-weighted"
    with pytest.raises(ValueError, match="whole evaluations"):
        StopRule.fixed_budget(budget=10.5)
    with pytest.raises(ValueError, match="has no unit"):
        StopRule.from_description({**StopRule.fixed_budget().describe(), "unit": "furlongs"})


def test_a_budget_rule_written_before_the_units_is_worded_as_the_count_it_was():
    from bench.reporting.report import _rule_sentence

    legacy = {"rule": "budget", "budget": 50_000, "max_iter": 100_000}
    assert _rule_sentence(legacy).startswith("budget rule in pose evaluations: 50,000")
    assert "Jacobian row its columns' worth" in _rule_sentence(StopRule.fixed_budget().describe())


def test_a_cascade_splits_iterations_and_pose_budget():
    first, second = Cascade(make("lm"), make("pso")).stage_rules(StopRule.fixed_budget(budget=10_000, max_iter=60))
    assert (first.budget, second.budget) == (5_000, 5_000) and (first.max_iter, second.max_iter) == (30, 30)
    first, second = StopRule.relative(max_iter=400).split(0.25)
    assert (first.max_iter, second.max_iter, first.rule) == (100, 300, RELATIVE)


def test_cost_and_time_traces_run_with_the_iterations():
    problem, _, _ = synthetic_problem()
    result = make("lm>pso").minimize(problem.fresh(), problem.x0, StopRule(max_iter=8), torch.Generator())
    assert len(result.costs) == len(result.times) == result.iterations + 1
    assert list(result.costs) == sorted(result.costs) and list(result.times) == sorted(result.times)


def test_the_relative_rule_lets_lm_reach_the_noise_floor_where_the_paper_rule_stops_early():
    """Data with 0.01 mm noise: the paper's 1e-3 mm² is far above the final objective (1e-4 mm²)."""
    problem, val, truth = synthetic_problem(noise=0.01, seed=3)
    floor = run_one(make("lm"), problem, StopRule(tol=0.0, max_iter=200), seed=0).result
    paper = run_one(make("lm"), problem, StopRule(), seed=0).result
    relative = run_one(make("lm"), problem, StopRule.relative(), seed=0).result
    loss = lambda r: float(r.loss_trace[-1])  # noqa: E731
    assert loss(relative) <= 1.01 * loss(floor)
    assert paper.iterations < relative.iterations


def test_bad_rules_are_refused():
    with pytest.raises(ValueError, match="stop rule must be one of"):
        StopRule(rule="sometimes")
    with pytest.raises(ValueError, match="needs a positive, finite budget"):
        StopRule(rule=BUDGET)
    with pytest.raises(ValueError, match=r"rtol \(--rtol\) must be in"):
        StopRule.relative(rtol=float("nan"))
    assert dataclasses.replace(StopRule(), tol=0.5).tol == 0.5


def test_under_the_relative_rule_every_lm_family_method_reaches_the_noise_floor():
    """The issue's bar on the synthetic default: within 10 % of the validation RMSE that LM reaches
    with an unlimited budget (here: tol 0, 200 iterations), on the same cases."""
    from bench.data.datasets import synthetic_dataset
    from bench.experiment.harness import run_experiment
    from bench.experiment.protocol import Protocol
    from bench.records import frames

    data = synthetic_dataset()
    lm_family = ["lm", "amlm", "ukf-vslm", "lm-bas", "amlm-bipso"]
    relative = frames(run_experiment(data, lm_family, Protocol(cases=4, stop=StopRule.relative())))["records"]
    unlimited = frames(run_experiment(data, ["lm"], Protocol(cases=4, stop=StopRule(tol=0.0, max_iter=200))))
    floor = unlimited["records"].query("method == 'lm'")["rmse"].mean()
    means = relative.groupby("method")["rmse"].mean()
    for method in lm_family:
        assert means[method] <= 1.10 * floor, (method, means[method], floor)
    assert means["before"] > 10 * floor


def test_the_cli_names_every_stop_rule():
    from bench.cli.options import STOP_CAPS
    from optimizers.problem import STOP_RULES

    assert tuple(STOP_CAPS) == STOP_RULES


def test_a_non_finite_candidate_fails_and_a_huge_finite_one_does_not():
    """:meth:`Progress.record` fails a run whose candidate holds a NaN or an infinity, whatever its loss; entries
    whose sum overflows (each finite) are not mistaken for it (the check's fast path sums the entries)."""
    from optimizers.problem import FAILED
    from optimizers.progress import Progress

    problem = synthetic_problem()[0]
    for bad in (float("nan"), float("inf")):
        progress = Progress(problem, StopRule(max_iter=10), problem.x0)
        x = problem.x0.clone()
        x[3] = bad
        assert progress.record(x, 1.0) and progress.status == FAILED and "non-finite" in progress.message
    progress = Progress(problem, StopRule(max_iter=10), problem.x0)
    assert not progress.record(torch.full_like(problem.x0, 1e308), 1e-9)
    assert progress.status is None and progress.best_loss == 1e-9
