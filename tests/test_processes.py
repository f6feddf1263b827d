"""The worker processes' start method and their pool (:mod:`bench.processes`)."""

import multiprocessing
import os
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import pytest

from bench.processes import PRELOAD, run_pooled, worker_context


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

    run_pooled(square_unless_it_dies, [(tmp_path, n) for n in range(8)], 2, worker_context(),
               lambda task, outcome: done.__setitem__(task[1], outcome), on_crash)
    assert done == {n: n * n for n in range(8) if n != 4}
    assert sorted(crashes) == [2, 4]
