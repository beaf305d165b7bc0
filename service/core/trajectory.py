"""Agent trajectories as piecewise polynomials (PPoly layout, degree ≤ 7)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from typing import Any

import numpy as np

from tubecast.schemas.limits import MAX_COORDINATE

from .bernstein import TABLES as BERNSTEIN
from .poly import DEG, ascending_pieces
from .search_layout import PATH_COLUMNS, path_rows
from .statespace import njit


@dataclass(frozen=True)
class Path:
    """A planar trajectory: ``coef`` (2, k + 1, m) in PPoly layout on ``breakpoints`` (m + 1,)."""

    breakpoints: np.ndarray
    coef: np.ndarray
    name: str | int = 0

    def __post_init__(self) -> None:
        bp, c = self.breakpoints, self.coef
        if bp.ndim != 1 or len(bp) < 2:
            raise ValueError(f"expected at least 2 breakpoints, got {len(bp)}")
        if not (np.isfinite(bp).all() and np.isfinite(c).all()):
            raise ValueError("expected finite breakpoints and coefficients")
        if not (bp[1:] > bp[:-1]).all():
            raise ValueError("expected strictly increasing breakpoints")
        if c.ndim != 3 or c.shape[0] != 2 or c.shape[2] != len(bp) - 1:
            raise ValueError(
                f"expected coefficients of shape (2, k + 1, {len(bp) - 1}), got {c.shape}"
            )
        if c.shape[1] > DEG + 1:
            raise ValueError(f"expected degree ≤ {DEG}, got {c.shape[1] - 1}")

    @classmethod
    def _from_rows(cls, rows: np.ndarray, k1: int, name: str | int) -> Path:
        """From the search's rows (m + 1, ``PATH_COLUMNS``), built and validated by the caller;
        ``breakpoints``, ``ascending`` and ``coef`` are views of them."""
        m = len(rows) - 1
        ascending = rows[:m, 2:].reshape(m, 2, DEG + 1)
        path = object.__new__(cls)  # frozen: fill __dict__ (the cached_properties' slots too)
        path.__dict__.update(
            breakpoints=rows[:, 0],
            coef=ascending[:, :, k1 - 1 :: -1].transpose(1, 2, 0),
            name=name,
            ascending=ascending,
            rows=rows,
        )
        return path

    @cached_property
    def ascending(self) -> np.ndarray:
        """Coefficients as ascending powers, (m, 2, 8), for the collision search."""
        return ascending_pieces(self.coef)

    @cached_property
    def rows(self) -> np.ndarray:
        """Breakpoints and pieces in the collision search's layout (``path_rows``)."""
        return path_rows(self.breakpoints, self.ascending)

    @property
    def t0(self) -> float:
        return float(self.breakpoints[0])

    @property
    def t1(self) -> float:
        return float(self.breakpoints[-1])

    def at(self, t: Any) -> np.ndarray:
        """Positions at times ``t`` (clipped to the domain), shape ``t.shape + (2,)``."""
        t = np.asarray(t, dtype=float)
        i = np.clip(
            np.searchsorted(self.breakpoints, t, side="right") - 1, 0, len(self.breakpoints) - 2
        )
        x = t - self.breakpoints[i]
        out = np.zeros((*t.shape, 2))
        for axis in (0, 1):
            acc = np.zeros_like(x)
            for row in self.coef[axis]:
                acc = acc * x + row[i]
            out[..., axis] = acc
        return out


def from_ppoly(breakpoints: Any, x: Any, y: Any, name: str | int = 0) -> Path:
    """From PPoly-layout coefficient arrays (k + 1, m) per axis; degrees may differ."""
    cx, cy = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    k1 = max(cx.shape[0], cy.shape[0])
    pad = lambda c: np.vstack([np.zeros((k1 - c.shape[0], c.shape[1])), c])  # noqa: E731
    return Path(np.asarray(breakpoints, dtype=float), np.stack([pad(cx), pad(cy)]), name)


def from_bernstein(t0: float, t1: float, control_points: Any, name: str | int = 0) -> Path:
    """From Bézier control points (n + 1, 2) on ``[t0, t1]`` (BeBOT's convention)."""
    p = np.asarray(control_points, dtype=float)
    if p.ndim != 2 or p.shape[1] != 2 or not 1 <= len(p) <= DEG + 1:
        raise ValueError(
            f"expected 1 to {DEG + 1} control points of shape (n + 1, 2), got {p.shape}"
        )
    if not t1 > t0:
        raise ValueError(f"expected t1 > t0, got t0={t0!r}, t1={t1!r}")
    n = len(p) - 1
    width = t1 - t0
    # Σ_i P_i b_{i,n}(w) = Σ_k C(n,k) Δ^k P_0 w^k, with forward differences of the points:
    # nearby points subtract exactly, whereas alternating binomial sums cancel terms up to
    # 35× the coordinates (2·10⁻⁸ m off at 10⁶ m: enough to miss a 2·10⁻⁹ m graze)
    asc = np.empty((n + 1, 2))
    diff = p.copy()
    for k in range(n + 1):
        asc[k] = math.comb(n, k) * diff[0]
        diff = diff[1:] - diff[:-1]
    asc /= (width ** np.arange(n + 1))[:, None]  # w = (t − t0)/width
    coef = asc[::-1].T[:, :, None]  # (2, n + 1, 1)
    return Path(np.array([t0, t1], dtype=float), coef, name)


def from_waypoints(
    t: Any,
    position: Any,
    velocity: Any | None = None,
    name: str | int = 0,
    *,
    reach: float = math.inf,
) -> Path:
    """Linear between waypoints, or cubic Hermite when velocities are given; a path whose
    Bézier hull leaves ``±reach`` raises."""
    t = np.ascontiguousarray(t, dtype=float)
    p = np.ascontiguousarray(position, dtype=float)
    if t.ndim != 1 or len(t) < 2:
        raise ValueError(_TIMES)
    if p.shape != (len(t), 2):
        raise ValueError(
            f"expected one position per time, of shape ({len(t)}, 2) in all, got {p.shape}"
        )
    v = None
    if velocity is not None:
        v = np.ascontiguousarray(velocity, dtype=float)
        if v.shape != (len(t), 2):
            raise ValueError(
                f"expected one velocity per time, of shape ({len(t)}, 2) in all, got {v.shape}"
            )
    return _waypoints(t, p, v, name, reach)


_TIMES = "expected at least 2 finite, strictly increasing waypoint times"
_NO_VELOCITY = np.empty((0, 2))


def _waypoints(
    t: np.ndarray, p: np.ndarray, v: np.ndarray | None, name: str | int, reach: float = math.inf
) -> Path:
    """``from_waypoints`` on contiguous arrays of checked shapes (at least 2 times); times
    not strictly increasing between finite ends, and a path whose Bézier hull leaves
    ``±reach``, raise."""
    rows, hull = _pieces(t, p, _NO_VELOCITY if v is None else v)
    if hull < 0:  # increasing (NaN fails it) between finite ends: every time is finite
        raise ValueError(_TIMES)
    if not math.isfinite(hull):
        if not (np.isfinite(p).all() and (v is None or np.isfinite(v).all())):
            raise ValueError("expected finite waypoint positions and velocities")
        # the times and positions are finite: a slope overflowed
        gap = float(np.diff(t).min())
        raise ValueError(
            f"expected waypoint times far enough apart for a finite speed, got two {gap:.3g} s "
            "apart"
        )
    if hull > reach:
        raise ValueError(
            f"expected a trajectory within ±{reach:g} m, got one whose hull reaches {hull:.3g} m"
        )
    return Path._from_rows(rows, 2 if v is None else 4, name)


def _pieces(t: Any, p: Any, v: Any) -> tuple[Any, float]:
    """The search's rows (m + 1, ``PATH_COLUMNS``) of the pieces between waypoints (ascending
    power coefficients): linear when ``v`` has no rows, else cubic Hermite; and the largest
    |coordinate| of their Bézier control points (the path lies in their hull; NaN or inf
    when not finite, −1 when the times are not strictly increasing between finite ends).

    Scalar loops, compiled: a request's candidates are built here, and numpy's dozen
    small array operations per path cost more than the search of a pair.
    """
    m = len(t) - 1
    rows = np.zeros((m + 1, PATH_COLUMNS))
    if not (math.isfinite(t[0]) and math.isfinite(t[m])):
        return rows, -1.0
    for i in range(m):
        if not t[i + 1] > t[i]:
            return rows, -1.0
    hull = 0.0
    rows[m, 0] = t[m]
    rows[m, 1] = 1.0
    for i in range(m):
        h = t[i + 1] - t[i]
        rows[i, 0] = t[i]
        for a in range(2):
            c = 2 + a * (DEG + 1)  # the axis's coefficients, ascending
            dp = p[i + 1, a] - p[i, a]
            rows[i, c] = p[i, a]
            hull = max(hull, abs(p[i, a]), abs(p[i + 1, a]))
            if v.shape[0] == 0:
                rows[i, c + 1] = dp / h
            else:
                v0, v1 = v[i, a], v[i + 1, a]
                rows[i, c + 1] = v0
                rows[i, c + 2] = 3 * dp / (h * h) - (2 * v0 + v1) / h
                rows[i, c + 3] = (v0 + v1) / (h * h) - 2 * dp / (h * h * h)
                hull = max(hull, abs(p[i, a] + v0 * h / 3), abs(p[i + 1, a] - v1 * h / 3))
            for j in range(4):
                if not math.isfinite(rows[i, c + j]):
                    return rows, math.nan
    return rows, hull


if njit is not None:
    _pieces = njit(cache=True, nogil=True)(_pieces)


def from_model(model: Any, index: int) -> Path:
    """From a ``tubecast.schemas`` trajectory model; the name defaults to the index."""
    name = model.name if model.name is not None else index
    if model.kind == "ppoly":
        return _bounded(from_ppoly(model.breakpoints, model.x, model.y, name))
    if model.kind == "bernstein":  # its control points are its hull: the schema bounds them
        return from_bernstein(model.t0, model.t1, model.control_points, name)
    if model.kind == "waypoints":
        # checked again, though the model was when built: a caller may have assigned to a
        # field since (assignments are not validated), and the compiled loop reads p[i + 1]
        # without bounds checks
        return from_waypoints(model.t, model.position, model.velocity, name, reach=MAX_REACH)
    raise ValueError(f"expected kind ppoly, bernstein or waypoints, got {model.kind!r}")


MAX_REACH = MAX_COORDINATE
"""How far from the origin a wire trajectory may go, m: every kind is held to its Bézier
hull, so one path is judged alike in any representation."""


def _bounded(path: Path) -> Path:
    """``path`` when the Bézier control points of every piece lie within ``±MAX_REACH``."""
    asc, h = path.ascending, np.diff(path.breakpoints)
    n = path.coef.shape[1] - 1
    scaled = asc[:, :, : n + 1] * h[:, None, None] ** np.arange(n + 1)  # on [0, 1]
    hull = np.abs(scaled @ BERNSTEIN[n][: n + 1, : n + 1]).max(axis=2)  # (m, 2)
    if not hull.max() <= MAX_REACH:
        piece, axis = np.unravel_index(int(np.argmax(hull)), hull.shape)
        raise ValueError(
            f"expected a trajectory within ±{MAX_REACH:g} m, got piece {piece} reaching "
            f"{hull[piece, axis]:.3g} m in {'xy'[axis]}"
        )
    return path
