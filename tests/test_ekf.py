"""The EKF's mechanism (M1): the Joseph-form update, sequential = batch on a linear problem,
a covariance that stays symmetric positive definite over passes, and the noise settings."""

import dataclasses

import pytest
import torch

from optimizers.methods.ekf import ExtendedKalmanFilter, filter_pass, kalman_update
from optimizers.problem import Problem, StopRule
from optimizers.stack import ProblemStack
from optimizers.testing import rmse, synthetic_problem


def one_pass(problem: Problem, x: torch.Tensor, cov: torch.Tensor, process_cov: torch.Tensor, noise_var: float,
             order: list[int] | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`filter_pass` over the rows of ``problem`` alone (a stack of one), in ``order`` (default: as they
    are): ``x: (p,)``, ``cov, process_cov: (p, p)`` → the state and covariance after the pass."""
    stack = ProblemStack.of([problem])
    m = problem.residuals(x[None]).shape[1]
    rows = [stack.restricted(torch.tensor([i])) for i in (range(m) if order is None else order)]
    x, cov = filter_pass(rows, x[None], cov[None], process_cov[None], torch.tensor([noise_var], dtype=x.dtype),
                         stack.lower, stack.upper, [True])
    return x[0], cov[0]


def prior_and_process(ekf: ExtendedKalmanFilter, problem: Problem) -> tuple[torch.Tensor, torch.Tensor]:
    """The filter's ``(p, p)`` prior and process covariances of ``problem``."""
    stack = ProblemStack.of([problem])
    return ekf.initial_covariance(stack)[0], ekf.process_covariance(stack)[0]


def random_spd(p: int, gen: torch.Generator) -> torch.Tensor:
    a = torch.randn(p, p, generator=gen, dtype=torch.float64)
    return a @ a.T + 0.1 * torch.eye(p, dtype=torch.float64)


def linear_problem(design: torch.Tensor, target: torch.Tensor, half_width: float = 1e3) -> Problem:
    """Residuals ``design @ x − target`` with wide bounds (the projection never acts)."""
    p = design.shape[1]
    bound = torch.full((p,), half_width, dtype=torch.float64)

    def restrict(rows):
        sub_design, sub_target = design[rows], target[rows]
        return (lambda x: x @ sub_design.T - sub_target), (lambda x: sub_design.expand(x.shape[0], -1, -1)), None

    return Problem(
        names=tuple(f"x{i}" for i in range(p)),
        kinds=("length",) * p,
        lower=-bound,
        upper=bound,
        x0=torch.zeros(p, dtype=torch.float64),
        residual_fn=lambda x: x @ design.T - target,
        jacobian_fn=lambda x: design.expand(x.shape[0], -1, -1),
        restrict_fn=restrict,
    )


@pytest.mark.parametrize("k", [1, 3])
def test_update_equals_closed_form_kalman_update(k):
    gen = torch.Generator().manual_seed(3)
    p, noise_var = 5, 0.09
    x, cov = torch.randn(p, generator=gen, dtype=torch.float64), random_spd(p, gen)
    h = torch.randn(k, p, generator=gen, dtype=torch.float64)
    z = torch.randn(k, generator=gen, dtype=torch.float64)  # measured
    residual = h @ x - z  # predicted minus measured
    new_x, new_cov = kalman_update(x, cov, residual, h, noise_var)

    s = h @ cov @ h.T + noise_var * torch.eye(k, dtype=torch.float64)
    gain = cov @ h.T @ torch.linalg.inv(s)
    torch.testing.assert_close(new_x, x + gain @ (z - h @ x), rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(new_cov, cov - gain @ h @ cov, rtol=1e-10, atol=1e-12)
    # and the information form: P⁺⁻¹ = P⁻¹ + Hᵀ R⁻¹ H
    information = torch.linalg.inv(cov) + h.T @ h / noise_var
    torch.testing.assert_close(torch.linalg.inv(new_cov), information, rtol=1e-9, atol=1e-9)


def test_one_pass_on_a_linear_problem_is_the_batch_posterior():
    """Without process noise, a pass of one-row updates over a linear problem is the batch
    Bayesian least-squares estimate (P0⁻¹ + AᵀA/R)⁻¹(P0⁻¹ x0 + Aᵀb/R), whatever the order."""
    gen = torch.Generator().manual_seed(5)
    m, p, noise_var = 12, 4, 0.25
    design = torch.randn(m, p, generator=gen, dtype=torch.float64)
    target = torch.randn(m, generator=gen, dtype=torch.float64)
    problem = linear_problem(design, target)
    x0 = torch.randn(p, generator=gen, dtype=torch.float64)
    cov0 = random_spd(p, gen)
    zero_q = torch.zeros(p, p, dtype=torch.float64)

    x, cov = one_pass(problem, x0, cov0, zero_q, noise_var)

    prior_info = torch.linalg.inv(cov0)
    batch_cov = torch.linalg.inv(prior_info + design.T @ design / noise_var)
    batch_x = batch_cov @ (prior_info @ x0 + design.T @ target / noise_var)
    torch.testing.assert_close(x, batch_x, rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(cov, batch_cov, rtol=1e-9, atol=1e-12)
    reversed_x, _ = one_pass(problem, x0, cov0, zero_q, noise_var, order=list(range(m))[::-1])
    torch.testing.assert_close(reversed_x, batch_x, rtol=1e-10, atol=1e-10)


def test_covariance_stays_symmetric_positive_definite_over_passes():
    problem, _, _ = synthetic_problem(n_train=48, n_val=8)
    ekf = ExtendedKalmanFilter()
    prior, process_cov = prior_and_process(ekf, problem)
    x, cov = problem.x0, prior
    smallest = []
    for _ in range(6):
        x, cov = one_pass(problem, x, cov, process_cov, ekf.measurement_sigma**2)
        assert float((cov - cov.T).abs().max()) <= 1e-12 * float(cov.abs().max())
        eigenvalues = torch.linalg.eigvalsh(cov)
        assert float(eigenvalues.min()) > 0
        smallest.append(float(eigenvalues.min()))
    # the data make it more certain pass after pass (down from the prior's (0.83 mm)² and (1.3°)²)
    assert smallest[-1] < smallest[0] < float(prior.diagonal().min())


def test_prior_and_process_noise_follow_the_bounds_and_kinds():
    problem, _, _ = synthetic_problem(n_train=8, n_val=2)
    ekf = ExtendedKalmanFilter()
    prior, process_cov = prior_and_process(ekf, problem)
    prior_sd = prior.diagonal().sqrt()
    torch.testing.assert_close(prior_sd, problem.by_kind(5.0 / 6.0, 8.0 / 6.0))  # the box is the ±6σ region
    process_sd = process_cov.diagonal().sqrt()
    torch.testing.assert_close(process_sd, problem.by_kind(ekf.process_sigma_length, ekf.process_sigma_angle_deg))


def test_filter_converges_on_a_noise_free_problem_and_ignores_the_generator():
    problem, val, _ = synthetic_problem()
    ekf = ExtendedKalmanFilter()
    first = ekf.minimize(problem.fresh(), problem.x0, StopRule(), torch.Generator().manual_seed(0))
    other = ekf.minimize(problem.fresh(), problem.x0, StopRule(), torch.Generator().manual_seed(1))
    assert torch.equal(first.x, other.x)
    assert rmse(val, first.x) < 0.01 * rmse(val, problem.x0)
    # one residual row and one (1, p) Jacobian per update, one full loss per pass
    assert first.jacobian_evals == 96 * first.iterations


def test_matched_noise_keeps_the_filter_stable_where_a_fixed_small_noise_does_not():
    """Cable lengths 2 mm off (noise): covariance matching keeps the filter stable, while
    R = (0.3 mm)² trusts each row too much and its first pass overshoots."""
    problem, val, _ = synthetic_problem(noise=2.0)
    ekf = ExtendedKalmanFilter()
    matched = ekf.minimize(problem.fresh(), problem.x0, StopRule(max_iter=3, tol=0.0), torch.Generator())
    assert bool((matched.loss_trace[1:] < matched.loss_trace[0]).all())
    fixed_x, _ = one_pass(problem, problem.x0, *prior_and_process(ekf, problem), 0.09)
    assert float(problem.loss(fixed_x[None])[0]) > float(matched.loss_trace[1])


def test_projection_keeps_every_update_inside_the_bounds():
    problem, _, _ = synthetic_problem(n_train=24, n_val=4)
    half = problem.by_kind(0.05, 0.005)
    tight = dataclasses.replace(problem.fresh(), lower=problem.x0 - half, upper=problem.x0 + half)
    ekf = ExtendedKalmanFilter()
    seen = []
    restrict = tight.restrict_fn
    assert restrict is not None

    def recording(rows):
        residual_fn, jacobian_fn, linearize_fn = restrict(rows)
        return residual_fn, jacobian_fn, lambda x: seen.append(x) or linearize_fn(x)

    # the wide prior of the full box, clipped to the tight one
    one_pass(dataclasses.replace(tight, restrict_fn=recording), tight.x0, *prior_and_process(ekf, problem), 0.09)
    states = torch.cat(seen)
    assert bool(((states >= tight.lower) & (states <= tight.upper)).all())
    assert bool(((states == tight.lower) | (states == tight.upper)).any()), "the bounds should bind here"
