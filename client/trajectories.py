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
    """From two one-dimensional ``scipy.interpolate`` piecewise polynomials on the same
    breakpoints: a ``PPoly`` or any subclass (``CubicSpline``, ``Akima1DInterpolator``,
    ``PchipInterpolator``), or a ``BPoly``, converted to the power basis.

    Anything else is a ``TypeError``: a ``BPoly``'s coefficients read as a ``PPoly``'s
    describe another curve, which a check would then call "safe".
    """
    from scipy.interpolate import BPoly, PPoly

    axes = []
    for label, spline in (("x", x), ("y", y)):
        if isinstance(spline, BPoly):
            spline = PPoly.from_bernstein_basis(spline)
        if not isinstance(spline, PPoly):
            raise TypeError(
                f"{label}: expected a scipy.interpolate.PPoly (CubicSpline, ...) or BPoly, "
                f"got {type(spline).__name__}"
            )
        if spline.c.ndim != 2:
            raise ValueError(
                f"{label}: expected a spline of one coordinate (c of shape (k, m)), got c of "
                f"shape {spline.c.shape}; build one spline per axis"
            )
        axes.append(spline)
    px, py = axes
    if px.x.shape != py.x.shape or (px.x != py.x).any():
        raise ValueError("expected x and y on the same breakpoints")
    return PPolyTrajectory(
        name=name,
        breakpoints=[float(b) for b in px.x],
        x=px.c.tolist(),
        y=py.c.tolist(),
    )
