"""Convenience builders for the three trajectory kinds of SPEC §4."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from tubecast.schemas import BernsteinTrajectory, PPolyTrajectory, WaypointsTrajectory

Point = tuple[float, float]


def straight(
    t0: float, t1: float, start: Point, end: Point, *, name: str | None = None
) -> WaypointsTrajectory:
    """Constant velocity from ``start`` at ``t0`` to ``end`` at ``t1``."""
    return WaypointsTrajectory(name=name, t=[t0, t1], position=[start, end])


def constant_velocity(
    t0: float, duration: float, start: Point, velocity: Point, *, name: str | None = None
) -> WaypointsTrajectory:
    """From ``start`` at ``t0`` moving at ``velocity`` for ``duration`` seconds."""
    end = (start[0] + velocity[0] * duration, start[1] + velocity[1] * duration)
    return straight(t0, t0 + duration, start, end, name=name)


def waypoints(
    t: Sequence[float],
    position: Sequence[Point],
    velocity: Sequence[Point] | None = None,
    *,
    name: str | None = None,
) -> WaypointsTrajectory:
    """Timed waypoints; cubic Hermite between them when ``velocity`` is given."""
    return WaypointsTrajectory(
        name=name,
        t=list(t),
        position=list(position),
        velocity=None if velocity is None else list(velocity),
    )


def bezier(
    t0: float, t1: float, control_points: Sequence[Point], *, name: str | None = None
) -> BernsteinTrajectory:
    """A Bézier curve (degree ≤ 7) on ``[t0, t1]``."""
    return BernsteinTrajectory(name=name, t0=t0, t1=t1, control_points=list(control_points))


def from_scipy(x: Any, y: Any, *, name: str | None = None) -> PPolyTrajectory:
    """From two ``scipy.interpolate.PPoly`` (or ``CubicSpline``) objects on the same breakpoints."""
    bx, by = x.x, y.x
    if list(bx) != list(by):
        raise ValueError("expected x and y on the same breakpoints")
    return PPolyTrajectory(
        name=name,
        breakpoints=[float(b) for b in bx],
        x=x.c.tolist(),
        y=y.c.tolist(),
    )
