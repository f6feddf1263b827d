"""The start method of calbench's worker processes: a fork server that has imported calbench once.

``calbench table`` runs its cells in worker processes (``--jobs``) and draws its figures in others
(:class:`bench.report.FigureWorkers`). Spawned, each would import torch, pandas, scipy and (a figure worker)
matplotlib and seaborn for itself: 2.5–3.5 s of CPU per process, four of them on a two-core machine while the
run starts. Forked from the main process, they would inherit torch's thread pools, which a fork may leave in a
broken state. A fork server is the middle way: one fresh process (started before the main process has run any
torch computation) imports :data:`PRELOAD` once and forks every worker from that state, so each worker starts
in milliseconds with the imports done and no threads inherited. Where there is no fork server (Windows), the
workers are spawned.
"""

from __future__ import annotations

import multiprocessing
from multiprocessing.context import BaseContext

PRELOAD = ("bench.harness", "bench.figures")
"""What the fork server imports before it forks a worker: everything a case worker and a figure worker need."""


def worker_context() -> BaseContext:
    """The multiprocessing context of the worker pools (module docstring)."""
    if "forkserver" not in multiprocessing.get_all_start_methods():
        return multiprocessing.get_context("spawn")
    context = multiprocessing.get_context("forkserver")
    context.set_forkserver_preload(list(PRELOAD))
    return context


def start_server() -> None:
    """Starts the fork server now, so that its imports run while this process does its own; nothing without one."""
    context = worker_context()
    if context.get_start_method() == "forkserver":
        from multiprocessing import forkserver

        forkserver.ensure_running()
