"""The bound-constrained LM pieces (optimizers.bounded) and the LM family on problems whose optimum
sits on bounds: a linear least squares with a known constrained solution, the synthetic cable
problem in a tightened box, and a RobotCali-new case against scipy's trf with tight tolerances."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest
import scipy.optimize
import torch

from bench.data.datasets import load_table
from bench.experiment.cells import setup_case
from bench.experiment.protocol import Protocol, make_cases
from optimizers import make
from optimizers.bounded import (
    bounded_step,
    box_qp,
    damped_step,
    projected_gradient_norm,
    solve_bounded,
)
from optimizers.problem import Problem, StopRule
from optimizers.testing import synthetic_problem

LM_FAMILY = ("lm", "amlm", "vslm")


def constrained_linear_problem(m: int = 20, p: int = 6, seed: int = 5):
    """``r = A x − b`` in the box ``[−1, 1]^p`` whose constrained minimiser ``x*`` is known by
    construction: ``x*₀ = −1`` (gradient pushing below it), ``x*₁ = 1`` (pushing above it), the rest
    inside with zero gradient; ``b`` solves ``Aᵀ(A x* − b) = g*``. Returns ``(problem, x*, g*)``."""
    gen = torch.Generator().manual_seed(seed)
    a = torch.randn(m, p, generator=gen, dtype=torch.float64)
    x_star = torch.tensor([-1.0, 1.0, 0.3, -0.2, 0.5, 0.0], dtype=torch.float64)[:p]
    g_star = torch.zeros(p, dtype=torch.float64)
    g_star[0], g_star[1] = 4.0, -3.0  # KKT: g ≥ 0 on a lower bound, g ≤ 0 on an upper one
    w = a @ torch.linalg.solve(a.T @ a, g_star)  # Aᵀ w = g*
    b = a @ x_star - w
    ones = torch.ones(p, dtype=torch.float64)
    problem = Problem(tuple(f"x{i}" for i in range(p)), ("length",) * p, -ones, ones, 0.0 * ones,
                      lambda x: x @ a.T - b, lambda x: a.expand(x.shape[0], m, p))
    return problem, x_star, g_star


def gradient(problem: Problem, x: torch.Tensor) -> torch.Tensor:
    """``Jᵀr`` at ``x: (p,)``, the gradient of ``½‖r‖²``."""
    r, jac = problem.linearize(x[None])
    return jac[0].T @ r[0]


def tight_cable_problem() -> Problem:
    """The kit's noise-free cable problem in a box of ±0.05 mm, ±0.005° around the start: its
    true deviation lies outside, so the optimum sits on most bounds (25 of 27)."""
    problem, _, _ = synthetic_problem()
    half = problem.by_kind(0.05, 0.005)
    return dataclasses.replace(problem.fresh(), lower=problem.x0 - half, upper=problem.x0 + half)


def test_projected_gradient_norm_is_zero_exactly_at_a_kkt_point():
    lower, upper = torch.zeros(3, dtype=torch.float64), torch.ones(3, dtype=torch.float64)
    x = torch.tensor([0.0, 1.0, 0.5], dtype=torch.float64)
    assert projected_gradient_norm(x, torch.tensor([2.0, -3.0, 0.0], dtype=torch.float64), lower, upper) == 0.0
    # a gradient pulling x₀ into the box, x₂'s gradient not zero: both count, capped by the box
    assert projected_gradient_norm(x, torch.tensor([-0.25, -3.0, 0.1], dtype=torch.float64), lower, upper) == 0.25
    assert projected_gradient_norm(x, torch.tensor([0.0, 0.0, -5.0], dtype=torch.float64), lower, upper) == 0.5


@pytest.mark.parametrize("seed", range(6))
def test_box_qp_matches_bounded_variable_least_squares(seed):
    """``½hᵀHh + gᵀh = ½‖Lᵀh + L⁻¹g‖² + const`` for ``H = LLᵀ``, so scipy's BVLS solves the same box
    QP (on the entries that are not pinned, the pinned one being 0)."""
    gen = torch.Generator().manual_seed(seed)
    p = 8
    root = torch.randn(p, p, generator=gen, dtype=torch.float64)
    hessian = root @ root.T + 0.1 * torch.eye(p, dtype=torch.float64)
    g = torch.randn(p, generator=gen, dtype=torch.float64) * 3
    lo = -torch.rand(p, generator=gen, dtype=torch.float64) * 0.3
    hi = torch.rand(p, generator=gen, dtype=torch.float64) * 0.3
    lo[0] = hi[1] = 0.0  # two parameters sit on a bound: held at the start, released if the model says so
    lo[2] = hi[2] = 0.0  # and one is pinned
    h = box_qp(hessian, g, lo, hi)
    rest = torch.tensor([i for i in range(p) if i != 2])
    chol = torch.linalg.cholesky(hessian[rest][:, rest])
    target = -torch.linalg.solve_triangular(chol, g[rest, None], upper=False)[:, 0]
    reference = scipy.optimize.lsq_linear(chol.T.numpy(), target.numpy(), bounds=(lo[rest].numpy(), hi[rest].numpy()),
                                          method="bvls", tol=1e-14)
    assert bool(((h >= lo) & (h <= hi)).all()) and h[2] == 0.0
    torch.testing.assert_close(h[rest], torch.from_numpy(reference.x), rtol=0, atol=1e-10)


def test_bounded_step_is_eq_9_while_eq_9_stays_inside():
    problem, _, _ = constrained_linear_problem()
    wide = dataclasses.replace(problem, lower=problem.lower * 1e3, upper=problem.upper * 1e3)
    x = wide.x0
    r, jac = wide.linearize(x[None])
    step = bounded_step(jac[0], r[0], x, wide.lower, wide.upper, 5.0)
    assert torch.equal(step, damped_step(jac[0], r[0], 5.0))


def test_bounded_step_reaches_the_constrained_optimum_of_a_linear_least_squares():
    """The damped model of a linear problem is exact: with μ → 0 one bounded step from any feasible
    point lands on ``x*``, which projecting eq. 9's step onto the box does not."""
    problem, x_star, g_star = constrained_linear_problem()
    x = torch.tensor([0.9, -0.9, 0.0, 0.0, -0.5, 0.5], dtype=torch.float64)
    r, jac = problem.linearize(x[None])
    step = bounded_step(jac[0], r[0], x, problem.lower, problem.upper, 1e-12)
    torch.testing.assert_close(x + step, x_star, rtol=0, atol=1e-9)
    clipped = problem.clip(x + damped_step(jac[0], r[0], 1e-12))
    assert float((clipped - x_star).abs().max()) > 1e-2
    torch.testing.assert_close(gradient(problem, x_star), g_star, rtol=0, atol=1e-9)
    assert projected_gradient_norm(x_star, g_star, problem.lower, problem.upper) == 0.0


@pytest.mark.parametrize("spec", LM_FAMILY)
def test_lm_family_reaches_the_constrained_optimum_of_a_linear_least_squares(spec):
    problem, x_star, _ = constrained_linear_problem()
    result = make(spec).minimize(problem.fresh(), problem.x0, StopRule(tol=1e-14, max_iter=60), torch.Generator())
    torch.testing.assert_close(result.x, x_star, rtol=0, atol=1e-6)
    assert projected_gradient_norm(result.x, gradient(problem, result.x), problem.lower, problem.upper) < 1e-6
    assert "projected gradient" in result.message and "2 of 6 parameters on a bound" in result.message


def test_solve_bounded_reaches_the_constrained_optimum_of_a_linear_least_squares():
    problem, x_star, g_star = constrained_linear_problem()
    x, loss = solve_bounded(problem.fresh(), problem.x0)
    torch.testing.assert_close(x, x_star, rtol=0, atol=1e-8)
    assert loss == pytest.approx(float(problem.loss(x_star[None])[0]), rel=1e-12)


@pytest.fixture(scope="module")
def tight_optimum():
    """The tightened cable problem, ``solve_bounded``'s point and objective on it, and the
    projected gradient at the start."""
    problem = tight_cable_problem()
    x, loss = solve_bounded(problem.fresh(), problem.x0)
    return problem, x, loss, projected_gradient_norm(problem.x0, gradient(problem, problem.x0), problem.lower,
                                                     problem.upper)


def test_solve_bounded_is_stationary_on_the_tightened_cable_problem(tight_optimum):
    problem, x, loss, start_measure = tight_optimum
    g = gradient(problem, x)
    on_lower, on_upper = x <= problem.lower, x >= problem.upper
    assert int((on_lower | on_upper).sum()) >= 20, "the optimum must sit on bounds for this test to mean anything"
    assert projected_gradient_norm(x, g, problem.lower, problem.upper) < 1e-5 * start_measure
    # KKT signs: every parameter held on a bound is pushed outward (or not at all)
    assert bool((g[on_lower] >= 0).all()) and bool((g[on_upper] <= 0).all())
    assert loss == pytest.approx(float(problem.loss(x[None])[0]), rel=1e-15)


@pytest.mark.parametrize("spec", LM_FAMILY)
def test_lm_family_reaches_the_bounded_optimum_of_the_tightened_cable_problem(spec, tight_optimum):
    problem, x_ref, loss_ref, start_measure = tight_optimum
    result = make(spec).minimize(problem.fresh(), problem.x0, StopRule(tol=1e-14, max_iter=60), torch.Generator())
    loss = float(result.loss_trace[-1])
    assert abs(loss - loss_ref) <= 1e-10 * loss_ref
    assert projected_gradient_norm(result.x, gradient(problem, result.x), problem.lower, problem.upper) < (
        1e-3 * start_measure)


@pytest.mark.parametrize("spec", LM_FAMILY)
def test_lm_family_under_the_paper_rule_gets_close_on_the_tightened_cable_problem(spec, tight_optimum):
    """Where clipping stalled on the bounds, the bounded step reaches the box's optimum within
    1e-5 of the objective in a few iterations of the paper's rule."""
    problem, _, loss_ref, _ = tight_optimum
    result = make(spec).minimize(problem.fresh(), problem.x0, StopRule(), torch.Generator())
    assert float(result.loss_trace[-1]) <= loss_ref * (1 + 1e-5)
    assert result.iterations <= 10


def test_bounded_pieces_follow_the_dtype_of_their_inputs():
    problem, _, _ = constrained_linear_problem()
    x = torch.tensor([0.9, -0.9, 0.0, 0.0, -0.5, 0.5], dtype=torch.float32)
    r, jac = (t.float() for t in problem.linearize(x.double()[None]))
    step = bounded_step(jac[0], r[0], x, problem.lower.float(), problem.upper.float(), 1e-3)
    assert step.dtype == torch.float32 and step.shape == x.shape
    assert bool(((x + step >= problem.lower.float() - 1e-6) & (x + step <= problem.upper.float() + 1e-6)).all())


@pytest.fixture(scope="module")
def robotcali_case(robotcali_new):
    """The problem of case 7 of the paper's protocol on RobotCali-new (scipy trf converges on it
    in ~17 000 evaluations; 12–17 of its 27 bounds are active at the optimum of the ten cases)."""
    data = load_table(robotcali_new)
    return setup_case(data, make_cases(len(data), Protocol())[7]).problem


TRF_REFERENCE = Path(__file__).parent / "fixtures" / "trf-robotcali-new-case7.json"
"""scipy's trf on the RobotCali-new case of :func:`robotcali_case` with ftol = xtol = gtol = 1e-15 (about 40 s of
CPU): its answer, cached. ``python tests/test_bounded.py`` writes it again (after a change of the case)."""


def trf_reference(problem) -> dict:
    """scipy's trf inside the box from the start, tolerances 1e-15: ``{"x", "loss", "status", "scipy"}``."""
    def residuals(v: np.ndarray) -> np.ndarray:
        return problem.residuals(torch.from_numpy(v)[None])[0].numpy()

    def jacobian(v: np.ndarray) -> np.ndarray:
        return problem.jacobian(torch.from_numpy(v)[None])[0].numpy()

    fit = scipy.optimize.least_squares(residuals, problem.clip(problem.x0).numpy(), jac=jacobian,
                                       bounds=(problem.lower.numpy(), problem.upper.numpy()), method="trf",
                                       x_scale=1.0, ftol=1e-15, xtol=1e-15, gtol=1e-15, max_nfev=100_000)
    return {"x": fit.x.tolist(), "loss": float(np.mean(fit.fun**2)), "status": int(fit.status),
            "scipy": scipy.__version__}


def test_solve_bounded_matches_scipy_trf_with_tight_tolerances(robotcali_case):
    problem = robotcali_case
    x, loss = solve_bounded(problem.fresh(), problem.x0)
    fit = json.loads(TRF_REFERENCE.read_text())
    assert fit["status"] > 0
    # the cached answer is of this problem: its point gives its objective here (to rounding)
    scipy_x = torch.tensor(fit["x"], dtype=torch.float64)
    assert bool(((scipy_x >= problem.lower) & (scipy_x <= problem.upper)).all())
    assert math.isclose(float(problem.loss(scipy_x[None])[0]), fit["loss"], rel_tol=1e-12)
    scipy_loss = fit["loss"]
    assert abs(loss - scipy_loss) < 1e-6 * scipy_loss
    assert loss <= scipy_loss * (1 + 1e-12), "no worse than scipy beyond its own ftol"
    assert bool(((x >= problem.lower) & (x <= problem.upper)).all())
    assert math.isclose(loss, float(problem.loss(x[None])[0]), rel_tol=1e-15)


if __name__ == "__main__":  # writes TRF_REFERENCE again
    data = load_table(Path(__file__).resolve().parents[2] / "shared" / "data" / "robotcali" / "RobotCali-new.xlsx")
    TRF_REFERENCE.write_text(json.dumps(trf_reference(setup_case(data, make_cases(len(data), Protocol())[7]).problem),
                                        indent=1) + "\n")


def test_on_the_tuning_set_the_box_step_fits_at_least_as_well_as_projecting_eq_9(monkeypatch):
    """The step was chosen on the RobotCali-new evaluation cases (module docstring); on the synthetic tuning set
    (:mod:`bench.experiment.tuning`, 20 cases) the choice stands: under the paper's rule LM's training RMSE over the
    noise, geometric mean over the cases, is no higher with the box step than with eq. 9's step projected onto the
    box, and the projection is worse by more than 1 % in some case."""
    import optimizers.bounded as bounded
    from bench.experiment.tuning import TUNING_PROTOCOL, tuning_cases
    from optimizers.run import run_one

    def train_scores() -> np.ndarray:
        scores = []
        for case in tuning_cases():
            result = run_one(make("lm"), case.setup.problem, TUNING_PROTOCOL.stop, case.seed).result
            residuals = case.setup.train.residuals(case.setup.full(result.x)[None])[0]
            scores.append(float(residuals.square().mean().sqrt()) / case.noise_mm)
        return np.array(scores)

    box = train_scores()
    monkeypatch.setattr(bounded, "bounded_step", lambda jac, r, x, lower, upper, mu: damped_step(jac, r, mu))
    projected = train_scores()  # lm_trial clips x + Δx onto the box: the projection
    assert np.exp(np.log(box).mean()) <= np.exp(np.log(projected).mean())
    assert (projected > 1.01 * box).any()
