"""The loopback fixture really carries queries between two sessions."""

from __future__ import annotations

import zenoh


def test_query_crosses_loopback(session_pair: tuple[zenoh.Session, zenoh.Session]) -> None:
    a, b = session_pair

    def handler(query: zenoh.Query) -> None:
        with query:
            query.reply(
                query.key_expr, b"pong:" + (query.payload.to_bytes() if query.payload else b"")
            )

    with a.declare_queryable("fixture/ping", handler):
        replies = list(b.get("fixture/ping", payload=b"hi", timeout=5.0))
    assert [r.ok.payload.to_bytes() for r in replies if r.ok] == [b"pong:hi"]
