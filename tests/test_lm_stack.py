"""The LM family on a stack of problems (optimizers.bounded.descend): the batched bounded step is each problem's
step alone, bit for bit, and a stack whose problems stall, hit their budget, sit in other boxes, have robust or
masked residuals gives each problem what it gets alone (the conformance kit's stack checks cover plain problems)."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from optimizers import make
from optimizers.bounded import bounded_step, box_qp
from optimizers.problem import ParameterMask, StopRule
from optimizers.robust import RobustLoss
from optimizers.stack import ProblemStack
from optimizers.testing import stack_differences, synthetic_stack

SAME_RTOL = 1e-12
"""How far a problem's answer in a batch may lie from its answer alone: the same arithmetic (the dense kernels run
per problem, :func:`optimizers.bounded.each`), so on one machine they agree to the bit, but a tolerance states the
claim without tying it to the rounding of a CPU's vector units."""


def test_box_qp_of_a_batch_is_each_problem_s_alone():
    """Each problem of the batch runs its own active-set passes (4 to 10 here), and its answer does not
    depend on the others in the batch (to :data:`SAME_RTOL`)."""
    gen = torch.Generator().manual_seed(3)
    k, p = 6, 9
    root = torch.randn(k, p, p + 4, generator=gen, dtype=torch.float64)
    hessian = root @ root.mT + 0.1 * torch.eye(p, dtype=torch.float64)
    g = torch.randn(k, p, generator=gen, dtype=torch.float64) * 3
    spread = torch.linspace(0.05, 3.0, k, dtype=torch.float64)[:, None]  # from boxes that cut to ones that do not
    lo = -torch.rand(k, p, generator=gen, dtype=torch.float64) * spread
    hi = torch.rand(k, p, generator=gen, dtype=torch.float64) * 0.3
    lo[:, 0] = hi[:, 1] = 0.0  # on a bound at the start
    batch = box_qp(hessian, g, lo, hi)
    assert batch.shape == (k, p) and bool(((batch >= lo) & (batch <= hi)).all())
    for i in range(k):
        torch.testing.assert_close(batch[i], box_qp(hessian[i], g[i], lo[i], hi[i]), rtol=SAME_RTOL, atol=1e-15)
    torch.testing.assert_close(box_qp(hessian[2:4], g[2:4], lo[2:4], hi[2:4]), batch[2:4], rtol=SAME_RTOL, atol=1e-15)


def test_bounded_step_of_a_stack_is_each_problem_s_alone():
    """Problems whose eq. 9 step stays inside their box and problems whose step the box cuts, in one batch: each
    step is the problem's alone (to :data:`SAME_RTOL`)."""
    problems, model = synthetic_stack((1, 2, 3, 4))
    half = problems[0].by_kind(0.05, 0.005)
    boxes = [(p.x0 - half, p.x0 + half) if k % 2 else (p.lower, p.upper) for k, p in enumerate(problems)]
    lower, upper = torch.stack([box[0] for box in boxes]), torch.stack([box[1] for box in boxes])
    x = torch.stack([p.x0 for p in problems])  # (K, p)
    r, jac = (value[:, 0] for value in model.linearize(x[:, None]))
    mu = torch.tensor([5.0, 0.1, 1e-3, 20.0], dtype=torch.float64)
    step = bounded_step(jac, r, x, lower, upper, mu)
    for k in range(len(problems)):
        alone = bounded_step(jac[k], r[k], x[k], lower[k], upper[k], float(mu[k]))
        torch.testing.assert_close(step[k], alone, rtol=SAME_RTOL, atol=1e-15)
    inside = ((x + step >= lower - 1e-12) & (x + step <= upper + 1e-12)).all(dim=-1)
    assert bool(inside.all())


def assert_stack_is_the_loop(spec: str, members, model, stop: StopRule) -> list:
    """``spec`` on the stack of ``members`` (with ``model``, or looped where it is ``None``) gives each what it gets
    alone: results to the kit's tolerance, the same messages and the same counters. Returns the results alone."""
    optimizer = make(spec)
    alone = [optimizer.minimize(member.fresh(), member.x0, stop, torch.Generator()) for member in members]
    fresh = [member.fresh() for member in members]
    stack = ProblemStack.of(fresh, model)
    stacked = optimizer.minimize_stack(stack, stack.x0, stop, [torch.Generator() for _ in fresh])
    for k, (one, other) in enumerate(zip(stacked, alone)):
        assert stack_differences(one, other) == [], k
        assert one.message == other.message, k
        assert fresh[k].counts.residuals == other.residual_evals + 1  # the start's evaluation, then its own
    return alone


@pytest.mark.parametrize("spec", ["lm:max_retries=2", "amlm:max_retries=2", "vslm:max_retries=1"])
def test_a_stack_of_robust_problems_in_other_boxes_that_stall_apart_is_the_loop(spec):
    """Robust residuals through the stacked model (``RobustStackedModel``), every other problem in a tight box (its
    steps cut by the active-set solve), few retries: the problems stall or reach their budget at different
    iterations, each frozen from then on while the others go on."""
    problems, model = synthetic_stack((11, 12, 13, 14))
    loss = RobustLoss("soft_l1", 0.05)
    half = problems[0].by_kind(0.05, 0.005)
    members = [loss.problem(dataclasses.replace(p, lower=p.x0 - half, upper=p.x0 + half) if k % 2 else p)
               for k, p in enumerate(problems)]
    alone = assert_stack_is_the_loop(spec, members, loss.stacked(model), StopRule(tol=0.0, max_iter=25))
    assert len({result.iterations for result in alone}) > 1
    assert "stalled" in {result.status for result in alone}


@pytest.mark.parametrize("spec", ["lm", "amlm", "vslm"])
def test_a_stack_of_masked_problems_is_the_loop(spec):
    """Parameters held fixed (``--fix``): the stack has no stacked model and loops over the members' functions."""
    problems, _ = synthetic_stack((11, 12, 13))
    fixed = ("dalpha6", "dtheta6")
    members = [p.masked(ParameterMask(tuple(n not in fixed for n in p.names), p.x0)) for p in problems]
    alone = assert_stack_is_the_loop(spec, members, None, StopRule(tol=1e-6, max_iter=30))
    assert len({result.iterations for result in alone}) > 1
