"""A real ``tubecast serve`` subprocess on a free loopback port, as users run it."""

from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

from tests.conftest import free_port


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
        if self.process.poll() is None:
            self.process.send_signal(sig)
        return self.process.wait(timeout)


def start_service(
    tmp: Path, *args: str, listen: str | None = None, timeout: float = 20.0
) -> Service:
    endpoint = listen or f"tcp/127.0.0.1:{free_port()}"
    log = tmp / f"serve-{endpoint.rsplit(':', 1)[-1]}.log"
    proc = subprocess.Popen(
        [*tubecast_exe(), "serve", "--listen", endpoint, *args],
        stdout=subprocess.PIPE,
        stderr=log.open("w"),
        text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    deadline = time.monotonic() + timeout
    assert proc.stdout is not None
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            if proc.poll() is not None:
                raise AssertionError(f"tubecast serve exited {proc.returncode}:\n{log.read_text()}")
            continue
        m = re.search(r"ready replica=(\w+)", line)
        if m:
            return Service(endpoint, proc, m.group(1), log)
    proc.kill()
    raise AssertionError(f"tubecast serve not ready after {timeout} s:\n{log.read_text()}")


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
