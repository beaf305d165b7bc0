"""Replicas and clients over their lifetime: restarts, resyncs, exits, bounded resources."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest

from tests.conftest import free_port, wait_for
from tests.integration.test_service import candidates, feed
from tubecast.client import Client
from tubecast.client import client as client_module
from tubecast.schemas import CheckRequest, Observation, TransportError


def test_a_replica_restarted_alone_syncs_once_a_peer_comes_back(spawn) -> None:
    """A restarted with nobody to sync from (B connects to A, not A to B) came back empty,
    said it was synced, and answered "safe" about obstacles it had never heard of."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    a = spawn(listen=ep)
    b = spawn("--connect", ep)
    with Client(connect=[b.endpoint], timeout=3.0) as c:
        wait_for(lambda: len(c.replicas) == 2, what="both replicas")
        feed(c)
        wait_for(lambda: [st.obstacles for st in c.status()] == [2, 2], what="both to hold it")
        a.process.kill()
        a.process.wait(10)
        wait_for(lambda: c.replicas == [b.zid], what="A's token to go")
        a2 = spawn(listen=ep)  # same port: B's session reconnects to it
        wait_for(lambda: len(c.replicas) == 2, timeout=30.0, what="B to reconnect to A")

        def restarted():
            return next(st for st in c.status() if st.replica == a2.zid)

        wait_for(lambda: restarted().obstacles == 2, timeout=20.0, what="A to resync from B")
        st = restarted()
        assert st.synced and st.counters["sync.rounds"] >= 1 and st.counters["sync.peers"] >= 1
        req = CheckRequest(trajectories=candidates(), safety_distance=2.0)
        for _ in range(6):  # round-robin: A answers some of these
            assert not c.check(req).results[0].safe


EXIT = textwrap.dedent(
    """
    import sys
    from tubecast.client import Client
    from tubecast.schemas import Observation
    c = Client(connect=[sys.argv[1]])
    c.observe(Observation(obstacle="car", t=0.0, position=(0, 0), velocity=(1, 0)))
    raise RuntimeError("an agent's bug")
    """
)


def test_a_process_that_never_closes_its_client_still_exits() -> None:
    """An uncaught exception left zenoh's teardown waiting on the client's callbacks: the
    agent never exited, so no supervisor restarted it."""
    ep = f"tcp/127.0.0.1:{free_port()}"  # nobody there: the client keeps trying
    done = subprocess.run(
        [sys.executable, "-c", EXIT, ep], capture_output=True, text=True, timeout=30
    )
    assert done.returncode == 1 and "an agent's bug" in done.stderr


def test_a_client_keeps_a_bounded_set_of_publishers(monkeypatch) -> None:
    """One advanced publisher per obstacle id, forever, grew CPU and memory on the client
    and on every replica (their heartbeats and caches) for a tracker of ever new ids."""
    monkeypatch.setattr(client_module, "MAX_PUBLISHERS", 4)
    ep = f"tcp/127.0.0.1:{free_port()}"
    with Client(listen=[ep]) as c:
        for i in range(10):
            c.observe(Observation(obstacle=f"o{i}", t=0.0, position=(0, 0), velocity=(1, 0)))
        assert list(c._publishers) == [
            f"tubecast/@v1/obstacles/o{i}/observation" for i in range(6, 10)
        ]
        c.observe(Observation(obstacle="o6", t=1.0, position=(0, 0), velocity=(1, 0)))
        assert list(c._publishers)[-1].endswith("/o6/observation")  # used last: kept longest


def test_a_closed_client_raises_transport_error() -> None:
    ep = f"tcp/127.0.0.1:{free_port()}"
    c = Client(listen=[ep], timeout=0.5, retries=0)
    c.close()
    req = CheckRequest(trajectories=candidates(), safety_distance=2.0)
    for call in (lambda: c.check(req), c.status, lambda: c.tube("car")):
        with pytest.raises(TransportError, match="closed"):
            call()
