"""One Client shared by threads: publishers released while another thread puts on them.

pyo3 refuses to undeclare a publisher another thread is putting on ("Already borrowed"),
which would make ``close()`` raise and leave the session open, and fail a thread whose new
obstacle evicts a publisher in use. So publishers are released by dropping them
(``publishers.undeclare_by_dropping``), which also avoids the GIL stall of explicit undeclares.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager

import pytest
import zenoh

from tests.conftest import wait_for
from tubecast.client import Client
from tubecast.client import trajectories as tr
from tubecast.client.publishers import PublisherLimits
from tubecast.schemas import CheckRequest, Keys, Observation, TransportError, TubecastError

REQUEST = CheckRequest(trajectories=[tr.straight(0, 1, (0, 0), (1, 0))], safety_distance=1)


@contextmanager
def silent_replicas(
    session: zenoh.Session, names: Sequence[str], keys: Sequence[str] = ()
) -> Iterator[list[zenoh.Query]]:
    """Fake replicas on ``session``: a token each, and queryables on their check keys (and
    on ``keys``) that keep every query unanswered, so zenoh times them out; yields the
    queries kept (at most 5,000)."""
    held: list[zenoh.Query] = []

    def hold(query: zenoh.Query) -> None:
        if len(held) < 5000:
            held.append(query)

    tokens = [session.liveliness().declare_token(Keys().replica(n)) for n in names]
    queryables = [
        session.declare_queryable(k, hold) for k in [*map(Keys().replica_check, names), *keys]
    ]
    try:
        yield held
    finally:
        held.clear()
        for q in queryables:
            q.undeclare()
        for tok in tokens:
            tok.undeclare()


def window(name: str, n: int, t0: float = 0.0) -> list[Observation]:
    return [
        Observation(obstacle=name, t=t0 + 1e-3 * i, position=(0.0, 0.0), velocity=(0.0, 0.0))
        for i in range(n)
    ]


def test_close_while_another_thread_publishes_closes_the_session(service) -> None:
    for _ in range(3):  # the race is won most of the time; three rounds make it sure
        c = Client(connect=[service.endpoint], timeout=3.0)
        wait_for(lambda: bool(c.replicas), what="the replica")  # noqa: B023
        c.observe(window("car", 1))
        ended: list[BaseException | None] = []

        def publish() -> None:
            t0 = 1.0
            try:
                while True:
                    c.observe(window("car", 500, t0))  # noqa: B023
                    t0 += 1.0
            except TransportError as e:
                ended.append(e)  # noqa: B023
            except BaseException as e:  # anything else is the defect
                ended.append(e)  # noqa: B023

        th = threading.Thread(target=publish)
        th.start()
        time.sleep(0.2)
        c.close()
        th.join(10)
        assert c.session.is_closed()
        assert len(ended) == 1 and isinstance(ended[0], TransportError), ended


def test_a_publisher_evicted_while_in_use_fails_no_thread(service) -> None:
    limits = PublisherLimits(most=4, idle_s=0.0)  # every new obstacle evicts
    with Client(connect=[service.endpoint], timeout=3.0, publisher_limits=limits) as c:
        wait_for(lambda: bool(c.replicas), what="the replica")
        stop = time.monotonic() + 2.0
        failures: list[BaseException] = []
        sent = [0]

        def long_batches() -> None:
            t0 = 0.0
            try:
                while time.monotonic() < stop:
                    sent[0] += c.observe(window("car", 300, t0))
                    t0 += 1.0
            except BaseException as e:
                failures.append(e)

        def new_obstacles() -> None:
            i = 0
            try:
                while time.monotonic() < stop:  # each a new publisher: "car" is evicted
                    c.observe(window(f"o{i}", 1))
                    i += 1
            except BaseException as e:
                failures.append(e)

        threads = [threading.Thread(target=f) for f in (long_batches, new_obstacles)]
        for th in threads:
            th.start()
        for th in threads:
            th.join(15)
        assert failures == [] and sent[0] > 0


def test_evicting_publishers_while_hedges_time_out_stalls_nothing(session_pair):
    """zenoh-python 1.10's ``AdvancedPublisher.undeclare()`` stops the publisher's
    heartbeat task while holding the GIL. Hedges that time out run their direct callbacks
    on zenoh's two ``net`` threads, which wait for the GIL. So each eviction, and
    ``close()``, would stall every Python thread for zenoh's 10 s: publishers are
    dropped instead."""
    limits = PublisherLimits(most=4, idle_s=0.0)  # every new obstacle evicts
    a, b = session_pair
    client = Client(session=b, timeout=0.1, retries=0, hedge_after=0.005, publisher_limits=limits)
    done = threading.Event()

    def checks() -> None:
        while not done.is_set():
            try:
                client.check(REQUEST)  # each round hedges to all three, and times out
            except TubecastError:
                pass

    checkers = [threading.Thread(target=checks) for _ in range(6)]
    with silent_replicas(a, ["mute0", "mute1", "mute2"]):
        try:
            wait_for(lambda: len(client.replicas) == 3, what="the fake replicas")
            for th in checkers:
                th.start()
            worst, n, cap = 0.0, 0, time.monotonic() + 30.0
            while n < 1000 and time.monotonic() < cap:  # evictions enough for a stall to show
                t = time.monotonic()
                client.observe(window(f"o{n}", 1))
                worst, n = max(worst, time.monotonic() - t), n + 1
            done.set()
            for th in checkers:
                th.join(15)
            assert worst < 5.0, f"an observation took {worst:.1f} s (after {n})"
            # and close(), releasing 64 publishers, while hedges still time out
            limits.most = 64
            client.observe([o for i in range(64) for o in window(f"c{i}", 1)])
            done.clear()
            checkers = [threading.Thread(target=checks) for _ in range(6)]
            for th in checkers:
                th.start()
            time.sleep(0.5)
            t = time.monotonic()
            client.close()
            assert time.monotonic() - t < 5.0
        finally:
            done.set()
            client.close()
            for th in checkers:
                th.join(15)


def test_close_ends_a_retrying_call_on_a_session_the_client_was_given(session_pair) -> None:
    """With ``session=``, ``close`` leaves the session open, and a call in flight checked
    for ``close`` only before its first try: it went on retrying for its whole budget and
    raised ``Timeout`` instead of ``TransportError``."""
    a, b = session_pair
    token = a.liveliness().declare_token(Keys().replica("mute"))

    def mute(query: zenoh.Query) -> None:
        query.drop()  # an empty answer: the client retries

    queryable = a.declare_queryable(Keys().replica_check("mute"), mute)
    out: dict[str, object] = {}
    client = Client(session=b, timeout=1.0, retries=40)

    def call() -> None:
        t = time.monotonic()
        try:
            client.check(REQUEST)
        except Exception as e:  # the type is the point
            out["error"] = e
        out["took"] = time.monotonic() - t

    try:
        wait_for(lambda: client.replicas == ["mute"], what="the fake replica")
        caller = threading.Thread(target=call)
        caller.start()
        time.sleep(0.3)
        client.close()
        caller.join(30)
        assert type(out.get("error")) is TransportError, out  # not its Timeout
        assert out["took"] < 5.0, out  # not the 41-try budget
    finally:
        queryable.undeclare()
        token.undeclare()


@pytest.mark.parametrize("call", ["status", "check", "tube"])
def test_close_during_a_call_raises_instead_of_answering_no_replicas(endpoint, open_session, call):
    """``close()`` from another thread ends a call in flight: its session closes and the
    replies stop. ``status()`` returned ``[]`` ("no replica answered") and, without
    retries left, ``check`` and ``tube`` raised ``NoReplica``; they raise
    ``TransportError`` now."""
    a = open_session(listen=[endpoint])
    client = Client(connect=[endpoint], timeout=5.0, retries=0)
    calls = {"status": client.status, "check": lambda: client.check(REQUEST)}
    calls["tube"] = lambda: client.tube("car")
    out: dict[str, object] = {}

    def run() -> None:
        try:
            out["answer"] = calls[call]()
        except Exception as e:  # the type is the point
            out["error"] = e

    with silent_replicas(a, ["mute"], [Keys().status, Keys().tube("car")]) as held:
        try:
            wait_for(lambda: client.replicas == ["mute"], what="the fake replica")
            caller = threading.Thread(target=run)
            caller.start()
            wait_for(lambda: bool(held), what="the query")
            client.close()
            caller.join(10)
            assert type(out.get("error")) is TransportError, out  # not NoReplica or Timeout
        finally:
            client.close()


def test_the_release_of_a_client_never_closed_leaves_its_threads_transport_errors(
    endpoint, open_session
):
    """What runs at exit for a client never closed (its finalizer), while other threads
    still use it. It emptied the publishers without the client's lock, and each drop
    lets other threads run: one evicting meanwhile got ``KeyError``. And the client did
    not count as closed, so calls on the closed session raised raw ``zenoh.ZError``."""
    limits = PublisherLimits(most=4, idle_s=0.0)  # every new obstacle evicts
    a = open_session(listen=[endpoint])
    client = Client(
        connect=[endpoint], timeout=0.1, retries=0, hedge_after=0.005, publisher_limits=limits
    )
    stop = threading.Event()
    foreign: list[BaseException] = []
    closed, ran = [0], [0]

    def keep(call) -> None:
        i = 0
        while not stop.is_set():
            ran[0] += 1
            try:
                call(i)
            except TransportError as e:
                closed[0] += "closed" in str(e)
            except TubecastError:
                pass  # the fakes' silence, before the release
            except BaseException as e:  # anything else is the defect
                foreign.append(e)
                return
            i += 1

    def check(i: int) -> None:
        client.check(REQUEST)

    def observe(i: int) -> None:
        client.observe(window(f"d{i % 300}", 1))

    threads = [threading.Thread(target=keep, args=(f,)) for f in [check] * 4 + [observe] * 2]
    with silent_replicas(a, ["mute0", "mute1", "mute2"]):
        try:
            wait_for(lambda: len(client.replicas) == 3, what="the fake replicas")
            for th in threads:
                th.start()
            wait_for(lambda: ran[0] >= 60, what="every thread at work")
            client._finalizer()  # what atexit runs for it
            wait_for(lambda: closed[0] > 0, what="calls after the release told it is closed")
        finally:
            stop.set()
            for th in threads:
                th.join(15)
            if client._finalizer.alive:  # failed before the release
                client.close()
    assert foreign == [], foreign
    assert closed[0] > 0
    assert client.session.is_closed()


def test_a_session_closed_by_its_owner_is_a_transport_error(session_pair) -> None:
    """With ``session=``, its owner may close it first: calls raised raw ``zenoh.ZError``,
    which no ``except TubecastError`` catches."""
    _, b = session_pair
    client = Client(session=b, timeout=1.0, retries=0)
    b.close()
    for call in (
        lambda: client.check(REQUEST),
        client.status,
        lambda: client.observe(window("car", 1)),
        lambda: client.tube("car"),
    ):
        try:
            call()
        except TransportError as e:
            assert "session is closed" in str(e)
        else:
            raise AssertionError("expected TransportError")
    client.close()
