"""Waiting for SIGTERM/SIGINT in a process whose other threads belong to zenoh."""

from __future__ import annotations

import signal
import threading
from collections.abc import Callable

POLL = 0.2
"""Seconds between the main thread's looks at its signals."""


def on_stop_signals(handler: Callable[[], None]) -> None:
    """Call ``handler`` (on the main thread) at SIGTERM or SIGINT."""
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: handler())


def wait(done: threading.Event) -> None:
    """Block until ``done`` is set, looking at signals every ``POLL`` seconds.

    The kernel hands a process's signal to any thread that does not block it,
    often one of zenoh's. Python then only flags it for the main thread, which an
    untimed ``done.wait()`` never wakes: the process would hang until SIGKILL
    (``docker stop``'s 10 s). A timed wait returns to the interpreter, which runs
    the flagged handler."""
    while not done.wait(POLL):
        pass
