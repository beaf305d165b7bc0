"""A real ``tubecast serve`` subprocess on a free loopback port, as users run it."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

from tests.conftest import free_port, stop, wait_line


def tubecast_exe() -> list[str]:
    exe = shutil.which("tubecast", path=str(Path(sys.executable).parent))
    return [exe] if exe else [sys.executable, "-m", "tubecast.service.cli"]


@dataclass
class Service:
    """A running replica: its endpoint, process, replica id and log file."""

    endpoint: str
    process: subprocess.Popen[str]
    zid: str
    log: Path

    def stop(self, sig: int = signal.SIGTERM, timeout: float = 10.0) -> int:
        return stop(self.process, sig, timeout)


def start_service(
    tmp: Path, *args: str, listen: str | None = None, timeout: float = 60.0
) -> Service:
    """``tubecast serve --listen ENDPOINT ARGS``, returned once it prints that it is ready.

    A service that hangs before its ready line fails the test after ``timeout``
    (``wait_line``). Without ``listen``, a free port is picked; another worker may take it
    before the service binds it, and then the service starts again on another."""
    for _ in range(3):
        endpoint = listen or f"tcp/127.0.0.1:{free_port()}"
        log = tmp / f"serve-{endpoint.rsplit(':', 1)[-1]}.log"
        proc = subprocess.Popen(
            [*tubecast_exe(), "serve", "--listen", endpoint, *args],
            stdout=subprocess.PIPE,
            stderr=log.open("w"),
            text=True,
            env={**os.environ, "PYTHONUNBUFFERED": "1"},
        )
        try:
            m = wait_line(proc, r"ready replica=(\w+)", timeout)
        except AssertionError as e:
            stop(proc, signal.SIGKILL)
            text = log.read_text()
            if listen is None and "Address already in use" in text:
                continue
            raise AssertionError(f"tubecast serve: {e}:\n{text}") from None
        return Service(endpoint, proc, m.group(1), log)
    raise AssertionError(f"tubecast serve: three free ports were taken first:\n{text}")


@pytest.fixture
def spawn(tmp_path: Path) -> Iterator[Callable[..., Service]]:
    """Start services with ``spawn(*extra_args, listen=None)``; all are stopped afterwards."""
    started: list[Service] = []

    def make(*args: str, listen: str | None = None) -> Service:
        svc = start_service(tmp_path, *args, listen=listen)
        started.append(svc)
        return svc

    yield make
    for svc in started:
        if svc.process.poll() is None:
            svc.process.kill()
            svc.process.wait(10)


@pytest.fixture
def service(spawn: Callable[..., Service]) -> Service:
    return spawn()
