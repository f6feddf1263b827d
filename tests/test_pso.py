"""M3 `pso`: the swarm mechanics (eq. 14–18) beyond the conformance kit."""

import math

import pytest
import torch

from optimizers import Problem, StopRule, lookup, make
from optimizers.methods.pso import initial_swarm, update_global_best, update_personal_best, velocity_update
from optimizers.testing import synthetic_problem

F64 = torch.float64


def quadratic_problem(target: torch.Tensor) -> Problem:
    """``r(x) = x − target`` on ±5 (lengths): the optimum is ``target``, loss ``mean((x − target)²)``."""
    p = len(target)
    return Problem(tuple(f"x{i}" for i in range(p)), ("length",) * p, torch.full((p,), -5.0, dtype=F64),
                   torch.full((p,), 5.0, dtype=F64), torch.zeros(p, dtype=F64), lambda x: x - target)


def test_registered_as_m3():
    cls = lookup("pso")
    assert cls.paper_id == "M3" and cls.capabilities == frozenset({"stochastic", "anytime", "batched"})
    settings = make("pso")
    assert (settings.swarm_size, settings.inertia, settings.cognitive, settings.social) == (100, 0.8, 1.2, 1.5)


def test_bad_settings_rejected():
    with pytest.raises(ValueError):
        make("pso:swarm_size=0")
    with pytest.raises(ValueError):
        make("pso:max_speed_share=0")


def test_initial_swarm_is_eq14_box_within_bounds():
    problem, _, _ = synthetic_problem()
    radius = problem.by_kind(1.0, 1.0)
    swarm = initial_swarm(problem, problem.x0, 500, radius, torch.Generator().manual_seed(0))
    assert swarm.shape == (500, problem.p) and swarm.dtype == F64
    offset = (swarm - problem.x0).abs()
    assert bool((offset <= radius).all())
    # uniform over the whole ±r box, not a fraction of it: the extremes come near r in every dimension
    assert bool((offset.max(dim=0).values > 0.95 * radius).all())
    angle = problem.kinds.index("angle")
    assert math.isclose(float(radius[angle]), math.radians(1.0))
    # a centre on a bound is projected: no particle outside
    center = problem.lower.clone()
    clipped = initial_swarm(problem, center, 200, radius, torch.Generator().manual_seed(1))
    assert bool((clipped >= problem.lower).all()) and bool((clipped <= problem.upper).all())
    assert bool((clipped == problem.lower).any())


def test_velocity_update_is_eq18_and_clamped():
    gen = torch.Generator().manual_seed(0)
    x = torch.zeros(1000, 3, dtype=F64)
    personal = torch.ones(1000, 3, dtype=F64)
    global_best = torch.full((3,), 2.0, dtype=F64)
    speed = torch.tensor([10.0, 10.0, 0.5], dtype=F64)
    r1, r2 = (torch.rand(x.shape, generator=gen, dtype=F64) for _ in range(2))
    v = velocity_update(x, torch.zeros_like(x), personal, global_best, 0.8, 1.2, 1.5, speed, r1, r2)
    assert bool((v.abs() <= speed).all())
    assert bool((v[:, 2] == 0.5).mean(dtype=F64) > 0.9)  # the clamp bites where the pull exceeds it
    # unclamped dimensions: c1·r1·1 + c2·r2·2 with r ~ U(0, 1) has mean 0.6 + 1.5 and range [0, 4.2]
    assert abs(float(v[:, :2].mean()) - 2.1) < 0.1
    assert float(v[:, :2].min()) >= 0.0 and float(v[:, :2].max()) <= 4.2
    # pure inertia when the particle sits on both bests
    v0 = torch.full_like(x, 0.25)
    still = velocity_update(personal, v0, personal, torch.ones(3, dtype=F64), 0.8, 1.2, 1.5, speed, r1, r2)
    assert torch.allclose(still, 0.8 * v0)


def test_personal_best_replaces_only_on_strict_improvement():
    best = torch.zeros(3, 2, dtype=F64)
    best_loss = torch.tensor([1.0, 1.0, 1.0], dtype=F64)
    x = torch.ones(3, 2, dtype=F64)
    new_best, new_loss = update_personal_best(x, torch.tensor([0.5, 1.0, 2.0], dtype=F64), best, best_loss)
    assert torch.equal(new_best[0], x[0]) and torch.equal(new_best[1], best[1]) and torch.equal(new_best[2], best[2])
    assert new_loss.tolist() == [0.5, 1.0, 1.0]


def test_global_best_is_elitist():
    best = torch.zeros(2, dtype=F64)
    worse = torch.ones(4, 2, dtype=F64)
    kept, kept_loss = update_global_best(worse, torch.full((4,), 3.0, dtype=F64), best, torch.tensor(1.0, dtype=F64))
    assert torch.equal(kept, best) and float(kept_loss) == 1.0
    losses = torch.tensor([3.0, 0.2, 0.5, 4.0], dtype=F64)
    moved, moved_loss = update_global_best(torch.arange(8, dtype=F64).reshape(4, 2), losses, best,
                                           torch.tensor(1.0, dtype=F64))
    assert moved.tolist() == [2.0, 3.0] and float(moved_loss) == 0.2
    # a stack of swarms: each problem's own best, the first of equal candidates, ties keep the previous best
    swarms = torch.arange(16, dtype=F64).reshape(2, 4, 2)  # (K, S, p)
    losses = torch.tensor([[3.0, 0.2, 0.2, 4.0], [2.0, 2.0, 5.0, 6.0]], dtype=F64)
    bests, best_losses = update_global_best(swarms, losses, torch.zeros(2, 2, dtype=F64),
                                            torch.tensor([1.0, 2.0], dtype=F64))
    assert bests.tolist() == [[2.0, 3.0], [0.0, 0.0]] and best_losses.tolist() == [0.2, 2.0]


def test_one_loss_call_per_iteration_on_the_whole_swarm():
    problem, _, _ = synthetic_problem()
    batches = []

    def counted(x):
        batches.append(x.shape[0])
        return problem.residual_fn(x)

    watched = Problem(problem.names, problem.kinds, problem.lower, problem.upper, problem.x0, counted)
    res = make("pso:swarm_size=40").minimize(watched, watched.x0, StopRule(tol=0.0, max_iter=5),
                                             torch.Generator().manual_seed(0))
    assert res.iterations == 5
    assert batches == [1, 40] + [40] * 5  # the start, the initial swarm (eq. 15), one call per iteration
    assert res.residual_evals == 1 + 40 + 5 * 40


def test_converges_on_a_quadratic_outside_the_initial_box():
    target = torch.tensor([0.3, -0.7, 1.8, 0.05], dtype=F64)  # 1.8 lies beyond the ±1 initial spread
    problem = quadratic_problem(target)
    res = make("pso").minimize(problem, problem.x0, StopRule(tol=0.0), torch.Generator().manual_seed(0))
    assert float((res.x - target).abs().max()) < 0.01


def test_global_best_is_the_best_point_evaluated_and_never_worse_than_the_start():
    """Started near the optimum, most of the ±1 mm swarm is worse than the start; the result is
    the lowest point evaluated, the start included."""
    problem, _, truth = synthetic_problem()
    seen = []

    def recording(x):
        seen.append(x.detach().clone())
        return problem.residual_fn(x)

    start = truth.x + problem.by_kind(0.05, 0.005)
    watched = Problem(problem.names, problem.kinds, problem.lower, problem.upper, start, recording)
    res = make("pso").minimize(watched, start, StopRule(tol=0.0, max_iter=5), torch.Generator().manual_seed(0))
    evaluated = torch.cat(seen)
    losses = problem.loss(evaluated)
    assert float(res.loss_trace[-1]) == float(losses.min()) <= float(res.loss_trace[0])
    assert torch.equal(res.x, evaluated[int(losses.argmin())])


def test_recorded_losses_are_the_objective_of_the_trace():
    problem, _, _ = synthetic_problem()
    res = make("pso").minimize(problem.fresh(), problem.x0, StopRule(tol=0.0, max_iter=10),
                               torch.Generator().manual_seed(0))
    assert torch.allclose(problem.loss(res.trace), res.loss_trace, rtol=1e-12, atol=0.0)
    assert float(res.loss_trace[-1]) < float(res.loss_trace[0])


