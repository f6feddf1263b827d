"""Timings of every paper method on one fixed case (pytest-benchmark), each also checked to
calibrate (validation RMSE below the nominal model's), so the file is a smoke test under
``--benchmark-disable`` too. The case is the first of the paper's protocol on the real
RobotCali-new data (96 training, 24 validation rows), at the CLI's default of one thread.
No wall-clock assertions: compare the numbers in the benchmark table (README, "Speed").
"""

from __future__ import annotations

import pytest
import torch

from bench.data.datasets import load_table
from bench.experiment.cells import setup_case
from bench.experiment.protocol import Protocol, case_seed, make_cases
from optimizers import make, paper_methods


@pytest.fixture(scope="module")
def setup(robotcali_new):
    data = load_table(robotcali_new)
    protocol = Protocol()
    case = make_cases(len(data), protocol)[0]
    return setup_case(data, case), case_seed(protocol, case), protocol.stop


@pytest.mark.parametrize("spec", paper_methods())
def test_method_on_one_case(benchmark, setup, spec):
    case, seed, stop = setup
    optimizer = make(spec)

    def solve():
        problem = case.problem.fresh()
        return optimizer.minimize(problem, problem.x0, stop, torch.Generator().manual_seed(seed))

    result = benchmark.pedantic(solve, rounds=3, iterations=1, warmup_rounds=1)
    rmse = lambda x: float(case.validation.residuals(x[None]).square().mean().sqrt())
    assert rmse(result.x) < rmse(case.problem.x0)
    benchmark.extra_info.update(iterations=result.iterations, validation_rmse_mm=rmse(result.x))
