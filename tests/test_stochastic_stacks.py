"""The stack forms of the stochastic refiners `bas` and `icmaes`: each problem of a stack draws what it draws alone
and gets the result it gets alone, to rounding (1e-9 relative), stops under its own rule and is frozen from then on;
so for the robust loss, frames of different ranks, and several stop rules served by one run."""

import pytest
import torch

from optimizers import make
from optimizers.problem import Problem, StopRule
from optimizers.robust import RobustLoss
from optimizers.run import run_rules, run_stack
from optimizers.stack import ProblemStack, own_normal_draws
from optimizers.testing import stack_differences, synthetic_stack

TOLERANCES = {"bas": 1e-2, "bas:directions=3": 3e-2, "icmaes:stop_patience=2": 0.1,
              "icmaes:elitist=false,stop_patience=2": 0.1}
"""Short runs whose four problems stop at different iterations (mm², at most 12 iterations), so that the freezing
of a finished problem is tested."""
STOP = StopRule(tol=1e-3, max_iter=12)


def test_each_problem_draws_its_own_normal_numbers():
    """``own_normal_draws``: problem k's numbers are what its generator gives alone for its own shape, zero past it;
    an inactive problem's generator is not drawn from."""
    generators = [torch.Generator().manual_seed(seed) for seed in (1, 2, 3)]
    like = torch.zeros(1, dtype=torch.float64)
    draws = own_normal_draws(generators, [(2, 3), (2, 3), (1, 2)], [True, False, True], like)
    assert draws.shape == (3, 2, 3) and not draws[1].any()
    assert torch.equal(draws[0], torch.randn(2, 3, generator=torch.Generator().manual_seed(1), dtype=torch.float64))
    assert torch.equal(draws[2, :1, :2], torch.randn(1, 2, generator=torch.Generator().manual_seed(3),
                                                     dtype=torch.float64))
    assert not draws[2, 1:].any() and not draws[2, :, 2:].any()
    assert torch.equal(generators[1].get_state(), torch.Generator().manual_seed(2).get_state())


def stacked_and_alone(spec: str, problems: list[Problem], model, stop: StopRule = STOP) -> None:
    """``minimize_stack`` on ``problems`` (seeds 0, 1, ...) against ``minimize`` on each alone: the same counts,
    iterations and status, the traces to 1e-9 relative, and each generator left where its run alone leaves it."""
    method = make(spec)
    alone, left, counts = [], [], []
    for k, problem in enumerate(problems):
        generator, isolated = torch.Generator().manual_seed(k), problem.fresh()
        alone.append(method.minimize(isolated, isolated.x0, stop, generator))
        left.append(generator.get_state())
        counts.append(isolated.counts)
    members = [problem.fresh() for problem in problems]
    stack = ProblemStack.of(members, model)
    generators = [torch.Generator().manual_seed(k) for k in range(len(members))]
    stacked = method.minimize_stack(stack, stack.x0, stop, generators)
    for k, (one, other) in enumerate(zip(stacked, alone)):
        assert stack_differences(one, other) == [], (spec, k)
        assert torch.equal(generators[k].get_state(), left[k]), (spec, k)
        assert members[k].counts == counts[k], (spec, k)


@pytest.mark.parametrize("spec", [*TOLERANCES, "bas:start_scale=covariance", "icmaes:start_scale=covariance"])
def test_the_stack_is_the_loop(spec):
    """Four synthetic problems (that stop at different iterations, but for the covariance frames, which stop at
    once from the nominal start), with the stacked model (one kernel call) and with the looped members, and with the
    robust loss."""
    problems, model = synthetic_stack((11, 12, 13, 14))
    stop = StopRule(tol=TOLERANCES.get(spec, 1e-3), max_iter=12)
    iterations = {make(spec).minimize(problem.fresh(), problem.x0, stop, torch.Generator().manual_seed(k)).iterations
                  for k, problem in enumerate(problems)}
    assert len(iterations) > 1 or spec not in TOLERANCES, "the problems must stop at different iterations"
    for stack_model in (model, None):
        stacked_and_alone(spec, problems, stack_model, stop)
    robust = RobustLoss("soft_l1", 0.15)
    stacked_and_alone(spec, [robust.problem(problem) for problem in problems], robust.stacked(model), stop)


def linear_problem(columns: int, seed: int) -> Problem:
    """A linear least-squares problem in 4 parameters whose design has only its first ``columns`` columns: its
    covariance frame has ``columns`` coordinates."""
    gen = torch.Generator().manual_seed(seed)
    design = torch.randn(30, 4, generator=gen, dtype=torch.float64)
    design[:, columns:] = 0.0
    target = torch.randn(30, generator=gen, dtype=torch.float64)
    wide = torch.full((4,), 1e3, dtype=torch.float64)
    return Problem(("a", "b", "c", "d"), ("length",) * 4, -wide, wide, torch.zeros(4, dtype=torch.float64),
                   lambda x: x @ design.T - target, lambda x: design.expand(x.shape[0], -1, -1))


@pytest.mark.parametrize("spec", ["bas:start_scale=covariance", "icmaes:start_scale=covariance"])
def test_frames_of_different_ranks_share_a_stack(spec):
    """Covariance frames of 4, 2 and 3 coordinates (and CMA-ES populations of 8, 6 and 7) in one stack."""
    stacked_and_alone(spec, [linear_problem(4, 0), linear_problem(2, 1), linear_problem(3, 2)], None)


@pytest.mark.parametrize("spec", ["bas", "icmaes:start_scale=covariance"])
def test_one_stacked_run_serves_every_stop_rule(spec):
    """:func:`run_stack` with three rules (one anytime run per problem of the stack) gives each problem what
    :func:`run_rules` gives it alone, bar the seconds."""
    problems, model = synthetic_stack((21, 22, 23))
    stops = (STOP, StopRule.relative(max_iter=20), StopRule.fixed_budget(budget=20_000))
    method = make(spec)
    stacked = run_stack(method, problems, stops, [0, 1, 2], model=model)
    for k, problem in enumerate(problems):
        for stop, one, other in zip(stops, stacked[k], run_rules(method, problem, stops, seed=k)):
            assert (one.status, one.counts) == (other.status, other.counts), (k, stop.rule)
            assert one.result is not None and other.result is not None
            assert stack_differences(one.result, other.result) == [], (k, stop.rule)
