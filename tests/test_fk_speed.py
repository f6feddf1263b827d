"""Timings of the kinematics kernels (pytest-benchmark), each also a check that the
variants agree, so the file is a smoke test under ``--benchmark-disable`` too.

Cable residuals at the population methods' size (B = 200 parameter sets × N = 96
poses, 2 threads), eager and compiled ahead of time; the B = 1 Jacobian in closed form and with
torch.func. No wall-clock assertions: compare the numbers in the benchmark table.
"""

from __future__ import annotations

import warnings

import pytest
import torch

from bench.performance.throughput import measure_throughput
from kinematics import IRB120, CableModel, PoseSet, batched_jacobian, positions
from kinematics.cable_kernels import CABLE_RESIDUALS
from kinematics.simulate import ROBOTCALI_JOINT_RANGES_DEG, random_joint_angles, random_truth, simulate_cable_lengths

BATCH, POSES = 200, 96
THREADS = 2  # the speed target's setting (the suite's conftest runs on 1)
FAST_ROUNDS = {"rounds": 200, "iterations": 20, "warmup_rounds": 1}
"""Calls of well under a millisecond: 200 rounds of 20 calls each (pytest-benchmark's default calibration would
keep thousands of raw timings per benchmark in the committed JSON)."""
SLOW_ROUNDS = {"rounds": 50, "iterations": 1, "warmup_rounds": 1}


@pytest.fixture(autouse=True)
def two_threads():
    previous = torch.get_num_threads()
    torch.set_num_threads(THREADS)
    yield
    torch.set_num_threads(previous)


@pytest.fixture(scope="module")
def case():
    gen = torch.Generator().manual_seed(2024)
    truth = random_truth(IRB120, gen)
    q = random_joint_angles(POSES, ROBOTCALI_JOINT_RANGES_DEG, gen)
    lengths = simulate_cable_lengths(IRB120, q, truth, 0.02, gen)
    poses = PoseSet.from_angles(IRB120, q)
    x = truth.x + 0.01 * torch.randn(BATCH, truth.x.numel(), generator=gen, dtype=torch.float64)
    # reference: the distance from the port to the flange positions, minus the length
    reference = (positions(poses, x) - x[:, None, 24:]).norm(dim=-1) - lengths
    return poses, lengths, x, reference


@pytest.mark.benchmark(group="cable residuals B=200 N=96")
def test_cable_residuals_eager(benchmark, case):
    poses, lengths, x, reference = case
    model = CableModel(poses, lengths, compile_mode="off")
    r = benchmark(model.residuals, x)
    assert r.shape == (BATCH, POSES) and r.dtype == torch.float64
    torch.testing.assert_close(r, reference, atol=1e-10, rtol=0)


@pytest.mark.benchmark(group="cable residuals B=200 N=96")
def test_cable_residuals_compiled(benchmark, case):
    poses, lengths, x, reference = case
    model = CableModel(poses, lengths, compile_mode="auto")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        first = model.residuals(x)  # loads the compiled kernel (built first on a new machine), outside the timing
    fallbacks = [str(w.message) for w in caught if "no compiled" in str(w.message)]
    assert not fallbacks and CABLE_RESIDUALS.runner_for((x,), IRB120.n_joints, mode="auto"), fallbacks
    r = benchmark.pedantic(model.residuals, args=(x,), **FAST_ROUNDS)
    torch.testing.assert_close(r, first, atol=0, rtol=0)
    torch.testing.assert_close(r, reference, atol=1e-9, rtol=0)
    # one compiled kernel serves other batch and pose counts (dynamic shapes)
    sub = model.subset(slice(0, 40))
    torch.testing.assert_close(sub.residuals(x[:7]), reference[:7, :40], atol=1e-9, rtol=0)


@pytest.mark.benchmark(group="cable jacobian B=1 N=96")
def test_cable_jacobian_analytic(benchmark, case):
    poses, lengths, x, _ = case
    model = CableModel(poses, lengths)
    jac = benchmark.pedantic(model.jacobian, args=(x[:1],), **FAST_ROUNDS)
    assert jac.shape == (1, POSES, 27)
    torch.testing.assert_close(jac, batched_jacobian(model.residuals, x[:1]), atol=1e-9, rtol=1e-10)


@pytest.mark.benchmark(group="cable jacobian B=1 N=96")
def test_cable_jacobian_autodiff(benchmark, case):
    poses, lengths, x, _ = case
    model = CableModel(poses, lengths)
    jac = benchmark(batched_jacobian, model.residuals, x[:1])
    torch.testing.assert_close(jac, model.jacobian(x[:1]), atol=1e-9, rtol=1e-10)


def test_measure_throughput_reports_consistent_figures():
    threads = torch.get_num_threads()
    out = measure_throughput(batch=20, poses=24, repeats=3, kernel="eager", threads=1, min_seconds=0.001)
    assert torch.get_num_threads() == threads  # restored
    assert out["batch"] == 20 and out["poses"] == 24 and out["threads"] == 1 and out["compiled"] is False
    assert out["kernel"] == "eager torch"
    assert out["residual_seconds_best"] <= out["residual_seconds"]
    assert out["poses_per_second"] == pytest.approx(20 * 24 / out["residual_seconds"])
    assert out["max_abs_jacobian_difference"] < 1e-9
    assert out["jacobian_speedup"] == pytest.approx(out["jacobian_autodiff_seconds"] / out["jacobian_analytic_seconds"])


@pytest.mark.parametrize("parameterisation, parameters", [("mdh", 27), ("hayati", 27), ("urdf", 39)])
def test_throughput_times_each_parameterisation_on_its_own_kernel(parameterisation, parameters):
    """``calbench throughput --parameterisation``: the chain kernels (eager, no C ceiling) with their closed-form
    Jacobians checked against torch.func on the same IRB 120 poses."""
    out = measure_throughput(batch=20, poses=24, repeats=3, kernel="compiled", threads=1, min_seconds=0.001,
                             parameterisation=parameterisation)
    assert (out["parameterisation"], out["parameters"], out["compiled"]) == (parameterisation, parameters, False)
    assert "ceiling_poses_per_second" not in out
    assert out["max_abs_jacobian_difference"] < 1e-9
    assert out["poses_per_second"] == pytest.approx(20 * 24 / out["residual_seconds"])


@pytest.mark.parametrize("kernel", ["default", "eager"])
@pytest.mark.parametrize("batch, poses", [(200, 96), (1000, 1042)])
@pytest.mark.benchmark(group="cable residuals, one thread, against the C ceiling")
def test_cable_residuals_one_thread_and_the_c_ceiling(benchmark, batch, poses, kernel):
    """The speed issue's two sizes on one thread: the default kernel path (compiled ahead of time) and eager torch
    (timed), and the C reference of the same formulation (bench.performance.ceiling, timed by ``calbench throughput``),
    which must agree."""
    from bench.performance.ceiling import reference_kernel

    torch.set_num_threads(1)
    gen = torch.Generator().manual_seed(7)
    truth = random_truth(IRB120, gen)
    q = random_joint_angles(poses, ROBOTCALI_JOINT_RANGES_DEG, gen)
    model = CableModel(PoseSet.from_angles(IRB120, q), simulate_cable_lengths(IRB120, q, truth, 0.02, gen),
                       compile_mode=None if kernel == "default" else "off")
    x = truth.x + 0.01 * torch.randn(batch, truth.x.numel(), generator=gen, dtype=torch.float64)
    r = benchmark.pedantic(model.residuals, args=(x,), **(FAST_ROUNDS if batch * poses < 100_000 else SLOW_ROUNDS))
    eager = CableModel(model.poses, model.lengths, compile_mode="off").residuals(x)
    torch.testing.assert_close(r, eager, atol=1e-9, rtol=0)  # the default path runs compiled (other roundings)
    reference, note = reference_kernel(model.poses, model.lengths)
    if reference is not None:
        torch.testing.assert_close(reference(x), r, atol=1e-9, rtol=0)
    benchmark.extra_info.update(batch=batch, poses=poses, kernel=kernel, ceiling=note or "C, one thread")


def test_the_throughput_command_offers_every_kernel_path():
    """``calbench throughput --kernel`` lists :data:`bench.performance.throughput.KERNELS` (the parser does not
    import torch)."""
    from bench.cli.main import build_parser
    from bench.performance.throughput import KERNELS

    action = next(a for a in build_parser()._subparsers._group_actions[0].choices["throughput"]._actions
                  if a.dest == "kernel")
    assert tuple(action.choices) == KERNELS and action.default == "default"
