"""The loopback fixture really carries queries between two sessions."""

from __future__ import annotations

import zenoh

from tests.conftest import wait_for


def test_query_crosses_loopback(session_pair: tuple[zenoh.Session, zenoh.Session]) -> None:
    a, b = session_pair

    def handler(query: zenoh.Query) -> None:
        with query:
            query.reply(
                query.key_expr, b"pong:" + (query.payload.to_bytes() if query.payload else b"")
            )

    got: list[bytes] = []

    def answered() -> bool:
        replies = b.get("fixture/ping", payload=b"hi", timeout=2.0)
        got[:] = [r.ok.payload.to_bytes() for r in replies if r.ok]
        return bool(got)

    # The declaration takes a moment to reach the other peer: an empty reply list
    # until then is exactly the "retryable" case clients must handle.
    with a.declare_queryable("fixture/ping", handler):
        wait_for(answered, what="the queryable to be reachable")
    assert got == [b"pong:hi"]
