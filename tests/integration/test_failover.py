"""A hung replica (SIGSTOP) costs a bounded stall, not a failed check."""

from __future__ import annotations

import json
import signal
import time
from pathlib import Path

from tests.conftest import stop, wait_for, wait_line
from tests.integration.test_service import candidates, feed
from tubecast.client import Client
from tubecast.schemas import CheckRequest

FAST = Path(__file__).resolve().parents[2] / "docker" / "config" / "fast-failover.json5"


def test_sigstop_stall_is_bounded_by_hedging_and_the_lease(spawn) -> None:
    a = spawn("--config", str(FAST))
    b = spawn("--config", str(FAST), "--connect", a.endpoint)
    req = CheckRequest(trajectories=candidates(), safety_distance=2.0)
    with Client(connect=[a.endpoint, b.endpoint], config=FAST, timeout=3.0, hedge_after=0.5) as c:
        wait_for(lambda: len(c.replicas) == 2, what="both replicas")
        feed(c)
        wait_for(
            lambda: len(c.status()) == 2 and all(s.obstacles == 2 for s in c.status()),
            what="both replicas to hold the data",
        )
        a.process.send_signal(signal.SIGSTOP)
        try:
            worst, failures = 0.0, 0
            end = time.monotonic() + 4.0  # across the lease expiry
            while time.monotonic() < end:
                start = time.monotonic()
                try:
                    assert not c.check(req).results[0].safe
                except Exception:
                    failures += 1
                worst = max(worst, time.monotonic() - start)
            wait_for(
                lambda: c.replicas == [b.zid],
                timeout=5.0,
                what="the hung replica's token to expire",
            )
        finally:
            a.process.send_signal(signal.SIGCONT)
    print(f"\n[sigstop] worst call {worst:.2f} s, failed checks {failures}")
    assert failures == 0
    assert worst <= 2.0


def test_status_names_a_replica_that_holds_its_token_but_stays_silent(spawn) -> None:
    """A hung replica (SIGSTOP: its token lives until the lease ends) was left out of
    ``tubecast status`` without a word, and the command succeeded."""
    import subprocess

    from tests.integration.conftest import tubecast_exe

    # behind a router, as deployed: a peer-to-peer client would not reach the hung one at all
    a = spawn("--mode", "router")
    b = spawn("--connect", a.endpoint, "--mode", "client")
    cmd = [*tubecast_exe(), "status", "--wait", "--connect", a.endpoint, "--mode", "client"]
    cmd += ["--timeout", "2"]
    wait_for(
        lambda: len(json.loads(subprocess.run(cmd, capture_output=True, text=True,
                                              timeout=60).stdout or "[]")) == 2,
        what="both replicas to answer",
    )  # fmt: skip
    b.process.send_signal(signal.SIGSTOP)
    try:
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    finally:
        b.process.send_signal(signal.SIGCONT)
    assert done.returncode == 1, done.stderr
    assert [s["replica"] for s in json.loads(done.stdout)] == [a.zid]
    assert f"replica {b.zid} is alive (its token) but did not answer" in done.stderr


def test_status_names_the_only_replica_when_it_stays_silent(spawn, tmp_path) -> None:
    """Behind a router, the one replica hung: ``tubecast status`` said "no service
    answered" without naming the replica whose token it saw."""
    import subprocess

    from tests.conftest import free_port
    from tests.integration.conftest import tubecast_exe

    ep = f"tcp/127.0.0.1:{free_port()}"
    router = subprocess.Popen(
        [*tubecast_exe(), "router", "--listen", ep], stdout=subprocess.PIPE, text=True
    )
    try:
        wait_line(router, "ready")
        b = spawn("--connect", ep, "--mode", "client")
        cmd = [*tubecast_exe(), "status", "--wait", "--connect", ep, "--mode", "client"]
        cmd += ["--timeout", "2"]
        wait_for(
            lambda: subprocess.run(cmd, capture_output=True, timeout=60).returncode == 0,
            what="the replica to answer",
        )
        b.process.send_signal(signal.SIGSTOP)
        try:
            done = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
        finally:
            b.process.send_signal(signal.SIGCONT)
        assert done.returncode == 1 and json.loads(done.stdout) == []
        assert "no service answered" in done.stderr
        assert f"replica {b.zid} is alive (its token) but did not answer" in done.stderr
    finally:
        stop(router)
        if router.stdout is not None:
            router.stdout.close()
