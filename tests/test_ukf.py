"""M4's stages: the UKF's unscented transform and update, and VSLM's step-size search."""

import dataclasses

import pytest
import torch

from optimizers.bounded import damped_step
from optimizers.methods.ukf import (
    SigmaWeights,
    UnscentedKalmanFilter,
    project_in_metric,
    sigma_points,
    unscented_update,
)
from optimizers.methods.vslm import VariableStepLM
from optimizers.problem import Problem, StopRule
from optimizers.stack import ProblemStack
from optimizers.testing import synthetic_problem, synthetic_stack


def random_spd(n: int, seed: int) -> torch.Tensor:
    """A covariance with mm²-to-rad² spread of scales, like the parameter vector's."""
    gen = torch.Generator().manual_seed(seed)
    a = torch.randn(n, n, generator=gen, dtype=torch.float64)
    scale = torch.logspace(-3, 0, n, dtype=torch.float64)
    return scale[:, None] * (a @ a.T / n + torch.eye(n, dtype=torch.float64)) * scale[None, :]


def linear_problem(m: int = 10, p: int = 4, seed: int = 11) -> Problem:
    gen = torch.Generator().manual_seed(seed)
    a = torch.randn(m, p, generator=gen, dtype=torch.float64)
    b = torch.randn(m, generator=gen, dtype=torch.float64) * 5
    wide = torch.full((p,), 1e3, dtype=torch.float64)
    return Problem(tuple(f"da{i + 1}" for i in range(p)), ("length",) * p, -wide, wide,
                   torch.zeros(p, dtype=torch.float64), lambda x: x @ a.T - b, lambda x: a.expand(x.shape[0], m, p))


def update_one(problem: Problem, x: torch.Tensor, cov: torch.Tensor, weights: SigmaWeights, noise: float):
    """:func:`unscented_update` of one problem (a stack of one) from ``x: (p,)``, ``cov: (p, p)``; it must not fail."""
    x_new, cov_new, failures = unscented_update(ProblemStack.of([problem]), x[None], cov[None], weights,
                                                x.new_tensor([noise]), [True])
    assert failures == [""]
    return x_new[0], cov_new[0]


@pytest.mark.parametrize("n, alpha, kappa", [(27, 1e-3, 0.0), (5, 0.5, 1.0), (3, 1.0, 0.0)])
def test_weights_sum_to_one_and_follow_the_scaled_transform(n, alpha, kappa):
    w = SigmaWeights.scaled(n, alpha, 2.0, kappa)
    spread = alpha**2 * (n + kappa)  # n + λ
    lam = spread - n
    assert float(w.mean.sum()) == pytest.approx(1.0, abs=1e-9)
    assert float(w.cov.sum()) == pytest.approx(1.0 + 1.0 - alpha**2 + 2.0, abs=1e-9)
    assert float(w.mean[0]) == pytest.approx(lam / spread, rel=1e-12)
    assert float(w.cov[0] - w.mean[0]) == pytest.approx(1.0 - alpha**2 + 2.0, rel=1e-9)
    torch.testing.assert_close(w.mean[1:], torch.full((2 * n,), 1.0 / (2.0 * spread), dtype=torch.float64))
    torch.testing.assert_close(w.cov[1:], w.mean[1:])


@pytest.mark.parametrize("alpha", [1e-3, 0.5])
def test_sigma_points_reproduce_mean_and_covariance(alpha):
    n = 27
    cov = random_spd(n, seed=1)
    x = torch.linspace(-1.0, 1.0, n, dtype=torch.float64)  # DH deviations (scales 1e-3 … 1) …
    x[-3:] = torch.tensor([242.8, -454.5, 9.1], dtype=torch.float64)  # … and an anchor in mm (scale 1)
    w = SigmaWeights.scaled(n, alpha)
    points = sigma_points(x, torch.linalg.cholesky(cov), w.spread)  # (2n+1, n)
    assert points.shape == (2 * n + 1, n)
    textbook_mean = (w.mean[:, None] * points).sum(0)
    textbook_cov = ((w.cov[:, None] * (points - x)).T @ (points - x))
    torch.testing.assert_close(textbook_mean, x, rtol=0, atol=1e-9 * float(x.abs().max()) / alpha)
    torch.testing.assert_close(textbook_cov, cov, rtol=1e-8, atol=1e-12)
    mean, _, central_cov = w.moments(points, points)
    torch.testing.assert_close(mean, x, rtol=0, atol=1e-12)
    torch.testing.assert_close(central_cov, cov, rtol=1e-8, atol=1e-12)


def test_central_moments_equal_the_textbook_sums_for_a_nonlinear_map():
    n, alpha = 4, 0.7  # an α where the textbook sums are well conditioned
    w = SigmaWeights.scaled(n, alpha)
    factor = torch.linalg.cholesky(random_spd(n, seed=2))
    points = sigma_points(torch.tensor([0.3, -0.2, 0.5, 1.0], dtype=torch.float64), factor, w.spread)
    y = torch.stack([torch.sin(points).sum(1), points.square().sum(1), torch.exp(points[:, 0])], dim=1)  # (2n+1, 3)
    x_bar, y_bar = (w.mean[:, None] * points).sum(0), (w.mean[:, None] * y).sum(0)
    textbook = (w.cov[:, None] * (points - x_bar)).T @ (y - y_bar)
    mean_x, mean_y, cross = w.moments(points, y)
    torch.testing.assert_close(mean_x, x_bar)
    torch.testing.assert_close(mean_y, y_bar)
    torch.testing.assert_close(cross, textbook)


def test_update_of_a_linear_measurement_is_the_kalman_update():
    problem = linear_problem()
    a = problem.jacobian(problem.x0[None])[0]
    x, cov, noise = torch.tensor([0.5, -1.0, 2.0, 0.0], dtype=torch.float64), random_spd(4, seed=3), 0.3
    x_new, cov_new = update_one(problem, x, cov, SigmaWeights.scaled(4), noise)
    innovation_cov = a @ cov @ a.T + noise * torch.eye(a.shape[0], dtype=torch.float64)
    gain = cov @ a.T @ torch.linalg.inv(innovation_cov)
    r = problem.residuals(x[None])[0]
    torch.testing.assert_close(x_new, x - gain @ r, rtol=1e-7, atol=1e-9)
    torch.testing.assert_close(cov_new, cov - gain @ a @ cov, rtol=1e-7, atol=1e-12)


@pytest.mark.parametrize("tight", [False, True])
def test_covariance_stays_symmetric_positive_definite(tight):
    problem, _, _ = synthetic_problem()
    if tight:  # bounds active: sigma points and means are projected
        half = problem.by_kind(0.05, 0.005)
        problem = dataclasses.replace(problem, lower=problem.x0 - half, upper=problem.x0 + half)
    ukf = UnscentedKalmanFilter()
    weights = SigmaWeights.scaled(problem.p)
    prior = problem.by_kind(ukf.prior_length, ukf.prior_angle_deg).square()
    x, cov = problem.x0, torch.diag(prior)
    for _ in range(12):
        noise = max(float(problem.loss(x[None])[0]), ukf.noise_floor**2)
        x, cov = update_one(problem, x, cov + torch.diag(ukf.process_fraction**2 * prior), weights, noise)
        assert torch.equal(cov, cov.T)
        assert float(torch.linalg.eigvalsh(cov).min()) > 0
        assert bool(((x >= problem.lower) & (x <= problem.upper)).all())


def test_projection_in_the_covariance_metric_moves_correlated_parameters():
    cov = torch.tensor([[1.0, 0.5], [0.5, 1.0]], dtype=torch.float64)
    lower, upper = -torch.ones(2, dtype=torch.float64), torch.ones(2, dtype=torch.float64)
    projected = project_in_metric(torch.tensor([2.0, 0.0], dtype=torch.float64), cov, lower, upper)
    torch.testing.assert_close(projected, torch.tensor([1.0, -0.5], dtype=torch.float64))
    outside = torch.tensor([2.0, -3.0], dtype=torch.float64)
    diagonal = project_in_metric(outside, torch.eye(2, dtype=torch.float64), lower, upper)
    torch.testing.assert_close(diagonal, torch.tensor([1.0, -1.0], dtype=torch.float64))


def test_vslm_takes_the_best_step_size_along_the_lm_step():
    problem = linear_problem()
    vslm = VariableStepLM()
    sizes = vslm.step_sizes()
    torch.testing.assert_close(sizes, torch.tensor([0.25, 0.5, 1.0, 2.0, 4.0], dtype=torch.float64))
    result = vslm.minimize(problem, problem.x0, StopRule(tol=0.0, max_iter=1), torch.Generator())
    x0 = problem.x0
    step = damped_step(problem.jacobian(x0[None])[0], problem.residuals(x0[None])[0], vslm.mu0)
    losses = problem.loss(x0 + sizes[:, None] * step)
    best = int(losses.argmin())
    assert sizes[best] != 1.0, "on this case the damped unit step is not the best of the grid"
    torch.testing.assert_close(result.x, x0 + sizes[best] * step)




def test_a_stacked_update_fails_or_freezes_a_problem_alone():
    """:func:`unscented_update` on a stack: a problem whose covariance is not positive definite fails with the reason
    and is not evaluated, a stopped one is neither evaluated nor updated, and the others get their update alone."""
    problems, model = synthetic_stack((11, 12, 13))
    ukf = UnscentedKalmanFilter()
    weights = SigmaWeights.scaled(problems[0].p)
    prior = problems[0].by_kind(ukf.prior_length, ukf.prior_angle_deg).square()
    stack = ProblemStack.of([problem.fresh() for problem in problems], model)
    x, cov = stack.x0, torch.diag(prior).repeat(3, 1, 1)
    cov[1] = -cov[1]
    x_new, cov_new, failures = unscented_update(stack, x, cov, weights, torch.full((3,), 0.01, dtype=torch.float64),
                                                [True, True, False])
    assert failures[0] == failures[2] == "" and "not positive definite" in failures[1]
    for k in (1, 2):
        assert torch.equal(x_new[k], x[k]) and torch.equal(cov_new[k], cov[k])
        assert stack.problems[k].counts.residuals == 0
    alone_x, alone_cov = update_one(problems[0].fresh(), x[0], cov[0], weights, 0.01)
    torch.testing.assert_close(x_new[0], alone_x, rtol=1e-9, atol=1e-12)
    torch.testing.assert_close(cov_new[0], alone_cov, rtol=1e-9, atol=1e-15)
