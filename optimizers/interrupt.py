"""The user's stop: SIGINT and SIGTERM during a run become :class:`RunInterrupted`, which the runners
(:mod:`optimizers.run`) let through where they record every other exception of a method as its failure."""

from __future__ import annotations

import signal
import threading
from collections.abc import Iterator
from contextlib import contextmanager


class RunInterrupted(KeyboardInterrupt):
    """The user stopped the run (SIGINT or SIGTERM, through :func:`stop_on_signals`); never recorded
    as a method's failure, unlike a ``KeyboardInterrupt`` that a plug-in raises itself."""


@contextmanager
def stop_on_signals() -> Iterator[None]:
    """SIGINT and SIGTERM raise :class:`RunInterrupted` in the main thread for the body (a run that
    the user stops), instead of a ``KeyboardInterrupt`` that a plug-in's own could be taken for.

    A signal the process was started ignoring stays ignored, as Python itself leaves an ignored SIGINT: a shell
    starts a background job (``calbench table ... &`` in a script) with SIGINT ignored, so that a Ctrl-C meant for
    the foreground does not stop it. Such a job ignores SIGINT for the whole run (taken over here, it would ignore
    it while starting and stop on it later), and SIGTERM stops it."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def interrupt(signum, frame):
        raise RunInterrupted(signal.Signals(signum).name)

    previous = {sig: signal.signal(sig, interrupt) for sig in (signal.SIGINT, signal.SIGTERM)
                if signal.getsignal(sig) is not signal.SIG_IGN}
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
