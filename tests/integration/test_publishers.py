"""``PublisherPool`` on a real zenoh session: bounded, least recently used first, and
within the session's declaration budget."""

from __future__ import annotations

import logging
import threading

import pytest

from tubecast.client.publishers import (
    DeclarationBudget,
    PublisherLimits,
    PublisherPool,
    SessionPuts,
)
from tubecast.schemas import Keys, TransportError, codec

KEYS = Keys()


def pool_on(session, limits: PublisherLimits, closing: threading.Event | None = None):
    return PublisherPool(session, codec.MSGPACK, 10, closing or threading.Event(), limits)


def names(pool: PublisherPool) -> list[str]:
    return [KEYS.parse_obstacle(k)[0] for k in pool.keys()]


def test_a_pool_keeps_a_bounded_set_of_publishers(open_session, endpoint) -> None:
    """One advanced publisher per obstacle id, forever, would grow CPU and memory on the
    client and on every replica (their heartbeats and caches) for a tracker of ever new
    ids."""
    limits = PublisherLimits(most=4, idle_s=0.0, budget=DeclarationBudget())
    pool = pool_on(open_session(listen=[endpoint]), limits)
    for i in range(10):
        pool.get(KEYS.observation(f"o{i}")).put(b"x")
    assert names(pool) == ["o6", "o7", "o8", "o9"]
    pool.get(KEYS.observation("o6"))
    assert names(pool) == ["o7", "o8", "o9", "o6"]  # used last: kept longest
    pool.release()
    assert pool.keys() == []


def test_publishers_give_way_only_when_idle_and_within_the_budget(
    open_session, endpoint, caplog: pytest.LogCaptureFixture
) -> None:
    """zenoh keeps a 16-bit id per declaration until the link closes, so a client that
    declares a publisher per put past ``most`` obstacles would hang for good once they
    run out. Publishers give way only when idle; the other obstacles' samples go through
    the session, and once the session's budget is spent all do."""
    session = open_session(listen=[endpoint])
    zid = str(session.info.zid())
    budget = DeclarationBudget(limit=6)
    limits = PublisherLimits(most=4, budget=budget)
    pool = pool_on(session, limits)
    for _ in range(3):
        for i in range(10):  # ten obstacles in turn, as a tracker streams them
            pool.get(KEYS.observation(f"o{i}"))
    assert budget.spent(zid) == 4  # the first four, kept: none idle for 10 s
    assert names(pool) == ["o0", "o1", "o2", "o3"]
    assert isinstance(pool.get(KEYS.observation("o5")), SessionPuts)
    limits.idle_s = 0.0
    with caplog.at_level(logging.WARNING, logger="tubecast.client"):
        got = [pool.get(KEYS.observation(f"o{i}")) for i in range(10, 20)]
    # idle ones gave way until the declarations were spent, then counted past them
    assert budget.spent(zid) == 7 and names(pool) == ["o2", "o3", "o10", "o11"]
    assert [isinstance(p, SessionPuts) for p in got] == [False, False] + [True] * 8
    spent = [r for r in caplog.records if "declared 6 publishers" in r.getMessage()]
    assert len(spent) == 1  # said once
    # the budget is the session's: a second pool on it declares none
    other = pool_on(session, limits)
    assert isinstance(other.get(KEYS.observation("o20")), SessionPuts)
    assert other.keys() == [] and budget.spent(zid) == 7


def test_a_closing_pool_declares_nothing(open_session, endpoint) -> None:
    closing = threading.Event()
    limits = PublisherLimits(budget=DeclarationBudget())
    pool = pool_on(open_session(listen=[endpoint]), limits, closing)
    pool.get(KEYS.observation("a"))
    assert pool.begin_close() and closing.is_set()
    assert not pool.begin_close()  # once
    with pytest.raises(TransportError, match="closed"):
        pool.get(KEYS.observation("b"))
    assert names(pool) == ["a"]  # until it is released
