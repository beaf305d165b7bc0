"""Keys every replica answers (ingest, tubes) read every replica's reply.

A real service and a scripted "replica" (a zenoh session with a replica token and the
same queryable) that refuses, stays silent or disagrees. With zenoh's default
consolidation the client saw one reply per key, so a refusal hid behind another
replica's acknowledgement (the refusing replica then lacked an acknowledged write for
good, and a default check sent there came back safe), and one replica that did not
track an obstacle made ``tube()`` fail although another had it.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager

import pytest
import zenoh

from tests.conftest import wait_for
from tests.integration.conftest import Service
from tests.integration.test_service import candidates
from tubecast.client import Client
from tubecast.schemas import (
    CheckRequest,
    Error,
    IngestReply,
    IngestRequest,
    Keys,
    Observation,
    Overloaded,
    Rejection,
    Timeout,
    UnknownObstacle,
    codec,
)

KEYS = Keys("tubecast")


def request(name: str = "car") -> IngestRequest:
    return IngestRequest(
        observations=[
            Observation(obstacle=name, t=t, position=(10 * t, 0.0), velocity=(10.0, 0.0))
            for t in (0.0, 0.5, 1.0)
        ]
    )


@contextmanager
def fake_replica(
    open_session: Callable[..., zenoh.Session],
    svc: Service,
    answers: dict[str, Callable[[zenoh.Query, int], None]],
) -> Iterator[tuple[str, list[str]]]:
    """A session with a replica token and, per key, a queryable that ``answer``s each
    query (with how many that key had before); yields its zenoh id and the keys asked."""
    s = open_session(connect=[svc.endpoint])
    zid = str(s.info.zid())
    asked: list[str] = []

    def on(key: str, answer: Callable[[zenoh.Query, int], None]) -> Callable[[zenoh.Query], None]:
        def on_query(query: zenoh.Query) -> None:
            with query:
                answer(query, asked.count(key))
                asked.append(key)

        return on_query

    token = s.liveliness().declare_token(KEYS.replica(zid))
    queryables = [s.declare_queryable(k, on(k, a)) for k, a in answers.items()]
    try:
        yield zid, asked
    finally:
        for q in queryables:
            q.undeclare()
        token.undeclare()


def refuse(query: zenoh.Query, n: int) -> None:
    query.reply_err(codec.encode(Error(code="overloaded", message="queue full")))


def client_of(svc: Service, n_replicas: int, **kw: object) -> Client:
    c = Client(connect=[svc.endpoint], timeout=2.0, **kw)  # type: ignore[arg-type]
    wait_for(lambda: len(c.replicas) == n_replicas, what="both replicas' tokens")
    return c


def stored(c: Client, svc: Service) -> int:
    return next(s.obstacles for s in c.status() if s.replica == svc.zid)


def test_an_ingest_a_replica_refuses_is_not_acknowledged(service, open_session) -> None:
    with fake_replica(open_session, service, {KEYS.ingest: refuse}) as (zid, asked):
        with client_of(service, 2, retries=1) as c:
            with pytest.raises(Overloaded) as refused:
                c.ingest(request())
            assert len(asked) == 2  # asked again before giving up
            assert f"stored by replica {service.zid}, not by {zid}" in refused.value.message
            assert stored(c, service) == 1  # what was stored stays stored (a retry is harmless)


def test_a_replica_that_refuses_once_is_asked_again(service, open_session) -> None:
    def flaky(query: zenoh.Query, n: int) -> None:
        if n == 0:
            refuse(query, n)
        else:
            query.reply(KEYS.ingest, codec.encode(IngestReply(accepted=3)))

    with fake_replica(open_session, service, {KEYS.ingest: flaky}) as (_, asked):
        with client_of(service, 2) as c:
            reply = c.ingest(request())
            assert (reply.accepted, reply.rejected, len(asked)) == (3, [], 2)
            assert reply.duplicates == 0  # the real replica's retry counted its duplicates


def test_a_silent_live_replica_times_the_ingest_out(service, open_session) -> None:
    def silent(query: zenoh.Query, n: int) -> None:
        pass  # finished without a reply, as a replica whose handler died

    with fake_replica(open_session, service, {KEYS.ingest: silent}) as (zid, asked):
        with client_of(service, 2, retries=1) as c:
            with pytest.raises(Timeout, match=f"not by {zid} \\(no answer\\)"):
                c.ingest(request())
            assert len(asked) == 2


def test_replicas_that_disagree_report_what_every_one_stored(service, open_session) -> None:
    def rejects_first(query: zenoh.Query, n: int) -> None:
        reason = Rejection(index=0, code="invalid_request", message="older than t=5.0")
        reply = IngestReply(accepted=2, rejected=[reason])
        query.reply(KEYS.ingest, codec.encode(reply))

    with fake_replica(open_session, service, {KEYS.ingest: rejects_first}) as (zid, _):
        with client_of(service, 2) as c:
            reply = c.ingest(request())
    assert reply.accepted == 2
    assert [(r.index, r.message) for r in reply.rejected] == [
        (0, f"older than t=5.0 (replica {zid})")
    ]


def test_a_tube_comes_from_the_replica_that_tracks_it(service, open_session) -> None:
    def unknown(query: zenoh.Query, n: int) -> None:
        message = "obstacle 'car' is not tracked"
        query.reply_err(codec.encode(Error(code="unknown_obstacle", message=message)))

    def acknowledge(query: zenoh.Query, n: int) -> None:
        query.reply(KEYS.ingest, codec.encode(IngestReply(accepted=3)))

    answers = {KEYS.all_tubes: unknown, KEYS.ingest: acknowledge}
    with fake_replica(open_session, service, answers) as (_, asked):
        with client_of(service, 2) as c:
            c.ingest(request())
            tube = c.tube("car")
            assert tube.obstacle == "car" and tube.version >= 1
            assert KEYS.all_tubes in asked  # asked too, and its refusal did not win
            with pytest.raises(UnknownObstacle):
                c.tube("bus")  # no replica tracks it: the refusal is the answer


def test_a_check_goes_on_past_two_replicas_that_say_ask_elsewhere(service, open_session) -> None:
    """With two unsynced replicas asked first, the round stopped after the second one's
    refusal and raised it, though the third (synced) was never asked: one check in three."""

    def unsynced(query: zenoh.Query, n: int) -> None:
        refusal = Error(
            code="insufficient_data",
            message="not synced",
            details={"synced": False, "retry_elsewhere": True},
        )
        query.reply_err(codec.encode(refusal))

    with client_of(service, 1) as c:
        c.ingest(request())  # before the fake replicas appear: they store nothing
    s1, s2 = (open_session(connect=[service.endpoint]) for _ in range(2))
    fakes = []
    for s in (s1, s2):
        zid = str(s.info.zid())
        fakes.append(s.liveliness().declare_token(KEYS.replica(zid)))
        fakes.append(s.declare_queryable(KEYS.replica_check(zid), lambda q: _answer(q, unsynced)))
    try:
        with client_of(service, 3) as c:
            req = CheckRequest(trajectories=candidates(), safety_distance=2.0)
            for _ in range(6):  # round robin: every order of the three comes up
                assert len(c.check(req).results) == 2
    finally:
        for f in fakes:
            f.undeclare()


def _answer(query: zenoh.Query, answer: Callable[[zenoh.Query, int], None]) -> None:
    with query:
        answer(query, 0)
