"""The synthetic tuning set: where the hyper-parameters that are not the paper's are chosen.

The evaluation data are never used to choose a setting: not the evaluation synthetic set
(:func:`bench.data.datasets.synthetic_dataset` with ``seed=0``, generator seed 10 000, cases drawn by
:func:`bench.experiment.protocol.make_cases` under protocol seed 0), not the RobotCali files. The tuning
set has its own seeds:

* data sets ``synthetic_dataset(seed=s)`` for ``s`` in :data:`TUNING_SEEDS` (1000–1004:
  generator seeds 11 000–11 004, so other true deviations, joint angles and noise draws),
  each at the noise levels :data:`TUNING_NOISE_MM`, fixed before any evaluation run was looked at: 0.05 mm (the
  embedded default's Gaussian cable noise, a cable encoder's resolution) and 1 mm (the order of the misfit the
  paper itself publishes for its data, 2.177 mm RMS before calibration and 0.33–0.60 mm after, Table 6; not a
  number of our runs), so that settings which depend on the noise level, such as a filter's measurement noise,
  are chosen for both regimes;
* on each, the cases of :func:`bench.experiment.protocol.make_cases` under :data:`TUNING_PROTOCOL`
  (120 samples, 96 train / 24 validation, protocol seed 1000, two cases), each method run
  with the harness's per-case generator seed (:func:`bench.experiment.protocol.case_seed`).

:func:`score` gives a method spec's mean RMSE over these cases in units of each data set's
noise, the geometric mean over the cases (1 is the noise level; a least-squares fit of the
~24 identifiable directions reaches about ``sqrt(1 − 24/96) = 0.87`` on the training rows
and ``sqrt(1 + 24/96) = 1.12`` on the validation rows), so the two noise levels weigh alike.
``python -m bench.cli.tune SPEC...`` (:mod:`bench.cli.tune`) prints the scores of a grid (``--metric train`` for
the training RMSE, ``--noise`` for one level): that is how the values the methods' docstrings cite were chosen.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

from bench.data.datasets import SYNTHETIC_NOISE_MM, synthetic_dataset
from bench.experiment.cells import CaseSetup, setup_case
from bench.experiment.protocol import Protocol, case_seed, make_cases
from optimizers import StopRule, make
from optimizers.run import run_one

TUNING_SEEDS = (1000, 1001, 1002, 1003, 1004)
TUNING_NOISE_MM = (SYNTHETIC_NOISE_MM, 1.0)
TUNING_PROTOCOL = Protocol(cases=2, seed=1000)
METRICS = ("validation", "train")


@dataclass(frozen=True)
class TuningCase:
    """One case of the tuning set: its setup, the noise of its data set (mm) and the method seed."""

    setup: CaseSetup
    noise_mm: float
    seed: int


@lru_cache(maxsize=4)
def tuning_cases(seeds: tuple[int, ...] = TUNING_SEEDS, noise_levels: tuple[float, ...] = TUNING_NOISE_MM,
                 protocol: Protocol = TUNING_PROTOCOL) -> tuple[TuningCase, ...]:
    """Every case of the tuning set: ``len(seeds) × len(noise_levels) × protocol.cases`` of them."""
    cases = []
    for seed in seeds:
        for noise in noise_levels:
            dataset = synthetic_dataset(seed=seed, noise_mm=noise)
            for case in make_cases(len(dataset), protocol):
                cases.append(TuningCase(setup_case(dataset, case), noise, case_seed(protocol, case)))
    return tuple(cases)


def case_scores(spec: str, metric: str = "validation", stop: StopRule | None = None,
                cases: tuple[TuningCase, ...] | None = None) -> list[float]:
    """The spec's RMSE on each tuning case (``metric``: ``"validation"`` or ``"train"``) over the
    case's noise level, under ``stop`` (default: the paper's rule, :data:`TUNING_PROTOCOL`)."""
    if metric not in METRICS:
        raise ValueError(f"metric must be one of {', '.join(METRICS)}, got {metric!r}")
    optimizer = make(spec)
    stop = stop or TUNING_PROTOCOL.stop
    scores = []
    for case in cases or tuning_cases():
        outcome = run_one(optimizer, case.setup.problem, stop, case.seed)
        if outcome.result is None or not outcome.usable:
            raise ValueError(f"{spec} {outcome.status} on a tuning case: {outcome.message}")
        result = outcome.result
        model = case.setup.validation if metric == "validation" else case.setup.train
        rmse = float(model.residuals(result.x[None])[0].square().mean().sqrt())
        scores.append(rmse / case.noise_mm)
    return scores


def score(spec: str, metric: str = "validation", stop: StopRule | None = None,
          cases: tuple[TuningCase, ...] | None = None) -> float:
    """The spec's RMSE over the tuning cases in units of each case's noise level, their geometric
    mean (lower is better): a tenth less RMSE counts alike on either noise level."""
    scores = case_scores(spec, metric, stop, cases)
    return math.exp(math.fsum(math.log(s) for s in scores) / len(scores))
