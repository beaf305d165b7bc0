"""``ReplicaSet``: which replicas are alive, the order to ask them in, and suspicion."""

from __future__ import annotations

import threading
import time

from tubecast.client.replicas import SETTLE_S, SUSPECT_MAX_S, ReplicaSet
from tubecast.schemas import Keys

KEYS = Keys()


class Clock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def replicas(*zids: str, clock: Clock | None = None) -> ReplicaSet:
    rs = ReplicaSet(KEYS, clock or Clock())
    for z in zids:
        rs.seen(z)
    return rs


def first_of(rs: ReplicaSet, n: int) -> list[str]:
    return [KEYS.parse_replica(rs.check_keys()[0]) for _ in range(n)]


def test_checks_go_round_robin_and_to_the_shared_key_without_replicas() -> None:
    assert replicas().check_keys() == [KEYS.check]
    rs = replicas("b", "a", "c")
    assert rs.alive() == ["a", "b", "c"]
    assert first_of(rs, 6) == ["a", "b", "c", "a", "b", "c"]
    assert rs.check_keys() == [KEYS.replica_check(z) for z in ("a", "b", "c")]


def test_a_silent_replica_is_asked_last_for_longer_each_time_it_stays_silent() -> None:
    clock = Clock()
    rs = replicas("a", "b", clock=clock)
    rs.silent(KEYS.replica_check("a"))
    assert rs.suspicion("a") == (clock.now + 2.0, 2.0)
    assert first_of(rs, 4) == ["b"] * 4
    assert rs.check_keys()[-1] == KEYS.replica_check("a")
    clock.now += 2.0  # the suspicion is over: round robin again
    assert sorted(first_of(rs, 2)) == ["a", "b"]
    periods = []
    for _ in range(6):
        rs.silent(KEYS.replica_check("a"))
        periods.append(rs.suspicion("a")[1])  # type: ignore[index]
    assert periods == [4.0, 8.0, 16.0, SUSPECT_MAX_S, SUSPECT_MAX_S, SUSPECT_MAX_S]


def test_an_answer_or_a_new_token_ends_the_suspicion() -> None:
    rs = replicas("a", "b")
    rs.silent(KEYS.replica_check("a"))
    rs.answered(KEYS.replica_check("a"))
    assert rs.suspicion("a") is None
    rs.silent(KEYS.replica_check("b"))
    rs.seen("b")
    assert rs.suspicion("b") is None


def test_a_replica_gone_is_forgotten_and_never_suspected() -> None:
    rs = replicas("a", "b")
    rs.silent(KEYS.replica_check("a"))
    rs.gone("a")
    assert rs.alive() == ["b"] and rs.suspicion("a") is None
    rs.silent(KEYS.replica_check("a"))  # its token went: suspected, it would stay for good
    assert rs.suspicion("a") is None


def test_shared_keys_name_no_replica_to_suspect() -> None:
    rs = replicas("a")
    for key in (KEYS.check, KEYS.ingest, KEYS.status, KEYS.tube("car")):
        rs.silent(key)
        rs.answered(key)
    assert rs.suspicion("a") is None


def test_suspects_are_rotated_too() -> None:
    rs = replicas("a", "b", "c")
    for z in ("b", "c"):
        rs.silent(KEYS.replica_check(z))
    lasts = [tuple(KEYS.parse_replica(k) for k in rs.check_keys()[1:]) for _ in range(2)]
    assert sorted(lasts) == [("b", "c"), ("c", "b")]


def test_settle_waits_once_for_a_replica_and_then_for_no_new_one() -> None:
    closing = threading.Event()
    rs = ReplicaSet(KEYS)
    start = time.monotonic()
    rs.settle(0.2, closing)  # none in sight: the whole limit
    assert 0.2 <= time.monotonic() - start < 3.0 and rs.settled
    start = time.monotonic()
    rs.settle(5.0, closing)  # once only
    assert time.monotonic() - start < 3.0

    rs = ReplicaSet(KEYS)
    threading.Timer(0.05, rs.seen, args=("a",)).start()
    start = time.monotonic()
    rs.settle(5.0, closing)
    took = time.monotonic() - start
    assert 0.05 + SETTLE_S <= took < 3.0, took


def test_settle_ends_when_the_client_closes() -> None:
    closing = threading.Event()
    threading.Timer(0.05, closing.set).start()
    start = time.monotonic()
    ReplicaSet(KEYS).settle(5.0, closing)
    assert time.monotonic() - start < 3.0
