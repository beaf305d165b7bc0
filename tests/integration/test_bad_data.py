"""Data that cannot make a tube is refused where it enters, so one bad sensor cannot break
the fleet's checks; a reply that does not decode is the service's fault, not the caller's."""

from __future__ import annotations

import json
import math
import re
import time

import pytest
import zenoh

from tests.conftest import free_port, wait_for
from tests.integration.conftest import Service
from tests.integration.test_service import candidates, client, window
from tubecast.client import Client, zenoh_config
from tubecast.schemas import (
    CheckRequest,
    IngestReply,
    IngestRequest,
    Internal,
    InvalidRequest,
    PPolyTrajectory,
    WaypointsTrajectory,
    codec,
)

KEY = "tubecast/@v1/obstacles/glitch/observation"


def _put_json(s: zenoh.Session, key: str, data: object) -> None:
    _put(s, key, json.dumps(data).encode())


def _put(s: zenoh.Session, key: str, payload: bytes) -> None:
    """A JSON put the test counts on: blocking, not dropped when zenoh's queue is full
    (puts default to DROP; a loaded CI machine lost one)."""
    s.put(
        key,
        payload,
        encoding=zenoh.Encoding.APPLICATION_JSON,
        congestion_control=zenoh.CongestionControl.BLOCK,
    )


def test_an_observation_a_float_step_after_the_newest_breaks_nothing(
    service: Service, open_session
) -> None:
    """The review's case: t = 0.1 then nextafter(0.1) divided by a zero gap in the tube
    build, and every default check and tube query answered "internal" until it aged out."""
    s = open_session(connect=[service.endpoint])
    with client(service) as c:
        c.ingest(IngestRequest(observations=window("car")))
        rows = [{"t": t, "position": [50, 50], "velocity": [0, 0]} for t in (0.0, 0.1)]
        rows.append({"t": math.nextafter(0.1, 1.0), "position": [50, 50], "velocity": [0, 0]})
        _put_json(s, KEY, rows)
        wait_for(
            lambda: c.status()[0].counters["observations.rejected"] >= 1,
            what="the near-duplicate to be rejected",
        )
        counters = c.status()[0].counters
        assert counters["observations.accepted"] == 12  # car's 10 and glitch's first two
        assert counters["observations.rejected"] == 1
        result = c.check(CheckRequest(trajectories=candidates(), safety_distance=2.0))
        names = {o.obstacle for o in result.results[0].obstacles}
        assert names == {"car", "glitch"}
        tube = c.tube("glitch")
        assert (tube.as_of, tube.window) == (0.1, 2)


@pytest.mark.parametrize(
    ("field", "value"),
    [("velocity", [1e300, 0.0]), ("position", [1e160, 0.5]), ("t", 1e300)],
)
def test_values_past_the_bounds_are_refused_with_their_field(
    service: Service, field: str, value: object
) -> None:
    """Velocities near 1e155 overflowed to inf in every check of the obstacle; positions
    near 1e160 rounded a collision away (safe, at 2.5e150 m)."""
    rows = [o.model_dump(mode="json", exclude_none=True) for o in window("fast")]
    rows[-1][field] = value
    with client(service) as c, zenoh.open(c_config(service)) as s:
        # through the acknowledged write: that item alone is refused, naming its field
        replies = list(s.get("tubecast/@v1/ingest", payload=codec.dumps({"observations": rows})))
        reply = IngestReply.model_validate(codec.loads(replies[0].ok.payload.to_bytes()))
        assert reply.accepted == 9 and [r.index for r in reply.rejected] == [9]
        assert reply.rejected[0].code == "invalid_request"
        assert re.search(rf": {field}(\.\d)?: ", reply.rejected[0].message), reply.rejected[0]
        result = c.check(CheckRequest(trajectories=candidates(), safety_distance=2.0))
        assert all(math.isfinite(o.min_distance) for r in result.results for o in r.obstacles)


def _swing(h: float, kind: str):
    """One path two ways: from 0 back to 0 in ``h`` s, leaving at 1e6 m/s and coming back
    at it (its Bézier hull reaches 1e6 · h / 3 m)."""
    if kind == "waypoints":
        return WaypointsTrajectory(
            t=[1.0, 1.0 + h], position=[[0, 0], [0, 0]], velocity=[[1e6, 0], [1e6, 0]]
        )
    x = [[2e6 / h**2], [-3e6 / h], [1e6], [0.0]]
    return PPolyTrajectory(breakpoints=[1.0, 1.0 + h], x=x, y=[[0.0]] * 4)


@pytest.mark.parametrize("kind", ["ppoly", "waypoints"])
def test_a_trajectory_that_leaves_the_bounds_is_refused_in_any_form(
    service: Service, kind: str
) -> None:
    """A ppoly with 1e200 coefficients overflowed; cubic Hermite waypoints could reach
    1e15 m. Both are held to their Bézier hull, so one path is judged alike."""
    huge = PPolyTrajectory(breakpoints=[1.0, 4.0], x=[[1e200], [0.0]], y=[[0.0], [0.0]])
    with client(service) as c:
        c.ingest(IngestRequest(observations=window("car")))
        with pytest.raises(InvalidRequest, match=r"trajectories\.0: expected a trajectory"):
            c.check(CheckRequest(trajectories=[huge], safety_distance=2.0, obstacles=["car"]))
        with pytest.raises(InvalidRequest, match=r"trajectories\.1: .*reach\w* 6\.67e\+09 m"):
            c.check(
                CheckRequest(
                    trajectories=[_swing(3.0, kind), _swing(2e4, kind)], safety_distance=2.0
                )
            )
        fine = c.check(CheckRequest(trajectories=[_swing(2e3, kind)], safety_distance=2.0))
        assert fine.results[0].obstacles[0].obstacle == "car"


def c_config(svc: Service) -> zenoh.Config:
    return zenoh_config(mode="peer", connect=[svc.endpoint])


def test_deep_json_is_an_invalid_request(service: Service, open_session) -> None:
    s = open_session(connect=[service.endpoint])
    payload = b"[" * 100_000 + b"]" * 100_000
    replies = list(
        s.get(
            "tubecast/@v1/ingest",
            payload=payload,
            encoding=zenoh.Encoding.APPLICATION_JSON,
            timeout=10.0,
        )
    )
    assert len(replies) == 1 and replies[0].err is not None
    err = json.loads(replies[0].err.payload.to_bytes())
    assert err["code"] == "invalid_request" and "nested" in err["message"]
    _put_json(s, KEY, None)  # the put path goes through the same parser
    _put(s, KEY, payload)
    with client(service) as c:
        wait_for(
            lambda: c.status()[0].counters["observations.rejected"] >= 2,
            what="both bad puts to be counted",
        )


@pytest.mark.parametrize("key", ["tubecast/@v1/check", "tubecast/@v1/ingest"])
def test_a_payload_in_another_format_says_which_encodings_are_read(
    service: Service, open_session, key: str
) -> None:
    """JSON sent as text/plain was refused as "not valid msgpack"; the error names the
    encoding instead, and the aliases of msgpack and raw bytes are still read as msgpack."""
    s = open_session(connect=[service.endpoint])
    body = json.dumps({"observations": [], "trajectories": []}).encode()
    (reply,) = s.get(key, payload=body, encoding=zenoh.Encoding.TEXT_PLAIN, timeout=10.0)
    assert reply.err is not None
    err = codec.loads(reply.err.payload.to_bytes())
    assert err["code"] == "invalid_request"
    assert "'text/plain'" in err["message"] and "application/json" in err["message"]
    assert err["details"]["encoding"] == "text/plain"
    request = IngestRequest(observations=window("alias"))
    for encoding in ("application/x-msgpack", "application/octet-stream", None):
        extra = {} if encoding is None else {"encoding": zenoh.Encoding(encoding)}
        (reply,) = s.get(
            "tubecast/@v1/ingest", payload=codec.encode(request), timeout=10.0, **extra
        )
        assert reply.ok is not None, encoding
        assert codec.loads(reply.ok.payload.to_bytes())["accepted"] in (0, 10)


def test_a_key_whose_id_ends_in_a_newline_is_refused(service: Service, open_session) -> None:
    # Python's ``$`` matches before a final newline: "abc\n" got in through the key and then
    # broke every default check of every Client (its reply failed the client's own schema)
    s = open_session(connect=[service.endpoint])
    rows = [o.model_dump(mode="json", exclude={"obstacle"}) for o in window("x")]
    _put_json(s, "tubecast/@v1/obstacles/abc\n/observation", rows)
    _put_json(s, "tubecast/@v1/obstacles/ok/observation", rows)
    with client(service) as c:
        wait_for(lambda: c.status()[0].obstacles >= 1, what="the good put to be stored")
        wait_for(
            lambda: c.status()[0].counters["observations.rejected"] >= 1,
            what="the put under the bad key to be rejected",
        )
        assert c.status()[0].obstacles == 1
        result = c.check(CheckRequest(trajectories=candidates(), safety_distance=2.0))
        assert [o.obstacle for o in result.results[0].obstacles] == ["ok"]


def test_an_intention_naming_another_obstacle_is_refused(service: Service, open_session) -> None:
    s = open_session(connect=[service.endpoint])
    intention = {
        "obstacle": "B",
        "t": 3.0,
        "position": [30.0, 0.0],
        "velocity": [10.0, 0.0],
        "position_variance": [1.0, 1.0],
        "velocity_variance": [1.0, 1.0],
    }
    _put_json(s, "tubecast/@v1/obstacles/A/intention", intention)
    with client(service) as c:
        wait_for(
            lambda: c.status()[0].counters["intentions.rejected"] >= 1,
            what="the mismatched intention to be rejected",
        )
        assert c.status()[0].counters["intentions.accepted"] == 0
        assert c.status()[0].obstacles == 0


@pytest.mark.parametrize(
    "payload",
    [
        codec.dumps({"results": [{"trajectory": 0, "safe": "maybe"}]}),
        codec.dumps({"results": []}) + b"\x00",  # trailing bytes
        b"\xc1",  # msgpack's one unused byte
    ],
    ids=["wrong-model", "trailing-bytes", "not-msgpack"],
)
def test_a_reply_that_does_not_decode_is_internal_not_invalid_request(
    open_session, payload: bytes
) -> None:
    """A broken (or impostor) service is not the caller's ``invalid_request``."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    s = open_session(listen=[ep])

    def answer(q: zenoh.Query) -> None:
        with q:
            q.reply(q.key_expr, payload)

    with s.declare_queryable("tubecast/@v1/check", answer):
        with Client(connect=[ep], timeout=2.0, retries=0) as c:
            wait_for(lambda: any(True for _ in c.session.info.peers_zid()), what="peers")
            with pytest.raises(Internal, match="not a valid CheckResult"):
                c.check(CheckRequest(trajectories=candidates(), safety_distance=2.0))


def test_a_check_past_the_work_cap_is_too_large_and_the_service_serves_on(spawn) -> None:
    """One request must not hold the check worker for minutes (64 candidates × 1,024 pieces
    against 4,096 obstacles would take ≈ 14): past ``--max-check-work`` it is too_large."""
    from tubecast.schemas import TooLarge, WaypointsTrajectory

    svc = spawn("--max-check-work", "100")
    t = [1.0 + 0.05 * k for k in range(61)]  # 60 pieces
    long = WaypointsTrajectory(t=t, position=[[x, 0.0] for x in range(61)])
    with client(svc) as c:
        c.ingest(IngestRequest(observations=window("car") + window("bus")))
        with pytest.raises(TooLarge, match="120 candidate pieces × obstacles") as e:
            c.check(CheckRequest(trajectories=[long], safety_distance=2.0))
        assert e.value.details == {"work": 120, "cap": 100}
        one = c.check(CheckRequest(trajectories=[long], safety_distance=2.0, obstacles=["car"]))
        assert [o.obstacle for o in one.results[0].obstacles] == ["car"]
        st = c.status()[0]
        assert st.counters["errors.too_large"] == 1
        print(f"\n[oversized] the long check took {st.latency_ms['max']:.0f} ms in the service")


def test_a_reply_past_the_request_cap_still_decodes(open_session) -> None:
    """The 4 MB cap bounds what the service decodes: a check of 64 × 600 answers 9 MB, and
    the client called that "internal" (before, ``too_large``)."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    s = open_session(listen=[ep])
    row = {
        "obstacle": "o",
        "version": 1,
        "collision": False,
        "intervals": [],
        "box_intervals": [],
        "axis_intervals": {"x": [[1.0, 2.0]], "y": []},
        "min_distance": 3.0,
        "min_distance_time": 1.5,
    }
    result = {"results": [{"trajectory": 0, "safe": True, "obstacles": [row] * 40_000}]}
    payload = codec.dumps(result)
    assert len(payload) > codec.MAX_PAYLOAD_BYTES

    def answer(q: zenoh.Query) -> None:
        with q:
            q.reply(q.key_expr, payload)

    with s.declare_queryable("tubecast/@v1/check", answer):
        with Client(connect=[ep], timeout=10.0, retries=0) as c:
            wait_for(lambda: any(True for _ in c.session.info.peers_zid()), what="peers")
            got = c.check(CheckRequest(trajectories=candidates(), safety_distance=2.0))
    assert len(got.results[0].obstacles) == 40_000


def test_an_oversized_payload_is_refused_before_it_waits_in_a_lane(spawn, open_session) -> None:
    """The size was checked only once a worker took the query: behind a long check, twenty
    payloads of 50 MB waited in the lane and held 1 GB, which stayed after they were refused.
    Now one is refused on arrival, while the check that holds the worker is still running."""
    import threading

    svc = spawn()
    t = [1.0 + 3.0 * k / 1024 for k in range(1025)]
    long = WaypointsTrajectory(t=t, position=[[0.03 * k, 0.0] for k in range(1025)])
    names = [f"o{i}" for i in range(20)]
    with client(svc, timeout=60.0, retries=0) as c:  # the long check, on a loaded machine
        c.ingest(IngestRequest(observations=[o for n in names for o in window(n)]))
        busy: list[object] = []
        request = CheckRequest(trajectories=[long] * 64, safety_distance=2.0, obstacles=names)
        worker = threading.Thread(target=lambda: busy.append(c.check(request)))
        s = open_session(connect=[svc.endpoint])
        worker.start()
        try:
            time.sleep(0.3)  # the long check has reached the worker (it takes about a second)
            replies = list(
                s.get(
                    "tubecast/@v1/check",
                    payload=b"\x00" * (codec.MAX_PAYLOAD_BYTES + 1),
                    encoding=zenoh.Encoding("application/msgpack"),
                    timeout=30.0,
                )
            )
            done = c.status()[0].counters["checks"]  # 0: the long check is still running
        finally:
            worker.join(60.0)
        error = codec.loads(replies[0].err.payload.to_bytes())
        assert error["code"] == "too_large" and error["details"]["cap"] == codec.MAX_PAYLOAD_BYTES
        assert done == 0, "the oversized query waited for the check ahead of it"
        assert busy and len(busy[0].results) == 64  # the long check was answered too
        st = c.status()[0]
        assert st.counters["errors.too_large"] == 1
        print(f"\n[oversized] the long check took {st.latency_ms['max']:.0f} ms in the service")
