"""M7 AMLM mechanism: eq. 11's momentum coefficient and eq. 10's corrected step."""

import math

import pytest
import torch

from optimizers.bounded import damped_step
from optimizers.methods.amlm import AdaptiveMomentumLM, error_reduction_ratio, momentum_coefficient
from optimizers.problem import Problem, StopRule
from optimizers.testing import synthetic_problem


def linear_problem(m: int = 12, p: int = 4, seed: int = 3) -> Problem:
    """``r = A x − b``: the LM model is exact, so every gain ratio is 1 and μ falls by 3 per step."""
    gen = torch.Generator().manual_seed(seed)
    a = torch.randn(m, p, generator=gen, dtype=torch.float64)
    b = torch.randn(m, generator=gen, dtype=torch.float64) * 10
    wide = torch.full((p,), 1e3, dtype=torch.float64)
    return Problem(
        tuple(f"da{i + 1}" for i in range(p)), ("length",) * p, -wide, wide, torch.zeros(p, dtype=torch.float64),
        lambda x: x @ a.T - b, lambda x: a.expand(x.shape[0], m, p),
    )


@pytest.mark.parametrize("rho, expected", [(1.0, 0.95), (0.0, 0.95 * math.exp(-0.6)), (0.5, 0.95 * math.exp(-0.3))])
def test_momentum_coefficient_follows_eq_11(rho, expected):
    rho_k = torch.tensor(rho, dtype=torch.float64)
    assert float(momentum_coefficient(rho_k, alpha=0.6, gamma_max=0.95)) == pytest.approx(expected, rel=1e-15)


def test_error_reduction_ratio_is_the_relative_fall_of_eq_12():
    previous = torch.tensor([4.0, 4.0, 0.0], dtype=torch.float64)
    loss = torch.tensor([1.0, 4.0, 0.0], dtype=torch.float64)
    assert error_reduction_ratio(previous, loss).tolist() == [0.75, 0.0, 0.0]


def test_applied_steps_combine_previous_and_current_lm_step_as_eq_10():
    problem = linear_problem()
    amlm = AdaptiveMomentumLM()
    result = amlm.minimize(problem, problem.x0, StopRule(tol=0.0, max_iter=3), torch.Generator())
    xs, losses = result.trace, result.loss_trace
    assert bool((losses[1:] < losses[:-1]).all()), "every step must be accepted for the trace to be the iterates"
    jac = problem.jacobian(xs[:1])[0]
    previous_step = torch.zeros(problem.p, dtype=torch.float64)  # Δx_0 = 0
    previous_loss, mu = float(losses[0]), amlm.mu0  # x_{−1} = x_0, so ρ_1 = 0
    for k in range(3):
        rho = (previous_loss - float(losses[k])) / previous_loss
        gamma = amlm.gamma_max * math.exp(-amlm.alpha * abs(rho - 1.0))
        r = problem.residuals(xs[k : k + 1])[0]
        expected = gamma * previous_step + (1.0 - gamma) * damped_step(jac, r, mu)
        torch.testing.assert_close(xs[k + 1] - xs[k], expected, rtol=1e-10, atol=1e-12)
        previous_step, previous_loss, mu = expected, float(losses[k]), mu / 3.0  # gain ratio 1 → μ/3


def test_first_step_is_the_lm_step_shortened_by_one_minus_gamma_1():
    problem = linear_problem()
    result = AdaptiveMomentumLM().minimize(problem, problem.x0, StopRule(tol=0.0, max_iter=1), torch.Generator())
    lm_step = damped_step(problem.jacobian(problem.x0[None])[0], problem.residuals(problem.x0[None])[0], 5.0)
    torch.testing.assert_close(result.x - problem.x0, (1.0 - 0.95 * math.exp(-0.6)) * lm_step)


def test_momentum_steps_that_climb_are_rejected_and_every_iterate_descends():
    problem, _, _ = synthetic_problem()
    problem = problem.fresh()
    result = AdaptiveMomentumLM().minimize(problem, problem.x0, StopRule(tol=0.0, max_iter=20), torch.Generator())
    assert bool((result.loss_trace[1:] < result.loss_trace[:-1]).all())
    trials = problem.counts.residuals - 1  # one evaluation of the start, then one per trial step
    assert trials > result.iterations, "some momentum step should have been rejected on this case"
