"""What a check and a tube query return: light, immutable mirrors of the result models.

``Predictor`` and ``Client`` return these (docs/api.md#results). They are msgspec
Structs with the field names, order, defaults and meaning of the pydantic models of
the same names in ``tubecast.schemas.models``, which stay the source of the JSON
Schemas and of anything validated by pydantic. A reply decodes straight into them in
C (docs/performance.md#client-cpu-per-check), with the same refusals: a float that is
not finite, an id outside the id pattern, a tube whose coefficient rows do not fit its
breakpoints. ``tests/unit/test_results.py`` holds the two field for field.

The pydantic names a caller may already use work on them too: ``model_validate``
(and ``_json``) validate with the pydantic model, ``model_dump`` (and ``_json``)
write plain data, ``model_copy(update=...)`` replaces fields.
"""

from __future__ import annotations

import sys
from typing import Annotated, Any, ClassVar, Final, TypeVar

import msgspec
from pydantic import BaseModel

from . import models
from .keys import all_obstacle_ids

R = TypeVar("R", bound="Result")

Finite = Annotated[float, msgspec.Meta(ge=-sys.float_info.max, le=sys.float_info.max)]
"""A float that is not NaN or infinite (the bounds refuse both)."""
Id = Annotated[str, msgspec.Meta(min_length=1, max_length=64)]
"""An obstacle id, held to ``OBSTACLE_ID_PATTERN`` when decoded by ``Result.check_ids``:
one match over all of a result's ids (``keys.all_obstacle_ids``), where msgspec's
``pattern`` took a third of a reply's decode."""


Interval = tuple[Finite, Finite]
"""Closed time interval ``[t_start, t_end]``, absolute seconds."""


class Result(msgspec.Struct, frozen=True, kw_only=True, omit_defaults=True):
    """Base of the result types: the pydantic surface callers use, over a Struct.

    ``omit_defaults`` drops the optional fields that are None when encoded, as the
    service's replies do (every optional field defaults to None).
    """

    model: ClassVar[type[BaseModel]]
    """The pydantic model this type mirrors."""

    @classmethod
    def model_validate(cls: type[R], data: Any) -> R:
        """``data`` (a mapping, or a result) validated by the pydantic model, as this type;
        pydantic's ``ValidationError`` when it is not one."""
        if isinstance(data, cls):
            return data
        checked = cls.model.model_validate(msgspec.to_builtins(data))
        return msgspec.convert(checked.model_dump(), cls)

    @classmethod
    def model_validate_json(cls: type[R], data: str | bytes) -> R:
        """JSON text validated by the pydantic model, as this type."""
        return msgspec.convert(cls.model.model_validate_json(data).model_dump(), cls)

    @classmethod
    def model_json_schema(cls, **kwargs: Any) -> dict[str, Any]:
        """The pydantic model's JSON Schema."""
        return cls.model.model_json_schema(**kwargs)

    def model_dump(self, *, mode: str = "python", exclude_none: bool = False) -> dict[str, Any]:
        """Plain data: dicts, lists, and tuples (lists in ``mode="json"``)."""
        return _plain(self, mode == "json", exclude_none)

    def model_dump_json(self, *, indent: int | None = None, exclude_none: bool = False) -> str:
        """The JSON text of ``model_dump``, indented by ``indent`` spaces when given."""
        text = msgspec.json.encode(self.model_dump(mode="json", exclude_none=exclude_none))
        return (text if indent is None else msgspec.json.format(text, indent=indent)).decode()

    def model_copy(self: R, *, update: dict[str, Any] | None = None) -> R:
        """A copy with the fields in ``update`` replaced (not validated, as in pydantic)."""
        return msgspec.structs.replace(self, **(update or {}))

    def ids(self) -> list[str]:
        """Every obstacle id this result holds, its parts' included."""
        return []

    def check_ids(self) -> None:
        """``ValueError`` unless every one of ``ids()`` matches ``OBSTACLE_ID_PATTERN`` (what
        decoding runs after msgspec's pass, as the pydantic models check each id)."""
        if not all_obstacle_ids(self.ids()):
            raise ValueError("expected obstacle ids matching the id pattern")


def _plain(value: Any, json: bool, exclude_none: bool) -> Any:
    if isinstance(value, Result):
        out = {}
        for name in value.__struct_fields__:
            v = getattr(value, name)
            if v is not None or not exclude_none:
                out[name] = _plain(v, json, exclude_none)
        return out
    if isinstance(value, list):
        return [_plain(v, json, exclude_none) for v in value]
    if isinstance(value, tuple):
        items = [_plain(v, json, exclude_none) for v in value]
        return items if json else tuple(items)
    return value


class TubeCalibration(Result, frozen=True, kw_only=True):
    """Which calibration state made a tube (docs/calibration.md)."""

    model = models.TubeCalibration
    pool: str
    version: int
    calibrated: bool


class Tube(Result, frozen=True, kw_only=True):
    """The predicted tube of one obstacle as exact piecewise polynomials
    (``models.Tube`` says field by field)."""

    model = models.Tube
    obstacle: Id
    version: int
    as_of: Finite
    window: int
    intention_time: Finite | None = None
    kappa: Finite
    breakpoints: list[Finite]
    mean_x: list[list[Finite]]
    mean_y: list[list[Finite]]
    var_x: list[list[Finite]]
    var_y: list[list[Finite]]
    calibration: TubeCalibration | None = None

    def ids(self) -> list[str]:
        return [self.obstacle]

    def __post_init__(self) -> None:
        # the rules of models.Tube: decoding runs this too, so a bad reply is refused
        bp = self.breakpoints
        m = len(bp) - 1
        if m < 1:
            raise ValueError("expected at least 2 breakpoints")
        i = models.first_not_increasing(bp)
        if i is not None:
            raise ValueError(f"expected strictly increasing breakpoints, at index {i}")
        for name, rows in models.TUBE_ROWS:
            c = getattr(self, name)
            if len(c) != rows or any(len(r) != m for r in c):
                raise ValueError(f"expected {name} of shape ({rows}, {m})")


class AxisIntervals(Result, frozen=True, kw_only=True):
    """Per-axis collision sets ``T_x^C`` and ``T_y^C``."""

    model = models.AxisIntervals
    x: list[Interval]
    y: list[Interval]


class ObstacleResult(Result, frozen=True, kw_only=True):
    """One candidate against one obstacle (``models.ObstacleResult`` says field by field);
    its id is checked by ``check_ids``."""

    model = models.ObstacleResult
    obstacle: Id
    version: int
    as_of: Finite | None = None
    kappa: Finite | None = None
    collision: bool
    intervals: list[Interval]
    box_intervals: list[Interval]
    axis_intervals: AxisIntervals
    min_distance: Finite
    min_distance_time: Finite
    span: Interval | None = None

    def ids(self) -> list[str]:
        return [self.obstacle]


class TrajectoryResult(Result, frozen=True, kw_only=True):
    """One candidate against every obstacle checked."""

    model = models.TrajectoryResult
    trajectory: str | int
    safe: bool
    first_collision: Finite | None = None
    min_distance: Finite | None = None
    min_distance_time: Finite | None = None
    obstacles: list[ObstacleResult]

    def ids(self) -> list[str]:
        return [o.obstacle for o in self.obstacles]


class CheckResult(Result, frozen=True, kw_only=True):
    """Answer to a ``CheckRequest`` (``models.CheckResult`` says field by field)."""

    model = models.CheckResult
    results: list[TrajectoryResult]
    tubes: list[Tube] | None = None
    unobserved: list[Id] | None = None
    ignored: list[str] | None = None
    shard: str | None = None
    halo: list[Id] | None = None
    elsewhere: list[Id] | None = None

    def ids(self) -> list[str]:
        named = [n for r in self.results for n in r.ids()]
        for extra in (self.unobserved, self.halo, self.elsewhere):
            named.extend(extra or ())
        return named + [t.obstacle for t in self.tubes or ()]


RESULTS: Final[tuple[type[Result], ...]] = (
    TubeCalibration,
    Tube,
    AxisIntervals,
    ObstacleResult,
    TrajectoryResult,
    CheckResult,
)
"""Every result type, each mirroring ``models.<its name>``."""
