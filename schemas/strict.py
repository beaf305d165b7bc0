"""Strict decoding of the write requests: msgspec mirrors first, the models for the rest.

A replica spends most of an acknowledged write validating its observations with
pydantic (docs/performance.md#hot-paths). The mirrors here read an
``IngestRequest``, ``Observation`` or ``Intention`` in one msgspec pass, and
accept only requests the pydantic models accept as they are, with the same
values: every bound of ``limits`` (``NaN`` and infinities fail them), the id
pattern, the list caps, and no field the models do not define. Anything else
(an unknown field to list as ignored, a value pydantic would coerce, any
error) is decoded again by the models, which say what is wrong exactly as
before. ``tests/unit/test_strict.py`` holds the two paths to the same results.
"""

from __future__ import annotations

from typing import Annotated, Any, Final, TypeVar, overload

import msgspec

from . import codec, models
from .keys import OBSTACLE_ID_PATTERN
from .limits import MAX_COORDINATE, MAX_INGEST_ITEMS, MAX_SPEED, MAX_TIME, MAX_VARIANCE

Id = Annotated[str, msgspec.Meta(pattern=OBSTACLE_ID_PATTERN)]
Time = Annotated[float, msgspec.Meta(ge=-MAX_TIME, le=MAX_TIME)]
Coordinate = Annotated[float, msgspec.Meta(ge=-MAX_COORDINATE, le=MAX_COORDINATE)]
Speed = Annotated[float, msgspec.Meta(ge=-MAX_SPEED, le=MAX_SPEED)]
Var = Annotated[float, msgspec.Meta(ge=0.0, le=MAX_VARIANCE)]
PositiveVar = Annotated[float, msgspec.Meta(gt=0.0, le=MAX_VARIANCE)]


class Mirror(msgspec.Struct, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """Base of the mirrors: a field the model does not define sends the request to it."""


class Observation(Mirror, frozen=True, kw_only=True):
    """``models.Observation``, strictly."""

    obstacle: Id | None = None
    t: Time
    position: tuple[Coordinate, Coordinate]
    velocity: tuple[Speed, Speed]
    position_variance: tuple[Var, Var] | None = None
    velocity_variance: tuple[Var, Var] | None = None
    category: Id | None = None


class Intention(Mirror, frozen=True, kw_only=True):
    """``models.Intention``, strictly."""

    obstacle: Id | None = None
    t: Time
    position: tuple[Coordinate, Coordinate]
    velocity: tuple[Speed, Speed]
    position_variance: tuple[PositiveVar, PositiveVar]
    velocity_variance: tuple[PositiveVar, PositiveVar]
    category: Id | None = None


class IngestRequest(Mirror, frozen=True, kw_only=True):
    """``models.IngestRequest``, strictly."""

    observations: Annotated[list[Observation], msgspec.Meta(max_length=MAX_INGEST_ITEMS)] = []
    intentions: Annotated[list[Intention], msgspec.Meta(max_length=MAX_INGEST_ITEMS)] = []


MIRRORS: Final[dict[type[models.RequestModel], type[Mirror]]] = {
    models.Observation: Observation,
    models.Intention: Intention,
    models.IngestRequest: IngestRequest,
}
"""Each model and its mirror."""

M = TypeVar("M", bound=models.RequestModel)

_DECODERS: Final = {
    (model, json): (msgspec.json if json else msgspec.msgpack).Decoder(mirror)
    for model, mirror in MIRRORS.items()
    for json in (False, True)
}


AnyObservation = models.Observation | Observation
AnyIntention = models.Intention | Intention
AnyIngestRequest = models.IngestRequest | IngestRequest


@overload
def decode(
    model: type[models.IngestRequest], payload: bytes, encoding: str = ...
) -> AnyIngestRequest: ...
@overload
def decode(model: type[M], payload: bytes, encoding: str = ...) -> M | Mirror: ...
def decode(model: type[M], payload: bytes, encoding: str = codec.MSGPACK) -> M | Mirror:
    """``codec.decode(model, payload, encoding)``: the mirror when it reads the payload,
    else the model (with its ``InvalidRequest`` or ``TooLarge``). Both carry the same
    fields and values; only a model has ``__pydantic_extra__``."""
    codec.check_size(len(payload))
    try:
        return _DECODERS[(model, encoding == codec.JSON)].decode(payload)
    except msgspec.DecodeError:  # ValidationError too: the model says what is wrong
        return codec.decode(model, payload, encoding)


@overload
def validate(model: type[models.Observation], data: Any) -> AnyObservation: ...
@overload
def validate(model: type[models.Intention], data: Any) -> AnyIntention: ...
@overload
def validate(model: type[M], data: Any) -> M | Mirror: ...
def validate(model: type[M], data: Any) -> M | Mirror:
    """``codec.validate(model, data)`` for plain data already parsed, mirror first."""
    try:
        return msgspec.convert(data, MIRRORS[model])
    except msgspec.ValidationError:
        return codec.validate(model, data)
