"""Hedged checks against slow replicas (real zenoh, servers in process): a hedge wins
or fails for good without waiting for the slow one, and a replica that stays silent is
asked last. The ``ReplicaSet`` passed in sets who is asked first."""

from __future__ import annotations

import threading
import time

import pytest

from tests.conftest import wait_for
from tests.integration.test_server_faults import REQ, observed, slowed, three_sessions
from tubecast.client import Client
from tubecast.client.replicas import ReplicaSet
from tubecast.schemas import CheckRequest, Keys, UnknownObstacle, codec
from tubecast.service.server import Server

KEYS = Keys()
HEDGER = "tubecast-hedger"
"""The name of a client's hedger thread."""


def test_a_slow_replica_is_hedged_while_its_answer_is_pending(endpoint, open_session) -> None:
    """The first key waits on zenoh's channel; a hedge that wins must end that wait at once."""
    slow_s, fast_s, client_s = three_sessions(endpoint, open_session)
    request = codec.decode(CheckRequest, REQ)
    replicas = ReplicaSet(KEYS)
    before = set(threading.enumerate())
    with (
        Server(slowed(3.0), slow_s) as slow,
        Server(observed(), fast_s) as fast,
        Client(session=client_s, timeout=5.0, hedge_after=0.2, replica_set=replicas) as client,
    ):
        wait_for(lambda: len(client.replicas) == 2, what="both replicas' tokens")
        worst = 0.0
        for _ in range(2):
            replicas.silent(KEYS.replica_check(fast.zid))  # the slow one is asked first
            replicas.answered(KEYS.replica_check(slow.zid))  # (the last round marked it)
            assert replicas.check_keys()[0] == KEYS.replica_check(slow.zid)
            start = time.monotonic()
            assert client.check(request).results[0].safe
            worst = max(worst, time.monotonic() - start)
        hedgers = [t for t in threading.enumerate() if t.name == HEDGER and t not in before]
        assert 0.2 <= worst < 2.5, f"the hedge should win after 0.2 s, the call took {worst:.2f} s"
    assert len(hedgers) == 1, hedgers  # this client's
    assert not hedgers[0].is_alive(), "close() ends the hedger thread"


def test_a_replica_that_stays_silent_is_asked_last(endpoint, open_session) -> None:
    """Once a hedge beat it, a hung replica goes to the back of the line (2 s, doubling while it
    stays silent): only the first call of a stream pays the hedge delay, not every other one."""
    slow_s, fast_s, client_s = three_sessions(endpoint, open_session)
    request = codec.decode(CheckRequest, REQ)
    replicas = ReplicaSet(KEYS)
    with (
        Server(slowed(2.5), slow_s) as slow,
        Server(observed(), fast_s),
        Client(session=client_s, timeout=5.0, hedge_after=0.5, replica_set=replicas) as client,
    ):
        wait_for(lambda: len(client.replicas) == 2, what="both replicas' tokens")
        took = []
        for _ in range(10):  # round robin would ask the slow one every other call
            start = time.monotonic()
            assert client.check(request).results[0].safe
            took.append(time.monotonic() - start)
        assert sum(t >= 0.5 for t in took) <= 1, [round(t, 3) for t in took]
        assert replicas.check_keys()[-1] == KEYS.replica_check(slow.zid)
        replicas.silent(KEYS.replica_check(slow.zid))  # silent again: longer
        until, period = replicas.suspicion(slow.zid) or (0.0, 0.0)
        assert period == 4.0 and until > time.monotonic() + 3.0


def test_a_hedge_that_fails_for_good_ends_the_wait_too(endpoint, open_session) -> None:
    """A non-retryable error from the hedge is the answer: no waiting for the slow replica."""
    slow_s, fast_s, client_s = three_sessions(endpoint, open_session)
    ghost = codec.decode(CheckRequest, REQ).model_copy(update={"obstacles": ["ghost"]})
    replicas = ReplicaSet(KEYS)
    with (
        Server(slowed(3.0), slow_s) as slow,
        Server(observed(), fast_s) as fast,
        Client(session=client_s, timeout=5.0, hedge_after=0.2, replica_set=replicas) as client,
    ):
        wait_for(lambda: len(client.replicas) == 2, what="both replicas' tokens")
        replicas.silent(KEYS.replica_check(fast.zid))  # the slow one is asked first
        assert replicas.check_keys()[0] == KEYS.replica_check(slow.zid)
        start = time.monotonic()
        with pytest.raises(UnknownObstacle):
            client.check(ghost)
        took = time.monotonic() - start
    assert took < 2.5, f"the hedge's error came at 0.2 s, but the call took {took:.2f} s"
