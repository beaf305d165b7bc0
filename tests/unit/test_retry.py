"""``RetryBudget``: tries, backoff, the overall deadline and what silence means."""

from __future__ import annotations

import itertools
import threading
import time

import pytest

from tubecast.client.retry import RetryBudget
from tubecast.schemas import (
    InvalidRequest,
    NoReplica,
    Overloaded,
    Timeout,
    TransportError,
    TubecastError,
)


def budget(timeout: float = 1.0, retries: int = 3, **kw) -> RetryBudget:
    return RetryBudget(timeout, retries, kw.pop("closing", threading.Event()), lambda: None, **kw)


def overloaded(e: TubecastError) -> bool:
    return isinstance(e, Overloaded)


def test_an_answer_ends_the_tries() -> None:
    calls: list[float] = []

    def once(deadline: float) -> str | None:
        calls.append(deadline)
        return None if len(calls) < 3 else "answer"

    start = time.monotonic()
    assert budget(timeout=2.0).run(once, lambda: "k", overloaded) == "answer"
    assert len(calls) == 3 and len(set(calls)) == 1  # one deadline for every try
    assert start + 8.0 <= calls[0] <= time.monotonic() + 8.0  # timeout × (retries + 1)


def test_silence_before_the_deadline_is_no_replica_saying_where() -> None:
    tries = [0]

    def once(deadline: float) -> None:
        tries[0] += 1

    with pytest.raises(NoReplica, match=r"answered on k1, k2; this client connects to x"):
        budget(retries=2, where="; this client connects to x").run(
            once, lambda: "k1, k2", overloaded
        )
    assert tries[0] == 3


def test_silence_past_the_deadline_is_a_timeout() -> None:
    def once(deadline: float) -> None:
        time.sleep(max(0.0, deadline - time.monotonic()))

    with pytest.raises(Timeout, match=r"no reply from k within 0.2 s \(2 tries of up to 0.1 s\)"):
        budget(timeout=0.1, retries=1).run(once, lambda: "k", overloaded)


def test_a_retryable_error_is_tried_again_and_raised_last() -> None:
    seen: list[int] = []

    def once(deadline: float) -> Overloaded:
        seen.append(1)
        return Overloaded(f"busy {len(seen)}")

    with pytest.raises(Overloaded, match="busy 4"):
        budget(retries=3).run(once, lambda: "k", overloaded)
    assert len(seen) == 4


def test_an_error_not_worth_retrying_is_raised_at_once() -> None:
    seen: list[int] = []

    def once(deadline: float) -> InvalidRequest:
        seen.append(1)
        return InvalidRequest("bad")

    with pytest.raises(InvalidRequest):
        budget().run(once, lambda: "k", overloaded)
    assert seen == [1]


def test_backoff_doubles_up_to_half_a_second() -> None:
    at: list[float] = []

    def once(deadline: float) -> None:
        at.append(time.monotonic())

    with pytest.raises(NoReplica):
        budget(timeout=10.0, retries=4).run(once, lambda: "k", overloaded)
    gaps = [b - a for a, b in itertools.pairwise(at)]
    assert len(gaps) == 4 and all(
        gap >= expected for gap, expected in zip(gaps, (0.1, 0.2, 0.4, 0.5), strict=True)
    ), gaps
    assert sum(gaps) < 5.0, gaps  # capped: not 0.8 s and 1.6 s at the end


def test_silence_may_be_an_answer_and_tries_may_be_fewer() -> None:
    tries = [0]

    def once(deadline: float) -> None:
        tries[0] += 1

    assert budget(retries=3).run(once, lambda: "k", overloaded, tries=1, silence=list) == []
    assert tries == [1]


def test_close_ends_the_backoff_and_the_tries_raise_transport_error() -> None:
    closing = threading.Event()

    def check() -> None:
        if closing.is_set():
            raise TransportError("client is closed")

    def once(deadline: float) -> None:
        threading.Timer(0.05, closing.set).start()

    start = time.monotonic()
    with pytest.raises(TransportError, match="closed") as raised:
        RetryBudget(10.0, 40, closing, check).run(once, lambda: "k", overloaded)
    assert type(raised.value) is TransportError  # not its Timeout or NoReplica
    assert time.monotonic() - start < 5.0  # not the backoff of 40 tries
