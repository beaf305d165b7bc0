"""Hostile input over the wire: every query gets a coded reply, the service keeps serving."""

from __future__ import annotations

import json
import math

import msgpack
import zenoh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tests.conftest import wait_for
from tests.integration.test_service import candidates, client, feed
from tubecast.schemas import ERROR_CODES, CheckRequest, CheckResult, Error, codec

KEYS = [
    "tubecast/@v1/check",
    "tubecast/@v1/ingest",
    "tubecast/@v1/obstacles/car/tube",
    "tubecast/@v1/obstacles/ghost/tube",
    "tubecast/@v1/obstacles/*/tube",
    "tubecast/@v1/obstacles/a..b/tube",
    "tubecast/@v1/obstacles/c$*/tube",
    "tubecast/@v1/obstacles/**",
    "tubecast/@v1/status",
    "tubecast/@v1/state",
    "tubecast/@v2/check",
]
scalars = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-(2**63), 2**63 - 1),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=20),
    st.binary(max_size=20),
)
junk = st.recursive(
    scalars,
    lambda inner: (
        st.lists(inner, max_size=6) | st.dictionaries(st.text(max_size=12), inner, max_size=6)
    ),
    max_leaves=30,
)
# messages that look almost right: real field names with junk values
near_miss = st.fixed_dictionaries(
    {
        "trajectories": st.one_of(
            junk,
            st.lists(
                st.fixed_dictionaries(
                    {
                        "kind": st.sampled_from(["waypoints", "bernstein", "ppoly", "*"]),
                        "t": junk,
                        "position": junk,
                        "t0": junk,
                        "t1": junk,
                        "control_points": junk,
                        "breakpoints": junk,
                        "x": junk,
                        "y": junk,
                    }
                ),
                max_size=3,
            ),
        ),
        "safety_distance": st.one_of(st.floats(allow_nan=True), junk),
        "obstacles": st.one_of(
            st.none(),
            st.lists(st.sampled_from(["car", "a*", "$x", "a/b", "..", "ghost"]), max_size=3),
        ),
        "observations": junk,
    }
)


def encode(data, as_json: bool) -> bytes:
    if as_json:
        return json.dumps(data, default=repr, allow_nan=True).encode()
    return msgpack.packb(data, use_bin_type=True, default=repr)


def assert_coded(replies: list[zenoh.Reply], key: str) -> None:
    assert replies, f"silence on {key}"
    for r in replies:
        if r.err is not None:
            err = codec.decode(Error, r.err.payload.to_bytes(), codec.media_type(r.err.encoding))
            assert err.code in ERROR_CODES and err.message


def test_fuzzed_queries_all_get_coded_replies(service, open_session) -> None:
    s = open_session(connect=[service.endpoint])
    with client(service) as c:
        feed(c, ["car"])
    wait_for(lambda: bool(list(s.get("tubecast/@v1/status", timeout=2.0))), what="the service")
    sent = [0]

    @settings(
        max_examples=250,
        deadline=None,
        suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
    )
    @given(
        key=st.sampled_from(KEYS),
        raw=st.one_of(st.binary(max_size=200), junk, near_miss),
        as_json=st.booleans(),
    )
    def fuzz(key, raw, as_json) -> None:
        payload = raw if isinstance(raw, bytes) else encode(raw, as_json)
        enc = zenoh.Encoding.APPLICATION_JSON if as_json else zenoh.Encoding("application/msgpack")
        assert_coded(list(s.get(key, payload=payload, encoding=enc, timeout=5.0)), key)
        sent[0] += 1

    fuzz()
    # oversized and huge inputs
    big = [{"t": [0.0, 1.0], "position": [[0, 0]] * 300_000, "kind": "waypoints"}]
    for payload in (
        b"\x92" + b"\xcb" + b"\x00" * 8,
        msgpack.packb({"trajectories": big}),
        b"[" * 100_000,
        msgpack.packb([math.nan] * 600_000),
    ):
        assert_coded(list(s.get("tubecast/@v1/check", payload=payload, timeout=10.0)), "big")
    for key in ("tubecast/@v1/obstacles/a..b/observation", "tubecast/@v1/obstacles/x/observation"):
        s.put(key, b"\xff\xfe garbage")  # bad puts: counted and dropped
    # still serving, still correct
    with client(service) as c:
        req = CheckRequest(trajectories=candidates(), safety_distance=2.0, obstacles=["car"])
        assert isinstance(c.check(req), CheckResult)
        wait_for(
            lambda: c.status()[0].counters.get("observations.rejected", 0) >= 1,
            what="the bad put to be counted",
        )
        errors = {k: v for k, v in c.status()[0].counters.items() if k.startswith("errors.")}
    assert sent[0] >= 250
    print(f"\n[fuzz] {sent[0]} fuzzed queries, all coded; errors by code: {errors}")
