"""Tikhonov regularisation toward the nominal (issue 28, item 3: ``calibrate --regularize λ``): the prior rows of
:mod:`optimizers.regularize` on one problem and on a stack, what the bench regularises, its effect on a small poorly
conditioned data set, and λ = 0 as no regularisation."""

from __future__ import annotations

import json
import math

import pandas as pd
import pytest
import torch

from bench.cli.main import main
from bench.data.datasets import synthetic_dataset
from bench.experiment.case_models import case_models
from bench.tasks.calibrate import calibrate
from bench.tasks.regularized import regularized_parameters
from kinematics.jacobian import batched_jacobian
from kinematics.measurement import StackedCableModel
from kinematics.truth import truth_reference
from optimizers import ParameterMask, Problem, StopRule, make
from optimizers.regularize import SCALES, Tikhonov, normal_condition, regularized_problem
from optimizers.robust import robust_problem
from optimizers.run import run_one
from optimizers.stack import ProblemStack

SMALL_ROWS, SMALL_SEED, WEIGHT = 70, 2, 1e-3
"""The small data set: 70 simulated IRB 120 cable rows (56 to train 27 parameters of which 20 are identifiable, the
wrist barely excited, as in RobotCali), and λ = 1e-3 (about σ²/τ² for 0.05 mm noise and a 1.6 mm prior spread)."""


def linear_problem(weight: float = 0.0) -> tuple[Problem, torch.Tensor, torch.Tensor]:
    """``r = A x − b`` over a length and an angle, nearly collinear columns; its regularised problem and the ridge
    solution ``(AᵀA + λS⁻²)⁻¹ (Aᵀb + λS⁻² x0)`` in closed form."""
    generator = torch.Generator().manual_seed(0)
    a = torch.randn(12, 2, generator=generator, dtype=torch.float64)
    a[:, 1] = 500 * a[:, 0] + 1e-3 * torch.randn(12, generator=generator, dtype=torch.float64)  # mm per rad
    b = torch.randn(12, generator=generator, dtype=torch.float64)
    x0 = torch.tensor([0.2, -1e-3], dtype=torch.float64)
    problem = Problem(("a", "t"), ("length", "angle"), torch.full((2,), -1e3, dtype=torch.float64),
                      torch.full((2,), 1e3, dtype=torch.float64), x0, lambda x: x @ a.T - b)
    prior = torch.diag(torch.tensor([1 / SCALES["length"] ** 2, 1 / SCALES["angle"] ** 2], dtype=torch.float64))
    ridge = torch.linalg.solve(a.T @ a + weight * prior, a.T @ b + weight * prior @ x0)
    return regularized_problem(problem, weight), ridge, x0


def test_lm_on_the_regularised_problem_finds_the_ridge_solution():
    for weight in (1e-4, 1e-2, 1.0):
        problem, ridge, x0 = linear_problem(weight)
        result = run_one(make("lm"), problem, StopRule(tol=1e-14, max_iter=200), 0).result
        assert result is not None
        torch.testing.assert_close(result.x, ridge, rtol=1e-6, atol=1e-9)
    plain, _, x0 = linear_problem(0.0)
    assert plain.residuals(x0[None]).shape == (1, 12)  # λ = 0: no prior rows


def test_the_prior_rows_their_jacobian_and_restrictions():
    data = synthetic_dataset(seed=0, rows=80)
    train, _ = case_models(data, torch.arange(60), torch.arange(60, 80))
    base = Problem.from_model(train, train.start())
    assert regularized_problem(base, 0.0) is base and Tikhonov().problem(base) is base
    chosen = torch.arange(base.p) < 24  # the DH deviations, not the port
    problem = regularized_problem(robust_problem(base, "soft_l1", 0.1), 0.04, chosen)
    x = base.x0[None] + 1e-3 * torch.randn(3, base.p, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    r = problem.residuals(x)
    assert r.shape == (3, 60 + 24)
    scales = torch.tensor([SCALES[k] for k in base.kinds[:24]], dtype=torch.float64)
    torch.testing.assert_close(r[:, 60:], 0.2 * (x - base.x0)[:, :24] / scales, rtol=1e-15, atol=0)  # not robust
    torch.testing.assert_close(problem.jacobian(x), batched_jacobian(problem.residual_fn, x), rtol=1e-9, atol=1e-9)
    for rows in ([5], [61], [0, 3, 70, 83]):
        sub = problem.restricted(torch.tensor(rows))
        torch.testing.assert_close(sub.residuals(x), r[:, rows], rtol=1e-14, atol=0)
        torch.testing.assert_close(sub.jacobian(x), problem.jacobian(x)[:, rows], rtol=1e-12, atol=1e-12)
    with pytest.raises(ValueError, match="--regularize takes a finite weight"):
        Tikhonov(-1.0)


def test_a_stack_of_regularised_problems_evaluates_as_the_problems_alone():
    data = synthetic_dataset(seed=1, rows=120)
    models = [case_models(data, torch.arange(k, k + 40), torch.arange(100, 120))[0] for k in (0, 40)]
    problems = [Problem.from_model(model, model.start()) for model in models]
    chosen = torch.arange(problems[0].p) < 24
    regularize = Tikhonov(0.01)
    looped = ProblemStack.of([regularize.problem(p, chosen) for p in problems])
    nominal = torch.stack([p.x0 for p in problems])
    stacked = ProblemStack.of(looped.problems, regularize.stacked(StackedCableModel.of(models), nominal,
                                                                  problems[0].kinds, chosen))
    x = nominal[:, None] + 1e-3 * torch.randn(2, 3, problems[0].p, generator=torch.Generator().manual_seed(2),
                                              dtype=torch.float64)
    torch.testing.assert_close(stacked.residuals(x), looped.residuals(x), rtol=1e-12, atol=1e-12)
    for a, b in zip(stacked.linearize(x), looped.linearize(x)):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-10)
    rows = torch.tensor([1, 39, 40, 63])  # data rows, then prior rows
    torch.testing.assert_close(stacked.restricted(rows).residuals(x), looped.restricted(rows).residuals(x),
                               rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(stacked.residuals(x, active=[False, True])[1], looped.residuals(x)[1],
                               rtol=1e-12, atol=1e-12)


def test_the_robot_s_geometry_is_regularised_not_the_setup():
    from kinematics import ParameterLayout
    from kinematics.chain import with_frames
    from kinematics.robot import IRB120

    layout = ParameterLayout.of(with_frames(IRB120), with_anchor=False)
    chosen = regularized_parameters(layout, ParameterMask.everything(torch.zeros(layout.size, dtype=torch.float64)))
    assert [n for n, c in zip(layout.names, chosen.tolist()) if not c] == [
        "base_x", "base_y", "base_z", "base_rz", "base_ry", "base_rx", "tool_x", "tool_y", "tool_z"]
    cable = ParameterLayout.of(IRB120, with_anchor=True)
    assert regularized_parameters(cable, ParameterMask.everything(torch.zeros(27, dtype=torch.float64))).sum() == 24
    assert math.isinf(normal_condition(torch.zeros(4, 2, dtype=torch.float64), ("length", "angle")))


@pytest.fixture(scope="module")
def small():
    return synthetic_dataset(seed=SMALL_SEED, rows=SMALL_ROWS)


def test_regularisation_lowers_the_parameter_error_on_a_small_poorly_conditioned_set(small):
    """On 56 training rows the plain fit moves the wrist's poorly excited angles by degrees (noise fitted as
    geometry: 1.26° RMS error against the truth); λ = 1e-3 keeps them near the nominal (0.14°), lowers the length
    error too, predicts the held-out rows as well (within 1 µm) and makes the normal matrix regular."""
    plain = calibrate(small, "lm", StopRule(), seed=0)
    fitted = calibrate(small, "lm", StopRule(), seed=0, regularize=Tikhonov(WEIGHT))
    reference = truth_reference(small.robot, small.truth, small.q)
    with_prior, without = reference.metrics(fitted.x), reference.metrics(plain.x)
    assert with_prior["param_err_angle_deg"] < 0.25 * without["param_err_angle_deg"]
    assert with_prior["param_err_length_mm"] < 0.7 * without["param_err_length_mm"]
    assert with_prior["pos_err_aligned_mm"] <= without["pos_err_aligned_mm"] * 1.01
    effect = fitted.summary()["regularization"]
    assert effect["regularize"] == WEIGHT and effect["without"]["after"] == plain.after  # the same split, no prior
    assert effect["with"]["after"] == fitted.after and abs(effect["held_out_rmse_change_mm"]) < 1e-3
    assert effect["with"]["distance"]["scaled_norm"] < 0.2 * effect["without"]["distance"]["scaled_norm"]
    assert effect["without"]["condition"] is None and effect["with"]["condition"] < 1e7  # singular → regular


def test_lambda_zero_is_no_regularisation(small):
    plain = calibrate(small, "lm", StopRule(), seed=0)
    zero = calibrate(small, "lm", StopRule(), seed=0, regularize=Tikhonov(0.0))
    assert torch.equal(zero.x, plain.x) and zero.summary() == plain.summary()
    assert "regularization" not in zero.summary()


def test_the_cli_reports_the_fit_with_and_without_the_prior(small, tmp_path, capsys):
    table = pd.DataFrame(torch.rad2deg(small.q).numpy(), columns=[f"q{j}" for j in range(1, 7)])
    table["L"] = small.lengths.numpy()
    path = tmp_path / "small.csv"
    table.to_csv(path, index=False)
    out = tmp_path / "cal"
    argv = ["calibrate", "--data", str(path), "--method", "lm", "--validation", "kfold:5", "--regularize", "0.001",
            "--out", str(out)]
    assert main(argv) == 0
    printed = capsys.readouterr().out
    line = next(line for line in printed.splitlines() if line.startswith("--regularize 0.001"))
    assert "with it RMSE" in line and "without it RMSE" in line and "condition singular" in line
    doc = json.loads((out / "calibration.json").read_text())["regularization"]
    assert set(doc["with"]) == {"after", "distance", "condition"} and doc["scale_angle_mrad"] == 1.0
    assert doc["with"]["distance"]["scaled_norm"] < doc["without"]["distance"]["scaled_norm"]
    assert main([*argv[:-2], "--regularize", "-1", "--out", str(tmp_path / "bad")]) == 2
    err = capsys.readouterr().err
    assert "--regularize takes a finite weight λ ≥ 0, got -1.0" in err and len(err.strip().splitlines()) == 1
