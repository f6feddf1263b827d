"""BAS mechanism: the beetle moves towards the better antenna by δ, δ decays, the record is elitist."""

import math

import torch

from optimizers.methods.bas import BeetleAntennaeSearch
from optimizers.problem import Problem, StopRule


def quadratic(centre, kinds, half_width=100.0) -> Problem:
    """``loss = mean((x − centre)²)`` in the units of each kind, start at 0, a wide box."""
    centre = torch.as_tensor(centre, dtype=torch.float64)
    p = len(centre)
    wide = torch.full((p,), half_width, dtype=torch.float64)
    names = tuple(f"x{i}" for i in range(p))
    return Problem(names, tuple(kinds), -wide, wide, torch.zeros(p, dtype=torch.float64), lambda x: x - centre)


def test_one_dimension_moves_towards_the_better_antenna_by_a_decaying_step():
    # in 1-D the direction is ±1 whatever the draw: every move goes towards the minimum at 10 mm
    problem = quadratic([10.0], ["length"])
    bas = BeetleAntennaeSearch()
    result = bas.minimize(problem, problem.x0, StopRule(tol=0.0, max_iter=12), torch.Generator().manual_seed(5))
    delta = bas.step_length * bas.decay ** torch.arange(12, dtype=torch.float64)
    torch.testing.assert_close(result.trace[1:, 0], delta.cumsum(0), rtol=1e-12, atol=1e-12)


def test_first_move_has_length_delta_in_per_kind_units_and_goes_downhill():
    bas = BeetleAntennaeSearch()
    unit = torch.tensor([bas.step_length, math.radians(bas.step_angle_deg)], dtype=torch.float64)
    problem = quadratic(100.0 * unit, ["length", "angle"])
    for seed in range(5):
        generator = torch.Generator().manual_seed(seed)
        result = bas.minimize(problem.fresh(), problem.x0, StopRule(tol=0.0, max_iter=1), generator)
        move = (result.x - problem.x0) / unit
        assert math.isclose(float(move.norm()), 1.0, rel_tol=1e-12)
        assert float(result.loss_trace[1]) < float(result.loss_trace[0])


def recording(problem: Problem, seen: list) -> Problem:
    """``problem`` whose residual calls append their ``(B, p)`` batch to ``seen``."""
    return Problem(problem.names, problem.kinds, problem.lower, problem.upper, problem.x0,
                   lambda x: seen.append(x.detach().clone()) or problem.residual_fn(x), problem.jacobian_fn)


def test_the_result_is_the_best_point_evaluated_while_the_beetle_goes_uphill():
    """Steps larger than the distance to the optimum: the beetle overshoots and climbs, the
    result is the lowest point it evaluated (antennae included), below the start."""
    problem = quadratic([0.6, -0.3, 0.2], ["length", "length", "anchor"])
    seen = []
    result = BeetleAntennaeSearch().minimize(recording(problem, seen), problem.x0, StopRule(tol=0.0, max_iter=10),
                                             torch.Generator().manual_seed(0))
    evaluated = torch.cat(seen)
    losses = problem.loss(evaluated)
    assert float(result.loss_trace[-1]) == float(losses.min()) < float(result.loss_trace[0])
    assert torch.equal(result.x, evaluated[int(losses.argmin())])
    assert bool((losses[-4:] > losses.min()).all())  # the last probes are away from the best point


def test_covariance_steps_are_standard_deviations_of_the_local_fit():
    """``start_scale="covariance"``: the first move is ``covariance_factor`` standard deviations of
    the least-squares estimate at the start, in the metric of its covariance."""
    gen = torch.Generator().manual_seed(2)
    scales = torch.tensor([1.0, 30.0, 0.2], dtype=torch.float64)
    design = torch.randn(30, 3, generator=gen, dtype=torch.float64) * scales
    target = torch.randn(30, generator=gen, dtype=torch.float64)
    wide = torch.full((3,), 1e3, dtype=torch.float64)
    problem = Problem(("a", "b", "c"), ("length", "angle", "length"), -wide, wide, torch.zeros(3, dtype=torch.float64),
                      lambda x: x @ design.T - target, lambda x: design.expand(x.shape[0], -1, -1))
    seen = []
    bas = BeetleAntennaeSearch(start_scale="covariance", covariance_factor=0.5)
    result = bas.minimize(recording(problem, seen), problem.x0, StopRule(tol=0.0, max_iter=1), torch.Generator())
    assert result.jacobian_evals == 1
    sigma2 = float(target.square().sum()) / (30 - 3)  # σ̂² at the start x = 0
    precision = design.T @ design / sigma2  # Σ⁻¹
    move = seen[-1][2] - problem.x0  # x − δ·b: the third row of the first probe batch
    assert abs(float(move @ precision @ move) ** 0.5 - 0.5) < 1e-9


def test_antennae_and_moves_of_all_directions_are_one_batch_per_iteration():
    problem = quadratic([3.0, -2.0, 1.0, 0.5], ["length"] * 4)
    calls = []

    def counted(x):
        calls.append(x.shape[0])
        return problem.residual_fn(x)

    counting = Problem(problem.names, problem.kinds, problem.lower, problem.upper, problem.x0, counted)
    bas = BeetleAntennaeSearch(directions=3)
    result = bas.minimize(counting, counting.x0, StopRule(tol=0.0, max_iter=7), torch.Generator())
    assert calls == [1] + [4 * 3] * result.iterations == [1] + [12] * 7


def test_several_directions_pick_the_best_move():
    problem = quadratic([40.0, -30.0, 20.0, 10.0, -5.0, 15.0], ["length"] * 6)
    seeds = range(8)

    def final_loss(directions, seed):
        res = BeetleAntennaeSearch(directions=directions).minimize(
            problem.fresh(), problem.x0, StopRule(tol=0.0, max_iter=30), torch.Generator().manual_seed(seed))
        return float(res.loss_trace[-1])
    plain = sum(final_loss(1, s) for s in seeds)
    improved = sum(final_loss(8, s) for s in seeds)
    assert improved < plain
