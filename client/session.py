"""A client's zenoh session: its options checked, opened, guarded, and let go of.

A client opens its own session unless it is given one; either way, ``Guard`` says
whether it may still be used, and ``release`` lets go of what the client declared
on it (at ``close()``, or at exit for a client never closed).
"""

from __future__ import annotations

import json
import threading
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import zenoh

from tubecast.schemas import TransportError, codec

from .config import DEFAULT_ENDPOINT, file_endpoints, zenoh_config, zenoh_message
from .publishers import PublisherPool

MAX_TIMEOUT = 1e6
"""Largest per-try timeout a Client takes, s (zenoh refuses an infinite one)."""
ZENOH_OPEN_TIMEOUT_MS = 10_000
"""zenoh's default ``transport/unicast/open_timeout``: a config that leaves it gets ours."""

_IP_PROTOCOLS = ("tcp/", "udp/", "tls/", "quic/", "ws/")


def check_options(encoding: str, timeout: float) -> None:
    """``ValueError`` for an encoding the codec lacks, or a timeout zenoh cannot keep."""
    if encoding not in (codec.MSGPACK, codec.JSON):
        raise ValueError(f"expected encoding {codec.MSGPACK!r} or {codec.JSON!r}, got {encoding!r}")
    if not 0 < timeout <= MAX_TIMEOUT:  # zenoh fails every query whose timeout is inf
        raise ValueError(f"expected a timeout in (0, {MAX_TIMEOUT:g}] s, got {timeout!r}")


def check_endpoints(connect: Sequence[str], listen: Sequence[str]) -> None:
    """``ValueError`` for endpoints zenoh would take but never reach."""
    for name, value in (("connect", connect), ("listen", listen)):
        if isinstance(value, str):  # iterated, it would be one endpoint per character
            raise ValueError(f"expected a list of {name} endpoints, got {value!r}")
        for endpoint in value:
            check_endpoint(name, endpoint)


def check_endpoint(name: str, endpoint: str) -> None:
    """A ``host:port`` endpoint without its port (or with a word for it) opens without
    complaint, and only the first query fails, as "no replica", seconds later."""
    if not isinstance(endpoint, str):
        raise ValueError(f"expected {name} endpoints as strings, got {endpoint!r}")
    locator = endpoint.split("#", 1)[0].split("?", 1)[0]
    if locator.startswith(_IP_PROTOCOLS):
        port = locator.rsplit(":", 1)[-1] if ":" in locator.split("/", 1)[1] else ""
        if not port.isdigit() or locator.endswith("]"):
            raise ValueError(
                f"expected a {name} endpoint like tcp/127.0.0.1:7447 (host and port), "
                f"got {endpoint!r}"
            )


def default_connect(
    connect: Sequence[str], listen: Sequence[str], config: str | Path | zenoh.Config | None
) -> Sequence[str]:
    """Where a client connects: ``connect``, or ``DEFAULT_ENDPOINT`` when nothing says."""
    if not connect and not listen and config is None:
        return [DEFAULT_ENDPOINT]
    return connect


def whereabouts(connect: Sequence[str], namespace: str) -> str:
    """Where a client looks, for "nobody answered" messages ("" when it says nothing)."""
    where = f"; this client connects to {', '.join(connect)}" if connect else ""
    if namespace != "tubecast":
        where += f" (namespace {namespace!r})"
    return where


def open_session(
    mode: str,
    connect: Sequence[str],
    listen: Sequence[str],
    config: str | Path | zenoh.Config | None,
    timeout: float,
) -> zenoh.Session:
    """A client's own session: listening nowhere unless told to, and giving up a handshake
    with a peer that never answers (a hung replica) within ``timeout``, not zenoh's 10 s."""
    try:
        extra: dict[str, Any] = {}
        if not listen and file_endpoints(config)["listen"] is None:
            extra["listen/endpoints"] = []  # zenoh's peer default is every interface
        conf = zenoh_config(mode=mode, connect=connect, listen=listen, config=config, extra=extra)
        # zenoh's 10 s would hold open() and close() that long, whatever the timeout; a
        # config that sets another keeps it
        key = "transport/unicast/open_timeout"
        if json.loads(conf.get_json(key)) == ZENOH_OPEN_TIMEOUT_MS:
            conf.insert_json5(key, str(int(min(10.0, max(1.0, timeout)) * 1e3)))
        return zenoh.open(conf)
    except zenoh.ZError as e:  # a malformed endpoint, an unreadable config file
        where = f" with {config}" if isinstance(config, (str, Path)) else ""
        raise TransportError(f"cannot open a zenoh session{where}: {zenoh_message(e)}") from None


class Guard:
    """Whether a client may still use its session: ``closing`` is set by ``close()``, or
    by the release at exit of a client never closed; a session it was given may also be
    closed by its owner. Holds no reference to the client."""

    __slots__ = ("closing", "session")

    def __init__(self, session: zenoh.Session) -> None:
        self.session = session
        self.closing = threading.Event()

    def check(self) -> None:
        """``TransportError`` once the client or its session is closed."""
        if self.closing.is_set():
            raise TransportError("client is closed")
        if self.session.is_closed():  # a session it was given, closed by its owner
            raise TransportError("the client's zenoh session is closed")


def release(
    closing: threading.Event,
    publishers: PublisherPool,
    liveliness: Sequence[Any],
    session: zenoh.Session | None,
    quiet: bool = False,
) -> None:
    """Let go of what a client declared: by ``close``, or at exit or collection for one
    never closed (``quiet``: nobody to raise to). ``session`` is the client's own, or None.

    At exit other threads may still be using the client: setting ``closing`` first makes
    them see it closed, whatever they call next."""
    closing.set()
    publishers.release()
    try:
        try:
            for subscriber in liveliness:
                subscriber.undeclare()
        finally:
            if session is not None:  # it releases whatever is left declared on it
                session.close()
    except Exception:
        if not quiet:
            raise
