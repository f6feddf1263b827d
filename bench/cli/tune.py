"""Scores method specs on the synthetic tuning set (:mod:`bench.experiment.tuning`), one line each: how the
values the methods' docstrings cite were chosen. ``python -m bench.cli.tune 'ekf:measurement_sigma=0.1' ekf``."""

from __future__ import annotations

import argparse

import torch

from bench.experiment.tuning import METRICS, score, tuning_cases


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m bench.cli.tune", description=__doc__.split("\n\n")[0])
    parser.add_argument("specs", nargs="+", help="method specs to score, e.g. 'ekf:measurement_sigma=0.1'")
    parser.add_argument("--metric", choices=METRICS, default="validation")
    parser.add_argument("--noise", type=float, action="append",
                        help="score on this noise level only (mm; repeatable; default: all tuning levels)")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    cases = tuning_cases(noise_levels=tuple(args.noise)) if args.noise else tuning_cases()
    for spec in args.specs:
        print(f"{score(spec, args.metric, cases=cases):.5f}  {spec}", flush=True)


if __name__ == "__main__":
    main()
