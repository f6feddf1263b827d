"""The native row paths (:mod:`kinematics.native`) against the torch code they replace, bit for bit
(``torch.equal``, one thread): the DH cable kernel, the per-row linearisation, the EKF's row pass, and whole
EKF and EKF-ICMA-ES runs with the C paths on and off; where the C paths must step aside (float32, autograd,
``torch.func``, ``CALBENCH_NATIVE=off``). Then pytest-benchmark timings of the C paths beside the torch ones,
each also checked against torch, so they are tests under ``--benchmark-disable`` too (the CI's setting)."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from kinematics import IRB120, CableModel, PoseSet, batched_jacobian, native
from kinematics.fk import CandidateTerms, deviation_base
from kinematics.measurement import cable_kernel
from kinematics.simulate import random_joint_angles, random_truth, simulate_cable_lengths
from optimizers import make
from optimizers.methods.ekf import ExtendedKalmanFilter, filter_pass, kalman_update
from optimizers.problem import Problem, StopRule
from optimizers.testing import WIDE_RANGES_DEG

UNAVAILABLE = native.availability()
requires_native = pytest.mark.skipif(bool(UNAVAILABLE), reason=UNAVAILABLE or "the native paths run here")



def test_every_c_source_compiles_where_there_is_a_compiler():
    """The capability skips above are for a machine without a compiler or MKL: a C source that fails to
    compile here must fail a test, not turn the native tests into skips."""
    from optimizers import bounded
    from optimizers.methods import bspline, pso, ukf

    if native.compiler() is None or native.torch_symbols()[0] is None:
        pytest.skip("no C compiler, or a torch without MKL")
    assert native.main_library()[2] == ""
    assert bspline.basis_library() is not None and bounded.step_library() is not None
    assert ukf.posterior_library() is not None and pso.velocity_library() is not None


BASE = deviation_base(IRB120, torch.float64)
N_KINEMATIC = 4 * IRB120.n_joints  # 24: the DH deviations, then the anchor's 3 columns


@pytest.fixture(autouse=True)
def one_thread_and_default_switches(monkeypatch):
    """Bit-for-bit comparisons on one thread; the C paths and the compile switch at their defaults
    (``CALBENCH_COMPILE=on`` would route CableModel.residuals past the C path)."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    monkeypatch.delenv("CALBENCH_NATIVE", raising=False)
    monkeypatch.delenv("CALBENCH_COMPILE", raising=False)
    yield
    torch.set_num_threads(previous)


def simulated(n_poses: int, seed: int, noise: float = 0.02):
    """``(poses, lengths (N,), truth x (27,), generator)``: an IRB 120 with random deviations measured by a cable."""
    gen = torch.Generator().manual_seed(seed)
    truth = random_truth(IRB120, gen)
    q = random_joint_angles(n_poses, WIDE_RANGES_DEG, gen)
    lengths = simulate_cable_lengths(IRB120, q, truth, noise, gen)
    return PoseSet.from_angles(IRB120, q), lengths, truth.x, gen


def candidates(centre: torch.Tensor, batch: int, gen: torch.Generator) -> torch.Tensor:
    """``(batch, 27)`` around ``centre`` (deviations of about a mm and the anchor at a few hundred mm): 0.01 σ."""
    return centre + 0.01 * torch.randn(batch, centre.numel(), generator=gen, dtype=torch.float64)


def torch_kernel(poses: PoseSet, lengths: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """The eager kernel the C one reproduces."""
    anchor = x[:, N_KINEMATIC:N_KINEMATIC + 3]
    return cable_kernel(CandidateTerms.of(IRB120, x), poses.cos_theta, poses.sin_theta, anchor, lengths)


def native_kernel(poses: PoseSet, lengths: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    return native.cable_residuals(BASE, poses.cos_theta, poses.sin_theta, lengths, x)


def spy(monkeypatch, name: str) -> list[int]:
    """Counts the calls of ``native.<name>`` (what CableModel calls through the module)."""
    calls: list[int] = []
    original = getattr(native, name)

    def counted(*args, **kwargs):
        calls.append(1)
        return original(*args, **kwargs)

    monkeypatch.setattr(native, name, counted)
    return calls


def simulated_problem(n_poses: int = 96, seed: int = 11, noise: float = 0.2,
                      use_native: bool = True) -> tuple[Problem, CableModel]:
    """The bench's problem on a simulated cable data set (zero DH deviation and the fitted port as start), and
    its model; ``use_native=False``: the torch paths alone (the reference)."""
    poses, lengths, _, _ = simulated(n_poses, seed, noise)
    model = CableModel(poses, lengths, native=use_native)
    return Problem.from_model(model, model.start()), model


def tight(problem: Problem) -> Problem:
    """The problem in a box of ±0.05 mm and ±0.005° about its start, where the projection binds."""
    half = problem.by_kind(0.05, 0.005)
    return dataclasses.replace(problem.fresh(), lower=problem.x0 - half, upper=problem.x0 + half)


def torch_row_update(row: CableModel, x, cov, process_cov, noise_var, lower, upper):
    """One update of :func:`optimizers.methods.ekf.filter_pass` by hand: the prediction, the row's linearisation at
    the state, :func:`kalman_update`, the projection."""
    cov = cov + process_cov
    residual, jac = (t[0] for t in row.linearize(x[None]))
    x, cov = kalman_update(x, cov, residual, jac, noise_var)
    return torch.clamp(x, lower, upper), cov


# ---------------------------------------------------------------------------------------------- the cable kernel


@requires_native
@pytest.mark.parametrize("batch", [1, 7, 200])
@pytest.mark.parametrize("n_poses", [1, 96, 1042])
def test_kernel_equals_the_eager_torch_kernel(batch, n_poses):
    poses, lengths, centre, gen = simulated(n_poses, seed=batch * 10_000 + n_poses)
    x = candidates(centre, batch, gen)
    r = native_kernel(poses, lengths, x)
    assert r.shape == (batch, n_poses) and r.dtype == torch.float64
    expected = torch_kernel(poses, lengths, x)
    assert torch.equal(r, expected), f"max |diff| {float((r - expected).abs().max()):.3g} mm"
    assert bool(torch.isfinite(r).all()) and float(r.abs().max()) < 100.0  # candidates near the truth: mm


@requires_native
def test_kernel_reads_strided_and_wider_parameter_sets():
    """A column slice of a wider tensor (rows ``stride(0) = 40`` apart), a transposed one (``stride(-1) ≠ 1``,
    copied) and extra columns after the anchor (ignored) give the eager kernel's values too."""
    poses, lengths, centre, gen = simulated(96, seed=5)
    x = candidates(centre, 33, gen)
    wide = torch.randn(33, 40, generator=gen, dtype=torch.float64)
    wide[:, 5:32] = x
    sliced = wide[:, 5:32]
    transposed = x.T.contiguous().T
    extra = wide[:, 5:]  # (33, 35): the 8 columns after the anchor are someone else's
    assert not sliced.is_contiguous() and sliced.stride() == (40, 1) and transposed.stride(-1) != 1
    expected = torch_kernel(poses, lengths, x)
    for variant in (sliced, transposed, extra):
        assert torch.equal(native_kernel(poses, lengths, variant), expected)
    assert torch.equal(wide[:, 5:32], x)  # the input untouched


@requires_native
@pytest.mark.parametrize("batch, n_poses", [(1, 96), (200, 96), (7, 1042)])
def test_model_residuals_take_the_c_path_and_equal_the_torch_path(monkeypatch, batch, n_poses):
    poses, lengths, centre, gen = simulated(n_poses, seed=3)
    x = candidates(centre, batch, gen)
    model = CableModel(poses, lengths)
    calls = spy(monkeypatch, "cable_residuals")
    by_default = model.residuals(x)
    assert len(calls) == 1  # the C path
    monkeypatch.setenv("CALBENCH_NATIVE", "off")
    eager = model.residuals(x)
    assert len(calls) == 1  # the torch path
    assert torch.equal(by_default, eager)
    monkeypatch.delenv("CALBENCH_NATIVE")
    assert torch.equal(CableModel(poses, lengths, compile_mode="off").residuals(x), eager) and len(calls) == 2


@requires_native
def test_model_residuals_of_a_strided_subset():
    """``CableModel.subset(slice(0, None, 2))`` keeps ``lengths[::2]`` as a view (stride 2): the C path reads its
    values, not the memory after its first element."""
    poses, lengths, centre, gen = simulated(40, seed=1)
    sub = CableModel(poses, lengths).subset(slice(0, None, 2))
    x = candidates(centre, 3, gen)
    assert not sub.lengths.is_contiguous()
    assert torch.equal(sub.residuals(x), torch_kernel(sub.poses, sub.lengths, x))


# ---------------------------------------------------------------------------------------------- the EKF's rows


@requires_native
def test_rows_equal_the_per_row_torch_linearisation():
    poses, lengths, centre, gen = simulated(30, seed=8)
    model = CableModel(poses, lengths, native=False)  # the torch reference
    for x in (centre, candidates(centre, 1, gen)[0], model.start()):
        residuals, jac = native.cable_rows(BASE, poses.cos_theta, poses.sin_theta, lengths, x)
        assert residuals.shape == (30,) and jac.shape == (30, 27)
        for i in range(30):
            r_i, jac_i = model.subset(torch.tensor([i])).linearize(x[None])
            assert torch.equal(residuals[i], r_i[0, 0]), i
            assert torch.equal(jac[i], jac_i[0, 0]), i
        # and what the batched torch linearisation of every row at once gives, which CableModel now hands to C
        r_all, jac_all = model.linearize(x[None])
        assert torch.equal(residuals, r_all[0]) and torch.equal(jac, jac_all[0])
        r_c, jac_c = CableModel(poses, lengths).linearize(torch.stack([x, centre]))
        r_t, jac_t = model.linearize(torch.stack([x, centre]))
        assert torch.equal(r_c, r_t) and torch.equal(jac_c, jac_t)


@requires_native
@pytest.mark.parametrize("box", ["default", "tight"])
def test_ekf_pass_equals_the_torch_loop(box):
    """Three passes with different measurement variances, the C pass (directly and through
    :meth:`Problem.filter_pass`) against :func:`filter_pass` over :meth:`Problem.restricted` rows; in the tight box
    the projection binds, so the clip is part of what must agree."""
    problem, model = simulated_problem()
    reference, _ = simulated_problem(use_native=False)
    ekf = ExtendedKalmanFilter()
    prior = ekf.initial_covariance(problem)  # the default box's, in the tight box too: the clip acts
    problem = tight(problem) if box == "tight" else problem.fresh()
    reference = tight(reference) if box == "tight" else reference.fresh()
    rows = [reference.restricted(torch.tensor([i])) for i in range(96)]  # torch alone
    process_cov = ekf.process_covariance(problem)
    x = x_native = x_problem = problem.x0
    cov = cov_native = cov_problem = prior
    bound = []
    for noise_var in (1.0, 0.04, 0.03**2):
        x, cov = filter_pass(rows, x, cov, process_cov, noise_var, problem.clip)
        x_in, cov_in = x_native, cov_native
        saved = (x_in.clone(), cov_in.clone())
        x_native, cov_native = native.ekf_cable_pass(BASE, model.poses.cos_theta, model.poses.sin_theta,
                                                     model.lengths, x_in, cov_in, process_cov, noise_var,
                                                     problem.lower, problem.upper)
        assert torch.equal(x_native, x) and torch.equal(cov_native, cov)
        assert torch.equal(x_in, saved[0]) and torch.equal(cov_in, saved[1])  # the inputs untouched
        out = problem.filter_pass(x_problem, cov_problem, process_cov, noise_var)
        assert out is not None
        x_problem, cov_problem = out
        assert torch.equal(x_problem, x) and torch.equal(cov_problem, cov)
        bound.append(int(((x == problem.lower) | (x == problem.upper)).sum()))
    assert bool(torch.isfinite(cov).all()) and float(torch.linalg.eigvalsh(cov).min()) > 0
    if box == "tight":
        assert min(bound) > 0, "the bounds should bind here"
    else:
        assert max(bound) == 0 and float(problem.loss(x[None])[0]) < float(problem.loss(problem.x0[None])[0])


@requires_native
@pytest.mark.parametrize("spec, stop", [("ekf", StopRule(tol=1e-7, max_iter=12)),
                                        ("ekf-icmaes", StopRule(tol=1e-7, max_iter=16))])
def test_whole_runs_are_the_same_with_the_c_paths_on_and_off(monkeypatch, spec, stop):
    """The filter's C pass (and, in M5's CMA-ES stage, the C kernel) change nothing of a seeded run: the result,
    its trace and the evaluation counts are the torch path's, bit for bit."""
    problem, _ = simulated_problem()
    optimizer = ExtendedKalmanFilter() if spec == "ekf" else make(spec)
    passes = spy(monkeypatch, "ekf_cable_pass")
    kernels = spy(monkeypatch, "cable_residuals")

    def run():
        fresh = problem.fresh()
        return optimizer.minimize(fresh, fresh.x0, stop, torch.Generator().manual_seed(4)), fresh.counts

    on, on_counts = run()
    assert len(passes) == on.stages[0] and len(kernels) > 0  # one C pass per filter iteration
    calls = (len(passes), len(kernels))
    monkeypatch.setenv("CALBENCH_NATIVE", "off")
    off, off_counts = run()
    assert (len(passes), len(kernels)) == calls  # the torch path throughout
    assert torch.equal(on.x, off.x) and torch.equal(on.loss_trace, off.loss_trace) and torch.equal(on.trace, off.trace)
    assert (on.iterations, on.stages, on.status, on.costs) == (off.iterations, off.stages, off.status, off.costs)
    assert on_counts == off_counts and on_counts.jacobian_rows >= 96 * on.stages[0]
    assert (on.residual_evals, on.jacobian_evals) == (off.residual_evals, off.jacobian_evals)
    assert float(on.loss_trace[-1]) < float(on.loss_trace[0])
    if spec == "ekf-icmaes":
        assert len(on.stages) == 2 and on.stages[1] > 0


# ---------------------------------------------------------------------------------------------- stepping aside


@requires_native
def test_plain_refuses_what_the_c_paths_cannot_take():
    x = torch.zeros(2, 27, dtype=torch.float64)
    assert native.plain(x)  # the control: plain float64 on the CPU
    assert not native.plain(x.float())
    assert not native.plain(x, x.float())
    assert not native.plain(x.clone().requires_grad_())
    assert native.plain(x.clone().requires_grad_().detach())
    seen: list[bool] = []

    def record(t: torch.Tensor) -> torch.Tensor:
        seen.append(native.plain(t))
        return t * 2

    torch.func.vmap(record)(x)
    torch.func.jacfwd(record)(x[0])
    torch.func.vmap(torch.func.jacfwd(record))(x)
    assert seen == [False, False, False]


@requires_native
def test_autodiff_of_the_residuals_falls_back_to_torch(monkeypatch):
    poses, lengths, centre, gen = simulated(24, seed=2)
    model = CableModel(poses, lengths)
    x = candidates(centre, 3, gen)
    calls = spy(monkeypatch, "cable_residuals")
    jac = batched_jacobian(model.residuals, x)  # vmap(jacfwd(...)) through the residuals
    assert not calls and jac.shape == (3, 24, 27)
    closed_form = model.jacobian(x)
    torch.testing.assert_close(jac, closed_form, rtol=1e-10, atol=1e-9)
    leaf = x.clone().requires_grad_()
    r = model.residuals(leaf)  # autograd: the torch kernel, with its graph
    assert not calls and r.grad_fn is not None
    r.sum().backward()
    assert leaf.grad is not None
    torch.testing.assert_close(leaf.grad, closed_form.sum(dim=1), rtol=1e-10, atol=1e-9)
    assert torch.equal(r.detach(), model.residuals(x)) and len(calls) == 1  # the same values from C


@pytest.mark.parametrize("setting", ["off", "0", "none", "OFF", "false", "no"])
def test_disabled_by_the_environment(monkeypatch, setting):
    problem, model = simulated_problem(n_poses=12, seed=6)
    ekf = ExtendedKalmanFilter()
    cov, process_cov = ekf.initial_covariance(problem), ekf.process_covariance(problem)
    monkeypatch.setenv("CALBENCH_NATIVE", setting)
    assert native.availability() == "disabled by CALBENCH_NATIVE"
    assert not native.plain(problem.x0)
    assert model.filter_pass(problem.x0, cov, process_cov, 1.0, problem.lower, problem.upper) is None
    assert problem.filter_pass(problem.x0, cov, process_cov, 1.0) is None
    assert problem.counts.residuals == 0  # a pass that did not happen is not counted
    calls = spy(monkeypatch, "cable_residuals")
    r = model.residuals(problem.x0[None])
    assert not calls and r.shape == (1, 12) and bool(torch.isfinite(r).all())


# ---------------------------------------------------------------------------------------------- benchmarks
# One thread (the CLI's default); compare the groups' rows in the benchmark table. Each also checks its result
# against torch, bit for bit, so under --benchmark-disable (CI) it runs once as a test. The kernel at the speed
# issue's two sizes, default path against eager torch: tests/test_fk_speed.py.
FAST_ROUNDS = {"rounds": 200, "iterations": 20, "warmup_rounds": 1}  # as tests/test_fk_speed.py


@pytest.fixture(scope="module")
def ekf_case():
    """A 96-pose problem on torch alone (the C benchmarks call :mod:`kinematics.native` themselves, and compare
    with this torch path), its model, the EKF's prior and process covariance, and the first-pass variance."""
    problem, model = simulated_problem(use_native=False)
    ekf = ExtendedKalmanFilter()
    return problem, model, ekf.initial_covariance(problem), ekf.process_covariance(problem), 1.0


def one_row(model: CableModel) -> CableModel:
    return model.subset(torch.tensor([0]))


@requires_native
@pytest.mark.benchmark(group="ekf row update, one thread")
def test_benchmark_ekf_row_update_native(benchmark, ekf_case):
    """One row as :func:`native.ekf_cable_pass` does it: a pass over a one-pose model."""
    problem, model, cov, process_cov, noise_var = ekf_case
    row = one_row(model)
    args = (BASE, row.poses.cos_theta, row.poses.sin_theta, row.lengths, problem.x0, cov, process_cov, noise_var,
            problem.lower, problem.upper)
    x, cov_after = benchmark.pedantic(native.ekf_cable_pass, args=args, **FAST_ROUNDS)
    expected = torch_row_update(row, problem.x0, cov, process_cov, noise_var, problem.lower, problem.upper)
    assert torch.equal(x, expected[0]) and torch.equal(cov_after, expected[1])
    assert abs(float(row.residuals(x[None])[0, 0])) < abs(float(row.residuals(problem.x0[None])[0, 0]))


@pytest.mark.benchmark(group="ekf row update, one thread")
def test_benchmark_ekf_row_update_torch(benchmark, ekf_case):
    """The same row in torch: the prediction, one row linearisation, one :func:`kalman_update`, the clip."""
    problem, model, cov, process_cov, noise_var = ekf_case
    row = one_row(model)
    x, cov_after = benchmark.pedantic(torch_row_update, args=(row, problem.x0, cov, process_cov, noise_var,
                                                              problem.lower, problem.upper), **FAST_ROUNDS)
    assert torch.equal(x, filter_pass([problem.restricted(torch.tensor([0]))], problem.x0, cov, process_cov,
                                      noise_var, problem.clip)[0])
    assert abs(float(row.residuals(x[None])[0, 0])) < abs(float(row.residuals(problem.x0[None])[0, 0]))
    assert float(torch.linalg.eigvalsh(cov_after).min()) > 0


@requires_native
@pytest.mark.benchmark(group="ekf pass, 96 rows, one thread")
def test_benchmark_ekf_pass_native(benchmark, ekf_case):
    problem, model, cov, process_cov, noise_var = ekf_case
    args = (BASE, model.poses.cos_theta, model.poses.sin_theta, model.lengths, problem.x0, cov, process_cov,
            noise_var, problem.lower, problem.upper)
    x, cov_after = benchmark.pedantic(native.ekf_cable_pass, args=args, **FAST_ROUNDS)
    rows = [problem.restricted(torch.tensor([i])) for i in range(96)]
    expected = filter_pass(rows, problem.x0, cov, process_cov, noise_var, problem.clip)
    assert torch.equal(x, expected[0]) and torch.equal(cov_after, expected[1])
    benchmark.extra_info.update(rows=96)


@pytest.mark.benchmark(group="ekf pass, 96 rows, one thread")
def test_benchmark_ekf_pass_torch(benchmark, ekf_case):
    problem, model, cov, process_cov, noise_var = ekf_case
    rows = [problem.restricted(torch.tensor([i])) for i in range(96)]
    x, cov_after = benchmark(filter_pass, rows, problem.x0, cov, process_cov, noise_var, problem.clip)
    assert float(problem.loss(x[None])[0]) < float(problem.loss(problem.x0[None])[0])
    assert float(torch.linalg.eigvalsh(cov_after).min()) > 0
    benchmark.extra_info.update(rows=96)


@pytest.fixture(scope="module")
def box_step():
    """An LM step on 96 residuals and 27 parameters from a point in a tight box, so the active-set solve of
    :func:`optimizers.bounded.bounded_step` runs (a third of the parameters start on a bound)."""
    generator = torch.Generator().manual_seed(13)
    jac = torch.randn(96, 27, generator=generator, dtype=torch.float64)
    r = 10.0 * torch.randn(96, generator=generator, dtype=torch.float64)
    width = 0.1 * torch.rand(27, generator=generator, dtype=torch.float64)
    x = -width + 2 * width * torch.rand(27, generator=generator, dtype=torch.float64)
    x[:9] = width[:9]
    return jac, r, x, -width, width, 1e-2


@pytest.mark.parametrize("path", ["native", "torch"])
@pytest.mark.benchmark(group="bounded LM step (box QP), 96 x 27, one thread")
def test_benchmark_bounded_step(benchmark, box_step, path):
    from optimizers import bounded

    if path == "native" and (UNAVAILABLE or bounded.step_library() is None):
        pytest.skip(UNAVAILABLE or "no C step library")
    step = bounded._native_step if path == "native" else bounded._torch_bounded_step
    result = benchmark.pedantic(step, args=box_step, **FAST_ROUNDS)
    assert torch.equal(result, bounded._torch_bounded_step(*box_step))
    jac, r, x, lower, upper, mu = box_step
    assert bool(((x + result <= lower) | (x + result >= upper)).any())  # the box acted


@pytest.mark.parametrize("path", ["native", "torch"])
@pytest.mark.benchmark(group="BIPSO interpolation, 27 curves x 100 points, one thread")
def test_benchmark_bipso_resample(benchmark, monkeypatch, path):
    from optimizers.methods import bspline

    values = torch.randn(27, 100, generator=torch.Generator().manual_seed(8), dtype=torch.float64)
    reference = bspline.resample(values, 100, 3, 0.01)
    if path == "torch":
        monkeypatch.setenv("CALBENCH_NATIVE", "off")
    elif UNAVAILABLE or not bspline._c_matches_mkl(100, 100, 3, torch.get_num_threads()):
        pytest.skip(UNAVAILABLE or "this machine's MKL factors 100 x 100 matrices with another blocking")
    result = benchmark.pedantic(bspline.resample, args=(values, 100, 3, 0.01), **FAST_ROUNDS)
    assert torch.equal(result, reference)


@pytest.fixture(scope="module")
def ukf_update():
    """A UKF measurement update of 27 parameters and 96 residuals (the sizes of a RobotCali-new case): the sigma
    points about a centre in a box that some of them leave, so the projection pins parameters."""
    from optimizers.methods.ukf import SigmaWeights

    generator = torch.Generator().manual_seed(17)
    p, m = 27, 96
    centre = torch.randn(p, generator=generator, dtype=torch.float64)
    offsets = 0.01 * torch.randn(p, p, generator=generator, dtype=torch.float64)
    lower, upper = centre - 0.012, centre + 0.012
    points = torch.cat([centre[None], centre + offsets, centre - offsets]).clamp(lower, upper)  # (2p+1, p)
    design = torch.randn(p, m, generator=generator, dtype=torch.float64)
    predicted = (points - centre) @ design + 1.0  # residuals that the update moves the mean out of the box to cut
    return points, predicted, SigmaWeights.scaled(p), 0.01, lower, upper


@pytest.mark.parametrize("path", ["native", "torch"])
@pytest.mark.benchmark(group="UKF update after the residuals, 27 x 96, one thread")
def test_benchmark_ukf_posterior(benchmark, ukf_update, path):
    from optimizers.methods import ukf

    reference = ukf.posterior(*ukf_update)
    if path == "native" and (UNAVAILABLE or ukf._native_posterior(*ukf_update) is None):
        pytest.skip(UNAVAILABLE or "no C posterior here")
    update = ukf._native_posterior if path == "native" else ukf.posterior
    x, cov = benchmark.pedantic(update, args=ukf_update, **FAST_ROUNDS)
    assert torch.equal(x, reference[0]) and torch.equal(cov, reference[1])
    lower, upper = ukf_update[4:]
    assert bool(((x == lower) | (x == upper)).any())  # the projection pinned parameters


@pytest.mark.parametrize("path", ["native", "torch"])
@pytest.mark.benchmark(group="PSO velocity update, swarm of 100 x 27, one thread")
def test_benchmark_pso_velocity_update(benchmark, path, monkeypatch):
    """The whole update, the two ``torch.rand`` included (33 µs of it): C against torch's expression."""
    from optimizers.methods import pso

    generator = torch.Generator().manual_seed(5)
    x, velocity, personal = (torch.randn(100, 27, generator=generator, dtype=torch.float64) for _ in range(3))
    global_best, speed = torch.randn(27, generator=generator, dtype=torch.float64), torch.full((27,), 0.5).double()
    args = (x, velocity, personal, global_best, 0.8, 1.2, 1.5, speed)
    reference = pso.velocity_update(*args, torch.Generator().manual_seed(0))
    if path == "native" and (UNAVAILABLE or pso.velocity_library() is None):
        pytest.skip(UNAVAILABLE or "no C velocity library")
    if path == "torch":
        monkeypatch.setattr(pso, "velocity_library", lambda: None)
    draws = torch.Generator()
    benchmark.pedantic(lambda: pso.velocity_update(*args, draws.manual_seed(0)), **FAST_ROUNDS)
    assert torch.equal(pso.velocity_update(*args, torch.Generator().manual_seed(0)), reference)


def test_the_cache_keeps_one_library_per_cpu(monkeypatch, tmp_path):
    """A cache folder shared by machines (a network home) holds one build per CPU: ``-march=native`` code
    from another machine is never loaded."""
    if native.compiler() is None:
        pytest.skip("no C compiler")
    monkeypatch.setenv("CALBENCH_CACHE", str(tmp_path))
    source = "int answer(void) { return 42; }\n"
    builds = []
    for cpu in ("cpu one", "cpu two", "cpu one"):
        monkeypatch.setattr(native, "machine_key", lambda cpu=cpu: cpu)
        monkeypatch.setattr(native, "_LIBRARIES", {})
        library, reason = native.compile_library("answer", source, native.FLAGS)
        assert library is not None and library.answer() == 42, reason
        builds.append(sorted(p.name for p in (tmp_path / "native").iterdir()))
    assert len(builds[0]) == 1 and len(builds[1]) == 2 and builds[2] == builds[1]  # the first CPU's build reused


def test_a_switch_that_is_neither_on_nor_off_is_refused_by_name(monkeypatch, tmp_path, capsys):
    """``CALBENCH_NATIVE=maybe``: the command stops before any cell with the variable and the words it takes."""
    from bench.cli import main

    monkeypatch.setenv("CALBENCH_NATIVE", "maybe")
    with pytest.raises(ValueError, match="CALBENCH_NATIVE='maybe': expected on"):
        native.native_enabled()
    assert main(["run", "--methods", "lm", "--cases", "2", "--out", str(tmp_path / "run"), "--quiet"]) == 2
    assert "CALBENCH_NATIVE='maybe'" in capsys.readouterr().err and not (tmp_path / "run").exists()


def test_a_cache_folder_that_cannot_be_written_falls_back_to_a_temporary_one(monkeypatch, tmp_path):
    """``CALBENCH_CACHE`` naming a file (or a read-only folder): the library is built in the temporary folder."""
    if native.compiler() is None:
        pytest.skip("no C compiler")
    blocker = tmp_path / "not-a-folder"
    blocker.write_text("")
    monkeypatch.setenv("CALBENCH_CACHE", str(blocker))
    monkeypatch.setattr(native, "_LIBRARIES", {})
    library, reason = native.compile_library("answer", "int answer(void) { return 42; }\n", native.FLAGS)
    assert library is not None and library.answer() == 42 and reason == ""


def test_the_install_reads_the_sources_the_modules_compile():
    """setup.py reads each C source from its module's text (no torch in the build environment): the very strings
    the modules compile at run time, so an install's libraries are the ones a run would build."""
    from pathlib import Path

    from bench import ceiling
    from kinematics import native_build
    from optimizers import bounded
    from optimizers.methods import bspline, pso, ukf

    compiled = {"native": (native.BLAS_DECLARATIONS + native.SOURCE, native.FLAGS),
                "bounded": (bounded.STEP_SOURCE, native.FLAGS), "bspline": (bspline.BASIS_SOURCE, native.FLAGS),
                "pso": (pso.VELOCITY_SOURCE, native.FLAGS), "ukf": (ukf.POSTERIOR_SOURCE, native.FLAGS),
                "ceiling": (ceiling.SOURCE, ceiling.FLAGS)}
    read = native_build.sources(Path(__file__).resolve().parents[1])
    assert read == {name: source for name, (source, _) in compiled.items()}
    assert {name: flags for name, _, _, flags in native_build.LIBRARIES} == {
        name: flags for name, (_, flags) in compiled.items()}


def test_a_run_loads_the_libraries_the_install_built_and_compiles_nothing(monkeypatch, tmp_path):
    """prebuild (setup.py) builds every library into a folder; a process that finds them there loads them and
    builds nothing into its (empty) cache; one that finds a library of another source builds that one."""
    from pathlib import Path

    from kinematics import native_build

    if native.compiler() is None:
        pytest.skip("no C compiler")
    prebuilt = tmp_path / "prebuilt"
    notes = native_build.prebuild(Path(__file__).resolve().parents[1], prebuilt)
    assert len(notes) == len(native_build.LIBRARIES) and all(note.startswith("calbench: built ") for note in notes)
    assert len(list(prebuilt.glob("*.so"))) == len(native_build.LIBRARIES)
    monkeypatch.setattr(native_build, "PREBUILT", prebuilt)
    monkeypatch.setenv("CALBENCH_CACHE", str(tmp_path / "cache"))
    monkeypatch.setattr(native, "_LIBRARIES", {})
    library, reason = native.compile_library("native", native.BLAS_DECLARATIONS + native.SOURCE, native.FLAGS)
    assert library is not None and reason == "" and not (tmp_path / "cache").exists()
    library, reason = native.compile_library("answer", "int answer(void) { return 42; }\n", native.FLAGS)
    assert library is not None and library.answer() == 42 and len(list((tmp_path / "cache" / "native").iterdir())) == 1
    again = native_build.prebuild(Path(__file__).resolve().parents[1], prebuilt)  # a second install builds nothing
    assert all(note.endswith(" is built already") for note in again)


def test_an_editable_install_leaves_bytecode_that_imports_use(tmp_path):
    """compile_bytecode (setup.py, editable installs) writes each module's bytecode where Python looks for it, and a
    process that may not write bytecode (``PYTHONDONTWRITEBYTECODE``) runs it: a source changed behind the bytecode's
    back (same size and time stamp) still imports as compiled. A package with a module that does not compile says so."""
    import os
    import subprocess
    import sys

    from kinematics import native_build

    package = tmp_path / "pkg"
    (package / "sub").mkdir(parents=True)
    (package / "__init__.py").write_text("")
    (package / "sub" / "__init__.py").write_text("")
    module = package / "sub" / "answer.py"
    module.write_text("VALUE = 42\n")
    assert native_build.compile_bytecode(tmp_path, ["pkg"]) == ["calbench: bytecode of pkg written"]
    stamp = module.stat()
    module.write_text("VALUE = 24\n")  # same size
    os.utime(module, ns=(stamp.st_atime_ns, stamp.st_mtime_ns))
    env = {**os.environ, "PYTHONDONTWRITEBYTECODE": "1", "PYTHONPATH": str(tmp_path)}
    done = subprocess.run([sys.executable, "-c", "import pkg.sub.answer as m; print(m.VALUE)"], env=env,
                          capture_output=True, text=True, check=True)
    assert done.stdout.strip() == "42"
    (package / "broken.py").write_text("def (:\n")
    failed = native_build.compile_bytecode(tmp_path, ["pkg"])
    assert failed == ["calbench: bytecode of pkg not written (a module fails)"]
