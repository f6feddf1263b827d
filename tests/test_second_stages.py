"""The registered cascades' second stages act: started at the first stage's result, with a scale
taken from that point, they lower the training objective below the first stage's."""

import pytest
import torch

from bench.experiment.tuning import tuning_cases
from optimizers import StopRule, make
from optimizers.scale import COVARIANCE
from optimizers.testing import first_stage_alone

CASCADES = ("ekf-icmaes", "lm-bas", "amlm-bipso")


@pytest.fixture(scope="module")
def noisy_case():
    """A synthetic IRB 120 case with 0.05 mm cable noise, RobotCali-like joint ranges: the first
    case of the tuning set (``bench.experiment.tuning``; not an evaluation case)."""
    case = tuning_cases(seeds=(1000,), noise_levels=(0.05,))[0]
    assert case.noise_mm == 0.05
    return case.setup.problem


@pytest.mark.parametrize("spec", CASCADES)
def test_registered_cascades_start_the_second_stage_from_the_local_covariance(spec):
    assert make(spec).second.start_scale == COVARIANCE


@pytest.mark.parametrize("spec", CASCADES)
@pytest.mark.parametrize("seed", [0, 1])
def test_second_stage_lowers_the_training_objective_below_the_first_stage(spec, seed, noisy_case):
    cascade = make(spec)
    stop = StopRule()
    result = cascade.minimize(noisy_case.fresh(), noisy_case.x0, stop, torch.Generator().manual_seed(seed))
    first_budget, _ = cascade.budgets(stop)
    first = cascade.first.minimize(noisy_case.fresh(), noisy_case.x0, stop.with_max_iter(first_budget),
                                   torch.Generator().manual_seed(seed))
    handed = result.stages[0]
    assert handed == first.iterations and torch.equal(result.trace[handed], first.x)  # the hand-over
    assert float(result.loss_trace[-1]) < float(first.loss_trace[-1])
    assert float(noisy_case.loss(result.x[None])[0]) == float(result.loss_trace[-1])  # a real, evaluated point


@pytest.mark.parametrize("spec", CASCADES)
def test_second_stage_starts_where_the_first_stopped_and_never_loses_its_point(spec, noisy_case):
    """The kit's first stage alone (seed 0) is what the cascade hands over; the joined trace is
    best-so-far across the hand-over."""
    cascade = make(spec)
    stop = StopRule()
    result = cascade.minimize(noisy_case.fresh(), noisy_case.x0, stop, torch.Generator().manual_seed(0))
    first = first_stage_alone(cascade, noisy_case, stop)
    k = first.iterations
    assert torch.equal(result.trace[k], first.x) and float(result.loss_trace[k]) == float(first.loss_trace[-1])
    assert bool((result.loss_trace[k + 1:] <= result.loss_trace[k:-1]).all())
    assert result.stages == (k, result.iterations - k) and result.iterations > k
