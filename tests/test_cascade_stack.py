"""Two-stage methods on a stack of problems (optimizers.run.run_stack, Cascade.minimize_stack): each stage that is
batched runs on the stack, the other problem by problem, and every problem gets what it gets alone, deterministic or
stochastic (each problem draws from its own generator what it would draw alone)."""

import time
from dataclasses import dataclass, field

import pytest
import torch

from optimizers import Cascade, StopRule, make
from optimizers.robust import RobustLoss, robust_problem
from optimizers.run import StackFallback, run_rules, run_stack, runs_stacked
from optimizers.stack import BATCHED, ProblemStack
from optimizers.testing import stack_differences, synthetic_stack

STOPS = (StopRule(tol=1e-4, max_iter=12), StopRule.relative(max_iter=16), StopRule.fixed_budget(budget=60_000))
"""The bench's three rules, short: the problems and the rules stop the stages at different iterations."""


@dataclass(frozen=True)
class Looped:
    """``method`` with its capabilities but ``batched``: a stage that the bench loops over the problems."""

    method: object
    name = "looped"

    @property
    def capabilities(self) -> frozenset[str]:
        return self.method.capabilities - {BATCHED}

    def minimize(self, problem, x0, stop, generator):
        return self.method.minimize(problem, x0, stop, generator)


@dataclass(frozen=True)
class Spied:
    """A batched ``method`` that notes the size of every stack it is given and its generators' seeds (``raises``: its
    stacks fail)."""

    method: object
    raises: bool = False
    stacks: list = field(default_factory=list, compare=False)
    seeds: list = field(default_factory=list, compare=False)
    name = "spied"

    @property
    def capabilities(self) -> frozenset[str]:
        return self.method.capabilities

    def minimize(self, problem, x0, stop, generator):
        return self.method.minimize(problem, x0, stop, generator)

    def minimize_stack(self, stack, x0, stop, generators):
        self.stacks.append(stack.size)
        self.seeds.append([generator.initial_seed() for generator in generators])
        if self.raises:
            raise RuntimeError("no stack today")
        return self.method.minimize_stack(stack, x0, stop, generators)


SWARM = "pso:swarm_size=16"
CASCADES = {
    "ekf>pso": lambda: Cascade(make("ekf"), Spied(make(SWARM))),
    "ekf>bipso": lambda: Cascade(make("ekf"), Spied(make("bipso:swarm_size=16,interpolated_points=24"))),
    "looped ekf>pso": lambda: Cascade(Looped(make("ekf")), Spied(make(SWARM))),
    "pso>ekf": lambda: Cascade(Spied(make(SWARM)), make("ekf")),  # a stochastic first stage: one run per rule
    "ekf>looped pso": lambda: Cascade(make("ekf"), Looped(make(SWARM))),
}


@pytest.fixture(scope="module")
def stack():
    return synthetic_stack((21, 22, 23))


def assert_outcomes_are_alone(cascade, problems, stacked, seeds, label):
    """Each problem's stacked outcomes are :func:`run_rules`' on it alone: status, counts and result to 1e-9."""
    for k, (problem, seed) in enumerate(zip(problems, seeds)):
        for stop, one, other in zip(STOPS, stacked[k], run_rules(cascade, problem, STOPS, seed)):
            assert (one.status, one.counts) == (other.status, other.counts), (label, k, stop.rule)
            assert one.result is not None and other.result is not None
            assert stack_differences(one.result, other.result) == [], (label, k, stop.rule)
            assert one.result.stages == other.result.stages and len(one.result.stages) == 2


def test_a_cascade_runs_stacked_where_either_stage_is_batched():
    assert runs_stacked(make("ekf>pso")) and runs_stacked(make("pso>ekf")) and runs_stacked(make("lm>bipso"))
    assert runs_stacked(Cascade(Looped(make("ekf")), make("pso")))
    assert not runs_stacked(Cascade(Looped(make("ekf")), Looped(make("pso"))))
    assert not runs_stacked(Cascade(Looped(make("ekf")), make("ekf>pso")))  # a cascade is no batched stage
    assert BATCHED not in make("ekf>pso").capabilities  # the cascade itself declares no stack form


SLOW_CASCADES = ("pso>ekf", "looped ekf>pso")  # 5-9 s each here: the slow set (the quick set keeps the others)


@pytest.mark.parametrize("name", [pytest.param(name, marks=pytest.mark.slow) if name in SLOW_CASCADES else name
                                  for name in CASCADES])
@pytest.mark.parametrize("stacked_model", [True, pytest.param(False, marks=pytest.mark.slow)],
                         ids=["stacked model", "looped model"])  # the looped members: the slow set
def test_the_stacked_cascade_is_its_loop(name, stacked_model, stack):
    """Under three rules, each problem's outcomes from the stack are its own alone (to 1e-9: the same draws, from its
    own generator, for a stochastic stage); a batched stage ran on stacks of all three problems (the first stage once
    for every rule where it is anytime and deterministic, else once per rule; a second stage once per rule)."""
    problems, model = stack
    cascade = CASCADES[name]()
    seeds = [0, 1, 2]
    outcomes = run_stack(cascade, problems, STOPS, seeds, model=model if stacked_model else None)
    assert_outcomes_are_alone(cascade, problems, outcomes, seeds, name)
    for stage in (cascade.first, cascade.second):
        if isinstance(stage, Spied):
            assert stage.stacks == [3] * len(STOPS), stage.stacks  # stochastic stages: one stack per rule


def test_the_repeats_of_a_case_share_a_deterministic_first_stage(stack):
    """Repeats (``--repeats``: one problem object, a seed each) of a cascade whose first stage is deterministic: the
    first stage runs once per problem (a stack of 2 for 2 problems × 2 repeats), a stochastic first stage once per
    repeat (4), and every repeat's outcomes are its own alone, its seconds counting the first stage it would pay
    alone."""
    problems, model = stack
    repeated = [problems[0]] * 2 + [problems[1]] * 2
    seeds = [0, 1, 2, 3]
    index = torch.tensor([0, 0, 1, 1])
    for first, runs in ((Spied(make("ekf")), [2]), (Spied(make(SWARM)), [4] * len(STOPS))):
        second = Spied(make(SWARM))
        cascade = Cascade(first, second)
        outcomes = run_stack(cascade, repeated, STOPS, seeds, model=model.problems(index))
        assert first.stacks == runs, first.stacks
        assert second.seeds == [seeds] * len(STOPS)  # each repeat's second stage draws from its own generator
        assert_outcomes_are_alone(cascade, repeated, outcomes, seeds, type(first.method).__name__)


@pytest.mark.slow
def test_a_robust_stacked_cascade_is_its_loop(stack):
    """The robust loss (``--loss soft_l1``): the problems' robust residuals and the stacked model's agree, and so do
    the stacked outcomes and the looped ones."""
    problems, model = stack
    loss = RobustLoss("soft_l1", 0.05)
    robust = [robust_problem(problem, "soft_l1", 0.05) for problem in problems]
    cascade = CASCADES["ekf>pso"]()
    outcomes = run_stack(cascade, robust, STOPS, [3, 4, 5], model=loss.stacked(model))
    assert_outcomes_are_alone(cascade, robust, outcomes, [3, 4, 5], "robust")


def test_a_second_stack_that_raises_runs_its_second_stages_alone(stack):
    """A second stage whose stack raises: a warning per rule, and each problem's second stage alone from its
    hand-over, which is what it gets alone."""
    problems, model = stack
    cascade = Cascade(make("ekf"), Spied(make(SWARM), raises=True))
    with pytest.warns(StackFallback, match="spied on a stack of 3 problems failed: .*no stack today"):
        outcomes = run_stack(cascade, problems, STOPS, [0, 1, 2], model=model)
    assert cascade.second.stacks == [3] * len(STOPS)
    assert_outcomes_are_alone(cascade, problems, outcomes, [0, 1, 2], "fallback")


def test_the_seconds_of_a_stacked_cascade_share_its_cpu_time(stack):
    """Each outcome's seconds are its first stage's share plus its second stage's share of their stacks; over the
    problems, one rule's seconds add up to at most the CPU time of the whole call."""
    problems, model = stack
    cascade = CASCADES["ekf>pso"]()
    start = time.process_time()
    outcomes = run_stack(cascade, problems, STOPS, [0, 1, 2], model=model)
    spent = time.process_time() - start
    for rule in range(len(STOPS)):
        seconds = [own[rule].seconds for own in outcomes]
        assert all(value > 0 for value in seconds) and sum(seconds) <= spent


@pytest.mark.parametrize("name", ["ekf>pso", "looped ekf>pso", "pso>ekf"])
def test_minimize_stack_of_a_cascade_is_minimize_alone(name, stack):
    """:meth:`Cascade.minimize_stack`: problem ``k``'s result is :meth:`Cascade.minimize` on it alone with its own
    generator; the second stage runs on the stack of the problems whose first stage did not fail."""
    problems, model = stack
    cascade = CASCADES[name]()
    stop = StopRule(tol=1e-4, max_iter=16)
    members = [problem.fresh() for problem in problems]
    on_stack = ProblemStack.of(members, model)
    stacked = cascade.minimize_stack(on_stack, on_stack.x0, stop, [torch.Generator().manual_seed(k) for k in range(3)])
    for k, problem in enumerate(problems):
        alone = cascade.minimize(problem.fresh(), problem.x0, stop, torch.Generator().manual_seed(k))
        assert stack_differences(stacked[k], alone) == [], (name, k)


def test_a_methods_run_gives_the_two_stage_methods_whose_first_stage_it_is_their_first_stages(stack):
    """``run_stack_and_first_stages``: one run of EKF on the stack gives EKF's own outcomes (those of its run alone,
    to 1e-9) and every rule's share of the first stage of a cascade that starts with it; the cascade's repeats (one
    problem object, a seed each) then run their second stages from there, with the outcomes each gets alone (to
    1e-9), and the filter never runs again. A cascade whose first stage has other settings is not served."""
    from optimizers.run import run_stack_and_first_stages, shares_first_stage

    problems, model = stack
    first = Spied(make("ekf"))
    cascade = Cascade(first, Spied(make(SWARM)))
    assert shares_first_stage(first, cascade) and shares_first_stage(make("ekf"), make("ekf-icmaes"))
    assert not shares_first_stage(make("ekf:prior_fraction=0.2"), make("ekf-icmaes"))
    assert not shares_first_stage(make(SWARM), Cascade(make(SWARM), make("lm")))  # a stochastic first stage
    first_rules = tuple(cascade.stage_rules(stop)[0] for stop in STOPS)
    own, first_stages = run_stack_and_first_stages(first, problems, STOPS, [0, 1, 2], first_rules, model=model)
    assert first.stacks == [3] and first_stages is not None
    for k, (problem, outcomes) in enumerate(zip(problems, own)):
        for one, other in zip(outcomes, run_rules(make("ekf"), problem, STOPS, k)):
            assert (one.status, one.counts) == (other.status, other.counts)
            assert stack_differences(one.result, other.result) == []
    repeated = [problems[0]] * 2 + [problems[1], problems[2]]
    seeds = [0, 1, 2, 3]
    outcomes = run_stack(cascade, repeated, STOPS, seeds, model=model.problems(torch.tensor([0, 0, 1, 2])),
                         first_stages=first_stages)
    assert first.stacks == [3]  # the first stages were handed over: no filter ran
    assert cascade.second.seeds == [seeds] * len(STOPS)
    assert_outcomes_are_alone(cascade, repeated, outcomes, seeds, "handed over")
    assert first_stages.handed([problems[0].fresh()], first_rules, [torch.Generator()]) is None  # another problem
