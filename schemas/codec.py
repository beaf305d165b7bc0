"""Encoding of wire models: msgpack (default) or JSON, chosen by zenoh encoding string."""

from __future__ import annotations

import json
from typing import Any, Final, TypeVar

import msgpack
import msgspec
import pydantic_core
from pydantic import BaseModel, ValidationError

from .errors import InvalidRequest, TooLarge
from .models import RequestModel
from .results import Result

MSGPACK: Final = "application/msgpack"
JSON: Final = "application/json"
MAX_PAYLOAD_BYTES: Final = 4 * 1024 * 1024
"""Largest payload the service decodes; bigger ones are ``too_large``."""

M = TypeVar("M", bound=BaseModel)
D = TypeVar("D", bound=BaseModel | Result)


def media_type(encoding: object | None) -> str:
    """Normalise a zenoh ``Encoding`` (or string, or None) to ``MSGPACK`` or ``JSON``.

    Anything that is not JSON is treated as msgpack, the protocol default.
    """
    text = "" if encoding is None else str(encoding)
    return JSON if text.split(";")[0].strip() in (JSON, "text/json") else MSGPACK


MSGPACK_ALIASES: Final = (
    "",
    "zenoh/bytes",
    MSGPACK,
    "application/x-msgpack",
    "application/octet-stream",
)
"""Encodings read as msgpack: zenoh's default (none given), msgpack's names, raw bytes."""


def request_media_type(encoding: object | None) -> str:
    """``media_type`` of a request's payload, refusing an encoding that names another format.

    A payload sent as ``text/plain`` (often JSON) is refused by its encoding's name, not
    as "not valid msgpack", which would send its author looking in the wrong place.
    """
    text = "" if encoding is None else str(encoding).split(";")[0].strip()
    if text in MSGPACK_ALIASES or media_type(text) == JSON:
        return media_type(text)
    raise InvalidRequest(
        f"encoding {text!r} is not one tubecast reads: send {MSGPACK} (the default) or {JSON}",
        details={"encoding": text, "supported": [MSGPACK, JSON]},
    )


def dumps(data: Any, encoding: str = MSGPACK) -> bytes:
    """Serialise plain data (dicts, lists, numbers, strings); non-finite floats raise.

    JSON goes through pydantic's serializer (faster than the json module; see
    docs/performance.md), which would write NaN and Infinity as bare constants: when
    those appear, even inside a string, the json module decides (and raises on a real one).
    """
    if encoding == JSON:
        out = pydantic_core.to_json(data)
        if b"NaN" in out or b"Infinity" in out:
            return json.dumps(data, separators=(",", ":"), allow_nan=False).encode()
        return out
    return msgpack.packb(data, use_bin_type=True)


def check_size(size: int, cap: int = MAX_PAYLOAD_BYTES) -> None:
    """``TooLarge`` for a payload of ``size`` bytes over ``cap``."""
    if size > cap:
        raise TooLarge(
            f"payload of {size} bytes exceeds the cap of {cap} bytes",
            details={"bytes": size, "cap": cap},
        )


_REPLY_DECODER: Final = msgspec.msgpack.Decoder()
"""msgspec's msgpack parser, for replies: faster than msgpack's (docs/performance.md); it
refuses bad bytes, trailing and truncated ones as msgpack does (its ``DecodeError`` is a
``ValueError``)."""


def loads(
    payload: bytes,
    encoding: str = MSGPACK,
    cap: int | None = MAX_PAYLOAD_BYTES,
    *,
    strict_keys: bool = True,
) -> Any:
    """Parse bytes into plain data; every failure is ``InvalidRequest`` or ``TooLarge``.

    ``cap`` bounds what the service decodes; a client reading a service's reply passes
    None (64 candidates against 4,096 obstacles answer in tens of MB). ``strict_keys``
    False parses msgpack with msgspec, which reads map keys that are not strings (msgpack
    refuses them), leaving them to pydantic: for replies, whose keys are the service's.
    """
    if cap is not None:
        check_size(len(payload), cap)
    try:
        if encoding == JSON:
            return json.loads(payload)
        if not strict_keys:
            return _REPLY_DECODER.decode(payload)
        return msgpack.unpackb(payload, raw=False, strict_map_key=True)
    except (ValueError, TypeError, msgpack.ExtraData, msgpack.FormatError, msgpack.StackError) as e:
        kind = "JSON" if encoding == JSON else "msgpack"
        why = str(e) or type(e).__name__  # msgpack's FormatError (byte 0xc1) has no message
        raise InvalidRequest(f"payload is not valid {kind}: {why}") from None
    except RecursionError:  # the json module parses nesting by recursion
        raise InvalidRequest("payload is nested too deeply") from None


def encode(model: BaseModel | Result, encoding: str = MSGPACK) -> bytes:
    """Serialise a wire model or a result (``None`` fields are dropped).

    JSON goes straight through pydantic's serializer (no intermediate dicts), a result
    through msgspec's. A request that cannot be written (a field it does not define,
    nested hundreds deep: such fields are kept and sent) is ``InvalidRequest``.
    """
    if isinstance(model, Result):
        return msgspec.json.encode(model) if encoding == JSON else msgspec.msgpack.encode(model)
    try:
        if encoding == JSON:
            return model.model_dump_json(exclude_none=True).encode()
        return dumps(model.model_dump(mode="json", exclude_none=True), encoding)
    except ValueError as e:  # pydantic's and msgpack's depth limits, non-finite floats
        if not isinstance(model, RequestModel):
            raise  # a reply that cannot be written is the service's fault, not the caller's
        raise InvalidRequest(f"{type(model).__name__} cannot be encoded: {e}") from None


def validate(model: type[M], data: Any) -> M:
    """Validate plain data as ``model``; failures name the field: ``InvalidRequest``."""
    try:
        return model.model_validate(data)
    except ValidationError as e:
        raise InvalidRequest(describe(e, model.__name__), details={"errors": _errors(e)}) from None


def decode(
    model: type[D],
    payload: bytes,
    encoding: str = MSGPACK,
    cap: int | None = MAX_PAYLOAD_BYTES,
    *,
    strict_keys: bool = True,
) -> D:
    """Parse and validate ``payload`` as ``model`` (``cap`` and ``strict_keys`` as in
    ``loads``).

    JSON is parsed by pydantic itself (one pass, no intermediate objects); a result type
    (``results.Result``) by msgspec into it, with every key a field name, so a string.
    """
    if issubclass(model, Result):
        if cap is not None:
            check_size(len(payload), cap)
        return _decode_result(model, payload, encoding)  # type: ignore[return-value]
    if encoding != JSON:
        return validate(model, loads(payload, encoding, cap, strict_keys=strict_keys))
    if cap is not None and len(payload) > cap:
        loads(payload, encoding, cap)  # raises TooLarge
    try:
        return model.model_validate_json(payload)
    except ValidationError as e:
        if e.errors()[0]["type"] == "json_invalid":
            raise InvalidRequest(f"payload is not valid JSON: {e.errors()[0]['msg']}") from None
        raise InvalidRequest(describe(e, model.__name__), details={"errors": _errors(e)}) from None


def decode_reply(model: type[D], payload: bytes, encoding: str = MSGPACK) -> D:
    """``decode`` of a service's reply: no size cap (64 candidates against 4,096 obstacles
    answer in tens of MB), parsed by msgspec.

    One difference from ``decode`` of a pydantic model: msgspec reads map keys that are
    not strings, which msgpack refuses, and leaves them to pydantic, which refuses one
    where it types the keys (``Error.details``) and ignores one where it would ignore an
    unknown field. Requests keep ``strict_keys``: their keys are the caller's, refused
    when not strings. A result type refuses such a key either way."""
    return decode(model, payload, encoding, cap=None, strict_keys=False)


_RESULT_DECODERS: dict[tuple[type[Result], bool], Any] = {}
"""msgspec's typed decoders, one per result type and format, made when first used."""


def _decode_result(model: type[Result], payload: bytes, encoding: str) -> Result:
    json = encoding == JSON
    decoder = _RESULT_DECODERS.get((model, json))
    if decoder is None:
        decoder = (msgspec.json if json else msgspec.msgpack).Decoder(model)
        _RESULT_DECODERS[(model, json)] = decoder
    try:
        out: Result = decoder.decode(payload)
        out.check_ids()  # a ValueError, as msgspec's ValidationError is
    except msgspec.ValidationError as e:  # a subclass of DecodeError: first
        raise InvalidRequest(f"invalid {model.__name__}: {e}") from None
    except msgspec.DecodeError as e:
        kind = "JSON" if json else "msgpack"
        raise InvalidRequest(f"payload is not valid {kind}: {e}") from None
    except ValueError as e:
        raise InvalidRequest(f"invalid {model.__name__}: {e}") from None
    return out


def describe(error: ValidationError, title: str) -> str:
    """One line per failure: ``field.path: reason``."""
    parts = [f"{_loc(e['loc']) or '(root)'}: {e['msg']}" for e in error.errors()[:8]]
    more = error.error_count() - len(parts)
    tail = f" (+{more} more)" if more > 0 else ""
    return f"invalid {title}: " + "; ".join(parts) + tail


def _loc(loc: tuple[Any, ...]) -> str:
    return ".".join(str(p) for p in loc)


def _errors(error: ValidationError) -> list[dict[str, str]]:
    return [{"field": _loc(e["loc"]), "reason": e["msg"]} for e in error.errors()[:32]]
