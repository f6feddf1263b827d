"""The ``calbench`` command (also ``python -m bench``)."""

from __future__ import annotations

import argparse
import atexit
import logging
import os
import sys
from importlib import metadata

from bench.cli.commands import calibrate, catalogue, diagnose, identify, peers, report, run_table, sweep, throughput
from bench.cli.commands import plan as plan_command
from bench.cli.options import INTERRUPTED


def installed_version() -> str:
    """calbench's version as installed (``importlib.metadata``); ``"unknown"`` in a checkout that is not installed."""
    try:
        return metadata.version("calbench")
    except metadata.PackageNotFoundError:
        return "unknown (not installed: pip install -e .)"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="calbench",
        description="Benchmark robot geometric (DH) calibration methods on the AMLM-BIPSO paper's protocol.",
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {installed_version()}")
    sub = parser.add_subparsers(dest="command", required=True)
    run_table.add_parsers(sub)
    report.add_parsers(sub)
    peers.add_parsers(sub)
    throughput.add_parsers(sub)
    calibrate.add_parsers(sub)
    identify.add_parsers(sub)
    plan_command.add_parsers(sub)
    diagnose.add_parsers(sub)
    sweep.add_parsers(sub)
    catalogue.add_parsers(sub)
    return parser


class _CurrentStderr(logging.StreamHandler):
    """A handler that writes to ``sys.stderr`` as it is at each record (a test's capture, a redirection made after
    the handler), not as it was when the handler was made."""

    calbench_cli = True

    @property
    def stream(self):
        return sys.stderr

    @stream.setter
    def stream(self, value) -> None:
        pass


def show_logs() -> None:
    """Shows the library's log (``bench.*`` and ``kinematics.*`` loggers, INFO and up: a kernel being compiled) on
    stderr, as bare lines: the library itself only logs (a NullHandler, :mod:`bench`, :mod:`kinematics`), the command
    decides where it goes. Once per process."""
    for name in ("bench", "kinematics"):
        logger = logging.getLogger(name)
        if not any(getattr(handler, "calbench_cli", False) for handler in logger.handlers):
            handler = _CurrentStderr()
            handler.setFormatter(logging.Formatter("%(message)s"))
            logger.addHandler(handler)
            logger.setLevel(logging.INFO)


SWAPPED_IN = ("calibrate", "report")
"""The commands other than run and table that write into a staging folder and swap it in whole
(bench.storage.run_folder), so that a failed write leaves --out as it was."""


def main(argv: list[str] | None = None) -> int:
    show_logs()
    parser = build_parser()
    argv = sys.argv[1:] if argv is None else argv
    args = parser.parse_args(argv)
    args.argv = argv
    try:
        return args.handler(args)
    except (ValueError, KeyError, FileNotFoundError) as err:  # bad input: a message, not a traceback
        message = err.args[0] if isinstance(err, KeyError) and err.args else err
        print(f"calbench: error: {message}", file=sys.stderr)
        return 2
    except OSError as err:  # the disk: full, read-only, gone
        where = f"{err.filename}: " if err.filename else ""
        kept = ("; finished cells are kept, --resume continues" if hasattr(args, "resume") else
                "; the stored cells are kept, the same command continues" if args.command == "sweep" else
                "; what --out held before is kept" if args.command in SWAPPED_IN else "")
        print(f"calbench: error: {where}{err.strerror or err}{kept}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:  # also optimizers.interrupt.RunInterrupted, outside the cells
        print("calbench: interrupted", file=sys.stderr)
        return INTERRUPTED


def console() -> None:
    """The ``calbench`` command: :func:`main`, then the interpreter's exit (threads joined, the ``atexit`` functions:
    worker pools, Ray) up to the teardown of its modules, which is skipped: the first exit function registered,
    so the last to run, ends the process (:func:`_exit_now`). Everything a command writes is written and flushed
    by then; tearing torch, pandas, scipy and matplotlib down object by object takes another 0.4–0.7 s that
    nothing needs. Before anything is imported, the process is kept from starting library threads
    (:func:`bench.experiment.processes.keep_single_threaded`), so that ``--jobs`` workers are forked from it, and
    its allocator keeps what it frees (:func:`bench.experiment.processes.tune_allocator`)."""
    # deferred: the parser and --help load none of the bench (no torch); a command loads what it runs
    from bench.experiment.processes import keep_single_threaded, tune_allocator

    keep_single_threaded()
    tune_allocator()
    code = [1]  # an exception out of main() exits 1, as Python does
    atexit.register(_exit_now, code)
    try:
        code[0] = main()
    except SystemExit as stop:  # argparse's --help, --version and usage errors
        code[0] = stop.code if isinstance(stop.code, int) else int(stop.code is not None)
        raise
    sys.exit(code[0])


def _exit_now(code: list[int]) -> None:
    """Ends the process with ``code[0]`` once the other exit functions have run, skipping the modules' teardown."""
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code[0])


if __name__ == "__main__":
    console()
