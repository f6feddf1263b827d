"""``--device``: the methods run on the device of their problem, the records are the CPU's.

Without a GPU the bench's path is checked under a default device of ``meta`` (every tensor made without a device is
a meta tensor, and the first operation that meets it with the CPU data fails, so a cell that makes one is recorded
as failed); with a GPU, the table's methods run on CUDA and are compared with the CPU.
"""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch

from bench.cli.main import main
from bench.data.datasets import synthetic_dataset
from bench.data.scenarios import scenarios
from bench.experiment.cells import setup_case
from bench.experiment.harness import run_experiment
from bench.experiment.protocol import Protocol, make_cases
from bench.records import is_reported
from kinematics.devices import moved
from optimizers import StopRule
from optimizers.registry import paper_methods

CUDA = torch.cuda.is_available()
DETERMINISTIC_RTOL = 1e-6
"""How far a deterministic method's validation RMSE on CUDA may lie from the CPU's: the same arithmetic in another
order (cuBLAS against MKL), where the paper stop rule ends both runs at the same iteration."""


def _cells(dataset, methods, protocol):
    return {(cell.record.method, cell.record.case): cell.record for cell in run_experiment(dataset, methods, protocol)}


@pytest.mark.parametrize("scenario", ["synthetic", pytest.param("irb120-pose", marks=pytest.mark.slow), "ur5-hayati",
                                      "arm7-urdf"])
def test_every_paper_method_makes_its_tensors_on_its_inputs_device(scenario):
    """The nine methods, the cascades, the kinematics of DH tables and chains, the pose model and the bench's case
    set-up, run under a default device of ``meta``: no cell fails, so no tensor on their path was made without a
    device (each follows its inputs, as on a GPU)."""
    dataset = scenarios()[scenario].dataset(seed=0)
    protocol = Protocol(cases=1, case_size=60, stop=StopRule(max_iter=3),
                        model=scenarios()[scenario].model)
    with torch.device("meta"):
        records = _cells(dataset, paper_methods(), protocol)
    failed = {key: record.message for key, record in records.items() if not is_reported(record)}
    assert failed == {}


def test_moved_copies_the_tensors_of_a_model_and_shares_the_rest():
    """:func:`kinematics.devices.moved` rebuilds a model's dataclasses with their tensors on the device (here
    ``meta``, which keeps the shapes), shares what holds no tensor, and returns a model already there unchanged."""
    dataset = synthetic_dataset()
    setup = setup_case(dataset, make_cases(len(dataset), Protocol(cases=1))[0])
    on_meta = moved(setup.train, "meta")
    assert on_meta.lengths.device.type == "meta" and on_meta.poses.cos_theta.device.type == "meta"
    assert on_meta.lengths.shape == setup.train.lengths.shape
    assert on_meta.poses.robot is setup.train.poses.robot and on_meta.layout == setup.train.layout
    assert setup.train.lengths.device.type == "cpu"  # the original is left alone
    assert moved(setup.train, "cpu") is setup.train
    assert moved(setup.mask, "meta").free == setup.mask.free


@pytest.mark.skipif(CUDA, reason="checks the message of a torch without CUDA")
def test_a_missing_gpu_is_a_one_line_usage_error(tmp_path, capsys):
    sweep = tmp_path / "tiny.toml"
    sweep.write_text('name = "tiny"\ndata = ["synthetic"]\nmethods = ["lm"]\nseeds = 1\ncase_size = [60]\n'
                     'noise_mm = [0.05]\n')
    for command in (["run", "--methods", "lm", "--cases", "2", "--quiet"], ["table", "--methods", "lm", "--quiet"],
                    ["calibrate", "--method", "lm"], ["sweep", str(sweep), "--quiet"]):
        assert main([*command, "--device", "cuda", "--out", str(tmp_path / "run")]) == 2, command
        error = capsys.readouterr().err
        assert "--device cuda: torch" in error and "sees no CUDA device" in error and "Traceback" not in error
    assert not (tmp_path / "run").exists()
    assert main(["run", "--methods", "lm", "--device", "tpu", "--quiet"]) == 2
    assert "--device takes cpu, cuda or cuda:N, got 'tpu'" in capsys.readouterr().err


@pytest.mark.skipif(not CUDA, reason="needs a CUDA GPU")
def test_the_table_methods_on_cuda_agree_with_the_cpu():
    """The nine paper methods on two synthetic cases on CUDA and on the CPU: every cell is usable on both; each
    deterministic method's validation RMSE agrees to :data:`DETERMINISTIC_RTOL`; a stochastic one draws from the
    GPU's generator (another stream), so its RMSE is only required to beat the nominal model's, as on the CPU."""
    dataset = synthetic_dataset()
    protocol = Protocol(cases=2)
    cpu = _cells(dataset, paper_methods(), protocol)
    gpu = _cells(dataset, paper_methods(), dataclasses.replace(protocol, device="cuda"))
    assert set(gpu) == set(cpu)
    assert all(is_reported(record) for record in gpu.values()), [r.message for r in gpu.values()]
    stochastic = {"pso", "bipso", "ekf-icmaes", "lm-bas", "amlm-bipso"}
    for (method, case), record in gpu.items():
        if method == "before":
            assert record.rmse == pytest.approx(cpu[method, case].rmse, rel=1e-12)
        elif method in stochastic:
            assert record.rmse < cpu["before", case].rmse
        else:
            assert math.isclose(record.rmse, cpu[method, case].rmse, rel_tol=DETERMINISTIC_RTOL), (method, case)
