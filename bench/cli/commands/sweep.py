"""``calbench sweep``: a grid of cells from a sweep file, resumable, locally or on Ray."""

from __future__ import annotations

import argparse
import dataclasses
import os
import shlex
import sys
from pathlib import Path

from bench.cli.device_flags import CPU, add_device_argument, checked_device, jobs_on
from bench.cli.options import (
    INTERRUPTED,
    add_limit_arguments,
    cell_limits,
)


def cmd_sweep(args: argparse.Namespace) -> int:
    # deferred: the parser and --help load none of the bench (no torch); a command loads what it runs
    from bench.sweeps.runner import dry_run_text, robot_of, run_sweep
    from bench.sweeps.spec import load_sweep, plan_cells
    from bench.sweeps.store import SweepStore

    if args.jobs < 1 or args.threads < 1:
        raise ValueError(f"--jobs and --threads must be at least 1, got {args.jobs} and {args.threads}")
    spec = load_sweep(args.sweep_file)
    if args.repeats is not None:
        if args.repeats < 1:
            raise ValueError(f"--repeats must be at least 1, got {args.repeats}")
        spec = dataclasses.replace(spec, repeats=args.repeats)
    out = args.out or named_folder(spec.name)
    if args.dry_run:
        done = SweepStore(out).done_ids() if out.is_dir() else set()
        print(dry_run_text(spec, plan_cells(spec, robot_of(spec)), done, args.jobs, probe=not args.no_probe,
                           folder=out))
        return 0
    device = checked_device(args.device)
    if device != CPU and args.backend != "local":
        raise ValueError(f"--device {device} runs on the local backend: Ray's tasks would each need a GPU resource "
                         f"(not done); use --backend local")
    workers = jobs_on(device, args.jobs)
    announce_sweep(args, spec, out, workers)
    limits = cell_limits(args, workers)
    outcome = run_sweep(spec, out, args.argv, backend=args.backend, workers=workers, threads=args.threads,
                        address=args.address, quiet=args.quiet, timeout=limits.timeout, memory_bytes=limits.memory_bytes
                        if args.backend == "local" else None, device=device)
    if outcome.interrupted:

        print(f"calbench: interrupted; {outcome.done_before + outcome.computed} of {outcome.planned} cells are kept "
              f"in {out}; continue with:\n  {shlex.join(['calbench', *args.argv])}", file=sys.stderr)
        return INTERRUPTED
    print(f"sweep {spec.name}: {outcome.planned} cells, {outcome.done_before} done before, {outcome.computed} "
          f"computed ({outcome.failed} failed) in {outcome.seconds:.1f} s on {args.backend} with {workers} "
          f"worker(s)")
    if not args.no_report:
        # deferred: the parser and --help load none of the bench (no torch); a command loads what it runs
        from bench.sweeps.report import build_sweep_report

        report = build_sweep_report(out)
        print(f"report: {report}")
    print(f"sweep folder: {out}")
    return 0


def announce_sweep(args: argparse.Namespace, spec, out: Path, workers: int) -> None:
    """The ``estimate:`` line before a sweep runs its remaining cells: from the stored cells' own seconds where the
    folder holds finished cells, else from a probe (``--no-probe`` or ``--quiet``: none)."""
    if args.quiet:
        return
    # deferred: the parser and --help load none of the bench (no torch); a command loads what it runs
    from bench.cli.estimates import announce
    from bench.sweeps.runner import PROBE_STACK, estimate, robot_of, stored_estimate
    from bench.sweeps.spec import plan_cells
    from bench.sweeps.store import SweepStore

    tasks = plan_cells(spec, robot_of(spec))
    done = SweepStore(out).done_ids() if out.is_dir() else set()
    remaining = [t for t in tasks if t.key.cell not in done]
    stored = stored_estimate(out, tasks) if done and remaining else None
    if stored is not None:
        announce(stored.wall(stored.remaining_cell_seconds, workers), workers,
                 f"the {len(remaining)} remaining cells, from the stored cells' own seconds: {stored.stored} cells, "
                 f"{stored.cell_seconds:.1f} s of cell time, × {stored.wall_factor:.2f} wall per cell second")
    elif remaining and not args.no_probe:
        guess = estimate(remaining, workers)
        timed = ", ".join(f"{m} {s:.2f} s" for m, s in guess.probe_seconds.items())
        announce(guess.seconds, workers, f"from a probe of one case of each method, a stack of up to {PROBE_STACK} "
                                         f"where it runs on stacks, {guess.probe_rows} training rows: {timed}")


SWEEPS = Path("results") / "sweeps"


def named_folder(name: str, parent: Path = SWEEPS) -> Path:
    """The default sweep folder ``parent/name``; a :class:`~bench.sweeps.spec.SweepError` where the name would put
    it anywhere but directly in ``parent`` (``load_sweep`` already refuses such a name: this holds if it did not)."""
    # deferred: the parser and --help load none of the bench (no torch); a command loads what it runs
    from bench.sweeps.spec import SweepError

    folder = parent / name
    if not name or Path(os.path.abspath(folder)).parent != Path(os.path.abspath(parent)):
        raise SweepError(f"sweep name {name!r} would put the sweep folder outside {parent}; give the sweep a plain "
                         f"name, or --out")
    return folder


def add_parsers(sub) -> None:
    """The subcommand parsers of this module on ``sub`` (``build_parser``'s subparsers)."""
    sweep = sub.add_parser(
        "sweep", help="run a grid of cells (data, methods with hyper-parameters, protocols, seeds) from a TOML file",
        description="Run every cell of a sweep file (one method on one case of one data set under one protocol "
                    "point) that is not done yet, locally or on Ray, into a sweep folder: a checkpoint per finished "
                    "cell, then one Parquet store (store/<kind>.parquet) and report.md with figures. The same "
                    "command resumes a sweep stopped at any point. The file format: README, 'Sweeps'.")
    sweep.add_argument("sweep_file", type=Path, help="the sweep file (TOML)")
    sweep.add_argument("--out", type=Path, default=None, help="sweep folder (default: results/sweeps/<name>)")
    sweep.add_argument("--backend", choices=("local", "ray"), default="local",
                       help="local processes (default) or Ray (pip install -e '.[ray]')")
    sweep.add_argument("--jobs", type=int, default=os.cpu_count() or 1,
                       help=f"workers: local processes, or the CPUs of a local Ray (default: {os.cpu_count() or 1}, "
                            f"the cores here)")
    sweep.add_argument("--address", default=None,
                       help="with --backend ray: the address of a running Ray cluster (default: start a local one)")
    sweep.add_argument("--threads", type=int, default=1, help="torch threads per worker (default: 1)")
    sweep.add_argument("--repeats", type=int, default=None,
                       help="generator seeds per case for every method that draws random numbers (the 'stochastic' "
                            "ones; the others run once), a 'repeat' column in the store; the report reads repeat 0 "
                            "(default: the sweep file's 'repeats', else 1)")
    sweep.add_argument("--dry-run", action="store_true",
                       help="print the cell count and an estimate of the time, of the remaining cells and of a fresh "
                            "run of the grid: from the folder's stored cells' own seconds where it holds finished "
                            "cells, else from a probe (times one case of each method here); runs nothing")
    sweep.add_argument("--no-probe", action="store_true",
                       help="time nothing before the work: with --dry-run the cell count alone; on a run no "
                            "'estimate:' line from a probe (one from the folder's stored cells is still printed, "
                            "where it is a minute or more)")
    sweep.add_argument("--no-report", action="store_true", help="do not build report.md and the figures at the end")
    sweep.add_argument("--quiet", action="store_true", help="no progress bar and no estimate")
    add_device_argument(sweep)
    add_limit_arguments(sweep, "one cell may take before it is recorded as 'timeout'",
                         "one cell may allocate before it is recorded as failed (local backend)", " shared by the jobs")
    sweep.set_defaults(handler=cmd_sweep)
