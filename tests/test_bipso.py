"""M8 `bipso`: the batched B-spline interpolation (eq. 19–27) and the rebuilt swarm (eq. 28–31)."""

import numpy as np
import pytest
import torch
from scipy.interpolate import BSpline, make_interp_spline

from bench.experiment.tuning import score
from optimizers import Problem, StopRule, lookup, make
from optimizers.methods import bipso
from optimizers.methods.bspline import (
    BANDED_MIN_WORK,
    banded_solve,
    basis_functions,
    chord_parameters,
    collocation_bandwidth,
    evaluate_spline,
    fit_interpolating_spline,
    not_a_knot_knots,
    resample,
)
from optimizers.scale import Frame
from optimizers.testing import synthetic_problem

F64 = torch.float64


def random_values(rows: int, points: int, seed: int) -> torch.Tensor:
    return torch.randn(rows, points, generator=torch.Generator().manual_seed(seed), dtype=F64)


# --- the B-spline kernels --------------------------------------------------------------------


def test_chord_parameters_are_eq20_22_with_the_uniform_floor():
    values = random_values(5, 12, 0)
    share = 0.01
    t = chord_parameters(values, share).numpy()
    for row, v in zip(t, values.numpy()):
        chord = np.abs(np.diff(v))  # eq. 20
        cumulative = np.concatenate([[0.0], np.cumsum(chord)]) / chord.sum()  # eq. 21–22
        expected = (1 - share) * cumulative + share * np.arange(len(v)) / (len(v) - 1)
        np.testing.assert_allclose(row, expected, rtol=0, atol=1e-15)
    assert bool((np.diff(t, axis=1) > 0).all())


@pytest.mark.parametrize("degree", [1, 3, 5])
def test_spline_matches_scipy_make_interp_spline(degree):
    values = random_values(27, 40, degree)
    params = chord_parameters(values, 0.01)
    knots, control = fit_interpolating_spline(params, values, degree)
    u = torch.rand(27, 64, generator=torch.Generator().manual_seed(9), dtype=F64)
    u[:, 0], u[:, -1] = 0.0, 1.0  # both ends of the domain
    ours = evaluate_spline(knots, control, u, degree)
    basis = basis_functions(knots, u, degree)
    for j in range(27):
        x, y = params[j].numpy(), values[j].numpy()
        reference = make_interp_spline(x, y, k=degree)  # scipy's default knots: not-a-knot
        np.testing.assert_allclose(knots[j].numpy(), reference.t, rtol=0, atol=1e-15)
        np.testing.assert_allclose(control[j].numpy(), reference.c, rtol=0, atol=1e-9)
        np.testing.assert_allclose(ours[j].numpy(), reference(u[j].numpy()), rtol=0, atol=1e-9)
        design = BSpline.design_matrix(u[j].numpy(), reference.t, degree).toarray()
        np.testing.assert_allclose(basis[j].numpy(), design, rtol=0, atol=1e-12)


def test_spline_passes_through_its_knots():
    values = random_values(27, 100, 1)
    params = chord_parameters(values, 0.01)
    knots, control = fit_interpolating_spline(params, values, 3)
    assert float((evaluate_spline(knots, control, params, 3) - values).abs().max()) < 1e-9


def test_basis_is_a_partition_of_unity_with_local_support():
    values = random_values(3, 20, 2)
    knots = not_a_knot_knots(chord_parameters(values, 0.01), 3)
    u = torch.linspace(0, 1, 301, dtype=F64).expand(3, -1)
    basis = basis_functions(knots, u, 3)
    assert torch.allclose(basis.sum(-1), torch.ones(3, 301, dtype=F64), atol=1e-14)
    assert bool((basis >= 0).all()) and int((basis > 0).sum(-1).max()) <= 4


def test_degenerate_points_give_finite_interpolants():
    constant = torch.full((2, 30), 0.7, dtype=F64)
    t = chord_parameters(constant, 0.01)
    assert torch.allclose(t, torch.linspace(0, 1, 30, dtype=F64).expand(2, -1), atol=1e-15)  # total chord 0
    assert torch.allclose(resample(constant, 50, 3, 0.01), torch.full((2, 50), 0.7, dtype=F64), atol=1e-12)
    # particles stuck on a bound: long runs of equal consecutive values, zero chord steps
    stuck = torch.round(torch.rand(27, 100, generator=torch.Generator().manual_seed(3), dtype=F64) * 2) / 2
    stuck[:, 30:70] = 1.0
    params = chord_parameters(stuck, 0.01)
    assert bool((params[:, 1:] > params[:, :-1]).all())
    knots, control = fit_interpolating_spline(params, stuck, 3)
    assert bool(torch.isfinite(control).all())
    assert float((evaluate_spline(knots, control, params, 3) - stuck).abs().max()) < 1e-9
    assert bool(torch.isfinite(resample(stuck, 100, 3, 0.01)).all())


@pytest.mark.parametrize("degree", [1, 3, 5, 7])
def test_the_collocation_band_and_its_solve(degree):
    """The not-a-knot collocation matrices have no non-zero beyond :func:`collocation_bandwidth` of the diagonal
    (exactly that far for degree 3 and up), and the band elimination solves them as ``torch.linalg.solve`` does,
    to 1e-12 relative; :func:`resample` gives the same curves whichever solve its batch size chooses."""
    gen = torch.Generator().manual_seed(degree)
    values = torch.rand(6, 40, generator=gen, dtype=F64)
    params = chord_parameters(values, 0.01)
    collocation = basis_functions(not_a_knot_knots(params, degree), params, degree)  # (6, 40, 40)
    offsets = (torch.arange(40)[None, :] - torch.arange(40)[:, None]).abs()
    reach = int(offsets[(collocation != 0).any(dim=0)].max())
    assert reach <= collocation_bandwidth(degree) and (degree < 3 or reach == collocation_bandwidth(degree))
    dense = torch.linalg.solve(collocation, values[..., None])[..., 0]
    width = collocation_bandwidth(degree)
    columns = torch.arange(40)[:, None] + torch.arange(-width, width + 1)  # (N, 2w+1): A[i, i − w + d]
    band = collocation.gather(2, columns.clamp(0, 39).expand(6, -1, -1)) * ((columns >= 0) & (columns < 40))
    banded = banded_solve(band, values, width)
    assert torch.allclose(banded, dense, rtol=1e-12, atol=1e-12 * float(dense.abs().max()))
    many = torch.rand(1 + BANDED_MIN_WORK // 40**2, 40, generator=gen, dtype=F64)  # a batch that solves in the band
    few = many[:3]
    assert torch.allclose(resample(many, 50, degree, 0.01)[:3], resample(few, 50, degree, 0.01), rtol=1e-12,
                          atol=1e-12)


# --- the interpolated swarm ------------------------------------------------------------------


def test_interpolated_candidates_are_the_per_dimension_curves_clipped_to_the_bounds():
    problem, _, _ = synthetic_problem()
    gen = torch.Generator().manual_seed(0)
    # a swarm spread over the whole box: the cubic curves overshoot it, the candidates must not
    swarm = problem.lower + (problem.upper - problem.lower) * torch.rand(30, problem.p, generator=gen, dtype=F64)
    raw = resample(swarm.T, 80, 3, 0.01).T  # (80, p)
    assert bool(((raw < problem.lower) | (raw > problem.upper)).any())
    candidates = bipso.interpolated_candidates(swarm, problem.lower, problem.upper, 80, 3, 0.01)
    assert candidates.shape == (80, problem.p)
    assert bool(((candidates >= problem.lower) & (candidates <= problem.upper)).all())
    assert torch.equal(candidates, problem.clip(raw))
    # column j is scipy's curve through column j over its own chord parameters
    u = np.linspace(0.0, 1.0, 80)
    for j in (0, 7, 20, 26):
        params = chord_parameters(swarm.T[j : j + 1], 0.01)[0].numpy()
        reference = make_interp_spline(params, swarm[:, j].numpy(), k=3)(u)
        np.testing.assert_allclose(raw[:, j].numpy(), reference, rtol=0, atol=1e-9)


def test_the_swarms_of_a_stack_are_interpolated_each_as_alone():
    """Eq. 19–27 on the ``(K, N, p)`` swarms of a stack of problems, with each problem's bounds: every swarm's
    candidates are those of that swarm alone (to 1e-12 relative), under both chord readings."""
    problem, _, _ = synthetic_problem()
    gen = torch.Generator().manual_seed(3)
    width = problem.upper - problem.lower
    swarms = problem.lower + width * torch.rand(3, 25, problem.p, generator=gen, dtype=F64)  # (K, N, p)
    lower = torch.stack([problem.lower, problem.lower + 0.1 * width, problem.lower])  # (K, p)
    upper = torch.stack([problem.upper, problem.upper, problem.upper - 0.2 * width])
    for chord in bipso.CHORDS:
        stacked = bipso.interpolated_candidates(swarms, lower, upper, 60, 3, 0.01, chord)
        assert stacked.shape == (3, 60, problem.p)
        for k in range(3):
            alone = bipso.interpolated_candidates(swarms[k], lower[k], upper[k], 60, 3, 0.01, chord)
            assert torch.allclose(stacked[k], alone, rtol=1e-12, atol=1e-12 * float(width.max())), (chord, k)


def test_registered_as_m8_with_table3_settings():
    cls = lookup("bipso")
    assert cls.paper_id == "M8" and cls.capabilities == frozenset({"stochastic", "anytime", "batched"})
    s = make("bipso")
    settings = (s.inertia, s.cognitive, s.social, s.swarm_size, s.interpolated_points, s.degree)
    assert settings == (0.8, 1.2, 1.5, 100, 100, 3)


@pytest.mark.parametrize("spec", ["bipso:interpolated_points=50", "bipso:degree=2", "bipso:degree=0",
                                  "bipso:swarm_size=3", "bipso:uniform_share=0"])
def test_bad_settings_rejected(spec):
    with pytest.raises(ValueError):
        make(spec)


def watched(problem: Problem, batches: list) -> Problem:
    def counted(x):
        batches.append(x.shape[0])
        return problem.residual_fn(x)

    return Problem(problem.names, problem.kinds, problem.lower, problem.upper, problem.x0, counted)


def test_more_interpolated_points_than_particles_keeps_n(monkeypatch):
    problem, _, _ = synthetic_problem()
    swarms = []
    original = bipso.interpolated_candidates

    def spy(swarm, lower, upper, count, degree, uniform_share, chord, width=None):
        swarms.append(swarm.shape)
        out = original(swarm, lower, upper, count, degree, uniform_share, chord, width)
        assert bool(((out >= problem.lower) & (out <= problem.upper)).all())
        return out

    monkeypatch.setattr(bipso, "interpolated_candidates", spy)
    batches = []
    res = make("bipso:swarm_size=30,interpolated_points=70").minimize(
        watched(problem, batches), problem.x0, StopRule(tol=0.0, max_iter=6), torch.Generator().manual_seed(0))
    assert res.iterations == 6
    assert swarms == [(1, 30, problem.p)] * 6  # every interpolation starts from the N kept particles
    assert batches == [1, 30] + [70] * 6  # start, initial swarm, ONE call on the M candidates per iteration
    assert res.residual_evals == 1 + 30 + 6 * 70


def test_global_best_never_worse_and_recorded_losses_are_real():
    problem, _, _ = synthetic_problem()
    res = make("bipso").minimize(problem.fresh(), problem.x0, StopRule(tol=0.0, max_iter=15),
                                 torch.Generator().manual_seed(0))
    assert bool((res.loss_trace[1:] <= res.loss_trace[:-1]).all())
    assert torch.allclose(problem.loss(res.trace), res.loss_trace, rtol=1e-12, atol=0.0)
    assert float(res.loss_trace[-1]) < 0.5 * float(res.loss_trace[0])


def test_initial_spread_follows_the_start_scale():
    """Eq. 14's half-widths: the paper's ±1 mm / ±1° by default; with ``start_scale="covariance"``
    the conditional standard deviations of the fit at the start, times the factor (0 for δα6,
    which the cable data do not see, so that it stays where the start put it)."""
    problem, _, _ = synthetic_problem(noise=0.05)
    start = make("lm").minimize(problem.fresh(), problem.x0, StopRule(), torch.Generator()).x
    fixed = make("bipso")
    torch.testing.assert_close(fixed.radius(problem.fresh(), start), problem.by_kind(1.0, 1.0))
    refining = make("bipso:start_scale=covariance,covariance_factor=2")
    radius = refining.radius(problem.fresh(), start)
    expected = Frame.covariance(problem.fresh(), start, 2.0).axis_steps()
    torch.testing.assert_close(radius, expected)
    assert float(radius[problem.names.index("dalpha6")]) == 0.0
    assert bool((radius[:3] > 0).all()) and float(radius.max()) < 0.1  # tenths of a mm at most, not ±1 mm
    res = refining.minimize(problem.fresh(), start, StopRule(tol=0.0, max_iter=3), torch.Generator().manual_seed(0))
    assert bool((res.trace[:, problem.names.index("dalpha6")] == start[problem.names.index("dalpha6")]).all())


def test_tight_bounds_collapse_dimensions_without_failing():
    problem, _, _ = synthetic_problem()
    # zero-width box on the anchor: those three dimensions are constant, total chord 0
    lower, upper = problem.lower.clone(), problem.upper.clone()
    lower[-3:] = upper[-3:] = problem.x0[-3:]
    pinned = Problem(problem.names, problem.kinds, lower, upper, problem.x0, problem.residual_fn)
    res = make("bipso").minimize(pinned, pinned.x0, StopRule(tol=0.0, max_iter=5), torch.Generator().manual_seed(0))
    assert res.status == "max_iter", res.message
    assert torch.equal(res.x[-3:], problem.x0[-3:])


def test_reset_velocities_beat_slot_wise_velocities():
    """The docstring's claim: keeping the pre-sort velocities per slot (``keep_velocity``) is
    worse, on the synthetic tuning set (``bench.experiment.tuning``, training RMSE)."""
    assert score("bipso", "train") < 0.95 * score("bipso:keep_velocity=true", "train")


def test_particle_chord_shares_one_parameterisation_across_dimensions():
    """``chord="particle"``: every dimension's curve runs over the scaled Euclidean distances
    between consecutive particles (eq. 20 read as a vector distance)."""
    from optimizers.methods.bipso import interpolated_candidates
    from optimizers.testing import synthetic_problem

    problem = synthetic_problem(n_train=12, n_val=4)[0]
    gen = torch.Generator().manual_seed(4)
    swarm = problem.x0 + 0.1 * torch.randn(20, problem.p, generator=gen, dtype=F64) * problem.by_kind(1.0, 1.0)
    scaled = swarm / (problem.upper - problem.lower)
    distances = (scaled[1:] - scaled[:-1]).norm(dim=1)
    params = chord_parameters(swarm.T, 0.01, distances[None])
    assert torch.equal(params, params[:1].expand_as(params))  # one parameterisation for all dimensions
    expected = torch.cat([torch.zeros(1, dtype=F64), torch.cumsum(0.99 * distances / distances.sum() + 0.01 / 19, 0)])
    assert torch.allclose(params[0], expected / expected[-1], atol=1e-15)
    per_dimension = chord_parameters(swarm.T, 0.01)
    assert not torch.allclose(per_dimension, per_dimension[:1].expand_as(per_dimension))
    candidates = interpolated_candidates(swarm, problem.lower, problem.upper, 40, 3, 0.01, chord="particle")
    assert candidates.shape == (40, problem.p)
    assert (torch.allclose(candidates[0], problem.clip(swarm[0]))
            and torch.allclose(candidates[-1], problem.clip(swarm[-1])))
    with pytest.raises(ValueError, match="chord must be one of"):
        make("bipso:chord=vector")


