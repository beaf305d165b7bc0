"""Shared fixtures: real zenoh sessions on loopback, multicast scouting off."""

from __future__ import annotations

import queue
import re
import signal
import socket
import subprocess
import sys
import threading
import time
import weakref
from collections.abc import Callable, Iterator

import pytest
import zenoh

from tubecast.client import zenoh_config


def pytest_sessionstart(session: pytest.Session) -> None:
    """Compile (or load) the numba kernels once, so no test's timeout pays for it."""
    from tubecast.service.predictor import warm_up

    warm_up()


def pytest_terminal_summary(terminalreporter, config: pytest.Config) -> None:
    """The random order's seed, also under ``-q`` (pytest-randomly's header is not)."""
    seed = getattr(config.option, "randomly_seed", None)
    if isinstance(seed, int):
        terminalreporter.write_line(f"random order: --randomly-seed={seed} repeats it")


@pytest.fixture(autouse=True)
def _no_tubecast_settings_from_outside(monkeypatch: pytest.MonkeyPatch) -> None:
    """The user's own ``TUBECAST_*`` settings (a namespace, an endpoint) must not reach the
    services the tests start; a test that wants one sets it."""
    import os

    for name in [k for k in os.environ if k.startswith("TUBECAST_")]:
        monkeypatch.delenv(name)


_LINES: weakref.WeakKeyDictionary[subprocess.Popen[str], queue.Queue[str | None]] = (
    weakref.WeakKeyDictionary()
)


def wait_line(proc: subprocess.Popen[str], pattern: str, timeout: float = 60.0) -> re.Match[str]:
    """The next line of ``proc``'s stdout (a text pipe) that matches ``pattern``.

    The pipe is read on a thread of its own, from the first call on: a process that hangs
    fails the test after ``timeout`` instead of blocking it, and one that writes more
    later never fills the pipe. ``AssertionError`` if it exits or times out first."""
    lines = _LINES.get(proc)
    if lines is None:
        lines = _LINES[proc] = queue.Queue()
        assert proc.stdout is not None, "start it with stdout=subprocess.PIPE, text=True"

        def drain(out, into: queue.Queue[str | None]) -> None:
            for line in out:
                into.put(line)
            into.put(None)

        threading.Thread(target=drain, args=(proc.stdout, lines), daemon=True).start()
    deadline = time.monotonic() + timeout
    while (left := deadline - time.monotonic()) > 0:
        try:
            line = lines.get(timeout=left)
        except queue.Empty:
            break
        if line is None:
            lines.put(None)  # for the next caller
            raise AssertionError(f"{proc.args!r} ended without a line matching {pattern!r}")
        m = re.search(pattern, line)
        if m:
            return m
    raise AssertionError(f"{proc.args!r}: no line matching {pattern!r} within {timeout} s")


def stop(proc: subprocess.Popen[str], sig: int = signal.SIGTERM, timeout: float = 10.0) -> int:
    """Signal ``proc`` and wait; killed if it outlives ``timeout`` (no process outlives its
    test). Returns its exit status."""
    if proc.poll() is None:
        proc.send_signal(sig)
    try:
        return proc.wait(timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(10)
        raise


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
