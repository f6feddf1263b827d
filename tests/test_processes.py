"""The worker processes' start method and their pool (:mod:`bench.experiment.processes`)."""

import multiprocessing
import os
import subprocess
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import pytest

from bench.experiment.processes import PRELOAD, QUIET_LIBRARIES, run_pooled, worker_context


def imported_before_the_task() -> list[str]:
    return [name for name in PRELOAD if name in sys.modules]


def test_workers_start_with_calbench_imported_by_the_fork_server():
    """A worker forked by the fork server has :data:`PRELOAD` imported before its first task (which is what
    saves each worker its own seconds of imports); without a fork server the workers are spawned."""
    context = worker_context()
    if "forkserver" not in multiprocessing.get_all_start_methods():
        assert context.get_start_method() == "spawn"
        pytest.skip("no fork server on this platform (the workers are spawned)")
    assert context.get_start_method() == "forkserver"
    with ProcessPoolExecutor(max_workers=1, mp_context=context) as pool:
        assert pool.submit(imported_before_the_task).result() == list(PRELOAD)


def test_the_fork_server_imports_no_torch():
    """:data:`PRELOAD` (what a figure worker needs) does not import torch: the server imports it on the core the main
    process leaves idle while it starts, and torch would be 1.3 s more of it, spilling into the cells."""
    check = f"import sys; {'; '.join(f'import {name}' for name in PRELOAD)}; print('torch' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", check], capture_output=True, text=True).stdout.strip() == "False"


def test_the_cells_start_without_the_reports_imports():
    """What ``calbench table`` imports before its first cell (the harness, the run folder, the workers) leaves out
    the report's modules: scipy.stats alone is 0.5 s of the main process's start, which every cell waits for."""
    left_out = ("scipy.stats", "scipy.spatial", "bench.reporting.tables", "bench.reporting.report", "matplotlib")
    check = (f"import sys, bench.cli.main, bench.experiment.harness, bench.storage.run_folder, "
             f"bench.experiment.processes; "
             f"print([m for m in {left_out} if m in sys.modules])")
    assert subprocess.run([sys.executable, "-c", check], capture_output=True, text=True).stdout.strip() == "[]"


def square_unless_it_dies(task: tuple[Path, int]) -> int:
    """Ends its worker process on tasks 2 and 4 until ``folder`` holds a note that task was recorded as failed."""
    folder, number = task
    if number in (2, 4) and not (folder / f"failed-{number}").exists():
        os._exit(3)
    return number * number


def test_a_task_that_kills_its_worker_goes_to_on_crash_and_the_others_complete(tmp_path):
    """Task 2 is run again after ``on_crash`` recorded it (returning True), task 4 is given up (False); every
    other task's outcome comes back, also those in flight when a worker died."""
    done: dict[int, int] = {}
    crashes: list[int] = []

    def on_crash(task: tuple[Path, int]) -> bool:
        crashes.append(task[1])
        if task[1] == 2:
            (tmp_path / "failed-2").touch()
            return True
        return False

    started: list[int] = []
    run_pooled(square_unless_it_dies, [(tmp_path, n) for n in range(8)], 2, worker_context,
               lambda task, outcome: done.__setitem__(task[1], outcome), on_crash,
               on_started=lambda: started.append(len(done)))
    assert started == [0]  # once, before any outcome, though the pool broke and others were made
    assert done == {n: n * n for n in range(8) if n != 4}
    assert sorted(crashes) == [2, 4]


SINGLE_THREADED_CHECK = """
import threading
from bench.experiment.processes import keep_single_threaded
keep_single_threaded()
# what the CLI has imported when the cells start
import bench.experiment.harness, bench.reporting.report, pandas, pyarrow.parquet
from bench.experiment.processes import cell_context, single_threaded
print(single_threaded(), cell_context().get_start_method())
event = threading.Event()
threading.Thread(target=event.wait).start()
print(single_threaded(), cell_context().get_start_method())
event.set()
"""


@pytest.mark.slow
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="cell workers are forked only on Linux")
def test_cell_workers_are_forked_only_from_a_single_threaded_process():
    """With :data:`QUIET_LIBRARIES` set, importing calbench, torch, pandas and pyarrow starts no thread, so the CLI
    forks its cell workers; one more thread, and they come from the fork server. Without the setting, numpy's
    OpenBLAS and pyarrow's jemalloc start threads at import (the pytest process here has them)."""
    env = {k: v for k, v in os.environ.items() if k not in QUIET_LIBRARIES}
    lines = subprocess.run([sys.executable, "-c", SINGLE_THREADED_CHECK], env=env, capture_output=True, text=True,
                           check=True).stdout.split("\n")
    assert lines[:2] == ["True fork", "False forkserver"]
    unquiet = subprocess.run([sys.executable, "-c", SINGLE_THREADED_CHECK.replace("keep_single_threaded()\n", "")],
                             env=env, capture_output=True, text=True, check=True).stdout.split("\n")
    assert unquiet[0] == "False forkserver"


ENDING_THREAD_CHECK = """
import _thread, time
from bench.experiment.processes import SETTLE_SECONDS, single_threaded
_thread.start_new_thread(time.sleep, (SETTLE_SECONDS / 3,))  # a thread Python does not count, ending soon
time.sleep(0.005)
print(single_threaded())
_thread.start_new_thread(time.sleep, (30 * SETTLE_SECONDS,))  # one that stays
time.sleep(0.005)
started = time.monotonic()
print(single_threaded(), time.monotonic() - started >= SETTLE_SECONDS)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the kernel's thread count is read on Linux")
def test_a_thread_that_is_ending_is_waited_for_and_one_that_stays_is_not():
    """single_threaded waits up to SETTLE_SECONDS for a thread that the kernel still counts while Python runs none
    (a pool's manager thread just after its shutdown), and says no for one that stays."""
    lines = subprocess.run([sys.executable, "-c", ENDING_THREAD_CHECK], env={**os.environ, **QUIET_LIBRARIES},
                           capture_output=True, text=True, check=True).stdout.split("\n")
    assert lines[:2] == ["True", "False True"]


def test_a_pool_that_breaks_between_two_outcomes_loses_and_repeats_no_task(monkeypatch):
    """A worker may die after one outcome came back and before the next task is handed out: the pool's
    ``submit`` then raises. That task never ran; it goes on in a new pool with the others not started, and each
    task's outcome is heard once."""
    import bench.experiment.processes as processes

    submitted: list[int] = []

    class BreaksOnItsThirdSubmit(ProcessPoolExecutor):
        made = 0

        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            type(self).made += 1
            self.first = type(self).made == 1

        def submit(self, function, task):
            if self.first and len(submitted) == 2:
                submitted.append(-1)  # once
                raise processes.BrokenProcessPool("a worker died")
            submitted.append(task)
            return super().submit(function, task)

    monkeypatch.setattr(processes, "ProcessPoolExecutor", BreaksOnItsThirdSubmit)
    done: list[int] = []
    run_pooled(abs, list(range(6)), 1, worker_context, lambda task, outcome: done.append(outcome),
               lambda task: pytest.fail("no task killed its worker"))
    assert sorted(done) == list(range(6)) and BreaksOnItsThirdSubmit.made == 2


def test_the_allocator_is_told_to_keep_what_it_frees_under_glibc_and_left_alone_elsewhere(monkeypatch):
    import bench.experiment.processes as processes

    calls = []

    class FakeLibc:
        def mallopt(self, parameter, value):
            calls.append((parameter, value))
            return 1

    monkeypatch.setattr(processes.ctypes, "CDLL", lambda name: FakeLibc())
    monkeypatch.setattr(processes.platform, "libc_ver", lambda: ("glibc", "2.36"))
    processes.tune_allocator()
    assert calls == [(-1, 256 << 20), (-3, 32 << 20)]  # M_TRIM_THRESHOLD, M_MMAP_THRESHOLD of malloc.h
    calls.clear()
    monkeypatch.setattr(processes.platform, "libc_ver", lambda: ("", ""))
    processes.tune_allocator()
    assert calls == []


def test_glibc_accepts_the_allocator_settings():
    """mallopt returns 1 on success and 0 for a value it refuses."""
    import ctypes
    import platform

    from bench.experiment.processes import ALLOCATOR_SETTINGS

    if platform.libc_ver()[0] != "glibc":
        pytest.skip("glibc's mallopt only")
    libc = ctypes.CDLL(None)
    assert [libc.mallopt(parameter, value) for parameter, value in ALLOCATOR_SETTINGS.values()] == [1, 1]
