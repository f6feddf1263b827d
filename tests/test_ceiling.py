"""The C reference of the cable kernel (bench.performance.ceiling): the same formulation, the same numbers."""

import pytest
import torch

from bench.performance.ceiling import compiler, reference_kernel
from bench.performance.throughput import measure_throughput
from kinematics import IRB120, CableModel, PoseSet
from kinematics.simulate import ROBOTCALI_JOINT_RANGES_DEG, random_joint_angles, random_truth

needs_cc = pytest.mark.skipif(compiler() is None, reason="no C compiler on this machine (the ceiling needs one)")


@needs_cc
def test_the_c_reference_computes_the_cable_residuals():
    generator = torch.Generator().manual_seed(4)
    truth = random_truth(IRB120, generator)
    q = random_joint_angles(37, ROBOTCALI_JOINT_RANGES_DEG, generator)
    model = CableModel(PoseSet.from_angles(IRB120, q), 500 + torch.rand(37, generator=generator, dtype=torch.float64))
    x = truth.x + 0.01 * torch.randn(5, truth.x.numel(), generator=generator, dtype=torch.float64)
    reference, note = reference_kernel(model.poses, model.lengths)
    assert reference is not None, note
    torch.testing.assert_close(reference(x), model.residuals(x), atol=1e-9, rtol=0)


@needs_cc
def test_throughput_reports_the_fraction_of_the_ceiling():
    m = measure_throughput(20, 30, repeats=2, kernel="eager", threads=1, jacobian=False, min_seconds=0.001)
    assert m["ceiling_max_difference_mm"] < 1e-9
    assert m["fraction_of_ceiling"] > 0
    speeds = m["poses_per_second"] / m["ceiling_poses_per_second"]
    assert abs(speeds - m["fraction_of_ceiling"]) < 1e-12 * max(1.0, speeds)


def test_a_throughput_grid_larger_than_the_memory_is_refused_before_it_allocates(capsys, monkeypatch):
    """``throughput --batch 100000000``: an error naming the flags and the sizes, not 21 GB of growth."""
    from bench.cli.main import main
    from bench.performance import throughput

    assert throughput.measurement_bytes(100_000_000, 1042) > 3000 * 2**30
    monkeypatch.setattr(throughput, "available_bytes", lambda: 8 * 2**30)
    assert main(["throughput", "--batch", "10,100000000", "--poses", "1042"]) == 2
    err = capsys.readouterr().err
    assert "--batch 100000000 with --poses 1042 needs about" in err and "of the 8.0 GiB available" in err
    throughput.check_memory([1000], [1042])  # the default grid's largest: 17 MB
