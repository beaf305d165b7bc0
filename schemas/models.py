"""Pydantic v2 wire models of the protocol (docs/protocol.md#messages).

Every model shares :class:`WireModel`'s config: finite floats only, unknown
fields ignored (forward compatibility), and attribute docstrings as field
descriptions (they appear in the JSON Schemas). Units: metres, seconds,
metres per second; variances in their squares. Times are absolute (for
example Unix seconds); the service rebases them internally.
"""

from __future__ import annotations

from typing import Annotated, Any, Final, Literal

from pydantic import (
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    model_validator,
)

from .errors import ERROR_CODES
from .keys import OBSTACLE_ID_PATTERN
from .limits import (
    MAX_COORDINATE,
    MAX_DEGREE,
    MAX_INGEST_ITEMS,
    MAX_KAPPA,
    MAX_OBSTACLES_PER_CHECK,
    MAX_PIECES,
    MAX_TRAJECTORIES,
    Category,
    EchoedId,
    Interval,
    ObstacleId,
    Point,
    PositiveVariance,
    Time,
    Variance,
    Velocity,
    Window,
)


class WireModel(BaseModel):
    """Base of every message: one config for the whole protocol."""

    model_config = ConfigDict(
        allow_inf_nan=False,
        extra="ignore",
        use_attribute_docstrings=True,
        populate_by_name=True,
        frozen=False,
    )


class RequestModel(WireModel):
    """Base of what clients send: fields it does not define are kept, not dropped.

    The protocol lets a message carry extra fields, so they are no error; but a misspelt
    optional one (``kapa``, ``position_varience``) would silently take its default, so
    ``ignored_fields`` lists them and replies say which were ignored.
    """

    model_config = ConfigDict(extra="allow")


MAX_IGNORED: Final = 32
"""Ignored fields a reply lists at most."""


def ignored_fields(request: object) -> list[str]:
    """Paths of the fields of ``request`` (and of the items of its lists of messages) that
    no model defines, such as ``kapa`` or ``trajectories.0.velocty``; at most
    ``MAX_IGNORED``. A strict mirror (``schemas.strict``) holds none."""
    if not isinstance(request, BaseModel):
        return []
    out = [str(k) for k in request.__pydantic_extra__ or ()]
    for name in _ITEMS.get(type(request).__name__, ()):  # every check asks: no field scan
        for i, item in enumerate(getattr(request, name)):
            extra = item.__pydantic_extra__
            if extra:
                out.extend(f"{name}.{i}.{k}" for k in extra)
                if len(out) >= MAX_IGNORED:
                    break
    return out[:MAX_IGNORED]


_ITEMS: Final = {"CheckRequest": ("trajectories",), "IngestRequest": ("observations", "intentions")}
"""The fields of requests that hold lists of messages."""


# --- obstacle data -----------------------------------------------------------


class Observation(RequestModel):
    """One measurement of an obstacle's position and velocity."""

    obstacle: ObstacleId | None = None
    """Obstacle id; may be omitted when the key expression names it."""
    t: Time
    """Measurement time, absolute seconds."""
    position: Point
    """Measured position ``[x, y]``, m."""
    velocity: Velocity
    """Measured velocity ``[vx, vy]``, m/s."""
    position_variance: Variance | None = None
    """Measurement noise variance of the position per axis, m²; service default when omitted."""
    velocity_variance: Variance | None = None
    """Measurement noise variance of the velocity per axis, (m/s)²; service default when omitted."""
    category: Category | None = None
    """The obstacle's calibration pool (``car``, ``pedestrian``, ...); the last one given
    holds. Obstacles without one share the default pool."""


class Intention(RequestModel):
    """A Gaussian belief about where the obstacle will be at a future time ``t``."""

    obstacle: ObstacleId | None = None
    """Obstacle id; may be omitted when the key expression names it."""
    t: Time
    """Time of the intended state, absolute seconds; must be after the newest observation."""
    position: Point
    """Mean intended position ``[x, y]``, m."""
    velocity: Velocity
    """Mean intended velocity ``[vx, vy]``, m/s."""
    position_variance: PositiveVariance
    """Variance of the intended position per axis, m²."""
    velocity_variance: PositiveVariance
    """Variance of the intended velocity per axis, (m/s)²."""
    category: Category | None = None
    """The obstacle's calibration pool, as on ``Observation``."""


def _flag(value: object) -> object:
    """``true`` or ``false`` only (lax pydantic would read ``"no"`` as False and ``1`` as True);
    a numpy bool, as ``mask.any()`` gives, is one."""
    if isinstance(value, bool):
        return value
    if type(value).__module__ == "numpy" and type(value).__name__ in ("bool", "bool_"):
        return bool(value)
    raise ValueError(f"expected true or false, got {value!r}")


Flag = Annotated[bool, BeforeValidator(_flag)]
"""A boolean of the wire: JSON's ``true`` / ``false`` (or Python's, or numpy's)."""


def _items_named(schema: dict[str, Any]) -> None:
    """Each item of an ``IngestRequest`` names its obstacle (docs/protocol.md#messages),
    though a put on an obstacle's own key need not: required here, in the schema, not in
    the shared item."""
    for field_name in ("observations", "intentions"):
        prop = schema["properties"][field_name]
        obstacle = {"type": "string", "pattern": OBSTACLE_ID_PATTERN}  # not null, here
        named = {"type": "object", "required": ["obstacle"], "properties": {"obstacle": obstacle}}
        prop["items"] = {"allOf": [prop["items"], named]}


class IngestRequest(RequestModel):
    """Acknowledged write of observations and intentions; each item names its obstacle."""

    model_config = ConfigDict(json_schema_extra=_items_named)

    observations: list[Observation] = Field(default_factory=list, max_length=MAX_INGEST_ITEMS)
    """Observations to add, in any obstacle order; times per obstacle must increase."""
    intentions: list[Intention] = Field(default_factory=list, max_length=MAX_INGEST_ITEMS)
    """Intentions to set (each replaces its obstacle's previous intention)."""


class Rejection(WireModel):
    """Why one item of an ``IngestRequest`` was not accepted."""

    index: int
    """Position of the item in its list."""
    item: Literal["observations", "intentions"] = "observations"
    """Which list ``index`` refers to."""
    code: str
    """Error code (see ``Error``)."""
    message: str
    """Human-readable reason, naming the field."""


class IngestReply(WireModel):
    """Outcome of an ``IngestRequest``: accepted items are stored, rejected ones are not."""

    accepted: int
    """Number of items stored, counting exact duplicates of stored observations (a retried
    write is not an error)."""
    duplicates: int = 0
    """How many of ``accepted`` were such duplicates, already stored."""
    rejected: list[Rejection] = Field(default_factory=list)
    """Items not stored, with their reasons."""
    ignored: list[str] | None = None
    """Fields of the request no message defines, which the service ignored (a misspelt
    optional one took its default), as paths such as ``observations.3.position_varience``;
    at most 32."""


# --- tubes --------------------------------------------------------------------


class TubeCalibration(WireModel):
    """Which calibration state made a tube (docs/calibration.md)."""

    pool: str
    """The calibration pool: the obstacle's category, or ``default``."""
    version: int
    """Increases with every recalibration of the pool; 0 is the configured θ (cold start)."""
    calibrated: bool
    """Whether the pool had enough scored predictions: False means the configured θ, no
    noise scale and no per-horizon correction."""


TUBE_ROWS: Final = (("mean_x", 4), ("mean_y", 4), ("var_x", 7), ("var_y", 7))
"""A tube's coefficient fields and their rows (cubic means, sextic variances)."""


class Tube(WireModel):
    """The predicted tube of one obstacle as exact piecewise polynomials.

    Polynomials use ``scipy.interpolate.PPoly``'s layout: ``c[j][i]``
    multiplies ``(t - breakpoints[i]) ** (k - j)`` on piece ``i``; ``k = 3``
    for means (4 rows) and ``k = 6`` for variances (7 rows).
    """

    obstacle: ObstacleId
    """Obstacle id."""
    version: int
    """Increases with every accepted update of this obstacle."""
    as_of: float
    """Time of the newest observation ``t_b``, absolute seconds."""
    window: int
    """Number of observations the tube conditions on."""
    intention_time: float | None = None
    """Time ``t_I`` of the intention used, or null when none is."""
    kappa: float
    """Band half-width in standard deviations (the tube is ``μ ± κσ``)."""
    breakpoints: list[float]
    """Piece boundaries, m + 1 increasing absolute times; the first is ``t_a``."""
    mean_x: list[list[float]]
    """Mean of x, 4 × m coefficients, m."""
    mean_y: list[list[float]]
    """Mean of y, 4 × m coefficients, m."""
    var_x: list[list[float]]
    """Variance of x, 7 × m coefficients, m²."""
    var_y: list[list[float]]
    """Variance of y, 7 × m coefficients, m²."""
    calibration: TubeCalibration | None = None
    """The calibration state this tube was made under; null when none applies (calibration
    off, or an obstacle with its own θ)."""

    @model_validator(mode="after")
    def _shapes(self) -> Tube:
        m = len(self.breakpoints) - 1
        if m < 1:
            raise ValueError("expected at least 2 breakpoints")
        _check_increasing(self.breakpoints, "breakpoints")
        for name, rows in TUBE_ROWS:
            c = getattr(self, name)
            if len(c) != rows or any(len(r) != m for r in c):
                raise ValueError(f"expected {name} of shape ({rows}, {m})")
        return self


# --- trajectories -------------------------------------------------------------


def first_not_increasing(values: list[float]) -> int | None:
    """The first index ``i`` with ``values[i]`` not above ``values[i - 1]`` (NaN fails), or
    None when ``values`` increase strictly."""
    for i in range(1, len(values)):
        if not values[i] > values[i - 1]:
            return i
    return None


def _check_increasing(values: list[float], name: str) -> None:
    i = first_not_increasing(values)
    if i is not None:
        raise ValueError(
            f"expected strictly increasing {name}, got {values[i - 1]!r} then {values[i]!r} "
            f"at index {i}"
        )


def _kind_required(schema: dict[str, Any]) -> None:
    """``kind`` is required on the wire (the union picks by it), though Python fills it in."""
    schema["required"] = ["kind", *(f for f in schema.get("required", []) if f != "kind")]


class PPolyTrajectory(RequestModel):
    """A trajectory as piecewise polynomials in ``PPoly`` layout (degree ≤ 7)."""

    model_config = ConfigDict(json_schema_extra=_kind_required)

    kind: Literal["ppoly"] = "ppoly"
    """Discriminator: required on the wire, filled in when built in Python."""
    name: str | None = Field(default=None, max_length=128)
    """Label echoed in the result; the index is used when omitted."""
    breakpoints: list[Time] = Field(min_length=2, max_length=MAX_PIECES + 1)
    """m + 1 increasing absolute times."""
    x: list[list[float]] = Field(min_length=1, max_length=MAX_DEGREE + 1)
    """x coefficients, (k + 1) × m, highest power first, m."""
    y: list[list[float]] = Field(min_length=1, max_length=MAX_DEGREE + 1)
    """y coefficients, (k + 1) × m, highest power first, m."""

    @model_validator(mode="after")
    def _shapes(self) -> PPolyTrajectory:
        _check_increasing(self.breakpoints, "breakpoints")
        m = len(self.breakpoints) - 1
        for axis in ("x", "y"):
            c = getattr(self, axis)
            bad = [j for j, row in enumerate(c) if len(row) != m]
            if bad:
                raise ValueError(
                    f"expected every row of {axis} to have {m} coefficients (one per piece), "
                    f"row {bad[0]} has {len(c[bad[0]])}"
                )
        return self


class BernsteinTrajectory(RequestModel):
    """A Bézier curve on ``[t0, t1]``: ``ψ(t) = Σ_i P_i b_{i,n}((t − t0)/(t1 − t0))``."""

    model_config = ConfigDict(json_schema_extra=_kind_required)

    kind: Literal["bernstein"] = "bernstein"
    """Discriminator: required on the wire, filled in when built in Python."""
    name: str | None = Field(default=None, max_length=128)
    """Label echoed in the result; the index is used when omitted."""
    t0: Time
    """Start time, absolute seconds."""
    t1: Time
    """End time, absolute seconds; after ``t0``."""
    control_points: list[Point] = Field(min_length=1, max_length=MAX_DEGREE + 1)
    """n + 1 control points ``[x, y]`` (degree n ≤ 7), m."""

    @model_validator(mode="after")
    def _span(self) -> BernsteinTrajectory:
        if not self.t1 > self.t0:
            raise ValueError(f"expected t1 > t0, got t0={self.t0!r}, t1={self.t1!r}")
        return self


class WaypointsTrajectory(RequestModel):
    """Timed waypoints: linear between them, or cubic Hermite when velocities are given."""

    model_config = ConfigDict(json_schema_extra=_kind_required)

    kind: Literal["waypoints"] = "waypoints"
    """Discriminator: required on the wire, filled in when built in Python."""
    name: str | None = Field(default=None, max_length=128)
    """Label echoed in the result; the index is used when omitted."""
    t: list[Time] = Field(min_length=2, max_length=MAX_PIECES + 1)
    """Increasing absolute times."""
    position: list[Point] = Field(min_length=2, max_length=MAX_PIECES + 1)
    """Position ``[x, y]`` at each time, m."""
    velocity: list[Velocity] | None = Field(default=None, max_length=MAX_PIECES + 1)
    """Velocity ``[vx, vy]`` at each time, m/s; makes the path cubic Hermite."""

    @model_validator(mode="after")
    def _shapes(self) -> WaypointsTrajectory:
        _check_increasing(self.t, "t")
        if len(self.position) != len(self.t):
            raise ValueError(
                f"expected one position per time ({len(self.t)}), got {len(self.position)}"
            )
        if self.velocity is not None and len(self.velocity) != len(self.t):
            raise ValueError(
                f"expected one velocity per time ({len(self.t)}), got {len(self.velocity)}"
            )
        return self


Trajectory = Annotated[
    PPolyTrajectory | BernsteinTrajectory | WaypointsTrajectory,
    Field(discriminator="kind"),
]
"""An agent's planned trajectory; ``kind`` selects the representation."""


# --- checks -------------------------------------------------------------------


class CheckRequest(RequestModel):
    """Ask whether candidate trajectories come within ``safety_distance`` of the tubes."""

    trajectories: list[Trajectory] = Field(min_length=1, max_length=MAX_TRAJECTORIES)
    """Candidate trajectories (1–64)."""
    safety_distance: Annotated[float, Field(gt=0.0, le=MAX_COORDINATE)]
    """Safety distance Δ, m; a distance to the tube ≤ Δ is a collision."""
    kappa: Annotated[float, Field(gt=0.0, le=MAX_KAPPA)] | None = None
    """Tube half-width in standard deviations; default 2 (the paper's 2σ)."""
    confidence: float | None = Field(default=None, gt=0.0, lt=1.0)
    """Instead of ``kappa``: probability that the joint box holds the obstacle,
    ``κ = Φ⁻¹((1 + √p)/2)``."""
    obstacles: list[ObstacleId] | None = Field(
        default=None, min_length=1, max_length=MAX_OBSTACLES_PER_CHECK
    )
    """Obstacles to check against (1–4096); every observed one when omitted (``too_large``
    when they are more than 4096). Unknown ids are errors, and so is an empty list:
    nothing would be checked."""
    horizon: Window | None = None
    """Only check ``[t0, t1]`` (absolute seconds)."""
    include_tubes: Flag = False
    """Also return the tubes used (``true`` or ``false`` only: lax pydantic would read ``"no"``
    as False, ``"yes"`` as True)."""

    @model_validator(mode="after")
    def _consistent(self) -> CheckRequest:
        if self.kappa is not None and self.confidence is not None:
            raise ValueError("expected kappa or confidence, not both")
        if self.horizon is not None and not self.horizon[1] > self.horizon[0]:
            raise ValueError(f"expected horizon [t0, t1] with t1 > t0, got {list(self.horizon)}")
        return self


class AxisIntervals(WireModel):
    """Per-axis collision sets ``T_x^C`` and ``T_y^C``."""

    x: list[Interval]
    """Times when ``d_x ≤ Δ``."""
    y: list[Interval]
    """Times when ``d_y ≤ Δ``."""


class ObstacleResult(WireModel):
    """One candidate against one obstacle."""

    obstacle: EchoedId
    """Obstacle id."""
    version: int
    """Version of the obstacle's data the answer used."""
    as_of: float | None = None
    """Newest observation time ``t_b`` of that data, absolute seconds."""
    kappa: float | None = None
    """κ used for the tube."""
    collision: bool
    """True when ``intervals`` is not empty."""
    intervals: list[Interval]
    """Exact Euclidean collision set ``{t : d(t) ≤ Δ}``."""
    box_intervals: list[Interval]
    """The paper's decision rule ``T_x^C ∩ T_y^C`` (a superset of ``intervals``)."""
    axis_intervals: AxisIntervals
    """Per-axis sets."""
    min_distance: float
    """Minimum of ``d(t)`` over the checked span, m."""
    min_distance_time: float
    """Where that minimum is reached, absolute seconds."""
    span: Interval | None = None
    """The checked span: trajectory domain ∩ ``[t_b, ∞)`` ∩ horizon."""


class TrajectoryResult(WireModel):
    """One candidate against every obstacle checked."""

    trajectory: str | int
    """The candidate's name, or its index when it has none."""
    safe: bool
    """True when no obstacle collides."""
    first_collision: float | None = None
    """Earliest start of any collision interval, or null."""
    min_distance: float | None = None
    """Smallest ``min_distance`` over the obstacles (null with no obstacles), m."""
    min_distance_time: float | None = None
    """Where that minimum is reached."""
    obstacles: list[ObstacleResult]
    """Per-obstacle details."""


class CheckResult(WireModel):
    """Answer to a ``CheckRequest``."""

    results: list[TrajectoryResult]
    """One per candidate, in request order."""
    tubes: list[Tube] | None = None
    """The tubes used, when ``include_tubes`` was set."""
    unobserved: list[EchoedId] | None = None
    """Obstacles a check without ``obstacles`` could not check: they have an intention but
    no observation yet, so no tube. ``safe`` says nothing about them."""
    ignored: list[str] | None = None
    """Fields of the request no message defines, which the service ignored (a misspelt
    optional one took its default: ``kapa`` checks at κ = 2), as paths such as
    ``trajectories.0.velocty``; at most 32."""
    shard: str | None = None
    """The quadkey prefix of the shard that answered, when a sharded replica answered on
    its shard's key (docs/protocol.md#shards); a client's merged answer has none."""
    halo: list[EchoedId] | None = None
    """On a shard's key: the obstacles answered that this shard holds in its halo only
    (their owner's copy, when as fresh, is the one to take)."""
    elsewhere: list[EchoedId] | None = None
    """On a shard's key: the named obstacles this shard does not answer for."""


# --- service ------------------------------------------------------------------


class PoolStatus(WireModel):
    """One calibration pool as a replica holds it (docs/calibration.md)."""

    pool: str
    """The category, or ``default`` for obstacles without one."""
    calibrated: bool
    """Whether the pool's own θ, noise scale and correction are in use (else the configured
    θ: a cold start)."""
    version: int
    """Recalibrations so far (0: never)."""
    samples: int
    """Scored prediction windows held (each scores several horizons)."""
    scored: int
    """Predictions scored so far, every horizon counted."""
    coverage: dict[str, tuple[float, float]] = Field(default_factory=dict)
    """Per-axis coverage of ``μ ± 2σ`` (nominal 95.45 %) at 0.5, 1, 2 and 3 s ahead, as a
    fraction, on windows scored after the parameters they were predicted under were set;
    a horizon without scored predictions is left out."""
    theta: dict[str, dict[str, float]] = Field(default_factory=dict)
    """θ per axis: ``{"x": {"theta_f", "theta_v", "tau"}, "y": {...}}``."""
    noise_scale: tuple[float, float] = (1.0, 1.0)
    """Factor on the declared measurement variances per axis."""
    horizon_factor: dict[str, tuple[float, float]] = Field(default_factory=dict)
    """Variance factor per axis at 0.5, 1, 2 and 3 s after the newest observation (linear
    between, constant outside)."""


class Status(WireModel):
    """Health and counters of one service replica."""

    service: str = "tubecast"
    """Service name."""
    version: str
    """Package version of the replica."""
    replica: str
    """Zenoh id of the replica."""
    obstacles: int
    """Obstacles observed now: those a check without ``obstacles`` is against."""
    uptime_s: float
    """Seconds since start."""
    synced: bool = True
    """Whether a sync has taken the whole state of a synced peer replica, or found no peer
    to take it from. While False the replica refuses every check (``insufficient_data``,
    ``retry_elsewhere``: what its peers hold may be missing here, for any obstacle). The
    ``sync.*`` counters add up every round: ``peers`` whose state arrived whole,
    ``expected`` live peers seen, ``failed`` replies."""
    prior_mean: Literal["zero", "window"] = "window"
    """The GP's prior mean of position: ``window`` (the oldest observation's position in
    each window, so tubes do not depend on the frame's origin), or ``zero`` (the paper's)."""
    calibration: Literal["online", "off"] = "off"
    """Whether the replica calibrates its tubes online (docs/calibration.md)."""
    pools: list[PoolStatus] = Field(default_factory=list)
    """The calibration pools, by name."""
    counters: dict[str, int] = Field(default_factory=dict)
    """Monotonic counters (observations accepted/rejected, checks, errors by code, evictions)."""
    latency_ms: dict[str, float] = Field(default_factory=dict)
    """Service time of the last 4,096 checks (decoding, checking and encoding): p50, p95,
    p99, max and the count ``n``, ms."""
    stages_ms: dict[str, dict[str, float]] = Field(default_factory=dict)
    """The same percentiles per stage of those checks: ``wait`` (in the service's queue,
    for a worker), ``decode``, ``check``, ``encode``, ``reply`` (handing it to zenoh), ms;
    empty before the first check. A msgpack reply is written by the check itself, so its
    ``encode`` is 0; a check that fails has its ``wait`` timed only."""


class Error(WireModel):
    """Payload of every ``reply_err``."""

    code: str = Field(json_schema_extra={"enum": list(ERROR_CODES)})
    """One of ``invalid_request``, ``unknown_obstacle``, ``insufficient_data``, ``too_large``,
    ``unsupported_version``, ``overloaded``, ``internal``: an enum in the JSON Schema (the
    closed list of docs/protocol.md#errors, for @v1), a str in Python, so this client
    takes an error of a newer service as ``TubecastError`` rather than refuse it."""
    message: str
    """Human-readable reason."""
    details: dict[str, Any] | None = None
    """Machine-readable context (for example the offending field)."""


MESSAGES: Final[tuple[type[WireModel], ...]] = (
    Observation,
    Intention,
    IngestRequest,
    IngestReply,
    Tube,
    PPolyTrajectory,
    BernsteinTrajectory,
    WaypointsTrajectory,
    CheckRequest,
    CheckResult,
    TrajectoryResult,
    ObstacleResult,
    Status,
    Error,
)
"""Every top-level message, in the order ``tubecast schema`` writes them."""
