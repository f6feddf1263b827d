"""Search frames from the local least-squares covariance (`optimizers.scale`)."""

import pytest
import torch

from optimizers.problem import Problem
from optimizers.scale import Frame, check_start_scale
from optimizers.testing import synthetic_problem

F64 = torch.float64


def linear_problem(design: torch.Tensor, target: torch.Tensor, half_width: float = 1e3) -> Problem:
    """Residuals ``design @ x − target`` inside ``±half_width``, start 0."""
    p = design.shape[1]
    bound = torch.full((p,), half_width, dtype=F64)
    return Problem(tuple(f"x{i}" for i in range(p)), ("length",) * p, -bound, bound, torch.zeros(p, dtype=F64),
                   lambda x: x @ design.T - target, lambda x: design.expand(x.shape[0], -1, -1))


def random_linear(m: int = 40, p: int = 5, seed: int = 0, scales=None):
    gen = torch.Generator().manual_seed(seed)
    design = torch.randn(m, p, generator=gen, dtype=F64)
    if scales is not None:
        design = design * torch.as_tensor(scales, dtype=F64)
    return design, torch.randn(m, generator=gen, dtype=F64)


def test_covariance_frame_of_a_linear_problem_is_the_least_squares_covariance():
    design, target = random_linear(scales=[1.0, 10.0, 0.1, 3.0, 1e3])  # mixed units
    problem = linear_problem(design, target)
    x = torch.full((5,), 0.2, dtype=F64)
    frame = Frame.covariance(problem, x, factor=2.0)
    r = design @ x - target
    variance = float(r.square().sum()) / (40 - 5)
    expected = variance * torch.linalg.inv(design.T @ design)
    torch.testing.assert_close(frame.basis @ frame.basis.T / 4.0, expected, rtol=1e-10, atol=0.0)
    assert frame.k == 5 and torch.equal(frame.origin, x)
    torch.testing.assert_close(frame.inverse @ frame.basis, torch.eye(5, dtype=F64), rtol=0.0, atol=1e-12)
    torch.testing.assert_close(frame.to_u(frame.to_x(torch.ones(3, 5, dtype=F64))), torch.ones(3, 5, dtype=F64))
    # one standard deviation of a parameter with the others held: σ̂ / ||J_j||, times the factor
    torch.testing.assert_close(frame.axis_steps(), 2.0 * variance**0.5 / design.norm(dim=0), rtol=1e-10, atol=0.0)


def test_the_frame_costs_one_linearisation_and_one_batch_of_checks():
    design, target = random_linear()
    problem = linear_problem(design, target)
    frame = Frame.covariance(problem, problem.x0)
    assert (problem.counts.jacobians, problem.counts.residuals) == (1, 1 + 2 * frame.k)


def test_unobservable_directions_get_no_coordinate_and_stay_put():
    design, target = random_linear()
    design = torch.cat([design, torch.zeros(40, 1, dtype=F64), design[:, :1] + design[:, 1:2]], dim=1)  # (40, 7)
    frame = Frame.covariance(linear_problem(design, target), torch.zeros(7, dtype=F64))
    assert frame.k == 5  # a zero column and a column that repeats a sum of two others
    assert torch.equal(frame.basis[5], torch.zeros(5, dtype=F64)) and float(frame.axis_steps()[5]) == 0.0
    moved = frame.to_x(torch.randn(100, 5, generator=torch.Generator().manual_seed(1), dtype=F64))
    assert bool((moved[:, 5] == 0).all())


def test_a_parameter_the_box_holds_is_not_searched():
    """At a bound with the descent direction pointing out of the box, a parameter is held
    (a zero row); at a bound with descent pointing inwards it is searched."""
    design = torch.eye(3, dtype=F64).repeat(4, 1)  # (12, 3): residual x − target, four times
    target = torch.tensor([2.0, -2.0, 0.5], dtype=F64).repeat(4)
    problem = linear_problem(design, target, half_width=1.0)
    x = torch.tensor([1.0, 1.0, 0.0], dtype=F64)  # x0 held at its upper bound, x1 at its upper bound but free
    frame = Frame.covariance(problem, x)
    steps = frame.axis_steps()
    assert float(steps[0]) == 0.0 and float(steps[1]) > 0 and float(steps[2]) > 0
    assert frame.k == 2


def test_a_start_the_box_holds_everywhere_leaves_nothing_to_search():
    design = torch.eye(2, dtype=F64).repeat(3, 1)
    problem = linear_problem(design, torch.full((6,), 3.0, dtype=F64), half_width=1.0)
    frame = Frame.covariance(problem, torch.ones(2, dtype=F64))  # the optimum (3, 3) lies outside the box
    assert frame.k == 1 and torch.equal(frame.basis, torch.zeros(2, 1, dtype=F64))


def test_long_directions_are_shortened_to_the_box_as_a_whole():
    design, target = random_linear(m=30, p=3, scales=[1.0, 1.0, 1e-4])  # the third parameter is barely seen
    problem = linear_problem(design, target, half_width=1.0)
    free = Frame.covariance(linear_problem(design, target), torch.zeros(3, dtype=F64))
    capped = Frame.covariance(problem, torch.zeros(3, dtype=F64))
    assert float(free.basis.abs().max()) > 10.0
    assert float(capped.basis.abs().max()) <= 1.0 + 1e-12
    # each direction keeps its direction: the columns are parallel to the uncapped ones
    cosine = (free.basis * capped.basis).sum(0) / (free.basis.norm(dim=0) * capped.basis.norm(dim=0))
    torch.testing.assert_close(cosine.abs(), torch.ones(3, dtype=F64))


def test_directions_where_the_objective_is_steeper_than_the_linear_model_are_shortened():
    """A residual with a quadratic term along x1: the loss at ±basis rises faster than the
    Gauss–Newton model predicts, and the frame shortens that direction to match it."""
    design, target = random_linear(m=30, p=2)

    def residuals(x):
        return x @ design.T - target + 50.0 * x[:, 1:2].square()

    bound = torch.full((2,), 1e3, dtype=F64)
    curved = Problem(("a", "b"), ("length", "length"), -bound, bound, torch.zeros(2, dtype=F64), residuals)
    straight = linear_problem(design, target)
    x = torch.zeros(2, dtype=F64)
    steps = [float(Frame.covariance(problem, x).axis_steps()[1]) for problem in (curved, straight)]
    assert steps[0] < 0.9 * steps[1]


def test_a_zero_residual_leaves_nothing_to_search():
    design, _ = random_linear()
    frame = Frame.covariance(linear_problem(design, torch.zeros(40, dtype=F64)), torch.zeros(5, dtype=F64))
    assert torch.equal(frame.basis, torch.zeros(5, 5, dtype=F64))
    assert torch.equal(frame.to_x(torch.ones(5, dtype=F64)), torch.zeros(5, dtype=F64))


def test_cable_problem_frame_is_finite_and_inside_the_box():
    problem, _, _ = synthetic_problem(n_train=48, n_val=4, noise=0.05)
    frame = Frame.covariance(problem, problem.x0)
    half_width = (problem.upper - problem.lower) / 2
    assert 0 < frame.k < problem.p  # cable data leave directions unobservable
    assert bool(torch.isfinite(frame.basis).all()) and bool(torch.isfinite(frame.inverse).all())
    assert bool((frame.basis.abs() <= half_width[:, None] * (1 + 1e-12)).all())
    assert float(frame.axis_steps()[problem.names.index("dalpha6")]) == 0.0


@pytest.mark.parametrize("scale, factor", [("wide", 1.0), ("fixed", 0.0), ("covariance", -1.0)])
def test_bad_start_scales_rejected(scale, factor):
    with pytest.raises(ValueError, match="start_scale|covariance_factor"):
        check_start_scale("m", scale, factor)
