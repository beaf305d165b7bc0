"""Bounds of every number and id on the wire, and the annotated types that hold them.

A request past a bound is ``invalid_request`` before any of it is computed, so
the engine never meets an overflow (docs/protocol.md#limits).
"""

from __future__ import annotations

from typing import Annotated, Final

from pydantic import Field, StringConstraints

from .keys import OBSTACLE_ID_PATTERN

MAX_TRAJECTORIES: Final = 64
"""Candidate trajectories in one ``CheckRequest``."""
MAX_PIECES: Final = 1024
"""Polynomial pieces (or waypoints − 1) in one trajectory."""
MAX_DEGREE: Final = 7
"""Highest polynomial degree of a trajectory piece."""
MAX_OBSTACLES_PER_CHECK: Final = 4096
"""Obstacles one ``CheckRequest`` checks: named, or every observed one (then ``too_large``
past it)."""
MAX_INGEST_ITEMS: Final = 10_000
"""Observations plus intentions in one ``IngestRequest`` or observation put."""

MAX_COORDINATE: Final = 1e9
"""Largest ``|x|``, ``|y|`` of a position the service accepts, m."""
MAX_SPEED: Final = 1e6
"""Largest ``|vx|``, ``|vy|`` of a velocity the service accepts, m/s."""
MAX_VARIANCE: Final = 1e12
"""Largest variance the service accepts, m² or (m/s)²."""
MAX_TIME: Final = 1e10
"""Largest ``|t|`` the service accepts, s (Unix seconds run to 2286)."""
MAX_KAPPA: Final = 1000.0
"""Largest tube half-width in standard deviations."""
# The bounds keep every product the tube and the search form finite and well above
# float64's resolution (at 1e9 m a position still resolves 1e-7 m): past them a check
# could overflow, or round a collision away.

Coordinate = Annotated[float, Field(ge=-MAX_COORDINATE, le=MAX_COORDINATE)]
Speed = Annotated[float, Field(ge=-MAX_SPEED, le=MAX_SPEED)]
Time = Annotated[float, Field(ge=-MAX_TIME, le=MAX_TIME)]
"""Absolute seconds (for example Unix time), within ``±MAX_TIME``."""
Point = tuple[Coordinate, Coordinate]
"""``[x, y]`` in metres, each within ``±MAX_COORDINATE``."""
Velocity = tuple[Speed, Speed]
"""``[vx, vy]`` in metres per second, each within ``±MAX_SPEED``."""
_Var = Annotated[float, Field(ge=0.0, le=MAX_VARIANCE)]
_PositiveVar = Annotated[float, Field(gt=0.0, le=MAX_VARIANCE)]
Variance = tuple[_Var, _Var]
"""Per-axis variances ``[σ²_x, σ²_y]``, non-negative, at most ``MAX_VARIANCE``."""
PositiveVariance = tuple[_PositiveVar, _PositiveVar]
"""Per-axis variances ``[σ²_x, σ²_y]``, strictly positive, at most ``MAX_VARIANCE``."""
Interval = tuple[float, float]
"""Closed time interval ``[t_start, t_end]``, absolute seconds."""
Window = tuple[Time, Time]
"""A time interval asked for: ``[t0, t1]``, absolute seconds within ``±MAX_TIME``."""


ObstacleId = Annotated[
    str,
    StringConstraints(pattern=OBSTACLE_ID_PATTERN),
    Field(description="Obstacle id: letters, digits, '_', '.', '-'; at most 64 characters."),
]
"""An obstacle id (docs/protocol.md#keys, checked in pydantic's core: decoding runs no Python
per id). It is also a safe key chunk: no ``*``, ``$``, ``/`` or ``?``."""

EchoedId = ObstacleId
"""An id the service echoes back in a result (the same rule)."""

Category = Annotated[
    str,
    StringConstraints(pattern=OBSTACLE_ID_PATTERN),
    Field(description="Calibration pool: letters, digits, '_', '.', '-'; at most 64 characters."),
]
"""An obstacle category ("car", "pedestrian", "aircraft"): the calibration pool whose θ,
noise scale and per-horizon correction its tubes use (docs/calibration.md). Obstacles
without one share one pool."""
