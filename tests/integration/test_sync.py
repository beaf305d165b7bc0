"""A starting replica recovers state before it serves checks (never "safe" out of ignorance)."""

from __future__ import annotations

import time

import zenoh

from tests.conftest import free_port, wait_for
from tests.integration.test_service import candidates, intention, window
from tubecast.client import Client
from tubecast.schemas import CheckRequest, CheckResult, IngestRequest, codec


def test_late_replica_syncs_plain_puts_from_a_peer(spawn, open_session) -> None:
    a = spawn()
    s = open_session(connect=[a.endpoint])
    with Client(connect=[a.endpoint], timeout=3.0) as c:
        wait_for(lambda: bool(c.replicas), what="replica a")
        for obs in window("plain"):  # plain puts: no publisher cache to recover them from
            s.put("tubecast/@v1/obstacles/plain/observation", codec.encode(obs))
        s.put("tubecast/@v1/obstacles/plain/intention", codec.encode(intention("plain")))
        wait_for(lambda: _tube_version(c, "plain") == 11, what="a to hold the puts")
        b = spawn("--connect", a.endpoint)
        wait_for(lambda: len(c.replicas) == 2, what="replica b")
        (st_b,) = [st for st in c.status() if st.replica == b.zid]
        assert st_b.synced and st_b.obstacles == 1
        assert st_b.counters["sync.observations"] == 10 and st_b.counters["sync.intentions"] == 1
        req = CheckRequest(trajectories=candidates(), safety_distance=2.0, obstacles=["plain"])
        via_a, via_b = (_check_on(s, c.keys.replica_check(r.zid), req) for r in (a, b))
        assert via_a == via_b and not via_a.results[0].safe


def test_late_replica_recovers_published_history(spawn) -> None:
    sensor_ep = f"tcp/127.0.0.1:{free_port()}"
    with Client(listen=[sensor_ep], timeout=3.0) as sensor:
        sensor.observe(window("cached"))  # advanced publisher: cached for late joiners
        sensor.set_intention(intention("cached"))
        b = spawn("--connect", sensor_ep)
        wait_for(lambda: bool(sensor.replicas), what="the late replica")
        wait_for(lambda: _tube_version(sensor, "cached") >= 11, what="history to be recovered")
        tube = sensor.tube("cached")
        assert tube.window == 10 and tube.intention_time == 3.0
        assert b.process.poll() is None


def _check_on(session: zenoh.Session, key: str, req: CheckRequest) -> CheckResult:
    """``req`` checked by the one replica whose check key is ``key``."""
    (reply,) = session.get(key, payload=codec.encode(req), timeout=5.0)
    assert reply.ok is not None, reply.err and reply.err.payload.to_bytes()
    return codec.decode_reply(CheckResult, reply.ok.payload.to_bytes())


def _tube_version(c: Client, name: str) -> int:
    try:
        return c.tube(name).version
    except Exception:
        return -1


def test_a_state_past_the_payload_cap_syncs_in_parts(spawn) -> None:
    """5,000 obstacles of 10 observations were one 4.4 MB state reply, past the 4 MB cap:
    the late replica (and the peer's own resync) refused it and served without the data."""
    from tubecast.schemas import IngestRequest

    a = spawn()
    names = [f"n{i}" for i in range(5000)]
    with Client(connect=[a.endpoint], timeout=30.0) as c:
        wait_for(lambda: bool(c.replicas), what="replica a")
        for k in range(0, len(names), 1000):
            batch = [o for n in names[k : k + 1000] for o in window(n)]
            assert c.ingest(IngestRequest(observations=batch)).accepted == len(batch)
        b = spawn("--connect", a.endpoint)
        wait_for(lambda: len(c.replicas) == 2, what="replica b")
        by_zid = {st.replica: st for st in c.status()}
        st_b = by_zid[b.zid]
        assert st_b.synced and st_b.obstacles == 5000, st_b
        assert st_b.counters["sync.peers"] >= 1 and st_b.counters["sync.failed"] == 0
        assert st_b.counters["sync.observations"] == 50_000

        def a_resynced() -> bool:  # from b, when b's token appears (its own part skipped)
            st_a = next(st for st in c.status() if st.replica == a.zid)
            assert st_a.synced and st_a.counters["sync.failed"] == 0, st_a.counters
            return st_a.counters.get("sync.peers", 0) >= 1

        wait_for(a_resynced, timeout=30, what="a's resync from b")


def _intentions(endpoints: list[str], open_session) -> dict[str, list[float]]:
    """Each replica's held intention position of "car", from its ``state`` reply."""
    import zenoh

    s = open_session(connect=endpoints)
    wait_for(lambda: len(list(s.info.peers_zid())) >= len(endpoints), what="the replicas")
    out = {}
    replies = s.get("tubecast/@v1/state", timeout=3.0, consolidation=zenoh.ConsolidationMode.NONE)
    for reply in replies:
        if reply.ok is not None:
            data = codec.loads(reply.ok.payload.to_bytes(), codec.media_type(reply.ok.encoding))
            held = data["obstacles"]["car"]["intention"]
            out[data["replica"]] = held[1] if held else None
    return out


def test_an_intention_replayed_from_a_cache_does_not_pass_a_newer_one(spawn, open_session) -> None:
    """A starting replica got the car's old intention from the publisher's cache, stamped it
    when it arrived, so it beat the newer one its peer had acknowledged, and the peer took
    the old one back at its next sync: both turned the car back to its old goal."""
    old = intention("car")
    new = old.model_copy(update={"position": (10.0, 20.0)})
    a = spawn()
    sensor_ep = f"tcp/127.0.0.1:{free_port()}"
    with Client(connect=[a.endpoint], listen=[sensor_ep], timeout=3.0) as c:
        wait_for(lambda: bool(c.replicas), what="replica a")
        c.ingest(IngestRequest(observations=window("car")))
        c.set_intention(old)  # a put: the client's publisher caches it
        wait_for(lambda: _intentions([a.endpoint], open_session) == {a.zid: [30.0, 0.0]})
        c.ingest(IngestRequest(intentions=[new]))  # acknowledged, and newer
        b = spawn("--connect", a.endpoint, "--connect", sensor_ep)
        wait_for(lambda: len(c.replicas) == 2, what="replica b")
        want = {a.zid: [10.0, 20.0], b.zid: [10.0, 20.0]}
        held = lambda: _intentions([a.endpoint, b.endpoint], open_session)  # noqa: E731
        wait_for(lambda: held() == want, timeout=30, what="the newer intention everywhere")
        # and it stays: b's history (the cached older put), its sync, a's resync
        end = time.monotonic() + 2.5
        while time.monotonic() < end:
            assert held() == want
