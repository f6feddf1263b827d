"""The cable kernel compiled ahead of time (kinematics.ahead_of_time): it agrees with eager torch at every size the
stacks and the one-problem model call it with, steps aside for autodiff and torch.func, keys its library by every
function it runs, and a failed build leaves the run eager, with a warning, once per machine."""

from __future__ import annotations

import sys
import warnings
from pathlib import Path

import pytest
import torch

import kinematics
import kinematics.ahead_of_time as ahead_of_time
from kinematics import IRB120, CableModel, PoseSet, batched_jacobian
from kinematics.cable_kernels import CABLE_LINEARIZATION, CABLE_RESIDUALS, cable_kernel, stacked_cable_kernel
from kinematics.fk import CandidateTerms
from kinematics.measurement import StackedCableModel
from kinematics.simulate import ROBOTCALI_JOINT_RANGES_DEG, random_joint_angles, random_truth, simulate_cable_lengths

RTOL = 1e-14
"""The compiled kernel against eager torch, relative to the distances (the same operations, vectorised otherwise)."""


def models(cases: int, poses: int, seed: int, compile_mode: str | None) -> list[CableModel]:
    gen = torch.Generator().manual_seed(seed)
    out = []
    for _ in range(cases):
        truth = random_truth(IRB120, gen)
        q = random_joint_angles(poses, ROBOTCALI_JOINT_RANGES_DEG, gen)
        out.append(CableModel(PoseSet.from_angles(IRB120, q), simulate_cable_lengths(IRB120, q, truth, 0.02, gen),
                              compile_mode=compile_mode))
    return out


def candidates(model: CableModel, shape: tuple[int, ...], seed: int) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    x = 0.01 * torch.randn(*shape, model.layout.size, generator=gen, dtype=torch.float64)
    x[..., model.layout.n_kinematic :] += torch.tensor([400.0, -300.0, 200.0], dtype=torch.float64)
    return x


@pytest.fixture(autouse=True)
def compiled_by_default(monkeypatch):
    monkeypatch.delenv(ahead_of_time.COMPILE_ENV, raising=False)


@pytest.mark.parametrize("cases, batch, poses", [(1, 1, 1), (1, 1, 96), (3, 1, 96), (1, 100, 96), (4, 7, 2),
                                                 (10, 100, 96)])
def test_the_compiled_stack_agrees_with_eager_torch_at_every_size(cases, batch, poses):
    cable = models(cases, poses, seed=cases * 100 + batch, compile_mode=None)
    compiled = StackedCableModel.of(cable)
    eager = StackedCableModel.of(models(cases, poses, seed=cases * 100 + batch, compile_mode="off"))
    x = candidates(cable[0], (cases, batch), seed=batch)
    assert CABLE_RESIDUALS.runner_for((x,), IRB120.n_joints) is not None, "the kernel must compile on this machine"
    r, reference = compiled.residuals(x), eager.residuals(x)
    assert r.shape == (cases, batch, poses)
    scale = (reference + eager.lengths).abs().max()  # the distances: what the kernel rounds
    torch.testing.assert_close(r, reference, atol=RTOL * float(scale), rtol=0)


@pytest.mark.parametrize("cases, batch, poses", [(1, 1, 1), (10, 1, 1), (10, 1, 96), (3, 4, 7)])
def test_the_compiled_linearisation_agrees_with_eager_torch(cases, batch, poses):
    cable = models(cases, poses, seed=cases + batch, compile_mode=None)
    compiled = StackedCableModel.of(cable)
    eager = StackedCableModel.of(models(cases, poses, seed=cases + batch, compile_mode="off"))
    x = candidates(cable[0], (cases, batch), seed=poses)
    assert CABLE_LINEARIZATION.runner_for((x,), IRB120.n_joints) is not None, "the kernel must compile here"
    (r, jac), (r_eager, jac_eager) = compiled.linearize(x), eager.linearize(x)
    assert jac.shape == (cases, batch, poses, 27)
    scale = float((r_eager + eager.lengths).abs().max())
    torch.testing.assert_close(r, r_eager, atol=RTOL * scale, rtol=0)
    torch.testing.assert_close(jac, jac_eager, atol=RTOL * scale, rtol=0)  # ∂r/∂x: distances over mm or radians


def test_a_problem_linearises_alike_alone_and_in_any_stack():
    """Each entry of the compiled linearisation is computed element-wise, so a problem's residuals and Jacobian do
    not depend on the stack around it (a batched matmul's would), and the one-problem model is a stack of one: a
    cell's records are the same whichever cells share its stack."""
    cable = models(20, 48, seed=21, compile_mode=None)
    x = candidates(cable[0], (20, 1), seed=22)
    r, jac = StackedCableModel.of(cable).linearize(x)
    for k in (0, 7, 19):
        alone_r, alone_jac = cable[k].linearize(x[k])
        torch.testing.assert_close(alone_r, r[k], atol=0, rtol=0)
        torch.testing.assert_close(alone_jac, jac[k], atol=0, rtol=0)
        part_r, part_jac = StackedCableModel.of(cable[k : k + 3]).linearize(x[k : k + 3])
        torch.testing.assert_close(part_jac[0], jac[k], atol=0, rtol=0)


def test_the_one_problem_model_runs_the_same_compiled_kernel():
    compiled, eager = models(1, 50, seed=5, compile_mode=None)[0], models(1, 50, seed=5, compile_mode="off")[0]
    x = candidates(compiled, (30,), seed=6)
    r = compiled.residuals(x)
    torch.testing.assert_close(r, eager.residuals(x), atol=RTOL * 1e3, rtol=0)
    stacked = StackedCableModel.of([compiled]).residuals(x[None])[0]
    torch.testing.assert_close(r, stacked, atol=0, rtol=0)  # one kernel: the same roundings whether stacked or not


def test_autodiff_and_torch_func_run_eagerly_through_the_compiled_model():
    model = models(1, 20, seed=7, compile_mode=None)[0]
    x = candidates(model, (1,), seed=8)
    torch.testing.assert_close(batched_jacobian(model.residuals, x), model.jacobian(x), atol=1e-9, rtol=1e-10)
    leaf = x.clone().requires_grad_()
    model.residuals(leaf).sum().backward()
    torch.testing.assert_close(leaf.grad[0], model.jacobian(x)[0].sum(dim=0), atol=1e-9, rtol=1e-10)


def test_off_is_eager_torch():
    model = models(1, 20, seed=9, compile_mode="off")[0]
    x = candidates(model, (5,), seed=10)
    terms = CandidateTerms.of(IRB120, x)
    eager = cable_kernel(terms, model.poses.cos_theta, model.poses.sin_theta, x[:, model.layout.n_kinematic :],
                         model.lengths)
    torch.testing.assert_close(model.residuals(x), eager, atol=0, rtol=0)
    assert CABLE_RESIDUALS.runner_for((x,), IRB120.n_joints, mode="off") is None


@pytest.mark.parametrize("kernel", [CABLE_RESIDUALS, CABLE_LINEARIZATION], ids=["residuals", "linearization"])
def test_the_library_key_covers_every_function_the_kernel_runs(kernel):
    """The key hashes the sources of ``kernel.sources``: an edit anywhere else that the kernel runs would leave a
    stale library in use. Every function of the kinematics package that an eager call runs must be listed."""
    model = models(1, 4, seed=11, compile_mode="off")[0]
    x = candidates(model, (2, 3), seed=12)
    stack = StackedCableModel.of([model, model])
    tensors = (*CandidateTerms.of(IRB120, x), stack.cos_theta, stack.sin_theta, x[..., 24:], stack.lengths)
    folder = str(Path(kinematics.__file__).parent)
    ran: set[str] = set()

    def profile(frame, event, arg):
        if event == "call" and frame.f_code.co_filename.startswith(folder):
            ran.add(frame.f_code.co_name)

    sys.setprofile(profile)
    try:
        kernel.fn(*tensors)
    finally:
        sys.setprofile(None)
    assert ran and ran <= {fn.__name__ for fn in kernel.sources}, ran
    other = ahead_of_time.AheadOfTime(kernel.fn, kernel.example, kernel.sources[:-1])
    assert other.key(6) != kernel.key(6) and kernel.key(6) != kernel.key(7)


def test_a_failed_build_warns_stays_eager_and_is_not_tried_again(monkeypatch, tmp_path, caplog):
    caplog.set_level("INFO", logger="kinematics.ahead_of_time")
    monkeypatch.setenv(ahead_of_time.KERNEL_CACHE_ENV, str(tmp_path))
    builds = []

    def broken(*args, **kwargs):
        builds.append(args)
        raise RuntimeError("no C++ compiler here")

    monkeypatch.setattr(ahead_of_time, "build_library", broken)
    model = models(1, 8, seed=13, compile_mode=None)[0]
    x = candidates(model, (3,), seed=14)
    kernel = ahead_of_time.AheadOfTime(stacked_cable_kernel, CABLE_RESIDUALS.example, CABLE_RESIDUALS.sources)
    with pytest.warns(RuntimeWarning, match="no C\\+\\+ compiler here"):
        assert kernel.runner_for((x,), 6) is None
    assert len(builds) == 1 and "no C++ compiler here" in next(tmp_path.glob("*.failed")).read_text()
    assert "compiling the kernel stacked_cable_kernel for 6 joints" in caplog.text  # the pause is announced
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert kernel.runner_for((x,), 6) is None  # this process: eager from now on, silently
    again = ahead_of_time.AheadOfTime(stacked_cable_kernel, CABLE_RESIDUALS.example, CABLE_RESIDUALS.sources)
    with pytest.warns(RuntimeWarning, match="an earlier build failed"):
        assert again.runner_for((x,), 6) is None  # another process: not tried again
    assert len(builds) == 1


def test_a_compiled_kernel_in_the_folder_is_loaded_not_built(monkeypatch):
    CABLE_RESIDUALS.runner(IRB120.n_joints)  # built in the default folder if it was not there
    monkeypatch.setattr(ahead_of_time, "build_library", lambda *args: pytest.fail("built again"))
    fresh = ahead_of_time.AheadOfTime(stacked_cable_kernel, CABLE_RESIDUALS.example, CABLE_RESIDUALS.sources)
    assert fresh.runner(IRB120.n_joints) is not None
