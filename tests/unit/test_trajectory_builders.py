"""The client's trajectory builders produce what the engine evaluates."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.interpolate import CubicSpline

from tubecast.client import trajectories as tr
from tubecast.service.core.trajectory import from_model


def test_straight_and_constant_velocity() -> None:
    a = tr.straight(1.0, 3.0, (0.0, 0.0), (20.0, -4.0), name="a")
    b = tr.constant_velocity(1.0, 2.0, (0.0, 0.0), (10.0, -2.0))
    for m in (a, b):
        path = from_model(m, 0)
        np.testing.assert_allclose(path.at(np.array([2.0])), [[10.0, -2.0]])
    assert a.name == "a" and from_model(a, 5).name == "a" and from_model(b, 5).name == 5


def test_waypoints_with_velocity_are_hermite() -> None:
    m = tr.waypoints([0.0, 1.0, 2.0], [(0, 0), (1, 1), (2, 0)], velocity=[(1, 2), (1, 0), (1, -2)])
    path = from_model(m, 0)
    h = 1e-6
    slope = (path.at(np.array([1.0 + h])) - path.at(np.array([1.0 - h]))) / (2 * h)
    np.testing.assert_allclose(slope, [[1.0, 0.0]], atol=1e-5)


def test_bezier_endpoints_and_scipy_splines() -> None:
    m = tr.bezier(0.0, 2.0, [(0, 0), (5, 5), (10, 0)])
    path = from_model(m, 0)
    np.testing.assert_allclose(path.at(np.array([0.0, 1.0, 2.0])), [[0, 0], [5, 2.5], [10, 0]])
    ts = np.linspace(0, 3, 7)
    sx, sy = CubicSpline(ts, np.sin(ts)), CubicSpline(ts, np.cos(ts))
    path = from_model(tr.from_scipy(sx, sy), 0)
    q = np.linspace(0, 3, 31)
    np.testing.assert_allclose(path.at(q), np.c_[sx(q), sy(q)], atol=1e-12)
    with pytest.raises(ValueError, match="same breakpoints"):
        tr.from_scipy(sx, CubicSpline(ts * 2, ts))
