"""Strict decoding of requests: msgspec mirrors first, the models for the rest.

A replica spends most of an acknowledged write, and a good part of a check's
overhead, validating the request with pydantic (docs/performance.md#hot-paths).
The mirrors here read an ``IngestRequest``, ``Observation``, ``Intention`` or
``CheckRequest`` in one msgspec pass, and accept only requests the pydantic
models accept as they are, with the same values: every bound of ``limits``
(``NaN`` and infinities fail them), the id pattern, the list caps, the models'
own rules (increasing times, shapes, ``kappa`` or ``confidence``), and no field
the models do not define. Anything else
(an unknown field to list as ignored, a value pydantic would coerce, any
error) is decoded again by the models, which say what is wrong exactly as
before. ``tests/unit/test_strict.py`` holds the two paths to the same results.
"""

from __future__ import annotations

from typing import Annotated, Any, ClassVar, Final, TypeVar, overload

import msgspec

from . import codec, models
from .keys import all_obstacle_ids
from .limits import (
    MAX_COORDINATE,
    MAX_DEGREE,
    MAX_INGEST_ITEMS,
    MAX_KAPPA,
    MAX_OBSTACLES_PER_CHECK,
    MAX_PIECES,
    MAX_SPEED,
    MAX_TIME,
    MAX_TRAJECTORIES,
    MAX_VARIANCE,
)
from .results import Finite

Id = Annotated[str, msgspec.Meta(min_length=1, max_length=64)]
"""An id, held to ``OBSTACLE_ID_PATTERN`` by ``_ids`` (``keys.all_obstacle_ids``)."""


class Refused(ValueError):
    """A model's own rule fails: the model decodes the request again and says why."""


def _ids(ids: list[str]) -> None:
    """``Refused`` unless every one of ``ids`` matches ``OBSTACLE_ID_PATTERN``."""
    if not all_obstacle_ids(ids):
        raise Refused


Time = Annotated[float, msgspec.Meta(ge=-MAX_TIME, le=MAX_TIME)]
Coordinate = Annotated[float, msgspec.Meta(ge=-MAX_COORDINATE, le=MAX_COORDINATE)]
Speed = Annotated[float, msgspec.Meta(ge=-MAX_SPEED, le=MAX_SPEED)]
Var = Annotated[float, msgspec.Meta(ge=0.0, le=MAX_VARIANCE)]
PositiveVar = Annotated[float, msgspec.Meta(gt=0.0, le=MAX_VARIANCE)]
Point = tuple[Coordinate, Coordinate]
Name = Annotated[str, msgspec.Meta(max_length=128)]
Times = Annotated[list[Time], msgspec.Meta(min_length=2, max_length=MAX_PIECES + 1)]
Rows = Annotated[list[list[Finite]], msgspec.Meta(min_length=1, max_length=MAX_DEGREE + 1)]


class Mirror(msgspec.Struct, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """Base of the mirrors: a field the model does not define sends the request to it."""


class Observation(Mirror, frozen=True, kw_only=True):
    """``models.Observation``, strictly; its ids are checked by ``decode`` and ``validate``
    (``_item_ids``), or by the request holding it."""

    obstacle: Id | None = None
    t: Time
    position: Point
    velocity: tuple[Speed, Speed]
    position_variance: tuple[Var, Var] | None = None
    velocity_variance: tuple[Var, Var] | None = None
    category: Id | None = None


class Intention(Mirror, frozen=True, kw_only=True):
    """``models.Intention``, strictly (its ids as ``Observation``'s)."""

    obstacle: Id | None = None
    t: Time
    position: Point
    velocity: tuple[Speed, Speed]
    position_variance: tuple[PositiveVar, PositiveVar]
    velocity_variance: tuple[PositiveVar, PositiveVar]
    category: Id | None = None


class IngestRequest(Mirror, frozen=True, kw_only=True):
    """``models.IngestRequest``, strictly."""

    observations: Annotated[list[Observation], msgspec.Meta(max_length=MAX_INGEST_ITEMS)] = []
    intentions: Annotated[list[Intention], msgspec.Meta(max_length=MAX_INGEST_ITEMS)] = []

    def __post_init__(self) -> None:
        for items in (self.observations, self.intentions):
            _ids([o.obstacle for o in items if o.obstacle is not None])
            _ids([o.category for o in items if o.category is not None])


def _item_ids(item: Observation | Intention) -> None:
    _ids([x for x in (item.obstacle, item.category) if x is not None])


def _increasing(values: list[float]) -> None:
    if models.first_not_increasing(values) is not None:
        raise Refused


class PPolyTrajectory(Mirror, frozen=True, kw_only=True, tag_field="kind", tag="ppoly"):
    """``models.PPolyTrajectory``, strictly."""

    kind: ClassVar[str] = "ppoly"
    name: Name | None = None
    breakpoints: Times
    x: Rows
    y: Rows

    def __post_init__(self) -> None:
        _increasing(self.breakpoints)
        m = len(self.breakpoints) - 1
        if any(len(row) != m for row in self.x) or any(len(row) != m for row in self.y):
            raise Refused


class BernsteinTrajectory(Mirror, frozen=True, kw_only=True, tag_field="kind", tag="bernstein"):
    """``models.BernsteinTrajectory``, strictly."""

    kind: ClassVar[str] = "bernstein"
    name: Name | None = None
    t0: Time
    t1: Time
    control_points: Annotated[list[Point], msgspec.Meta(min_length=1, max_length=MAX_DEGREE + 1)]

    def __post_init__(self) -> None:
        if not self.t1 > self.t0:
            raise Refused


class WaypointsTrajectory(Mirror, frozen=True, kw_only=True, tag_field="kind", tag="waypoints"):
    """``models.WaypointsTrajectory``, strictly."""

    kind: ClassVar[str] = "waypoints"
    name: Name | None = None
    t: Times
    position: Annotated[list[Point], msgspec.Meta(min_length=2, max_length=MAX_PIECES + 1)]
    velocity: (
        Annotated[list[tuple[Speed, Speed]], msgspec.Meta(max_length=MAX_PIECES + 1)] | None
    ) = None

    def __post_init__(self) -> None:
        _increasing(self.t)
        if len(self.position) != len(self.t):
            raise Refused
        if self.velocity is not None and len(self.velocity) != len(self.t):
            raise Refused


class CheckRequest(Mirror, frozen=True, kw_only=True):
    """``models.CheckRequest``, strictly."""

    trajectories: Annotated[
        list[PPolyTrajectory | BernsteinTrajectory | WaypointsTrajectory],
        msgspec.Meta(min_length=1, max_length=MAX_TRAJECTORIES),
    ]
    safety_distance: Annotated[float, msgspec.Meta(gt=0.0, le=MAX_COORDINATE)]
    kappa: Annotated[float, msgspec.Meta(gt=0.0, le=MAX_KAPPA)] | None = None
    confidence: Annotated[float, msgspec.Meta(gt=0.0, lt=1.0)] | None = None
    obstacles: (
        Annotated[list[Id], msgspec.Meta(min_length=1, max_length=MAX_OBSTACLES_PER_CHECK)] | None
    ) = None
    horizon: tuple[Time, Time] | None = None
    include_tubes: bool = False

    def __post_init__(self) -> None:
        if self.obstacles is not None:
            _ids(self.obstacles)
        if self.kappa is not None and self.confidence is not None:
            raise Refused
        if self.horizon is not None and not self.horizon[1] > self.horizon[0]:
            raise Refused


MIRRORS: Final[dict[type[models.RequestModel], type[Mirror]]] = {
    models.Observation: Observation,
    models.Intention: Intention,
    models.IngestRequest: IngestRequest,
    models.PPolyTrajectory: PPolyTrajectory,
    models.BernsteinTrajectory: BernsteinTrajectory,
    models.WaypointsTrajectory: WaypointsTrajectory,
    models.CheckRequest: CheckRequest,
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
AnyCheckRequest = models.CheckRequest | CheckRequest


def replace(request: AnyCheckRequest, **changes: Any) -> AnyCheckRequest:
    """``request`` with ``changes`` (unvalidated, as ``model_copy(update=...)``), a model or
    a mirror alike."""
    if isinstance(request, Mirror):
        return msgspec.structs.replace(request, **changes)
    return request.model_copy(update=changes)


@overload
def decode(
    model: type[models.IngestRequest], payload: bytes, encoding: str = ...
) -> AnyIngestRequest: ...
@overload
def decode(
    model: type[models.CheckRequest], payload: bytes, encoding: str = ...
) -> AnyCheckRequest: ...
@overload
def decode(model: type[M], payload: bytes, encoding: str = ...) -> M | Mirror: ...
def decode(model: type[M], payload: bytes, encoding: str = codec.MSGPACK) -> M | Mirror:
    """``codec.decode(model, payload, encoding)``: the mirror when it reads the payload,
    else the model (with its ``InvalidRequest`` or ``TooLarge``). Both carry the same
    fields and values; only a model has ``__pydantic_extra__``."""
    codec.check_size(len(payload))
    try:
        out = _DECODERS[(model, encoding == codec.JSON)].decode(payload)
        if isinstance(out, (Observation, Intention)):
            _item_ids(out)
        return out
    except (msgspec.DecodeError, Refused):  # ValidationError too: the model says what is wrong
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
        out = msgspec.convert(data, MIRRORS[model])
        if isinstance(out, (Observation, Intention)):
            _item_ids(out)
        return out
    except (msgspec.ValidationError, Refused):
        return codec.validate(model, data)
