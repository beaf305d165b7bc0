"""Reading a query's selector: its parameters, reply encoding and payload.

A parameter nobody reads is refused, not ignored: ignored, ``kapa=3`` would
give a tube at the default κ and a check's ``?kappa=3`` a verdict at κ = 2
(docs/protocol.md#tubes-and-selector-parameters).
"""

from __future__ import annotations

import re

import zenoh

from tubecast.schemas import InvalidRequest, codec

REPLY_ENCODINGS = {
    "json": codec.JSON,
    codec.JSON: codec.JSON,
    "msgpack": codec.MSGPACK,
    codec.MSGPACK: codec.MSGPACK,
}
"""What ``?encoding=`` may ask for, and the encoding each names."""

_NUMBER = re.compile(r"[+-]?(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][+-]?[0-9]+)?")
"""A number in a selector parameter: JSON's, with an optional + and bare dot allowed."""


def payload(query: zenoh.Query) -> bytes:
    """The request's bytes; a payload-less query to a key that needs one is refused."""
    if query.payload is None:
        raise InvalidRequest("payload: this key expects a request payload")
    return query.payload.to_bytes()


def request_encoding(query: zenoh.Query) -> str:
    """The media type the request's payload is in."""
    return codec.request_media_type(query.encoding)


def reply_encoding(query: zenoh.Query) -> str:
    """The request's encoding; for payload-less gets, ``?encoding=json`` may ask for JSON."""
    if query.payload is not None:
        return codec.media_type(query.encoding)
    asked = query.parameters.get("encoding")
    return REPLY_ENCODINGS.get(asked or "", codec.MSGPACK)


def check_parameters(query: zenoh.Query, what: str, allowed: tuple[str, ...]) -> None:
    """Refuse the selector parameters a query does not take, or gives twice, and an
    ``encoding`` it cannot name. Names starting with "_" are zenoh's own (``_time``,
    ``_anyke``). ``what`` names the route in the message."""
    text = str(query.parameters)
    if not text:  # the common case, a check's: nothing to parse
        return
    names = [kv.split("=", 1)[0] for kv in text.split(";") if kv]
    unknown = [k for k in names if k not in allowed and not k.startswith("_")]
    if unknown:
        listed = ", ".join(map(repr, unknown))
        if not allowed:
            raise InvalidRequest(
                f"{what} parameters {listed} unknown: {what} takes none (its options are "
                "fields of the request, and its reply is in the request's encoding)"
            )
        raise InvalidRequest(f"{what} parameters {listed} unknown: expected " + ", ".join(allowed))
    twice = sorted({k for k in names if names.count(k) > 1})
    if twice:  # the first of `kappa=3;kappa=500` would win, silently
        raise InvalidRequest(f"{what} parameters {', '.join(map(repr, twice))} given twice")
    asked = query.parameters.get("encoding")
    if asked is not None and asked not in REPLY_ENCODINGS:
        raise InvalidRequest(
            f"encoding: expected {' or '.join(REPLY_ENCODINGS)}, got {asked!r}",
            details={"supported": list(REPLY_ENCODINGS)},
        )


def float_param(params: zenoh.Parameters, name: str) -> float | None:
    """A finite number, or None when absent; a bare name or a non-number is refused."""
    raw = params.get(name)
    if raw is None:
        return None
    if raw == "":  # a bare `kappa` would be a tube at the default κ
        raise InvalidRequest(f"{name}: expected a number, got nothing")
    if not _NUMBER.fullmatch(raw):  # float() alone also reads "1_000", " 2" and "infinity"
        raise InvalidRequest(f"{name}: expected a number, got {raw!r}")
    value = float(raw)
    if value != value or value in (float("inf"), float("-inf")):
        raise InvalidRequest(f"{name}: expected a finite number, got {raw!r}")
    return value
