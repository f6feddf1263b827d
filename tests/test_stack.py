"""optimizers.stack: a stack of problems evaluates only its active members, stacked or looped alike."""

import pytest
import torch

from optimizers.stack import ProblemStack, own_draws
from optimizers.testing import synthetic_stack


def test_an_inactive_problem_is_neither_evaluated_nor_counted():
    """With ``active``, the stacked model runs on the sub-stack of the active problems (their rows are what the
    whole stack gives them, to 1e-12), the others' rows are zero and their counters stay; the looped path agrees."""
    problems, model = synthetic_stack((41, 42, 43))
    x = torch.stack([problem.x0 for problem in problems])[:, None].repeat(1, 2, 1)  # (K, 2, p)
    x[:, 1] += 0.01
    whole = ProblemStack.of([problem.fresh() for problem in problems], model)
    full_r, full_jac = whole.linearize(x)
    for stack_model in (model, None):
        stack = ProblemStack.of([problem.fresh() for problem in problems], stack_model)
        active = [True, False, True]
        r = stack.residuals(x, active)
        res, jac = stack.linearize(x, active)
        for k in (0, 2):
            assert torch.allclose(r[k], full_r[k], rtol=1e-12, atol=1e-12)
            assert torch.allclose(jac[k], full_jac[k], rtol=1e-12, atol=1e-12)
        assert not r[1].any() and not res[1].any() and not jac[1].any()
        counts = [problem.counts for problem in stack.problems]
        assert counts[1].residuals == counts[1].jacobians == counts[1].poses == 0
        assert counts[0].residuals == counts[2].residuals == 4 and counts[0].jacobians == 2
        rows = stack.restricted(torch.tensor([3, 5]))
        assert rows.loss(x, [False, True, False]).shape == (3, 2)
        assert stack.problems[1].counts.residuals == 2 and stack.problems[0].counts.residuals == 4
        with pytest.raises(ValueError, match="no active problem"):
            stack.residuals(x, [False, False, False])


def test_each_problem_draws_from_its_own_generator():
    """``own_draws``: problem k's numbers are what its generator gives alone; an inactive one's is not drawn."""
    generators = [torch.Generator().manual_seed(seed) for seed in (1, 2, 3)]
    like = torch.zeros(1, dtype=torch.float64)
    draws = own_draws(generators, (4, 2), [True, False, True], like)
    assert draws.shape == (3, 4, 2) and not draws[1].any()
    assert torch.equal(draws[0], torch.rand(4, 2, generator=torch.Generator().manual_seed(1), dtype=torch.float64))
    assert torch.equal(generators[1].get_state(), torch.Generator().manual_seed(2).get_state())


def test_a_stack_that_raises_runs_its_problems_alone_and_says_so():
    """A batched method whose ``minimize_stack`` raises: :func:`run_stack` warns (``StackFallback``, naming the
    method and the error) and gives every problem what it gets alone, so the run is slower, never wrong."""
    from dataclasses import dataclass

    from optimizers import make
    from optimizers.problem import StopRule
    from optimizers.run import StackFallback, run_rules, run_stack

    ekf = make("ekf")

    @dataclass(frozen=True)
    class BrokenStack:
        name = "broken-stack"
        capabilities = frozenset({"batched", "anytime"})

        def minimize(self, problem, x0, stop, generator):
            return ekf.minimize(problem, x0, stop, generator)

        def minimize_stack(self, stack, x0, stop, generators):
            raise RuntimeError("no stack today")

    problems, model = synthetic_stack((51, 52))
    stop = StopRule(tol=1e-4, max_iter=5)
    with pytest.warns(StackFallback, match="broken-stack on a stack of 2 problems failed: .*no stack today"):
        stacked = run_stack(BrokenStack(), problems, (stop,), [0, 1], model=model)
    for problem, seed, outcomes in zip(problems, (0, 1), stacked):
        alone = run_rules(BrokenStack(), problem, (stop,), seed)[0]
        assert outcomes[0].status == alone.status and outcomes[0].result is not None and alone.result is not None
        assert torch.allclose(outcomes[0].result.x, alone.result.x, rtol=1e-12, atol=1e-12)


def test_a_restricted_problem_builds_its_rows_model_when_first_evaluated():
    """``Problem.restricted`` defers ``restrict_fn(rows)`` to the first evaluation (a filter's one-row stacks are
    evaluated through the stacked model, their members never), and a subset without a Jacobian or a joint
    linearisation of its own gets forward-mode autodiff of its residuals, counted as the full problem counts them."""
    from optimizers.problem import Problem

    target = torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64)
    built = []

    def restrict(rows):
        built.append(rows)
        return (lambda x: (x.square() - target)[:, rows]), None, None

    problem = Problem(names=("a", "b", "c"), kinds=("length",) * 3, lower=-torch.ones(3, dtype=torch.float64),
                      upper=torch.ones(3, dtype=torch.float64), x0=torch.zeros(3, dtype=torch.float64),
                      residual_fn=lambda x: x.square() - target, restrict_fn=restrict)
    sub = problem.restricted(torch.tensor([0, 2]))
    assert built == []
    x = torch.tensor([[0.5, -0.25, 0.75]], dtype=torch.float64)
    r, jac = sub.linearize(x)
    assert len(built) == 1
    assert torch.allclose(r, torch.tensor([[0.25 - 1.0, 0.5625 - 3.0]], dtype=torch.float64), rtol=0, atol=1e-15)
    expected = torch.tensor([[[1.0, 0.0, 0.0], [0.0, 0.0, 1.5]]], dtype=torch.float64)  # d(x²)/dx = 2x on rows 0, 2
    assert torch.allclose(jac, expected, rtol=0, atol=1e-15)
    assert torch.allclose(sub.jacobian(x), expected, rtol=0, atol=1e-15) and len(built) == 1
    counts = problem.counts
    assert (counts.residuals, counts.jacobians, counts.poses, counts.jacobian_rows) == (1, 2, 2, 4)
