"""Waiting for SIGTERM/SIGINT in a process whose other threads belong to zenoh."""

from __future__ import annotations

import logging
import queue
import signal
import threading
from collections.abc import Callable

log = logging.getLogger("tubecast.stopping")

POLL = 0.2
"""Seconds between the main thread's looks at its signals."""


def on_stop_signals(handler: Callable[[], None]) -> None:
    """Call ``handler`` at SIGTERM or SIGINT, on a thread of its own.

    Python runs a signal handler on the main thread between two bytecodes,
    possibly inside ``Event.wait`` while it holds the event's lock: a handler
    that set that event would wait for its own thread for ever. So the handler
    only enqueues (``SimpleQueue.put`` is reentrant) and a relay thread calls
    ``handler``, taking whatever locks it needs like any other thread."""
    signals: queue.SimpleQueue[int] = queue.SimpleQueue()

    def relay() -> None:
        while True:
            signals.get()
            try:
                handler()
            except Exception:  # keep relaying: a second signal must still stop
                log.exception("stop handler failed")

    threading.Thread(target=relay, name="tubecast-signals", daemon=True).start()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda signum, _frame: signals.put(signum))


def wait(done: threading.Event) -> None:
    """Block until ``done`` is set, looking at signals every ``POLL`` seconds.

    The kernel hands a process's signal to any thread that does not block it,
    often one of zenoh's. Python then only flags it for the main thread, which an
    untimed ``done.wait()`` never wakes: the process would hang until SIGKILL
    (``docker stop``'s 10 s). A timed wait returns to the interpreter, which runs
    the flagged handler."""
    while not done.wait(POLL):
        pass
