"""Where a sweep's cells run: this process, a local process pool (the default), or Ray.

Every executor takes the cells to compute (:class:`bench.sweeps.spec.CellTask`), runs them as the work units
of :func:`bench.sweeps.spec.work_units` (a cell alone, or the cells of one stack), and hands each finished cell
to ``on_done(key, cell)`` in the calling process, as soon as its unit is back; the caller checkpoints it
there (:meth:`bench.sweeps.store.SweepStore.put`). A cell's records depend only on its task and, to rounding, not
on its stack (:func:`bench.sweeps.spec.run_unit`: fresh data, a seeded generator, one torch thread unless told
otherwise; data sets are cached per process and only read); the units depend on the cells to run alone,
so the records are the same whichever executor, worker count or order computed them.

* ``local`` with one worker runs the cells in this process.
* ``local`` with ``workers > 1``: a ``spawn`` process pool (:func:`bench.experiment.processes.run_pooled`).
  Workers ignore SIGINT (the parent decides) and end with the parent (:func:`bench.experiment.processes.end_with`).
  A worker
  that dies (a segfault, the OOM killer) breaks the pool, and every unit in flight is suspect: each is
  then run alone in a one-worker pool; a stack that breaks that one too runs as its cells, each alone, and
  only a cell that breaks a pool alone is recorded as failed.
* ``ray``: one Ray task per unit (``num_cpus=1``) on the cluster at ``address``, or on a local Ray
  started here with ``workers`` CPUs; file data sets go through the object store once, so the nodes
  need calbench installed but not the files. A task whose worker dies is retried by Ray
  (``max_retries``), then recorded as failed. The memory guard is left to Ray's own monitor.
"""

from __future__ import annotations

import functools
import logging
import multiprocessing
import os
from collections.abc import Callable
from dataclasses import replace
from typing import Any

import torch

from bench.experiment.cells import worker_died_cell
from bench.experiment.harness import _worker_start
from bench.experiment.processes import run_pooled, tune_allocator
from bench.records import Cell
from bench.sweeps.cells import WorkUnit, run_unit, work_units
from bench.sweeps.spec import CellKey, CellTask, cell_dataset

BACKENDS = ("local", "ray")
RAY_RETRIES = 2
OnDone = Callable[[CellKey, Cell], None]


def _crashed(task: CellTask, why: str) -> Cell:
    """The failed cell of a task whose worker died (``why``), labelled as the sweep's other cells of its method
    (:func:`bench.experiment.cells.worker_died_cell`)."""
    key = task.key
    return worker_died_cell(key.case, key.method, key.stop_rule, key.repeat, why=why)


def _set_threads(threads: int) -> None:

    torch.set_num_threads(threads)


def run_here(tasks: list[CellTask], on_done: OnDone, threads: int = 1) -> None:
    _set_threads(threads)
    for unit in work_units(tasks):
        for done in run_unit(unit):
            on_done(*done)


def run_local(tasks: list[CellTask], on_done: OnDone, workers: int, threads: int = 1) -> None:
    """The cells' work units on ``workers`` local processes (in this process when ``workers`` is 1), through
    :func:`bench.experiment.processes.run_pooled`: a stack that kills its worker even when run alone runs again as
    its cells,
    each alone, and a cell that kills its worker alone is recorded as failed."""
    if workers <= 1:
        run_here(tasks, on_done, threads)
        return

    spawned = functools.partial(multiprocessing.get_context, "spawn")

    def finished(unit: WorkUnit, done: list) -> None:
        for key, cell in done:
            on_done(key, cell)

    def crashed(unit: WorkUnit) -> bool:
        if len(unit) > 1:  # the stack's cells one by one, to find the one that kills its worker
            run_pooled(run_unit, [(task,) for task in unit], 1, spawned, finished, crashed,
                       initializer=_worker_start, initargs=(threads, os.getpid()))
        else:
            on_done(unit[0].key, _crashed(unit[0], "the worker process died running this cell alone (a crash or "
                                                   "the out-of-memory killer)"))
        return False

    run_pooled(run_unit, work_units(tasks), workers, spawned, finished, crashed,
               initializer=_worker_start, initargs=(threads, os.getpid()))


def _ray_unit(unit: WorkUnit, dataset, threads: int) -> list[tuple[CellKey, Cell]]:
    tune_allocator()
    _set_threads(threads)
    return run_unit(unit, dataset)


def run_ray(tasks: list[CellTask], on_done: OnDone, workers: int, threads: int = 1, address: str | None = None) -> None:
    """The cells as Ray tasks on the cluster at ``address`` (``ray.init(address=...)``), or on a local Ray
    with ``workers`` CPUs started here (and shut down after)."""
    try:
        # deferred: ray is optional (the [ray] extra)
        import ray
    except ImportError:
        raise ValueError("--backend ray needs Ray: pip install -e '.[ray]' (or pip install 'calbench[ray]')") from None
    started_here = not ray.is_initialized()
    if started_here:
        options: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False, "logging_level": logging.WARNING,
                   "configure_logging": True}
        if address:
            ray.init(address=address, **options)
        else:
            ray.init(num_cpus=workers, **options)
    pending: dict = {}
    try:
        remote = ray.remote(num_cpus=1, max_retries=RAY_RETRIES)(_ray_unit)
        datasets: dict[str, object] = {}
        for unit in work_units([replace(task, memory_bytes=None) for task in tasks]):
            ref = None
            source = unit[0].source  # a stack's cells share their source
            if not source.is_synthetic:
                source_key = f"{source.sha256}:{source.sheet}"
                if source_key not in datasets:
                    datasets[source_key] = ray.put(cell_dataset(source, unit[0].robot, 0, 0.0))
                ref = datasets[source_key]
            pending[remote.remote(unit, ref, threads)] = unit
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=min(len(pending), 8), timeout=0.5)
            for ref in ready:
                unit = pending.pop(ref)
                try:
                    done = ray.get(ref)
                except ray.exceptions.RayError as err:  # a crashed worker or node, Ray's OOM killer, a lost object
                    why = (f"the Ray task failed {RAY_RETRIES + 1} times: {type(err).__name__}: "
                           f"{str(err).splitlines()[0]}")
                    done = [(task.key, _crashed(task, why)) for task in unit]
                for key, cell in done:
                    on_done(key, cell)
    except BaseException:
        for ref in list(pending):
            ray.cancel(ref, force=True)
        raise
    finally:
        if started_here:
            ray.shutdown()


def run_cells(tasks: list[CellTask], on_done: OnDone, backend: str = "local", workers: int = 1, threads: int = 1,
              address: str | None = None) -> None:
    """The cells on ``backend`` (:data:`BACKENDS`)."""
    if backend == "local":
        run_local(tasks, on_done, workers, threads)
    elif backend == "ray":
        run_ray(tasks, on_done, workers, threads, address)
    else:
        raise ValueError(f"--backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
