"""Robust fits (optimizers.robust): scipy's losses exactly, the chain-rule Jacobian, LM on the robust problem at
scipy trf's minimiser, ``linear`` as the identity, the stacked and restricted forms, and the settings' errors."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.optimize import least_squares

from optimizers import Problem, StopRule, make
from optimizers.robust import LOSSES, RobustLoss, robust_cost, robust_linearized, robust_problem, robust_residuals
from optimizers.stack import ProblemStack
from optimizers.testing import synthetic_stack

ROBUST = [loss for loss in LOSSES if loss != "linear"]


def scipy_cost(r: np.ndarray, loss: str, scale: float) -> float:
    """scipy's ``cost`` (``0.5 Σ s²ρ(z)``) of the residuals ``r``: least_squares on a function that is ``r``
    whatever its one parameter, which stops at once (zero gradient) and reports the cost there."""
    done = least_squares(lambda x: r + 0 * x[0], np.zeros(1), jac=lambda x: np.zeros((len(r), 1)), loss=loss,
                         f_scale=scale, method="trf")
    assert done.nfev == 1
    return float(done.cost)


@pytest.mark.parametrize("loss", LOSSES)
@pytest.mark.parametrize("scale", [0.15, 1.0, 3.0])
def test_the_robust_cost_is_scipys(loss, scale):
    generator = torch.Generator().manual_seed(3)
    r = 4 * torch.randn(200, dtype=torch.float64, generator=generator)  # inside and far beyond the scale
    ours = robust_cost(r, loss, scale)
    theirs = scipy_cost(r.numpy(), loss, scale)
    assert math.isclose(0.5 * float(ours.sum()), theirs, rel_tol=1e-12)
    # the transform's squares are the costs, so a problem's mean-square loss is the mean robust cost
    assert torch.allclose(robust_residuals(r, loss, scale).square(), ours, rtol=1e-13, atol=0)


@pytest.mark.parametrize("loss", LOSSES)
def test_the_jacobian_is_the_chain_rule(loss):
    generator = torch.Generator().manual_seed(5)
    a = torch.randn(40, 3, dtype=torch.float64, generator=generator)
    b = 2 * torch.randn(40, dtype=torch.float64, generator=generator)

    def transformed(x):
        return robust_residuals(a @ x + b, loss, 0.7)

    x = torch.randn(3, dtype=torch.float64, generator=generator)
    expected = torch.autograd.functional.jacobian(transformed, x)
    r, jac = robust_linearized(a @ x + b, a, loss, 0.7)
    assert torch.allclose(r, transformed(x), rtol=1e-14, atol=0)
    assert torch.allclose(jac, expected, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("loss", ROBUST)
def test_the_jacobian_is_finite_at_a_zero_residual(loss):
    r = torch.tensor([[0.0, 1e-300, -1e-12, 5.0]], dtype=torch.float64)
    rt, jac = robust_linearized(r, torch.ones(1, 4, 1, dtype=torch.float64), loss, 0.5)
    assert bool(torch.isfinite(jac).all()) and bool(torch.isfinite(rt).all())
    assert jac[0, :3, 0].tolist() == pytest.approx([1.0, 1.0, 1.0], abs=1e-12)  # ρ'(0) = 1
    assert rt[0, 0] == 0


@pytest.mark.parametrize("loss", ROBUST)
def test_the_gauss_newton_weights_lie_between_triggs_and_irls(loss):
    """``w = g² = ρ'²z/ρ`` (the normal matrix's weight of GN on r̃) between Triggs's ``ρ' + 2zρ''`` and IRLS's
    ``ρ'``, and positive (optimizers.robust's docstring)."""
    from optimizers.robust import rho, shrink

    z = torch.logspace(-8, 6, 2001, dtype=torch.float64).requires_grad_()
    first = rho(z, loss)[1]
    (second,) = torch.autograd.grad(first.sum(), z)
    z, first = z.detach(), first.detach()
    w = shrink(z, loss)[1].square()
    assert bool((w > 0).all()) and bool((w <= first * (1 + 1e-12)).all())
    assert bool((w >= first + 2 * z * second - 1e-12).all())


def exponential_problem(t: torch.Tensor, y: torch.Tensor) -> Problem:
    """``y ≈ a·exp(b·t) + c`` as a Problem over ``(a, b, c)``, with a wide box."""
    def residuals(x):  # (B, 3) -> (B, m)
        return x[:, :1] * torch.exp(x[:, 1:2] * t) + x[:, 2:] - y

    def jacobian(x):
        e = torch.exp(x[:, 1:2] * t)
        return torch.stack([e, x[:, :1] * t * e, torch.ones_like(e)], dim=-1)

    big = torch.full((3,), 50.0, dtype=torch.float64)
    return Problem(("a", "b", "c"), ("length",) * 3, -big, big, torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64),
                   residuals, jacobian)


@pytest.mark.parametrize("loss", LOSSES)
def test_lm_on_the_robust_problem_reaches_scipys_minimiser(loss):
    generator = torch.Generator().manual_seed(11)
    t = torch.linspace(0, 2, 60, dtype=torch.float64)
    y = 2.0 * torch.exp(-1.3 * t) + 0.5 + 0.05 * torch.randn(60, dtype=torch.float64, generator=generator)
    y[[7, 23, 41]] += torch.tensor([3.0, -4.0, 5.0], dtype=torch.float64)  # outliers
    problem = exponential_problem(t, y)
    scale = 0.1
    expected = least_squares(lambda z: problem.residual_fn(torch.as_tensor(z)[None])[0].numpy(),
                             problem.x0.numpy(), jac=lambda z: problem.jacobian_fn(torch.as_tensor(z)[None])[0].numpy(),
                             loss=loss, f_scale=scale, method="trf", ftol=1e-15, xtol=1e-15, gtol=1e-15,
                             max_nfev=10_000).x
    robust = robust_problem(problem, loss, scale)
    result = make("lm").minimize(robust, robust.x0, StopRule(tol=0.0, max_iter=400, patience=3),
                                 torch.Generator().manual_seed(0))
    assert np.allclose(result.x.numpy(), expected, rtol=1e-6, atol=1e-9), (result.x, expected, result.message)
    # its loss is the mean robust cost
    cost = robust_cost(problem.residual_fn(result.x[None])[0], loss, scale).mean()
    assert math.isclose(float(robust.loss(result.x[None])[0]), float(cost), rel_tol=1e-12)
    if loss != "linear":  # the outliers pull the plain fit, not the robust one
        plain = make("lm").minimize(problem, problem.x0, StopRule(tol=0.0, max_iter=400, patience=3),
                                    torch.Generator().manual_seed(0))
        truth = torch.tensor([2.0, -1.3, 0.5], dtype=torch.float64)
        assert (result.x - truth).norm() < (plain.x - truth).norm()


def test_linear_is_the_identity_transform():
    problem = exponential_problem(torch.linspace(0, 1, 5, dtype=torch.float64), torch.ones(5, dtype=torch.float64))
    assert robust_problem(problem, "linear", 0.3) is problem
    assert RobustLoss().problem(problem) is problem and RobustLoss().stacked(None) is None
    r = torch.randn(4, 7, dtype=torch.float64)
    assert robust_residuals(r, "linear", 0.3) is r


@pytest.mark.parametrize("loss", ROBUST)
def test_the_restricted_and_stacked_forms_agree(loss):
    problems, stacked = synthetic_stack((1, 2), noise=0.05)
    chosen = RobustLoss(loss, 0.15)
    robust = [chosen.problem(problem) for problem in problems]
    x = torch.stack([problem.x0 for problem in problems])[:, None, :] + 0.01  # (K, 1, p)
    looped, with_model = ProblemStack.of(robust), ProblemStack.of(robust, chosen.stacked(stacked))
    for a, b in zip(looped.linearize(x), with_model.linearize(x)):
        assert torch.allclose(a, b, rtol=1e-10, atol=1e-12)
    rows = torch.tensor([3, 10, 50])
    sub = robust[0].restricted(rows)
    r, jac = sub.linearize(x[0])
    full_r, full_jac = robust[0].linearize(x[0])
    assert torch.allclose(r, full_r[:, rows], rtol=1e-12) and torch.allclose(jac, full_jac[:, rows], rtol=1e-12)
    assert torch.allclose(sub.residuals(x[0]), r, rtol=1e-12)
    assert torch.allclose(looped.restricted(rows).residuals(x), with_model.restricted(rows).residuals(x),
                          rtol=1e-10, atol=1e-12)
    # an outlier's robust residual is shrunk, an inlier's not
    plain = problems[0].residuals(x[0])[0]
    shrunk = robust[0].residuals(x[0])[0]
    assert bool((shrunk.abs() <= plain.abs() * (1 + 1e-12)).all())


@pytest.mark.parametrize(("name", "scale", "flag"), [("l2", 1.0, "--loss"), ("huber", 0.0, "--loss-scale"),
                                                     ("cauchy", math.inf, "--loss-scale"),
                                                     ("soft_l1", -1.0, "--loss-scale")])
def test_bad_settings_name_their_flag(name, scale, flag):
    with pytest.raises(ValueError, match=f"\\({flag}\\)"):
        RobustLoss(name, scale)


def lm_position_errors(scenario: str, loss: str = "linear", scale: float = 1.0) -> list[float]:
    """LM's gauge-free position error (``pos_err_aligned_mm``) on each case of ``scenario`` under its protocol
    defaults and the paper's stop rule, fitted with ``loss``, through the bench's cells."""
    from bench.data.scenarios import lookup
    from bench.experiment.cells import method_cells
    from bench.experiment.protocol import Protocol, make_cases
    from optimizers.run import CellLimits

    chosen = lookup(scenario)
    dataset = chosen.dataset()
    protocol = Protocol(cases=chosen.cases, case_size=chosen.case_size, train_fraction=chosen.train_fraction,
                        loss=loss, loss_scale=scale)
    cells = [method_cells(dataset, case, "lm", protocol, CellLimits(), (protocol.stop,))[0]
             for case in make_cases(len(dataset), protocol)]
    assert all(cell.record.status == "converged" for cell in cells)
    return [cell.record.pos_err_aligned_mm for cell in cells]


def test_soft_l1_brings_lm_on_outliers_to_within_one_and_a_half_of_the_clean_error():
    """Issue 28's bar: on ``synthetic-outliers``, ``--loss soft_l1`` (at the scenario's rule, 3σ of its noise) brings
    LM's median gauge-free position error over the ten cases to within 1.5× its error on the outlier-free
    ``synthetic`` scenario, which the plain fit on the outliers is not (measured: 0.129, 0.110 and 1.233 mm)."""
    from bench.data.scenarios import lookup

    loss, scale = lookup("synthetic-outliers").robust_loss
    assert (loss, scale) == ("soft_l1", pytest.approx(0.15))
    clean = float(np.median(lm_position_errors("synthetic")))
    robust = float(np.median(lm_position_errors("synthetic-outliers", loss, scale)))
    plain = float(np.median(lm_position_errors("synthetic-outliers")))
    assert robust <= 1.5 * clean < plain, (robust, clean, plain)


def test_a_robust_cell_records_plain_metrics_and_its_robust_objective(tmp_path, monkeypatch):
    """Only the fit is robust: the record's validation RMSE/MAE and training RMSE are of plain residuals at the
    fitted point, its trace's objective is the mean robust cost, and the protocol and the optimum cache name the
    loss (a least-squares protocol describes itself as before)."""
    from bench.data.scenarios import lookup
    from bench.experiment.cells import outcome_cell, setup_case
    from bench.experiment.protocol import Protocol, make_cases
    from bench.experiment.reference_optimum import reference_optimum
    from optimizers.run import run_one

    monkeypatch.setenv("CALBENCH_CACHE", str(tmp_path))
    dataset = lookup("synthetic-outliers").dataset()
    protocol = Protocol(cases=1, loss="soft_l1", loss_scale=0.15)
    assert protocol.describe()["loss"] == "soft_l1" and protocol.describe()["loss_scale"] == 0.15
    assert "loss" not in Protocol(cases=1).describe()
    case = make_cases(len(dataset), protocol)[0]
    setup = setup_case(dataset, case, robust=protocol.robust)
    plain_setup = setup_case(dataset, case)
    outcome = run_one(make("lm"), setup.problem, protocol.stop, 0)
    cell = outcome_cell(dataset, setup, "lm", "M2", "paper", outcome)
    x = setup.full(outcome.result.x)
    validation = setup.validation.residuals(x[None])[0]
    assert cell.record.rmse == pytest.approx(float(validation.square().mean().sqrt()), rel=1e-12)
    assert cell.record.mae == pytest.approx(float(validation.abs().mean()), rel=1e-12)
    train = plain_setup.problem.residuals(outcome.result.x[None])[0]
    assert cell.record.train_rmse == pytest.approx(float(train.square().mean().sqrt()), rel=1e-12)
    robust_objective = float(robust_cost(train, "soft_l1", 0.15).mean())
    assert cell.traces[-1].train_loss == pytest.approx(robust_objective, rel=1e-9)
    assert robust_objective < 0.5 * float(train.square().mean())  # the outliers cost less than their squares
    robust_optimum, x_optimum = reference_optimum(setup, {"data": "outliers"}, seed=0)
    at_optimum = plain_setup.problem.residuals(x_optimum[None])[0]
    assert robust_optimum.train_rmse == pytest.approx(float(at_optimum.square().mean().sqrt()), rel=1e-12)
    plain_optimum, _ = reference_optimum(plain_setup, {"data": "outliers"}, seed=0)
    assert len(list((tmp_path / "optimum").iterdir())) == 2  # the loss is part of the key
    assert robust_optimum.loss <= robust_objective * (1 + 1e-9) and robust_optimum.loss < plain_optimum.loss


def test_the_outliers_table_reports_both_losses(tmp_path):
    """``calbench table --scenario synthetic-outliers`` runs its methods again with the scenario's robust loss into
    ``robust/`` (a run folder of its own whose env.json and run.json name the loss), and report.md sets the two
    fits side by side."""
    import json

    from bench.cli.main import main
    from bench.reporting.robust import loss_sentence
    from bench.storage.run_folder import validate_run

    out = tmp_path / "table"
    assert main(["table", "--scenario", "synthetic-outliers", "--methods", "lm", "--cases", "2", "--rankings", "",
                 "--repeats", "1", "--no-box-study", "--quiet", "--jobs", "1", "--out", str(out)]) == 0
    companion = out / "robust"
    assert validate_run(companion) == []
    env = json.loads((companion / "env.json").read_text())
    assert (env["loss"], env["loss_scale"]) == ("soft_l1", 0.15) and "loss" not in json.loads((out / "env.json")
                                                                                               .read_text())
    assert json.loads((companion / "run.json").read_text())["fingerprint"]["protocol"]["loss"] == "soft_l1"
    report = (out / "report.md").read_text()
    assert "## Robust fit" in report and "| M2 lm |" in report.split("## Robust fit")[1]
    assert "`soft_l1` with the scale 0.15 mm" in loss_sentence(env)


@pytest.mark.parametrize("method", ["lm", "amlm", "lm-bas", "ekf", "ukf-vslm", "ekf-icmaes", "pso", "bipso",
                                    "amlm-bipso"])
def test_every_paper_method_fits_a_robust_problem(method):
    """Each method runs on the robust problem through the one interface: its result passes the bench's checks
    (the loss trace is the robust objective at the returned point) and lowers the robust objective."""
    from optimizers.run import run_one
    from optimizers.testing import synthetic_problem

    problem = RobustLoss("soft_l1", 0.15).problem(synthetic_problem(noise=0.05)[0])
    outcome = run_one(make(method), problem, StopRule(max_iter=4), 0)
    assert outcome.usable and outcome.result is not None, outcome.message
    start = float(problem.fresh().loss(problem.x0[None])[0])
    assert float(outcome.result.loss_trace[-1]) < start
