"""Convenience builders for the three trajectory kinds of docs/protocol.md."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from tubecast.schemas import BernsteinTrajectory, PPolyTrajectory, WaypointsTrajectory

Point = ArrayLike
"""``(x, y)``: a tuple, a list or a numpy array of shape (2,), metres."""
Points = ArrayLike
"""(n, 2) points: a list of pairs or a numpy array."""
Times = ArrayLike
"""(n,) times, absolute seconds: a list or a numpy array."""


def straight(
    t0: float, t1: float, start: Point, end: Point, *, name: str | None = None
) -> WaypointsTrajectory:
    """Constant velocity from ``start`` at ``t0`` to ``end`` at ``t1``."""
    return WaypointsTrajectory(name=name, t=[t0, t1], position=[_pair(start), _pair(end)])


def constant_velocity(
    t0: float, duration: float, start: Point, velocity: Point, *, name: str | None = None
) -> WaypointsTrajectory:
    """From ``start`` at ``t0`` moving at ``velocity`` for ``duration`` seconds."""
    p, v = np.asarray(start, dtype=float), np.asarray(velocity, dtype=float)
    return straight(t0, t0 + duration, p, p + v * duration, name=name)


def waypoints(
    t: Times, position: Points, velocity: Points | None = None, *, name: str | None = None
) -> WaypointsTrajectory:
    """Timed waypoints, (n,) times and (n, 2) positions; cubic Hermite between them when
    (n, 2) ``velocity`` is given (m/s)."""
    return WaypointsTrajectory(
        name=name,
        t=_floats(t),
        position=_pairs(position),
        velocity=None if velocity is None else _pairs(velocity),
    )


def bezier(
    t0: float, t1: float, control_points: Points, *, name: str | None = None
) -> BernsteinTrajectory:
    """A Bézier curve (degree ≤ 7, so 2–8 (n, 2) control points) on ``[t0, t1]``."""
    return BernsteinTrajectory(
        name=name, t0=float(t0), t1=float(t1), control_points=_pairs(control_points)
    )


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
            spline = _powers(spline, PPoly)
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


def _powers(spline: Any, ppoly: Any) -> Any:
    """A 1-D ``BPoly`` as the ``PPoly`` of the same curve, by forward differences of its
    coefficients (``PPoly.from_bernstein_basis`` sums them with alternating binomial
    weights, which far from the origin rounds the curve by many ulps: 2·10⁻⁸ m at 10⁶ m)."""
    if np.iscomplexobj(spline.c):  # float() would keep the real parts: another curve
        raise TypeError("expected a real BPoly, got complex coefficients")
    c = np.asarray(spline.c, dtype=float)
    if c.ndim != 2:
        return ppoly.from_bernstein_basis(spline)  # refused by the shape check that follows
    k, widths = len(c) - 1, np.diff(spline.x)
    out, diff = np.empty_like(c), c.copy()
    for n in range(k + 1):  # Σ_a c_a b_{a,k}(w) = Σ_n C(k, n) Δⁿc_0 wⁿ, w = (t − x_j) / h_j
        out[k - n] = math.comb(k, n) * diff[0] / widths**n
        diff = diff[1:] - diff[:-1]
    return ppoly(out, spline.x)


def _floats(values: ArrayLike) -> list[float]:
    return [float(v) for v in np.asarray(values, dtype=float).reshape(-1)]


def _pair(point: ArrayLike) -> tuple[float, float]:
    values = _floats(point)
    if len(values) != 2:
        raise ValueError(f"expected a point (x, y), got {point!r}")
    return (values[0], values[1])


def _pairs(points: ArrayLike) -> list[tuple[float, float]]:
    return [_pair(p) for p in np.asarray(points, dtype=float)]
