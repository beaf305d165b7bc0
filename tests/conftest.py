"""Shared fixtures: real zenoh sessions on loopback, multicast scouting off."""

from __future__ import annotations

import socket
import sys
import time
from collections.abc import Callable, Iterator

import pytest
import zenoh

from tubecast.client import zenoh_config


def pytest_sessionstart(session: pytest.Session) -> None:
    """Compile (or load) the numba kernels once, so no test's timeout pays for it."""
    from tubecast.service.predictor import warm_up

    warm_up()


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def with_default_sigint(argv: list[str]) -> list[str]:
    """``argv`` run with SIGINT at its default action. A shell starts a background job with
    SIGINT ignored, its children inherit that (rightly keeping it), and a test's Ctrl-C then
    does nothing. An exec keeps a disposition set to the default, so a tiny launcher sets it
    and execs (``preexec_fn`` is unsafe once zenoh's threads run in this process)."""
    launcher = (
        "import os, signal, sys; signal.signal(signal.SIGINT, signal.SIG_DFL); "
        "os.execv(sys.argv[1], sys.argv[1:])"
    )
    return [sys.executable, "-c", launcher, *argv]


def signal_a_zenoh_thread(pid: int, sig: int) -> str:
    """Send ``sig`` to one of process ``pid``'s zenoh threads, not its main thread (Linux
    ``tgkill``), as the kernel may pick any thread for a signal sent to the process.
    Returns the thread's name."""
    import ctypes
    import os

    libc = ctypes.CDLL(None, use_errno=True)
    if not sys.platform.startswith("linux") or not hasattr(libc, "tgkill"):
        pytest.skip("needs Linux's tgkill (glibc ≥ 2.30)")
    names = {}
    for tid in os.listdir(f"/proc/{pid}/task"):
        try:
            with open(f"/proc/{pid}/task/{tid}/comm") as f:
                names[int(tid)] = f.read().strip()
        except OSError:  # the thread ended meanwhile
            pass
    zenoh_threads = [
        t for t, name in names.items() if t != pid and name.startswith(("net", "rx", "tx", "acc"))
    ]
    assert zenoh_threads, f"no zenoh thread among {names}"
    tid = zenoh_threads[0]
    if libc.tgkill(pid, tid, sig) != 0:
        raise OSError(ctypes.get_errno(), f"tgkill {pid} {tid}")
    return names[tid]


@pytest.fixture
def endpoint() -> str:
    """A fresh ``tcp/127.0.0.1:PORT`` endpoint."""
    return f"tcp/127.0.0.1:{free_port()}"


@pytest.fixture
def open_session() -> Iterator[Callable[..., zenoh.Session]]:
    """Factory of zenoh peer sessions that are closed after the test.

    ``open_session(listen=[ep])`` or ``open_session(connect=[ep])``.
    """
    sessions: list[zenoh.Session] = []

    def opener(**kwargs: object) -> zenoh.Session:
        session = zenoh.open(zenoh_config(mode="peer", **kwargs))  # type: ignore[arg-type]
        sessions.append(session)
        return session

    yield opener
    for s in reversed(sessions):
        s.close()


@pytest.fixture
def session_pair(
    endpoint: str, open_session: Callable[..., zenoh.Session]
) -> tuple[zenoh.Session, zenoh.Session]:
    """Two connected peers: the first listens on ``endpoint``, the second connects to it."""
    a = open_session(listen=[endpoint])
    b = open_session(connect=[endpoint])
    wait_for(lambda: any(True for _ in b.info.peers_zid()), what="peers to connect")
    return a, b


def wait_for(
    predicate: Callable[[], bool], *, timeout: float = 10.0, what: str = "condition"
) -> None:
    """Poll ``predicate`` until it holds, failing the test after ``timeout`` seconds."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return
        time.sleep(0.02)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")
