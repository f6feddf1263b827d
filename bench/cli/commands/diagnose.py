"""``calbench diagnose``: the model's adequacy and the extensions that remove structure from its residuals."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from bench.cli.estimates import add_estimate_flag
from bench.cli.options import (
    add_data_source,
    check_threads,
    load_data,
    progress_bar,
)


def cmd_diagnose(args: argparse.Namespace) -> int:

    # deferred: the parser and --help load none of the bench (no torch); a command loads what it runs
    import torch

    # deferred: the parser and --help load none of the bench (no torch); a command loads what it runs
    from bench.cli.estimates import announce_diagnose
    from bench.reporting.figures import figure_residual_joints, figure_residual_order, save
    from bench.storage.run_folder import write_atomically
    from bench.tasks.diagnose import CANDIDATES, check_diagnosable, diagnose

    check_threads(args)
    torch.set_num_threads(args.threads)
    dataset = load_data(args)
    candidates = CANDIDATES if args.candidates == "default" else tuple(
        c.strip() for c in args.candidates.split(",") if c.strip())
    # deferred: the parser and --help load none of the bench (no torch); a command loads what it runs
    from kinematics.extensions import parse_model

    for candidate in candidates:
        try:
            parse_model(candidate)
        except ValueError as err:
            raise ValueError(f"--candidates: {err}".replace("--model must", "a model must")) from None
    check_diagnosable(dataset)  # before the estimate's probe fits a model the data cannot take
    announce_diagnose(args, dataset, candidates)
    bar, step = progress_bar(args, len(candidates), f"diagnose {dataset.name}")
    found = diagnose(dataset, folds=args.folds, seed=args.seed, candidates=candidates,
                     on_step=lambda model: step(model, 0))
    bar.close()
    args.out.mkdir(parents=True, exist_ok=True)
    doc = {"data": dataset.describe(), "robot": dataset.robot.name, **found.describe()}
    write_atomically(args.out / "diagnose.json", (json.dumps(doc, indent=2) + "\n").encode())
    text = found.markdown(dataset.name)
    write_atomically(args.out / "diagnose.md", text.encode())
    save(figure_residual_order(found.residuals, found.session_labels,
                               f"{dataset.name}: residuals of the paper's model against the sample order"),
         args.out / "diagnose-order")
    assert dataset.lengths is not None  # diagnose refuses tracker data
    save(figure_residual_joints(found.residuals, torch.rad2deg(dataset.q).numpy(), dataset.lengths.numpy(),
                                f"{dataset.name}: residuals against each joint and the length"),
         args.out / "diagnose-joints")
    print(text)
    print(f"written: {args.out / 'diagnose.md'}, {args.out / 'diagnose.json'} and the figures")
    return 0


def add_parsers(sub) -> None:
    """The subcommand parsers of this module on ``sub`` (``build_parser``'s subparsers)."""
    diagnose = sub.add_parser(
        "diagnose", help="model adequacy: structure in the residuals, and which model extension removes it",
        description="Fit the paper's cable model on every row, test its residuals for structure (sample order, "
                    "joint angles, length, sessions) and rank the measurement-model extensions (tool, group, drift, "
                    "scale, compliance) by cross-validated RMSE, the paper's protocol, AIC and BIC; with measurement "
                    "sessions in the data the choices are by whole sessions held out (session folds, the cases of "
                    "'table --split sessions'). Writes diagnose.md, diagnose.json and figures.")
    add_data_source(diagnose)
    diagnose.add_argument("--folds", type=int, default=5, help="cross-validation folds (default: 5)")
    diagnose.add_argument("--seed", type=int, default=0, help="seed of the folds (default: 0)")
    diagnose.add_argument("--candidates", default="default",
                          help="comma list of models to rank (default: cable and each extension, cable+tool+group "
                               "and all together)")
    diagnose.add_argument("--threads", type=int, default=1, help="torch intra-op threads (default: 1)")
    diagnose.add_argument("--quiet", action="store_true", help="no progress bar and no estimate")
    add_estimate_flag(diagnose)
    diagnose.add_argument("--out", type=Path, default=Path("results") / "diagnose",
                          help="output folder (default: results/diagnose)")
    diagnose.set_defaults(handler=cmd_diagnose)
