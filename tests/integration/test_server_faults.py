"""Server behaviour under overload and internal failures (in process, real zenoh)."""

from __future__ import annotations

import threading
import time

import pytest
import zenoh

from tests.conftest import wait_for
from tubecast.schemas import CheckRequest, Error, Observation, WaypointsTrajectory, codec
from tubecast.service import Predictor
from tubecast.service.server import Lanes, Route, Server, ServerConfig

REQ = codec.encode(
    CheckRequest(
        trajectories=[WaypointsTrajectory(t=[0.0, 1.0], position=[[0, 0], [1, 1]])],
        safety_distance=1.0,
    )
)


def ask(session: zenoh.Session, key: str = "tubecast/@v1/check") -> list[zenoh.Reply]:
    return list(session.get(key, payload=REQ, timeout=5.0))


def codes(replies: list[zenoh.Reply]) -> list[str]:
    return [codec.decode(Error, r.err.payload.to_bytes()).code if r.err else "ok" for r in replies]


def observed() -> Predictor:
    """A predictor holding one obstacle that ``REQ`` checks against (with none observed, a
    check of every obstacle is an error)."""
    p = Predictor()
    for t in (0.0, 0.25, 0.5):
        p.observe(Observation(obstacle="car", t=t, position=(9.0 + t, 9.0), velocity=(1.0, 0.0)))
    return p


def three_sessions(endpoint: str, open_session) -> tuple[zenoh.Session, ...]:
    """A slow replica's session listening on ``endpoint``, then a fast one's and a client's."""
    return (
        open_session(listen=[endpoint]),
        open_session(connect=[endpoint]),
        open_session(connect=[endpoint]),
    )


def wrap_checks(predictor: Predictor, wrap) -> Predictor:
    """Both ways the server answers a check (msgpack bytes, or dicts for JSON) through
    ``wrap(real)``; ``wrap(None)`` puts the real ones back."""
    for name in ("check_bytes", "check_wire"):
        if wrap is None:
            predictor.__dict__.pop(name, None)
        else:
            setattr(predictor, name, wrap(getattr(type(predictor), name).__get__(predictor)))
    return predictor


def slowed(seconds: float) -> Predictor:
    """A predictor whose checks take at least ``seconds``."""

    def slow(real):
        def call(req):
            time.sleep(seconds)
            return real(req)

        return call

    return wrap_checks(observed(), slow)


def test_full_queue_answers_overloaded_at_once(session_pair) -> None:
    a, b = session_pair
    predictor = slowed(0.3)
    with Server(predictor, a, ServerConfig(workers=1, queue_size=1)):
        wait_for(lambda: bool(ask(b)), what="the check queryable")
        results: list[list[str]] = []
        threads = [threading.Thread(target=lambda: results.append(codes(ask(b)))) for _ in range(8)]
        start = time.monotonic()
        for t in threads:
            t.start()
        for t in threads:
            t.join(30)
        flat = [c for r in results for c in r]
        assert len(flat) == 8, "every query got exactly one reply"
        assert "overloaded" in flat and "ok" in flat, flat
        assert time.monotonic() - start < 5.0


def test_internal_errors_are_answered_and_serving_goes_on(session_pair) -> None:
    a, b = session_pair
    predictor = wrap_checks(observed(), lambda real: lambda req: 1 / 0)
    with Server(predictor, a) as server:
        wait_for(lambda: bool(ask(b)), what="the check queryable")
        replies = ask(b)
        assert codes(replies) == ["internal"]
        assert "ZeroDivisionError" in codec.decode(Error, replies[0].err.payload.to_bytes()).message
        wrap_checks(predictor, None)
        assert codes(ask(b)) == ["ok"]
        assert server.status().counters["errors.internal"] >= 1


def test_ttl_evictions_are_counted_once(session_pair) -> None:
    from tubecast.schemas import Observation
    from tubecast.service import PredictorConfig, StoreConfig

    a, _ = session_pair
    predictor = Predictor(PredictorConfig(store=StoreConfig(ttl=0.05)))
    for i in range(3):
        predictor.observe(Observation(obstacle=f"o{i}", t=0.0, position=(0, 0), velocity=(0, 0)))
    with Server(predictor, a, ServerConfig(evict_every=0.05)) as server:
        wait_for(lambda: server.status().obstacles == 0, what="the TTL sweep")
        counters = server.status().counters
    assert counters["evictions"] == 3 == counters["evictions.ttl"]


def test_a_slow_service_is_a_timeout_not_an_internal_error(session_pair) -> None:
    """zenoh answers an expired query with an error of its own; the client must say Timeout."""
    from tubecast.client import Client
    from tubecast.schemas import Timeout

    a, b = session_pair
    predictor = slowed(1.0)
    request = codec.decode(CheckRequest, REQ)
    with Server(predictor, a), Client(session=b, timeout=0.3, retries=1) as client:
        wait_for(lambda: bool(client.replicas), what="the replica's token")
        start = time.monotonic()
        with pytest.raises(Timeout):
            client.check(request)
        assert time.monotonic() - start < 3.0


def test_status_and_ingest_are_answered_while_checks_queue(session_pair) -> None:
    """Checks have their own lane: a backlog of slow checks does not hold up the other keys."""
    from tubecast.schemas import IngestRequest, Observation

    a, b = session_pair
    with Server(slowed(1.5), a, ServerConfig(workers=1)):
        wait_for(lambda: bool(ask(b)), what="the check queryable")
        backlog = [threading.Thread(target=ask, args=(b,)) for _ in range(4)]
        for t in backlog:
            t.start()
        time.sleep(0.1)  # the check worker is busy, three checks wait behind it
        start = time.monotonic()
        (status,) = b.get("tubecast/@v1/status", timeout=5.0)
        assert status.ok is not None
        obs = Observation(obstacle="o", t=0.0, position=(0, 0), velocity=(1, 0))
        ingest = IngestRequest(observations=[obs])
        (reply,) = b.get("tubecast/@v1/ingest", payload=codec.encode(ingest), timeout=5.0)
        assert reply.ok is not None
        waited = time.monotonic() - start
        for t in backlog:
            t.join(10)
    assert waited < 1.2, f"status and ingest waited {waited:.2f} s behind the checks"


def test_a_sync_a_peer_could_not_answer_is_not_synced(session_pair) -> None:
    """A peer that answers ``state`` with an error (overloaded, say) leaves the replica
    unsynced: it retries for ``sync_wait``, then serves with ``Status.synced`` False and
    refuses every check (one of every obstacle could miss the peer's, a named one could
    lack what the peer acknowledged) until a later sync succeeds. A clean start is synced."""
    a, b = session_pair
    every = codec.decode(CheckRequest, REQ)
    named = codec.encode(every.model_copy(update={"obstacles": ["car"]}))

    def busy(query: zenoh.Query) -> None:
        with query:
            query.reply_err(codec.encode(Error(code="overloaded", message="busy")))

    config = ServerConfig(sync_timeout=0.5, sync_wait=1.0, catch_up=(2.5,))
    busy_state = a.declare_queryable("tubecast/@v1/state", busy)
    start = time.monotonic()
    with Server(observed(), b, config) as server:
        assert 1.0 <= time.monotonic() - start < 3.0, "it retried for sync_wait, then served"
        status = server.status()
        assert not status.synced and status.counters["sync.failed"] >= 2
        (reply,) = ask(a)
        err = codec.decode(Error, reply.err.payload.to_bytes()) if reply.err else None
        assert err is not None and err.code == "insufficient_data", reply
        assert "has not synced" in err.message
        # named obstacles too: an acknowledged intention or later rows may be missing here
        # while an older copy is held (such a check answered "safe")
        (reply,) = a.get("tubecast/@v1/check", payload=named, timeout=5.0)
        assert reply.err is not None
        err = codec.decode(Error, reply.err.payload.to_bytes())
        assert err.code == "insufficient_data" and err.details == {
            "synced": False,
            "retry_elsewhere": True,
        }
        busy_state.undeclare()  # the peer recovers: the catch-up sync finds nobody to wait for
        wait_for(lambda: server.synced, timeout=10.0, what="the catch-up sync")
        assert codes(ask(a)) == ["ok"]
    with Server(observed(), b, ServerConfig(sync_timeout=0.5)) as server:
        status = server.status()
        assert status.synced and status.counters["sync.failed"] == 0


def test_status_and_state_are_answered_while_ingests_queue(session_pair) -> None:
    """Status and state have a lane of their own: a backlog of writes failed health probes
    (an orchestrator restarts a replica whose probe times out) and peers' syncs."""
    from tubecast.schemas import IngestRequest, Observation

    a, b = session_pair
    predictor = observed()
    gate, real = threading.Event(), predictor.ingest

    def stuck(*args, **kwargs):
        gate.wait(10.0)
        return real(*args, **kwargs)

    predictor.ingest = stuck  # type: ignore[method-assign]
    obs = Observation(obstacle="o", t=0.0, position=(0, 0), velocity=(1, 0))
    payload = codec.encode(IngestRequest(observations=[obs]))
    with Server(predictor, a):
        wait_for(lambda: bool(list(b.get("tubecast/@v1/status", timeout=1.0))), what="status")
        writes = [
            threading.Thread(
                target=lambda: list(b.get("tubecast/@v1/ingest", payload=payload, timeout=10.0))
            )
            for _ in range(3)
        ]
        for t in writes:
            t.start()
        time.sleep(0.2)  # the control worker is stuck in the first write, two wait behind it
        start = time.monotonic()
        (status,) = b.get("tubecast/@v1/status", timeout=5.0)
        state = list(b.get("tubecast/@v1/state", timeout=5.0))
        waited = time.monotonic() - start
        gate.set()
        for t in writes:
            t.join(10)
    assert status.ok is not None and state and all(r.ok is not None for r in state)
    assert waited < 3.0, f"status and state waited {waited:.2f} s behind the writes"


def test_a_query_that_waited_past_max_wait_is_overloaded_not_computed(session_pair) -> None:
    """A backlog's tail was computed and answered seconds after its callers had timed out
    (the review measured 9 s of queueing): past ``max_wait`` it is refused unworked."""
    a, b = session_pair
    calls: list[float] = []

    def slow(real):
        def call(req):
            calls.append(time.monotonic())
            time.sleep(0.6)
            return real(req)

        return call

    with Server(wrap_checks(observed(), slow), a, ServerConfig(max_wait=0.3)) as server:
        wait_for(lambda: bool(ask(b)), what="the check queryable")
        calls.clear()
        results: list[list[zenoh.Reply]] = []
        threads = [threading.Thread(target=lambda: results.append(ask(b))) for _ in range(3)]
        for t in threads:
            t.start()
            time.sleep(0.05)
        for t in threads:
            t.join(10)
        counters = server.status().counters
    flat = [r for rs in results for r in rs]
    assert sorted(codes(flat)) == ["ok", "overloaded", "overloaded"]
    assert len(calls) == 1, "the two that waited 0.6 s behind the first were not computed"
    message = next(codec.decode(Error, r.err.payload.to_bytes()).message for r in flat if r.err)
    assert "waited" in message and "in the queue" in message
    assert counters["errors.overloaded"] == 2


def test_a_slow_check_on_the_only_replica_is_computed_once(session_pair) -> None:
    """The hedge went to the shared check key, which the same replica answers: every check
    slower than ``hedge_after`` was computed twice, doubling the load of a busy replica."""
    from tubecast.client import Client

    a, b = session_pair
    request = codec.decode(CheckRequest, REQ)
    with (
        Server(slowed(0.8), a) as server,
        Client(session=b, timeout=5.0, hedge_after=0.2) as client,
    ):
        wait_for(lambda: bool(client.replicas), what="the replica's token")
        before = server.status().counters["checks"]
        assert client.check(request).results[0].safe
        time.sleep(1.0)  # a hedge queued behind it would be computed by now
        assert server.status().counters["checks"] - before == 1


def test_a_catch_up_sync_fills_what_only_a_peer_stored(session_pair) -> None:
    """A restarted replica missed the writes its peers acknowledged while the writers were
    still relinking to it, for good: one sync at start, and a synced row older than the
    newest was refused. Its catch-up sync now puts them in the middle of its window."""
    a, b = session_pair

    def seen(t: float, *replicas: Predictor) -> None:
        for p in replicas:
            p.observe(Observation(obstacle="car", t=t, position=(t, 0), velocity=(1, 0)))

    first = Predictor()
    with Server(first, a):
        for t in (0.0, 0.1, 0.2):
            seen(t, first)
        second = Predictor()
        with Server(second, b, ServerConfig(catch_up=(1.0,))) as late:
            assert late.synced and second.tube("car").window == 3
            for t in (0.3, 0.4, 0.5):  # acknowledged by the first only, during the relink
                seen(t, first)
            for t in (0.6, 0.7):  # then both get the stream again
                seen(t, first, second)
            assert second.tube("car").window == 5
            wait_for(lambda: second.tube("car").window == 8, what="the catch-up sync")
            mine, theirs = second.tube("car"), first.tube("car")
            assert mine.mean_x == theirs.mean_x and mine.version >= theirs.version


def _fake_peer(session: zenoh.Session, state, seen_by: zenoh.Session, name: str = "fakepeer"):
    """A live replica token, and a ``state`` queryable answering ``state(query)``; returned
    once ``seen_by`` (the session a replica under test starts on) sees both: a sync run
    before they reached it would find no peer and count as complete."""
    from tubecast.schemas import Keys

    key = Keys("tubecast").replica(name)
    token = session.liveliness().declare_token(key)
    queryable = session.declare_queryable("tubecast/@v1/state", state)
    wait_for(
        lambda: any(r.ok is not None for r in seen_by.liveliness().get(key, timeout=1.0)),
        what=f"{name}'s token",
    )
    wait_for(
        lambda: bool(list(seen_by.get("tubecast/@v1/state", timeout=1.0))),
        what=f"{name}'s state queryable",
    )
    return token, queryable


def _failing(query: zenoh.Query) -> None:
    with query:
        query.reply_err(codec.encode(Error(code="overloaded", message="busy")))


def test_an_unsynced_peer_completes_no_sync(endpoint, open_session) -> None:
    """A replica serving unsynced answered ``state`` like any other, and a third replica
    took it as a complete sync: it then said "safe" without the failed peer's obstacles."""
    a, b, c = three_sessions(endpoint, open_session)
    token, failing = _fake_peer(a, _failing, seen_by=b)
    unsynced_state = {
        "replica": "unsyncedpeer", "synced": False, "part": 0, "parts": 1,
        "obstacles": observed().store.export(),
    }  # fmt: skip

    def answer(query: zenoh.Query) -> None:
        with query:
            query.reply("tubecast/@v1/state", codec.dumps(unsynced_state))

    other = c.declare_queryable("tubecast/@v1/state", answer)
    try:
        predictor = Predictor()
        with Server(predictor, b, ServerConfig(sync_timeout=0.5, sync_wait=0.5)) as server:
            assert not server.synced, "an unsynced peer's state proves nothing"
            assert predictor.obstacles == ["car"], "its rows are taken all the same"
    finally:
        other.undeclare()
        failing.undeclare()
        token.undeclare()


def test_replicas_all_unsynced_sync_from_each_other_once_the_one_they_waited_for_goes(
    endpoint, open_session
) -> None:
    """Only a synced peer completed a sync: two replicas serving unsynced (the peer they
    waited for was wedged) waited for each other for ever once it was gone, and refused
    every check. Every live peer's whole state, none synced, is all there is."""
    a, b, c = three_sessions(endpoint, open_session)
    token, failing = _fake_peer(a, _failing, seen_by=b)
    bus = Predictor()
    for t in (0.0, 0.25, 0.5):
        bus.observe(Observation(obstacle="bus", t=t, position=(t, 0.0), velocity=(1.0, 0.0)))
    config = ServerConfig(sync_timeout=0.3, sync_wait=0.5, catch_up=())
    with Server(observed(), b, config) as one, Server(bus, c, config) as two:
        assert not one.synced and not two.synced
        failing.undeclare()
        token.undeclare()  # the wedged peer goes: its DELETE wakes both resyncs
        wait_for(lambda: one.synced and two.synced, timeout=10.0, what="both to sync")
        assert sorted(one.predictor.obstacles) == sorted(two.predictor.obstacles) == ["bus", "car"]
        assert codes(ask(a)) == ["ok"]


def test_a_state_with_parts_out_of_range_completes_no_sync(session_pair) -> None:
    """A peer's state counted as whole when as many parts arrived as it announced, whichever
    they were: parts 0 and 5 of 2 completed the sync, part 1 never came."""

    a, b = session_pair
    held = observed().store.export()

    def odd(query: zenoh.Query) -> None:
        with query:
            for part in (0, 5):
                data = {"replica": "oddpeer", "synced": True, "part": part, "parts": 2}
                query.reply("tubecast/@v1/state", codec.dumps({**data, "obstacles": held}))

    token, state = _fake_peer(a, odd, seen_by=b, name="oddpeer")
    try:
        config = ServerConfig(sync_timeout=0.5, sync_wait=0.5, catch_up=())
        with Server(Predictor(), b, config) as server:
            assert not server.synced
            assert server.status().counters["sync.failed"] >= 1
    finally:
        state.undeclare()
        token.undeclare()


@pytest.mark.parametrize(
    "bad", [{"part": [0]}, {"parts": [2]}, {"part": "0"}, {"parts": True}, {"part": -1}]
)
def test_a_state_reply_with_malformed_parts_fails_that_peer_not_the_replica(
    session_pair, bad
) -> None:
    """``"part": [0]`` (unhashable) raised out of the sync: ``start`` failed, so no replica
    could start while such a peer was up, and later the resync thread died for good."""
    from tubecast.schemas import Keys

    a, b = session_pair
    held = observed().store.export()

    def reply(query: zenoh.Query) -> None:
        with query:
            data = {"replica": "badpeer", "synced": True, "part": 0, "parts": 1, **bad}
            query.reply("tubecast/@v1/state", codec.dumps({**data, "obstacles": held}))

    token, state = _fake_peer(a, reply, seen_by=b, name="badpeer")
    try:
        config = ServerConfig(sync_timeout=0.5, sync_wait=0.5, catch_up=(0.1,))
        with Server(Predictor(), b, config) as server:
            assert not server.synced
            wait_for(lambda: server.status().counters.get("sync.rounds", 0) >= 1, what="a resync")
            assert server.status().counters["sync.failed"] >= 2  # first sync and the resync
            assert codes(ask(b, Keys("tubecast").status)) == ["ok"]  # it serves
    finally:
        state.undeclare()
        token.undeclare()


def test_a_replica_left_alone_syncs_and_serves_every_check(session_pair) -> None:
    """Only a peer appearing woke the resync: once the peer it waited for was gone, an
    unsynced replica refused checks of every obstacle until it was restarted."""
    a, b = session_pair
    token, failing = _fake_peer(a, _failing, seen_by=b)
    config = ServerConfig(sync_timeout=0.3, sync_wait=0.5, catch_up=())
    with Server(observed(), b, config) as server:
        assert not server.synced
        (reply,) = ask(a)
        assert reply.err is not None
        failing.undeclare()
        token.undeclare()  # its DELETE wakes the resync: nobody left to wait for
        wait_for(lambda: server.synced, timeout=5.0, what="the replica alone to sync")
        assert codes(ask(a)) == ["ok"]


def test_a_client_asks_the_next_replica_when_one_has_not_synced(endpoint, open_session) -> None:
    """``insufficient_data`` was final: every other check of a client failed while one of
    its replicas served unsynced, though the next replica could answer."""
    from tubecast.client import Client

    slow_s, fast_s, client_s = three_sessions(endpoint, open_session)
    request = codec.decode(CheckRequest, REQ)
    with (
        Server(observed(), slow_s) as stale,
        Server(observed(), fast_s),
        Client(session=client_s, timeout=5.0) as client,
    ):
        wait_for(lambda: len(client.replicas) == 2, what="both replicas' tokens")
        stale.sync.synced = False  # as if its sync had failed
        assert all(client.check(request).results[0].safe for _ in range(6))
        assert stale.status().counters["errors.insufficient_data"] >= 2


def test_stop_while_syncing_declares_nothing_more(session_pair) -> None:
    """``stop()`` during the first sync undeclared what existed, then ``start()`` went on to
    declare the check routes and the token: clients sent checks nobody would answer."""
    a, b = session_pair
    token, failing = _fake_peer(a, _failing, seen_by=b)
    try:
        server = Server(observed(), b, ServerConfig(sync_timeout=0.3, sync_wait=30.0))
        starting = threading.Thread(target=server.start)
        starting.start()
        time.sleep(0.8)
        began = time.monotonic()
        server.stop()
        starting.join(10)
        assert not starting.is_alive() and time.monotonic() - began < 3.0
        tokens = [r.ok for r in a.liveliness().get("tubecast/@v1/replicas/*", timeout=1.0)]
        assert [str(t.key_expr) for t in tokens if t] == ["tubecast/@v1/replicas/fakepeer"]
        assert ask(a) == [], "no check queryable was left behind"
    finally:
        failing.undeclare()
        token.undeclare()


def test_a_query_zenoh_dispatches_after_stop_began_is_still_answered(session_pair) -> None:
    """``undeclare`` returns before zenoh's dispatch thread has made its last calls: a
    query it hands over after ``stop`` has ended the lanes must still be answered, not
    leave its caller waiting out the whole timeout."""
    a, b = session_pair

    class Lagging(Lanes):
        def admit(self, route: Route):
            inner = super().admit(route)

            def on_query(query: zenoh.Query) -> None:
                if "_lag" in str(query.parameters):  # "_": a name no query refuses
                    time.sleep(0.3)  # a dispatch thread waiting for the GIL, say
                inner(query)

            return on_query

    config = ServerConfig(sync_timeout=0.2, sync_wait=0.0, catch_up=())
    server = Server(Predictor(), a, config, lanes=Lagging)
    server.start()
    # the status queryable reaches b's session a moment after start returns
    wait_for(lambda: bool(ask(b, "tubecast/@v1/status")), what="the status queryable")
    assert codes(ask(b, "tubecast/@v1/status")) == ["ok"]
    out: dict[str, object] = {}

    def asking() -> None:
        t = time.monotonic()
        out["codes"] = codes(list(b.get("tubecast/@v1/status?_lag=1", timeout=4.0)))
        out["took"] = time.monotonic() - t

    caller = threading.Thread(target=asking)
    caller.start()
    time.sleep(0.1)  # it reached the queryable; its dispatch lags
    server.stop()
    caller.join()
    assert out["codes"] == ["ok"] and out["took"] < 2.0, out


def test_a_server_stopped_before_it_starts_declares_nothing(session_pair) -> None:
    """``stop`` racing the very start of ``start`` missed what start declared after it:
    queryables and workers stayed up, and ``status`` still answered after ``stop``."""
    a, b = session_pair
    server = Server(Predictor(), a, ServerConfig(sync_timeout=0.2, sync_wait=0.0, catch_up=()))
    server.stop()
    server.start()
    assert list(b.get("tubecast/@v1/status", timeout=0.5)) == []
    assert not server.lanes.running
