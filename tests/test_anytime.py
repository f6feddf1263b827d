"""One run for every stop rule: anytime methods (optimizers.progress.ANYTIME, optimizers.run.run_rules)."""

import dataclasses
import time

import pytest
import torch

from bench.data.datasets import synthetic_dataset
from bench.experiment.cells import method_cell
from bench.experiment.harness import case_cells
from bench.experiment.protocol import Protocol, make_cases
from bench.storage.run_folder import CellStore
from optimizers import Progress, StopRule, register
from optimizers.run import CellLimits, one_run_for_rules, run_one, run_rules
from optimizers.testing import ConformanceChecks, outcome_differences, synthetic_problem

RULES = (StopRule(tol=0.0, max_iter=10), StopRule.relative(rtol=0.0, max_iter=40))  # stop at 10 and at 40


@pytest.fixture(scope="module")
def problem():
    return synthetic_problem(n_train=24, n_val=8)[0]


@dataclasses.dataclass(frozen=True)
class Walk:
    """A seeded walk down the gradient that keeps its best point (the search of the toy methods below): a step of
    ``radius`` (mm or rad) along the normalised gradient plus a seeded jitter, halved until the loss falls, so that
    every iteration records a true fall (the bench refuses a loss trace that is not the loss at ``x``); ``trouble``
    is called with the iteration before each step."""

    radius: float = 1e-3

    def trouble(self, iteration: int) -> None:
        pass

    def minimize(self, problem, x0, stop, generator):
        progress = Progress(problem, stop, x0)
        x = x0
        while True:
            self.trouble(progress.iteration + 1)
            r, jac = problem.linearize(x[None])
            gradient = jac[0].T @ r[0]
            jitter = 1e-3 * torch.randn(problem.p, generator=generator, dtype=x0.dtype)
            step = self.step(stop)
            while True:
                candidate = problem.clip(x - step * (gradient / gradient.norm() + jitter))
                loss = float(problem.loss(candidate[None])[0])
                if loss < progress.best_loss or step < 1e-12:
                    break
                step /= 2
            x = candidate
            if progress.record(x, loss):
                break
        return progress.result()

    def step(self, stop: StopRule) -> float:
        return self.radius


@register("test-anytime-walk", capabilities={"anytime", "stochastic"})
@dataclasses.dataclass(frozen=True)
class AnytimeWalk(Walk):
    """An honest anytime method."""


@register("test-anytime-liar", capabilities={"anytime", "stochastic"})
@dataclasses.dataclass(frozen=True)
class RuleDependentWalk(Walk):
    """Declares anytime, but its step shrinks with the rule's iteration cap: a search that depends on the rule."""

    def step(self, stop: StopRule) -> float:
        return self.radius * 10 / stop.max_iter


@register("test-anytime-two-progress", capabilities={"anytime", "stochastic"})
@dataclasses.dataclass(frozen=True)
class TwoProgress(Walk):
    """A warm-up stage with a Progress of its own before the walk: the walk's Progress is the second."""

    def minimize(self, problem, x0, stop, generator):
        Progress(problem, StopRule(max_iter=1), x0).result()
        return super().minimize(problem, x0, stop, generator)


@register("test-anytime-edits-result", capabilities={"anytime", "stochastic"})
@dataclasses.dataclass(frozen=True)
class EditsResult(Walk):
    """Adds to the message of its result: not Progress.result() as it is."""

    def minimize(self, problem, x0, stop, generator):
        result = super().minimize(problem, x0, stop, generator)
        return dataclasses.replace(result, message=result.message + f"; ended at {float(result.loss_trace[-1]):g}")


@dataclasses.dataclass(frozen=True)
class FailsLate(Walk):
    """Raises at iteration 20: after the first rule stopped it, before the second does."""

    def trouble(self, iteration: int) -> None:
        if iteration == 20:
            raise RuntimeError("lost at iteration 20")


@dataclasses.dataclass(frozen=True)
class HangsLate(Walk):
    """Hangs at iteration 20, until the cell's time limit."""

    def trouble(self, iteration: int) -> None:
        if iteration == 20:
            time.sleep(30)


def test_one_run_gives_each_rule_the_outcome_of_a_run_under_it_alone(problem):
    method = AnytimeWalk()
    shared = one_run_for_rules(method, problem, RULES, seed=3)
    assert shared is not None
    alone = [run_one(method, problem, stop, seed=3) for stop in RULES]
    assert [outcome.result.iterations for outcome in alone] == [10, 40]
    for one, other in zip(shared, alone):
        assert outcome_differences(one, other) == []
    assert shared[0].seconds < shared[1].seconds  # the first rule's time is up to where it stopped the run
    assert shared[0].counts.residuals == alone[0].counts.residuals < shared[1].counts.residuals


def test_the_kit_catches_a_method_whose_search_depends_on_the_rule():
    class Check(ConformanceChecks):
        spec = "test-anytime-liar"

    case = synthetic_problem(n_train=24, n_val=8)
    with pytest.raises(AssertionError, match="under the (relative|budget) rule"):
        Check().test_one_run_serves_every_stop_rule(RuleDependentWalk(), case)


def test_the_kit_passes_an_honest_anytime_method():
    class Check(ConformanceChecks):
        spec = "test-anytime-walk"

    Check().test_one_run_serves_every_stop_rule(AnytimeWalk(), synthetic_problem(n_train=24, n_val=8))


@pytest.mark.parametrize("method", [TwoProgress(), EditsResult()], ids=["two-progress", "edits-result"])
def test_a_run_that_cannot_serve_every_rule_is_run_rule_by_rule(problem, method):
    assert one_run_for_rules(method, problem, RULES, seed=3) is None
    outcomes = run_rules(method, problem, RULES, seed=3)
    for outcome, stop in zip(outcomes, RULES):
        assert outcome_differences(outcome, run_one(method, problem, stop, seed=3)) == []


def test_a_method_that_is_not_anytime_is_not_shared(problem):
    assert one_run_for_rules(FailsLate(), problem, RULES, seed=3) is None  # no capability


@pytest.mark.parametrize("method, limits, status", [(FailsLate(), CellLimits(), "failed"),
                                                    (HangsLate(), CellLimits(timeout=0.5), "timeout")],
                         ids=["raises", "hangs"])
def test_a_run_that_fails_late_keeps_the_rules_that_had_stopped_it(problem, method, limits, status, monkeypatch):
    monkeypatch.setattr(type(method), "capabilities", frozenset({"anytime"}), raising=False)
    first, second = run_rules(method, problem, RULES, seed=3, limits=limits)
    assert first.usable and outcome_differences(first, run_one(method, problem, RULES[0], seed=3, limits=limits)) == []
    assert second.status == status and second.result is None
    if status == "failed":
        assert "lost at iteration 20" in second.message
        assert outcome_differences(second, run_one(method, problem, RULES[1], seed=3, limits=limits)) == []


def _without_times(cell):
    return dataclasses.replace(cell, record=dataclasses.replace(cell.record, seconds=0.0),
                               traces=tuple(dataclasses.replace(t, seconds=0.0) for t in cell.traces))


def test_the_harness_records_of_a_shared_run_are_those_of_runs_rule_by_rule(tmp_path):
    """An anytime method's cells of every rule of a case come from one run and equal those of a run per rule (bar
    the times); a resume that holds some of them computes only the others."""
    dataset = synthetic_dataset()
    protocol = Protocol(cases=1, seed=1, rankings=(StopRule.relative(), StopRule.fixed_budget()))
    case = make_cases(len(dataset), protocol)[0]
    cells = case_cells(dataset, case, ["pso", "lm"], protocol, CellLimits())
    assert [(c.record.method, c.record.stop_rule) for c in cells] == [
        ("before", "paper"), ("pso", "paper"), ("lm", "paper"), ("pso", "relative"), ("lm", "relative"),
        ("pso", "budget"), ("lm", "budget")]
    for cell in cells[1:]:
        stop = next(s for s in protocol.stops if s.rule == cell.record.stop_rule)
        alone = method_cell(dataset, case, cell.record.method, protocol, CellLimits(), stop)
        assert _without_times(cell) == _without_times(alone), (cell.record.method, stop.rule)

    store = CellStore(tmp_path / "cells")
    store.directory.mkdir()
    store.put(cells[3])  # pso under the relative rule
    again = case_cells(dataset, case, ["pso"], protocol, CellLimits(), sink=store)
    assert [(c.record.method, c.record.stop_rule) for c in again] == [("before", "paper"), ("pso", "paper"),
                                                                      ("pso", "budget")]
    assert [_without_times(c) for c in again[1:]] == [_without_times(cells[1]), _without_times(cells[5])]


def test_a_first_stage_that_draws_from_the_generator_is_not_shared(problem):
    """``pso>lm``: PSO is anytime but draws from the generator, so how far it drew by each rule's stop is not
    known from one run; each rule gets a run of its own, with the outcome of a run under it alone."""
    from optimizers import make
    from optimizers.run import one_first_stage_for_rules

    method, stops = make("pso>lm"), (StopRule(max_iter=10), StopRule.relative(max_iter=40))
    assert one_first_stage_for_rules(method, problem, stops, seed=3) is None
    assert one_first_stage_for_rules(make("lm>pso"), problem, stops, seed=3) is not None
    for outcome, stop in zip(run_rules(method, problem, stops, seed=3), stops):
        assert outcome_differences(outcome, run_one(method, problem, stop, seed=3)) == []
