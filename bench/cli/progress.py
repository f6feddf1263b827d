"""Progress bars of the long commands (tqdm on stderr), each with its remaining time (ETA) in view."""

from __future__ import annotations

import argparse
import sys

BAR_FORMAT = "{l_bar}{bar}| {n_fmt}/{total_fmt} [{elapsed} elapsed, {remaining} left, {rate_fmt}{postfix}]"
"""Every bar's format: done / total, elapsed, tqdm's remaining time (from the recent rate), the rate and the postfix
(what finished last). The remaining time is shown from the first step on, however narrow the terminal."""


def bar_options() -> dict:
    """The keyword arguments every calbench bar shares (tqdm's)."""
    return {"file": sys.stderr, "bar_format": BAR_FORMAT, "dynamic_ncols": True}


def progress_bar(args: argparse.Namespace, total: int, desc: str, initial: int = 0):
    """A progress bar on stderr and the ``on_step(name, case)`` callback that advances it. ``args.progress_note``,
    where a suite sets it, follows ``desc`` (the scenario's place in the suite and the suite's remaining time)."""
    # deferred: the parser and --help load none of the bench (no torch); a command loads what it runs
    from tqdm import tqdm

    tqdm.monitor_interval = 0  # no monitor thread: the bar redraws at each step, and cell workers are forked from
    # this process only while it runs a single thread (bench.experiment.processes.cell_context)
    bar = tqdm(total=total, initial=initial, unit="run", disable=args.quiet,
               desc=desc + getattr(args, "progress_note", ""), **bar_options())

    def step(name: str, case: int) -> None:
        bar.set_postfix_str(f"{name} case {case}")
        bar.update()

    return bar, step
