"""``calbench report``: rebuild a run folder's (or a sweep folder's) tables, figures and report.md from its raw
records."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from bench.cli.options import (
    add_report_options,
)


def cmd_report(args: argparse.Namespace) -> int:
    # deferred: the parser and --help load none of the bench (no torch); a command loads what it runs
    from bench.reporting.report import build_report
    from bench.storage.run_folder import RunFolder, validate_run
    from bench.sweeps.report import build_sweep_report, is_sweep_folder
    from bench.sweeps.suite import build_suite_report, is_suite_folder

    if is_sweep_folder(args.run_dir):
        print(f"report: {build_sweep_report(args.run_dir, allow_partial=args.allow_partial)}")
        return 0
    if is_suite_folder(args.run_dir):
        print(f"report: {build_suite_report(args.run_dir)}")
        return 0

    problems = validate_run(args.run_dir)
    listed = "; ".join(problems[:3]) + (f"; and {len(problems) - 3} more" if len(problems) > 3 else "")
    if problems and not args.allow_partial:
        raise ValueError(f"{args.run_dir} fails validation: {listed}. Nothing was written; --allow-partial "
                         f"reports what is there and lists what is wrong")
    with RunFolder(args.run_dir) as folder:
        def derive(work: Path) -> None:
            build_report(work, reference=args.reference, table5_method=args.table5_method, log_y=not args.linear_y,
                         problems=problems, margin=args.margin)

        try:
            folder.rebuild(derive)
        except ValueError as err:
            if not problems:
                raise
            raise ValueError(f"{args.run_dir}: too little is left to report ({err}); it fails validation: "
                             f"{listed}. Nothing was written") from None
    for problem in problems:
        print(f"warning: {problem}", file=sys.stderr)
    print(f"report: {Path(args.run_dir) / 'report.md'}")
    return 0


def add_parsers(sub) -> None:
    """The subcommand parsers of this module on ``sub`` (``build_parser``'s subparsers)."""
    report = sub.add_parser("report", help="rebuild the tables, figures and report.md of a run folder",
                            description="Rebuild every table, figure and report.md from a run folder's raw records "
                                        "(no optimizer runs).")
    report.add_argument("run_dir", type=Path, help="a run folder written by 'calbench run' or 'calbench table', or a "
                                                   "sweep folder written by 'calbench sweep'")
    add_report_options(report)
    report.add_argument("--linear-y", action="store_true", help="linear RMSE axis in Fig. 4 (default: log)")
    report.add_argument("--allow-partial", action="store_true",
                        help="report a folder that fails validation (missing cells, changed files); the report "
                             "lists what is wrong")
    report.set_defaults(handler=cmd_report)
