"""The generic two-stage combinator: budget split, hand-over, joined trace and counts."""

from dataclasses import dataclass, field

import pytest
import torch

from optimizers import FAILED, Cascade, Progress, StopRule, make
from optimizers.testing import synthetic_problem


@dataclass(frozen=True)
class FixedSteps:
    """Moves x0 by ``shift`` per iteration for all of its budget; remembers what it was given."""

    shift: float
    seen: list = field(default_factory=list, compare=False)
    capabilities = frozenset({"stochastic"})

    def minimize(self, problem, x0, stop, generator):
        self.seen.append((x0.clone(), stop.max_iter))
        progress = Progress(problem, StopRule(tol=0.0, max_iter=stop.max_iter), x0)
        x = x0
        while True:
            x = problem.clip(x + self.shift * (problem.x0 - x0 + 1e-3))
            if progress.record(x, float(problem.loss(x[None])[0])):
                return progress.result()


@pytest.fixture(scope="module")
def problem():
    return synthetic_problem(n_train=24, n_val=8)[0]


def test_hand_over_budget_trace_and_counts(problem):
    first, second = FixedSteps(0.5), FixedSteps(-0.25)
    cascade = Cascade(first, second)
    result = cascade.minimize(problem.fresh(), problem.x0, StopRule(max_iter=60), torch.Generator())
    (start, budget_1), = first.seen
    (handed, budget_2), = second.seen
    assert (budget_1, budget_2) == (30, 30)  # the paper's 30 + 30
    assert torch.equal(start, problem.x0)
    alone = FixedSteps(0.5).minimize(problem.fresh(), problem.x0, StopRule(max_iter=30), torch.Generator())
    assert torch.equal(handed, alone.x)  # the second stage starts at the first stage's best
    assert result.stages == (30, 30) and result.iterations == 60
    assert result.trace.shape == (61, problem.p) and torch.equal(result.trace[30], alone.x)
    assert result.message.startswith("stage 1: ") and "; stage 2: " in result.message
    assert result.residual_evals == 2 * alone.residual_evals


def test_split_and_capabilities():
    assert Cascade(FixedSteps(1), FixedSteps(1), split=0.25).budgets(StopRule(max_iter=60)) == (15, 45)
    assert Cascade(FixedSteps(1), FixedSteps(1)).budgets(StopRule(max_iter=3)) == (2, 1)
    with pytest.raises(ValueError, match="at least 2 iterations"):
        Cascade(FixedSteps(1), FixedSteps(1)).budgets(StopRule(max_iter=1))
    with pytest.raises(ValueError, match="split must be in"):
        Cascade(FixedSteps(1), FixedSteps(1), split=1.0)
    assert make("lm>bipso").capabilities == {"stochastic"}  # exact only if the second stage is
    assert make("bipso>lm").capabilities == {"stochastic", "exact"}
    assert "anytime" in make("pso").capabilities and make("pso>bipso").capabilities == {"stochastic"}  # stages split


def test_failed_first_stage_stops_the_cascade(problem):
    @dataclass(frozen=True)
    class Fails:
        capabilities = frozenset()

        def minimize(self, problem, x0, stop, generator):
            progress = Progress(problem, stop, x0)
            progress.record(torch.full_like(x0, float("nan")), float("nan"))
            return progress.result()

    second = FixedSteps(0.1)
    result = Cascade(Fails(), second).minimize(problem.fresh(), problem.x0, StopRule(), torch.Generator())
    assert result.status == FAILED and second.seen == []
