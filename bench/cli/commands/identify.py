"""``calbench identify``: what the measurements can identify."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from bench.cli.options import (
    add_data_source,
    add_limit_arguments,
    add_model_argument,
    add_stop_arguments,
    cell_limits,
    check_threads,
    load_data,
    stop_rule,
)
from bench.cli.robot_flags import hayati_hint


def cmd_identify(args: argparse.Namespace) -> int:

    # deferred: the parser and --help load none of the bench (no torch); a command loads what it runs
    import torch

    # deferred: the parser and --help load none of the bench (no torch); a command loads what it runs
    from bench.experiment.case_models import case_models
    from bench.experiment.identify import analyse_poses
    from bench.experiment.protocol import Protocol, make_cases

    check_threads(args)
    torch.set_num_threads(args.threads)
    dataset = load_data(args)
    if args.case is None:
        rows, where = torch.arange(len(dataset)), f"{dataset.name}, all {len(dataset)} rows"
    else:
        protocol = Protocol(cases=args.case + 1, case_size=args.case_size, train_fraction=args.train_fraction,
                            seed=args.seed)
        if args.case < 0:
            raise ValueError(f"--case must be ≥ 0, got {args.case}")
        rows = make_cases(len(dataset), protocol)[args.case].train
        where = f"{dataset.name}, training rows of case {args.case} ({len(rows)} of {len(dataset)}, seed {args.seed})"
    model, _ = case_models(dataset, rows, rows[:1], args.model)
    analysis = analyse_poses(model, args.method, stop_rule(args), args.seed, cell_limits(args))
    hint = hayati_hint(dataset.robot)
    doc = {"data": dataset.describe(), "robot": dataset.robot.name, "rows": where, **analysis.describe(),
           "parameterisation_hint": hint}
    if args.out is not None:
        # deferred: the parser and --help load none of the bench (no torch); a command loads what it runs
        from bench.reporting.figures import figure_correlation, save
        from bench.storage.run_folder import write_atomically

        args.out.mkdir(parents=True, exist_ok=True)
        write_atomically(args.out / "identify.json", (json.dumps(doc, indent=2) + "\n").encode())
        save(figure_correlation(analysis.solution, f"Correlation of the estimates at the {args.method} solution\n"
                                                   f"({where})"), args.out / "correlation")
    print(json.dumps(doc, indent=2) if args.json else analysis.text(where))
    if hint is not None:
        print(f"warning: {hint}", file=sys.stderr)
    if args.out is not None and not args.json:
        print(f"\nwritten: {args.out / 'identify.json'}, {args.out / 'correlation.png'} (and .svg)")
    return 0


def add_parsers(sub) -> None:
    """The subcommand parsers of this module on ``sub`` (``build_parser``'s subparsers)."""
    identify = sub.add_parser(
        "identify", help="what the measurements can identify: rank, base parameters, observability, uncertainty",
        description="Analyse the Jacobian of the cable model at the nominal parameters and at a solution: singular "
                    "values and rank, the base parameters (QR with column pivoting) with the combinations the data "
                    "determine, the condition number and observability indices O1-O4, the standard deviation of "
                    "each parameter and their correlations, and the warnings an engineer needs.")
    add_data_source(identify)
    identify.add_argument("--case", type=int, default=None,
                          help="analyse the training rows of this case of the protocol (default: every row)")
    identify.add_argument("--case-size", type=int, default=120, help="samples per case (default: 120)")
    identify.add_argument("--train-fraction", type=float, default=0.8, help="training share of a case (default: 0.8)")
    identify.add_argument("--seed", type=int, default=0, help="seed of the case draws and the method (default: 0)")
    identify.add_argument("--method", default="lm", help="the method that finds the solution (default: lm)")
    add_model_argument(identify)
    add_stop_arguments(identify, default="relative")
    identify.add_argument("--threads", type=int, default=1, help="torch intra-op threads (default: 1)")
    add_limit_arguments(identify, "the fit may take", "the fit may allocate")
    identify.add_argument("--json", action="store_true", help="print the analysis as JSON (for scripts)")
    identify.add_argument("--out", type=Path, default=None,
                          help="also write identify.json and the correlation heat map (correlation.png/.svg) here")
    identify.set_defaults(handler=cmd_identify)
