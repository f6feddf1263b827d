"""The start method of calbench's worker processes: forked from the main process when that is safe, else forked
by a fork server that has imported the figures' modules once.

``calbench table`` runs its cells in worker processes (``--jobs``) and draws its figures in others
(:class:`FigureWorkers`). Spawned, each would import torch, pandas, scipy and (a figure worker)
matplotlib and seaborn for itself: 2.5–3.5 s of CPU per process, four of them on a two-core machine.

* **Cell workers** (:func:`cell_context`) are forked from the main process itself when it runs a single thread
  (Linux, read from ``/proc/self/task``): they start in milliseconds with calbench, torch and the data already
  in memory, and no thread of the parent (a torch or OpenMP pool, which a fork leaves broken) can have been
  inherited, because there is none. The CLI keeps the main process single-threaded up to then: it sets
  :data:`QUIET_LIBRARIES` (:func:`keep_single_threaded`), torch runs with the ``--threads`` count (one by
  default, so no pool exists), the progress bar runs without tqdm's monitor thread, and the figure workers are
  started only after the cells. A process that does run a second thread (a library caller such as pytest, an
  ``OPENBLAS_NUM_THREADS`` of the user's, ``--threads 2`` after a torch computation) gets the fork server.
* **Figure workers** and that fallback come from a fork server (:func:`worker_context`): one fresh process,
  started at the top of ``calbench table`` (:func:`start_server`), imports :data:`PRELOAD` on the core the
  main process leaves idle while it imports and loads the data, and forks every such worker from that state.
  Where there is no fork server (Windows), the workers are spawned.

:func:`run_pooled` is the pool both ``calbench run --jobs`` (:func:`bench.experiment.harness.run_experiment`) and a
local
sweep (:func:`bench.sweeps.executors.run_local`) run their tasks on, with the recovery from a worker that dies.
"""

from __future__ import annotations

import ctypes
import importlib
import multiprocessing
import os
import platform
import select
import signal
import sys
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from multiprocessing import forkserver
from multiprocessing.context import BaseContext
from pathlib import Path
from typing import Any, TypeVar

Task = TypeVar("Task")
Outcome = TypeVar("Outcome")

PRELOAD = ("bench.reporting.figures", "bench.reporting.report")
"""What the fork server imports before it forks a worker: what a figure worker needs to draw the figures and write
the report (calbench's tables, pandas, scipy, matplotlib and seaborn, and not torch: tests/test_processes.py; a cell
worker forked by the server imports the harness itself)."""


def worker_context() -> BaseContext:
    """The multiprocessing context of the worker pools (module docstring)."""
    if "forkserver" not in multiprocessing.get_all_start_methods():
        return multiprocessing.get_context("spawn")
    context = multiprocessing.get_context("forkserver")
    context.set_forkserver_preload(list(PRELOAD))
    return context


QUIET_LIBRARIES = {"OPENBLAS_NUM_THREADS": "1", "JE_ARROW_MALLOC_CONF": "background_thread:false"}
"""The environment that keeps the libraries calbench loads from starting threads at import: numpy's and scipy's
OpenBLAS start one per further core (calbench's BLAS work is torch's MKL, at ``--threads``; numpy's and scipy's
matrices are small), pyarrow's jemalloc a purging thread (jemalloc then purges on its allocation path)."""


def keep_single_threaded() -> None:
    """Sets :data:`QUIET_LIBRARIES` where the user has not set them; it acts only before numpy and pyarrow are
    first imported (the ``calbench`` command calls it first)."""
    for name, value in QUIET_LIBRARIES.items():
        os.environ.setdefault(name, value)


ALLOCATOR_SETTINGS = {"M_TRIM_THRESHOLD": (-1, 256 << 20), "M_MMAP_THRESHOLD": (-3, 32 << 20)}
"""glibc ``mallopt`` parameters (their numbers in ``malloc.h``) and the values :func:`tune_allocator` gives them."""


def tune_allocator() -> None:
    """Tells glibc's ``malloc`` to keep the memory a process frees for its next allocations: blocks below 32 MiB
    from the heap (not each its own fresh ``mmap``), and the heap's free top handed back to the system only beyond
    256 MiB; where the C library is not glibc, nothing. Every kinematics call allocates its ``(K, B, N)`` outputs and
    the compiled loop's buffers anew; under glibc's defaults each block above its threshold is a fresh mapping and
    each freed heap top is returned, so the next call faults its pages in again (measured on the 2-core machine:
    ``calbench table --repeats 5`` 8.7 s of system time and 64.3 s of CPU in all, 1.6 s and 55.9 s with these
    settings; ``results/README.md``). The cost is a heap that stays at its peak, which calbench's bounded blocks
    keep small. The ``calbench`` command calls it first, and every worker process (:func:`worker_setup`, a Ray
    task)."""
    if platform.libc_ver()[0] != "glibc":
        return
    libc = ctypes.CDLL(None)
    for parameter, value in ALLOCATOR_SETTINGS.values():
        libc.mallopt(parameter, value)


def cell_context() -> BaseContext:
    """The multiprocessing context of the cell workers (module docstring): ``fork`` from this process when it is
    single-threaded on Linux, else :func:`worker_context`. Asked when a pool is made; a
    :class:`~concurrent.futures.ProcessPoolExecutor` of the ``fork`` context forks all its workers at its first
    ``submit``, before it starts its own threads."""
    if forks_here():
        return multiprocessing.get_context("fork")
    return worker_context()


def forks_here() -> bool:
    """Whether worker processes may be forked from this process: on Linux, while it runs a single thread
    (:func:`single_threaded`)."""
    return sys.platform.startswith("linux") and single_threaded()


SETTLE_SECONDS = 0.1
"""How long :func:`single_threaded` waits for threads that are ending."""


def single_threaded() -> bool:
    """Whether this process runs one thread, counted by the kernel (``/proc/self/task``): threads started by C
    libraries (OpenMP, MKL) count, which :func:`threading.active_count` does not see. A thread that Python has
    joined may still be ending in the kernel for a few milliseconds (a process pool's manager thread just after its
    shutdown: in a ``calbench table`` suite, every second scenario found one and ran on one job); so while Python
    runs no other thread, the kernel's count is read again for up to :data:`SETTLE_SECONDS`."""
    deadline = time.monotonic() + SETTLE_SECONDS
    while True:
        try:
            count = len(os.listdir("/proc/self/task"))
        except OSError:
            return False
        if count == 1:
            return True
        if threading.active_count() > 1 or time.monotonic() > deadline:
            return False
        time.sleep(0.002)


def start_server() -> None:
    """Starts the fork server now, so that its imports run while this process does its own; nothing without one."""
    context = worker_context()
    if context.get_start_method() == "forkserver":

        forkserver.ensure_running()


@dataclass(frozen=True)
class ByName:
    """The function ``name`` of the module ``module``, called in a worker: pickled as the two names, so that the
    process that submits the task need not import that module to name it (the main process of ``calbench table``
    imports neither ``bench.reporting.figures``, matplotlib, nor ``bench.reporting.report``, scipy.stats; the
    workers have them,
    :data:`PRELOAD`)."""

    module: str
    name: str

    def __call__(self, *args: Any) -> Any:
        return getattr(importlib.import_module(self.module), self.name)(*args)


def worker_setup(parent: int) -> None:
    """What every worker process does first: the parent decides on SIGINT (the workers ignore it, the parent ends
    them), SIGTERM ends the worker, the worker ends with the process ``parent`` (:func:`end_with`), and its
    allocator keeps what it frees (:func:`tune_allocator`)."""
    tune_allocator()
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    end_with(parent)


def end_with(parent: int) -> None:
    """Ends this process the moment the process ``parent`` ends, however it ends (``kill -9`` included).

    A worker forked by the fork server is the server's child, not ``parent``'s, so ``PR_SET_PDEATHSIG`` alone waits
    for the server, and the server waits for its children (each holds the write end of its alive pipe): a killed
    ``calbench`` left its workers and the server behind, blocked forever. So a daemon thread waits on a pidfd of
    ``parent`` (Linux ≥ 5.3) and ends the process when it is readable. ``PR_SET_PDEATHSIG`` is set as well (Linux),
    for the process's own parent; elsewhere nothing."""
    if sys.platform.startswith("linux"):

        PR_SET_PDEATHSIG = 1
        try:
            ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGKILL)
        except (OSError, AttributeError):
            pass
    try:
        handle = os.pidfd_open(parent)
    except ProcessLookupError:  # ended already
        os._exit(1)
    except (AttributeError, OSError):  # no pidfd here
        return

    def watch() -> None:
        select.select([handle], [], [])
        os._exit(1)

    threading.Thread(target=watch, name="calbench-end-with-parent", daemon=True).start()


class FigureWorkers:
    """Processes that draw a run's figures and write its report.

    Drawing and saving Figs. 3–8 (PNG and SVG) is seconds of matplotlib, and importing matplotlib and seaborn
    seconds more; neither needs the main process. :meth:`start` decides, for a run of at least :data:`MIN_CELLS`
    method × case cells (a smaller one is over before the fork server has imported matplotlib), that ``count``
    worker processes of :func:`worker_context` draw them. Those of the fork server, which has
    imported :mod:`bench.reporting.figures` while the main process started, are forked when the figures are handed
    out, in
    milliseconds; so while the cells run, no thread of this pool runs in the main process (cell workers are forked
    from it only while it is single-threaded, :func:`cell_context`). Spawned ones (no fork
    server) start at once and import the figures' modules while the methods run.
    :meth:`submit` hands them one figure each (:func:`bench.reporting.figures.write_figure`, which reads the run
    folder's
    raw records itself), once per folder: ``calbench table`` as soon as the raw files are written, with the tables
    and ``report.md`` as one more task first (:func:`bench.reporting.report.write_report`), so that the main process
    never
    imports the report's modules (scipy.stats: 0.5 s of CPU the fork server has spent already, while the main
    process started); :meth:`finished` then waits for them. Else :func:`bench.reporting.report.build_report` hands
    out the
    figures and builds the tables meanwhile. Not started, or for a task whose worker fails, the main process does
    the work (:func:`bench.reporting.report.build_report`), so a broken worker never costs a figure. A context
    manager: leaving
    it stops the processes. Here, not in :mod:`bench.reporting.report`, so that ``calbench table`` starts its cells
    without
    importing the report's modules.
    """

    MIN_CELLS = 60
    LONGEST_FIRST = ("fig3", "fig5", "fig6", "fig4", "fig7", "fig8")
    """The figures (:data:`bench.reporting.figures.RUN_FIGURES`) in the order they are handed out, the longest to
    draw first
    so that the workers end together (on RobotCali-new 0.95, 0.75, 0.57, 0.42, 0.40 and 0.30 s)."""

    def __init__(self, count: int = 2) -> None:
        self.count = count
        self.wanted = False
        self.pool: ProcessPoolExecutor | None = None
        self.drawing: tuple[tuple[Path, bool], dict[str, Future]] | None = None
        self.reporting: Future | None = None  # the tables and report.md of the folder being drawn

    def start(self, cells: int) -> None:
        """Has the workers draw the figures if a run of ``cells`` method × case cells is worth them (spawned ones
        start now)."""
        if cells < self.MIN_CELLS:
            return
        self.wanted = True
        if worker_context().get_start_method() == "spawn":
            pool = self._open()
            for _ in range(self.count):  # the workers start now and import the figures' modules
                pool.submit(importlib.import_module, "bench.reporting.figures")

    def _open(self) -> ProcessPoolExecutor:
        if self.pool is None:
            self.pool = ProcessPoolExecutor(max_workers=self.count, mp_context=worker_context(),
                                            initializer=worker_setup, initargs=(os.getpid(),))
        return self.pool

    def submit(self, run_dir: Path, log_y: bool, report: tuple[str, str | None] | None = None) -> dict[str, Future]:
        """One task per figure (:data:`LONGEST_FIRST`), by name; none when the workers were not started. With
        ``report`` (Table 7's reference method and Table 5's method), a task that writes the tables and
        ``report.md`` (:func:`bench.reporting.report.write_report`, 0.5 s on RobotCali-new) goes first. Handed out
        once per
        folder and axis: a second call (the report's, after ``calbench table`` handed them out as soon as the raw
        files were written) returns the same figure tasks."""
        if not self.wanted:
            return {}
        if self.drawing is not None and self.drawing[0] == (Path(run_dir), log_y):
            return self.drawing[1]
        try:
            pool = self._open()
            if report is not None:  # by name: the submitting module is not imported in the worker
                self.reporting = pool.submit(ByName("bench.reporting.report", "write_report"), run_dir, *report)
            draw = ByName("bench.reporting.figures", "write_figure")
            futures = {name: pool.submit(draw, run_dir, name, log_y) for name in self.LONGEST_FIRST}
        except (BrokenProcessPool, OSError, EOFError):  # a worker or the fork server is gone: drawn here
            self.reporting = None
            return {}
        self.drawing = ((Path(run_dir), log_y), futures)
        return futures

    def finished(self, run_dir: Path, log_y: bool) -> bool:
        """Waits for the report and the figures of ``run_dir`` handed out by :meth:`submit`; whether the workers
        wrote all of them (``False``: not handed out, or a task failed, which the caller then does itself)."""
        if self.reporting is None or self.drawing is None or self.drawing[0] != (Path(run_dir), log_y):
            return False
        written = True
        for future in (self.reporting, *self.drawing[1].values()):
            try:
                future.result()
            except Exception:  # a worker that died or failed: the caller writes it, where its error shows
                written = False
        return written

    def close(self) -> None:
        if self.pool is not None:
            self.pool.shutdown(wait=True, cancel_futures=True)
            self.pool, self.drawing, self.reporting = None, None, None

    def __enter__(self) -> FigureWorkers:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def run_pooled(function: Callable[[Task], Outcome], tasks: Sequence[Task], workers: int,
               context: Callable[[], BaseContext],
               on_done: Callable[[Task, Outcome], None], on_crash: Callable[[Task], bool],
               initializer: Callable[..., None] | None = None, initargs: tuple = (),
               on_started: Callable[[], None] | None = None) -> None:
    """``function(task)`` for every task on ``workers`` processes of the context ``context()`` (asked for each pool
    made, e.g. :func:`cell_context`; each process set up by ``initializer(*initargs)``); ``on_done(task, outcome)``
    hears each outcome in this process as soon as it is back.

    A worker that dies (a segfault, ``os._exit``, the out-of-memory killer) breaks the pool, and every task in
    flight is suspect: each is then run alone in a one-worker pool, and one that breaks that pool too goes to
    ``on_crash(task)``, which returns ``True`` to have it run alone again (it has changed what the task will do,
    e.g. recorded the part that killed the worker as failed) or ``False`` to give it up. The tasks not started go
    on in a new pool. An exception (an interrupt) ends the worker processes at once and propagates; ``on_done`` has
    heard every task that finished before it. ``on_started()`` is called once, when the first tasks are handed to
    the first pool (whose ``fork`` workers are forked by then: a thread it starts does not keep them from it)."""
    pending = list(tasks)
    while pending:
        suspects, pending = _until_broken(function, pending, workers, context, on_done, initializer, initargs,
                                          on_started)
        on_started = None
        for task in suspects:  # each alone: a task that kills its worker again is the culprit
            while _until_broken(function, [task], 1, context, on_done, initializer, initargs)[0]:
                if not on_crash(task):
                    break


def _until_broken(function: Callable[[Task], Outcome], tasks: list[Task], workers: int,
                  context: Callable[[], BaseContext],
                  on_done: Callable[[Task, Outcome], None], initializer: Callable[..., None] | None,
                  initargs: tuple, on_started: Callable[[], None] | None = None) -> tuple[list[Task], list[Task]]:
    """Runs ``tasks`` (at most two per worker in flight) on a new pool until all are done or the pool breaks,
    calling ``on_started()`` once the first are handed out; returns the tasks in flight when it broke (the
    suspects) and those not started (both ``[]`` when all finished)."""
    queue = list(reversed(tasks))  # popped from the end: the tasks' order
    others = set(multiprocessing.active_children())  # the children that are not this pool's workers
    pool = ProcessPoolExecutor(max_workers=workers, mp_context=context(), initializer=initializer, initargs=initargs)
    running: dict[Future, Task] = {}
    suspects: list[Task] = []
    broken = False  # no more tasks for this pool: a worker died
    try:
        while queue or running:
            while queue and len(running) < 2 * workers and not broken:
                task = queue.pop()
                try:
                    running[pool.submit(function, task)] = task
                except BrokenProcessPool:  # a worker died since the last outcome came back: this task never ran
                    queue.append(task)
                    broken = True
            if on_started is not None:
                on_started()
                on_started = None
            if not running:
                break
            finished, _ = wait(running, return_when=FIRST_COMPLETED)
            for future in finished:
                task = running.pop(future)
                try:
                    outcome = future.result()
                except BrokenProcessPool:
                    suspects.append(task)
                    broken = True
                    continue
                on_done(task, outcome)
    except BaseException:  # an interrupt: end the workers now (ProcessPoolExecutor has no terminate of its own)
        processes = [process for process in multiprocessing.active_children() if process not in others]
        pool.shutdown(wait=False, cancel_futures=True)
        for process in processes:
            process.terminate()
        for process in processes:
            process.join(timeout=10)
        raise
    pool.shutdown(wait=True, cancel_futures=True)
    return suspects, list(reversed(queue))
