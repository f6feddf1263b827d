"""The worker processes' start method (:mod:`bench.processes`)."""

import multiprocessing
import sys
from concurrent.futures import ProcessPoolExecutor

import pytest

from bench.processes import PRELOAD, worker_context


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
