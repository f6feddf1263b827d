"""The CMA-ES mechanism (`icmaes`): Hansen's constants, the update, the length rule for
injected steps, the bound repair, the batch evaluation, and a run beside the `cma` package."""

import math
import statistics

import pytest
import torch

from optimizers.methods.cmaes import CMAConstants, CMAState, ImprovedCMAES, cma_update, limit_length
from optimizers.problem import Problem, StopRule


def quadratic_problem(weights, start=1.0, half_width=1e3, center=0.0) -> Problem:
    """Loss ``Σ w_i (x_i − center)²`` as a mean squared residual, start ``(start, …)``."""
    w = torch.as_tensor(weights, dtype=torch.float64)
    n = len(w)
    bound = torch.full((n,), half_width, dtype=torch.float64)
    return Problem(
        names=tuple(f"x{i}" for i in range(n)),
        kinds=("length",) * n,
        lower=-bound,
        upper=bound,
        x0=torch.full((n,), start, dtype=torch.float64),
        residual_fn=lambda x: (x - center) * (w * n).sqrt(),
    )


def test_default_constants_are_hansens():
    c = CMAConstants.default(27)
    assert (c.population, c.parents) == (13, 6)
    assert math.isclose(float(c.weights.sum()), 1.0, rel_tol=1e-15)
    assert bool((c.weights > 0).all()) and bool((c.weights[1:] < c.weights[:-1]).all())
    assert math.isclose(c.mu_eff, 1 / float(c.weights.square().sum()))
    assert 1 < c.mu_eff < c.parents
    assert 0 < c.c_1 and 0 < c.c_mu and c.c_1 + c.c_mu <= 1
    assert 0 < c.c_c < 1 and 0 < c.c_sigma < 1 and c.d_sigma >= 1
    assert math.isclose(c.chi_n, math.sqrt(2) * math.exp(math.lgamma(14.0) - math.lgamma(13.5)), rel_tol=1e-4)


@pytest.mark.parametrize("n", [5, 27])
def test_constants_agree_with_the_cma_package(n):
    cma = pytest.importorskip("cma")
    ours = CMAConstants.default(n)
    es = cma.CMAEvolutionStrategy(n * [0.0], 0.5, {"verbose": -9, "CMA_active": False})
    theirs = es.sp
    assert theirs.popsize == ours.population and theirs.weights.mu == ours.parents
    torch.testing.assert_close(ours.weights, torch.tensor(theirs.weights[: ours.parents], dtype=torch.float64))
    assert math.isclose(ours.mu_eff, theirs.weights.mueff, rel_tol=1e-12)
    assert math.isclose(ours.c_c, theirs.cc, rel_tol=1e-12)
    assert math.isclose(ours.c_1, theirs.c1, rel_tol=1e-12)


def test_mean_moves_toward_the_better_samples():
    n, target = 8, torch.full((8,), 2.0, dtype=torch.float64)
    c = CMAConstants.default(n)
    state = CMAState.start(torch.zeros(n, dtype=torch.float64), sigma=1.0)
    y = state.steps(torch.randn(c.population, n, generator=torch.Generator().manual_seed(0), dtype=torch.float64))
    losses = (state.mean + state.sigma * y - target).square().sum(dim=1)
    selected = y[torch.argsort(losses)[: c.parents]]
    new = cma_update(state, c, selected)
    torch.testing.assert_close(new.mean, state.mean + state.sigma * (c.weights @ selected))
    distance = lambda m: float((m - target).norm())
    assert distance(new.mean) < distance(state.mean)
    assert distance(new.mean) < distance(state.mean + y.mean(dim=0))  # selection, not just averaging


def test_covariance_stays_symmetric_positive_definite_and_learns_an_ellipsoid():
    n = 6
    weights = torch.tensor([10.0 ** (4 * i / (n - 1)) for i in range(n)], dtype=torch.float64)
    c = CMAConstants.default(n)
    gen = torch.Generator().manual_seed(1)
    state = CMAState.start(torch.ones(n, dtype=torch.float64), sigma=0.5)
    for _ in range(400):
        y = state.steps(torch.randn(c.population, n, generator=gen, dtype=torch.float64))
        losses = ((state.mean + state.sigma * y).square() * weights).sum(dim=1)
        state = cma_update(state, c, y[torch.argsort(losses)[: c.parents]])
        assert torch.equal(state.cov, state.cov.T)
        assert float(torch.linalg.eigvalsh(state.cov).min()) > 0
        torch.testing.assert_close(state.basis @ torch.diag(state.scales.square()) @ state.basis.T, state.cov)
    # C approaches the inverse Hessian: variances fall along the axes as the weights rise
    variances = state.cov.diagonal()
    assert float(variances[0] / variances[-1]) > 1e2
    assert float((state.mean.square() * weights).sum()) < 1e-6


def test_length_limit_shortens_only_long_steps():
    n = 4
    c = CMAConstants.default(n)
    cov = torch.diag(torch.tensor([4.0, 1.0, 0.25, 1.0], dtype=torch.float64))
    eigenvalues, basis = torch.linalg.eigh(cov)
    state = CMAState(torch.zeros(n, dtype=torch.float64), 1.0, cov, basis, eigenvalues.sqrt(),
                     torch.zeros(n, dtype=torch.float64), torch.zeros(n, dtype=torch.float64))
    long = torch.tensor([[0.0, 0.0, 2 * c.injection_limit * 0.5, 0.0]], dtype=torch.float64)  # Mahalanobis 2 c_y
    short = torch.tensor([[1.0, 0.5, 0.0, 0.0]], dtype=torch.float64)
    limited = limit_length(state, torch.cat([long, short]), c.injection_limit)
    assert math.isclose(float(state.whiten(limited[0]).norm()), c.injection_limit, rel_tol=1e-12)
    torch.testing.assert_close(limited[0], long[0] / 2)
    assert torch.equal(limited[1], short[0])
    zero = torch.zeros(1, n, dtype=torch.float64)
    assert torch.equal(limit_length(state, zero, 1.0), zero)


@pytest.mark.parametrize("elitist", [True, False])
def test_one_batched_loss_call_per_generation(elitist):
    problem = quadratic_problem([1.0] * 5)
    calls = []
    counting = Problem(problem.names, problem.kinds, problem.lower, problem.upper, problem.x0,
                       lambda x: calls.append(x.shape[0]) or problem.residual_fn(x))
    stop = StopRule(tol=0.0, max_iter=7)
    res = ImprovedCMAES(elitist=elitist).minimize(counting, counting.x0, stop, torch.Generator())
    lam = CMAConstants.default(5).population
    assert res.iterations == 7
    assert calls == [1] + [lam - 1 if elitist else lam] * 7


def test_repair_converges_onto_an_active_bound():
    """The optimum (x = 3) lies outside the box [-1, 1]: the projected samples and their
    injected steps must carry the search to the corner, not stall or leave the box."""
    problem = quadratic_problem([1.0] * 5, start=0.0, half_width=1.0, center=3.0)
    stop = StopRule(tol=0.0, max_iter=60)
    res = ImprovedCMAES().minimize(problem, problem.x0, stop, torch.Generator().manual_seed(0))
    assert bool(((res.trace >= -1) & (res.trace <= 1)).all())
    assert float((res.x - 1.0).abs().max()) < 1e-3


def test_elitist_run_returns_the_best_point_it_evaluated():
    """Started near the optimum, most samples are worse than the start; the result is the best
    point evaluated (the start included) and lower than the start."""
    base = quadratic_problem([1.0, 10.0, 100.0], start=0.1)
    seen = []
    problem = Problem(base.names, base.kinds, base.lower, base.upper, base.x0,
                      lambda x: seen.append(x.detach().clone()) or base.residual_fn(x))
    res = ImprovedCMAES().minimize(problem, problem.x0, StopRule(tol=0.0, max_iter=5), torch.Generator().manual_seed(0))
    evaluated = torch.cat(seen)
    losses = base.loss(evaluated)
    assert float(res.loss_trace[-1]) == float(losses.min()) < float(res.loss_trace[0])
    assert torch.equal(res.x, evaluated[int(losses.argmin())])


def correlated_problem(n: int = 6, m: int = 40, seed: int = 0) -> Problem:
    """A linear least-squares problem with strongly correlated, badly scaled parameters and
    noise, started three standard deviations from its optimum along the worst-determined
    direction (where a first stage stopped by a tolerance leaves its error)."""
    gen = torch.Generator().manual_seed(seed)
    base = torch.randn(m, 1, generator=gen, dtype=torch.float64)
    design = (base + 1e-2 * torch.randn(m, n, generator=gen, dtype=torch.float64)) * torch.logspace(0, 2, n)
    target = torch.randn(m, generator=gen, dtype=torch.float64)
    optimum = torch.linalg.lstsq(design, target[:, None]).solution[:, 0]
    sigma = float((design @ optimum - target).norm()) / (m - n) ** 0.5
    _, singular, vh = torch.linalg.svd(design)
    start = optimum + 3 * sigma / float(singular[-1]) * vh[-1]
    bound = torch.full((n,), 1e3, dtype=torch.float64)
    return Problem(tuple(f"x{i}" for i in range(n)), ("length",) * n, -bound, bound, start,
                   lambda x: x @ design.T - target, lambda x: design.expand(x.shape[0], -1, -1))


def test_covariance_start_refines_where_a_fixed_scale_cannot():
    """From a point near the optimum of a correlated problem, the search distribution of the
    local covariance finds lower points within a few generations; fixed per-kind steps (the
    stand-alone default) sample far outside the valley and find none."""
    problem = correlated_problem()
    stop = StopRule(tol=0.0, max_iter=8)

    def fall(spec: str) -> float:
        res = ImprovedCMAES(start_scale=spec).minimize(problem.fresh(), problem.x0, stop,
                                                       torch.Generator().manual_seed(0))
        return 1.0 - float(res.loss_trace[-1] / res.loss_trace[0])

    assert fall("fixed") == 0.0
    assert fall("covariance") > 1e-3


def test_covariance_start_counts_its_linearisation_and_searches_the_identifiable_span():
    problem = quadratic_problem([1.0, 4.0, 9.0, 0.0])  # x3 has no effect: rank 3
    res = ImprovedCMAES(start_scale="covariance").minimize(problem, problem.x0, StopRule(tol=0.0, max_iter=3),
                                                           torch.Generator().manual_seed(0))
    assert res.jacobian_evals == 1
    assert res.residual_evals == 1 + 1 + 2 * 3 + 3 * (CMAConstants.default(3).population - 1)
    assert bool((res.trace[:, 3] == problem.x0[3]).all())
    with pytest.raises(ValueError, match="start_scale"):
        ImprovedCMAES(start_scale="wide")


def test_sphere_run_matches_the_cma_package():
    """Same dimension, population, start and σ0, non-elitist and unbounded, ten seeds each:
    the median best loss after 100 generations agrees within half a decade (of ~6.7 gained)."""
    cma = pytest.importorskip("cma")
    import numpy as np

    n, generations, sigma0 = 10, 100, 0.5
    ours, theirs = [], []
    for seed in range(10):
        problem = quadratic_problem([1.0] * n)
        res = ImprovedCMAES(sigma_length=sigma0, elitist=False).minimize(
            problem, problem.x0, StopRule(tol=0.0, max_iter=generations), torch.Generator().manual_seed(seed)
        )
        ours.append(math.log10(float(res.loss_trace[-1])))
        es = cma.CMAEvolutionStrategy(n * [1.0], sigma0, {"CMA_active": False, "seed": seed + 1, "verbose": -9})
        for _ in range(generations):
            xs = es.ask()
            es.tell(xs, [float(np.sum(np.square(x))) for x in xs])
        theirs.append(math.log10(es.result.fbest))
    start = math.log10(n)
    assert statistics.median(ours) < start - 5
    assert abs(statistics.median(ours) - statistics.median(theirs)) < 0.5
