"""The limits around one call of a method (:func:`optimizers.run.run_one`): a time limit the method cannot switch
off, an address-space guard, and the end of every process the method left behind.

- **Time** (:func:`time_limit`). ``SIGALRM`` first: its handler raises :class:`CellTimeout` in the thread that
  runs the method (the main thread), also out of a blocking ``sleep``. A method can switch that off
  (``signal.signal(SIGALRM, SIG_IGN)``, ``setitimer(ITIMER_REAL, 0)``), so a watchdog thread stands behind it:
  :data:`WATCHDOG_GRACE` seconds after the limit it raises :class:`CellTimeout` in the method's thread through
  CPython's ``PyThreadState_SetAsyncExc`` (the interpreter's own API for raising in another thread, reached through
  ``ctypes.pythonapi``: no C library is loaded), again every :data:`WATCHDOG_REPEAT` seconds until the method has
  let go. A thread other than the main one gets the watchdog alone. Neither interrupts one C call that never
  returns (a torch kernel); the exception arrives when it does.
- **Memory** (:func:`memory_limit`): the address-space limit ``RLIMIT_AS`` raised by that many bytes above what the
  process holds, for the call only: an allocation beyond it fails at once instead of the kernel's OOM killer ending
  the whole run.
- **Processes** (:func:`ending_children`): a process the method started and left running (a server, a child that
  holds calbench's stdout, so that a caller reading the pipe would wait for it) is ended with the call. On Linux
  the process running methods is made a child subreaper (``prctl(PR_SET_CHILD_SUBREAPER)``), so a grandchild whose
  parent exits becomes its child instead of init's, and every new child and its descendants are sent ``SIGKILL``
  and reaped when the call ends. Elsewhere, nothing is ended.
"""

from __future__ import annotations

import ctypes
import os
import resource
import signal
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path


class CellTimeout(BaseException):
    """Raised into a cell that ran past its limit (a BaseException, so ``except Exception`` in a
    plug-in does not swallow it)."""


WATCHDOG_GRACE = 1.0
"""Seconds after the time limit at which the watchdog raises in a method that switched ``SIGALRM`` off (the alarm,
when it works, has ended the call by then)."""
WATCHDOG_REPEAT = 0.05
"""Seconds between the watchdog's raises, for a method that catches :class:`CellTimeout` and goes on."""


@contextmanager
def time_limit(seconds: float | None) -> Iterator[None]:
    """Raises :class:`CellTimeout` into the body after ``seconds`` (module docstring); ``None``: no limit."""
    if seconds is None:
        yield
        return
    alarm = threading.current_thread() is threading.main_thread()
    if alarm:
        previous = signal.signal(signal.SIGALRM, _expire)
        signal.setitimer(signal.ITIMER_REAL, seconds)
    watchdog = _Watchdog(threading.get_ident(), seconds + (WATCHDOG_GRACE if alarm else 0.0))
    try:
        yield
    finally:
        watchdog.stand_down()
        if alarm:
            signal.setitimer(signal.ITIMER_REAL, 0)
            signal.signal(signal.SIGALRM, previous)


def _expire(signum, frame):
    raise CellTimeout


class _Watchdog:
    """A thread that raises :class:`CellTimeout` in the thread ``target`` from ``delay`` seconds on, until
    :meth:`stand_down`."""

    def __init__(self, target: int, delay: float) -> None:
        self.target = target
        self.done = threading.Event()
        self.lock = threading.Lock()  # held while raising: after stand_down no raise can be on its way
        self.thread = threading.Thread(target=self._watch, args=(delay,), name="calbench-watchdog", daemon=True)
        self.thread.start()

    def _watch(self, delay: float) -> None:
        if self.done.wait(delay):
            return
        while True:
            with self.lock:
                if self.done.is_set():
                    return
                _raise_in(self.target, CellTimeout)
            if self.done.wait(WATCHDOG_REPEAT):
                return

    def stand_down(self) -> None:
        """Ends the watchdog; a raise it made that has not arrived yet is withdrawn. A raise that arrives while
        this runs (the body ended just as the watchdog struck) is caught and the standing down done again, so
        that the caller sees a finished body or a :class:`CellTimeout` from it, never one from its own cleanup."""
        while True:
            try:
                with self.lock:
                    self.done.set()
                    _raise_in(self.target, None)
                break
            except CellTimeout:
                continue
        self.thread.join()


def _raise_in(thread: int, exception: type[BaseException] | None) -> None:
    """Raises ``exception`` in the thread ``thread`` at its next bytecode (``None``: withdraws one not raised yet)."""
    ctypes.pythonapi.PyThreadState_SetAsyncExc(ctypes.c_ulong(thread),
                                               None if exception is None else ctypes.py_object(exception))


def _address_space() -> int:
    """Bytes of virtual address space this process holds now (Linux ``/proc/self/statm``)."""
    with open("/proc/self/statm") as statm:
        return int(statm.read().split()[0]) * os.sysconf("SC_PAGE_SIZE")


@contextmanager
def memory_limit(extra_bytes: int | None) -> Iterator[None]:
    """Caps the address space at what the process holds plus ``extra_bytes`` for the body."""
    if extra_bytes is None:
        yield
        return
    try:
        soft, hard = resource.getrlimit(resource.RLIMIT_AS)
        cap = _address_space() + extra_bytes
        if hard != resource.RLIM_INFINITY:
            cap = min(cap, hard)
        resource.setrlimit(resource.RLIMIT_AS, (cap, hard))
    except (OSError, ValueError):  # no /proc or no RLIMIT_AS here: run without the guard
        yield
        return
    try:
        yield
    finally:
        resource.setrlimit(resource.RLIMIT_AS, (soft, hard))


PR_SET_CHILD_SUBREAPER = 36
"""``prctl`` option (linux/prctl.h): orphaned descendants are reparented to this process."""
_subreaper: list[int] = []  # the process id that made itself a subreaper (a forked child must do it again)


@contextmanager
def ending_children() -> Iterator[None]:
    """Ends, when the body ends, every process started during it that is still running (module docstring)."""
    if not _make_subreaper():
        yield
        return
    before = _children()
    try:
        yield
    finally:
        _end_processes(_children() - before)


def _make_subreaper() -> bool:
    """Makes this process a child subreaper once (Linux); whether it is one."""
    if _subreaper and _subreaper[0] == os.getpid():
        return True
    if not Path("/proc/self/task").is_dir():
        return False
    if ctypes.CDLL(None, use_errno=True).prctl(PR_SET_CHILD_SUBREAPER, 1, 0, 0, 0) != 0:
        return False
    _subreaper[:] = [os.getpid()]
    return True


def _children(pid: int | str = "self") -> set[int]:
    """The process ids of the children of process ``pid`` (every thread's, ``/proc/PID/task/*/children``)."""
    found: set[int] = set()
    try:
        tasks = list(Path(f"/proc/{pid}/task").iterdir())
    except OSError:
        return found
    for task in tasks:
        try:
            found.update(int(child) for child in (task / "children").read_text().split())
        except OSError:
            continue
    return found


def _end_processes(started: set[int]) -> None:
    """``SIGKILL`` to the processes ``started`` and their descendants, then reaps those that are this process's
    children (the subreaper's, the orphans among them included). Descendants are collected before any is ended,
    and the children are listed again afterwards, for those reparented to this process meanwhile."""
    reaped: set[int] = set()
    while started:
        doomed, frontier = set(), set(started)
        while frontier:
            doomed |= frontier
            frontier = {child for pid in frontier for child in _children(pid)} - doomed
        for pid in doomed:
            try:
                os.kill(pid, signal.SIGKILL)
            except OSError:
                pass
        for pid in started:
            try:
                os.waitpid(pid, 0)
            except ChildProcessError:
                pass
        reaped |= started
        started = _children() & (doomed - reaped)  # descendants that became ours as their parents died
