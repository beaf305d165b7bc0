"""The client's trajectory builders produce what the engine evaluates."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.interpolate import CubicSpline

from tests.reference import de_casteljau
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


def test_from_scipy_reads_a_bpoly_as_the_curve_it_is() -> None:
    """A BPoly's coefficients were read as a PPoly's (x(2.5) came out 5.875, not 2.25, and a
    check of that other curve said "safe"); other spline objects are refused."""
    from scipy.interpolate import Akima1DInterpolator, BPoly, BSpline

    bx = BPoly.from_derivatives([1, 2, 3], [[0, 0], [1, 2], [4, 4]])
    by = BPoly.from_derivatives([1, 2, 3], [[0], [0], [0]])
    path = from_model(tr.from_scipy(bx, by), 0)
    q = np.linspace(1, 3, 41)
    np.testing.assert_allclose(path.at(q), np.c_[bx(q), by(q)], atol=1e-12)
    assert abs(path.at(np.array([2.5]))[0, 0] - 2.25) < 1e-12
    ts = np.linspace(0, 3, 7)
    ak = Akima1DInterpolator(ts, np.sin(ts))  # a PPoly subclass: taken as it is
    np.testing.assert_allclose(from_model(tr.from_scipy(ak, ak), 0).at(q)[:, 0], ak(q))
    complex_bpoly = BPoly(np.array([[1 + 1j, 2], [3, 4], [5, 6]]), [0, 1, 2])
    with pytest.raises(TypeError, match="complex"):  # its real parts are another curve
        tr.from_scipy(complex_bpoly, complex_bpoly)
    spline = BSpline(np.r_[[0] * 4, [1.5], [3] * 4], np.ones(5), 3)
    with pytest.raises(TypeError, match=r"x: expected a scipy\.interpolate\.PPoly.*got BSpline"):
        tr.from_scipy(spline, ak)
    with pytest.raises(ValueError, match=r"y: expected a spline of one coordinate.*\(4, 6, 2\)"):
        tr.from_scipy(ak, CubicSpline(ts, np.c_[ts, ts]))


@pytest.mark.parametrize("hermite", [False, True])
def test_waypoint_paths_match_scipy_densely(hermite: bool) -> None:
    """The compiled waypoint builder against numpy's linear interpolation and scipy's cubic
    Hermite spline, at 2,000 times across uneven waypoints."""
    from scipy.interpolate import CubicHermiteSpline

    from tubecast.service.core.trajectory import from_waypoints

    rng = np.random.default_rng(4)
    for n in (2, 3, 17, 200):
        t = 1.7e3 + np.cumsum(rng.uniform(0.01, 1.0, n))
        p = rng.normal(0, 20, (n, 2))
        v = rng.normal(0, 5, (n, 2)) if hermite else None
        path = from_waypoints(t, p, v)
        q = np.linspace(t[0], t[-1], 2000)
        if hermite:
            ref = np.c_[
                CubicHermiteSpline(t, p[:, 0], v[:, 0])(q),
                CubicHermiteSpline(t, p[:, 1], v[:, 1])(q),
            ]
        else:
            ref = np.c_[np.interp(q, t, p[:, 0]), np.interp(q, t, p[:, 1])]
        np.testing.assert_allclose(path.at(q), ref, rtol=1e-9, atol=1e-9)
    with pytest.raises(ValueError, match="far enough apart for a finite speed, got two 1e-300"):
        from_waypoints([0.0, 1e-300], [[0.0, 0.0], [1e10, 0.0]])  # a slope overflows


@pytest.mark.parametrize(
    ("t", "p", "v", "message"),
    [
        ([0.0, np.nan], [[0, 0], [1, 1]], None, "strictly increasing waypoint times"),
        ([np.inf, 1.0], [[0, 0], [1, 1]], None, "strictly increasing waypoint times"),
        ([0.0, 1.0, np.inf], [[0, 0], [1, 1], [2, 2]], None, "strictly increasing waypoint"),
        ([0.0, 1.0, 1.0], [[0, 0], [1, 1], [2, 2]], None, "strictly increasing waypoint times"),
        ([0.0, 2.0, 1.0], [[0, 0], [1, 1], [2, 2]], None, "strictly increasing waypoint times"),
        ([0.0], [[0, 0]], None, "at least 2 finite"),
        (3.0, [[0, 0]], None, "at least 2 finite"),
        ([[0.0, 1.0]], [[0, 0]], None, "at least 2 finite"),
        ([0.0, 1.0], [[0, 0]], None, r"one position per time, of shape \(2, 2\)"),
        ([0.0, 1.0], [[0, 0], [1, 1]], [[0, 0]], r"one velocity per time, of shape \(2, 2\)"),
        ([0.0, 1.0], [[0, np.inf], [1, 1]], None, "finite waypoint positions and velocities"),
        ([0.0, 1.0], [[0, 0], [1, 1]], [[0, np.nan], [1, 1]], "finite waypoint positions"),
    ],
)
def test_bad_waypoints_say_what_is_wrong(t, p, v, message) -> None:
    """The compiled builder checks the times itself: each mistake keeps its own message."""
    from tubecast.service.core.trajectory import from_waypoints

    with pytest.raises(ValueError, match=message):
        from_waypoints(t, p, v)


def test_waypoint_paths_are_built_in_the_search_layout() -> None:
    """``rows`` are built first and ``breakpoints``, ``ascending`` and ``coef`` are views of
    them: they must agree with the layout ``search_layout.path_rows`` makes from the pieces."""
    from tubecast.service.core.search_layout import path_rows
    from tubecast.service.core.trajectory import Path, from_waypoints

    t = [0.0, 1.0, 3.0, 3.5]
    p = [[0, 0], [1, 2], [5, 5], [6, 4]]
    for v in (None, [[1, 0], [1, 1], [0, 2], [3, -1]]):
        path = from_waypoints(t, p, v)
        np.testing.assert_array_equal(path.breakpoints, t)
        np.testing.assert_array_equal(path.rows, path_rows(path.breakpoints, path.ascending))
        # the PPoly view, rebuilt by the public constructor, gives the same pieces
        again = Path(np.array(t), np.ascontiguousarray(path.coef))
        np.testing.assert_array_equal(again.rows, path.rows)


@pytest.mark.parametrize("origin", [0.0, 1e5, 1e6])
def test_a_bezier_far_from_the_origin_is_the_curve_to_a_few_ulps(origin: float) -> None:
    """The control points' conversion to powers lost 2·10⁻⁸ m at 10⁶ m (alternating binomial
    sums 35× the coordinates): a graze 2·10⁻⁹ m deep came back "safe"."""
    from fractions import Fraction

    rng = np.random.default_rng(7)
    cp = origin + np.cumsum(rng.uniform(-20, 20, (8, 2)), axis=0)
    t0, t1 = 1.0, 4.0
    path = from_model(tr.bezier(t0, t1, cp), 0)
    q = np.linspace(t0, t1, 41)
    worst = 0.0
    for t, got in zip(q, path.at(q), strict=True):
        w = (Fraction(t) - Fraction(t0)) / Fraction(t1 - t0)
        exact = de_casteljau([[Fraction(a), Fraction(b)] for a, b in cp], w)
        worst = max(worst, *(abs(float(Fraction(g) - e)) for g, e in zip(got, exact, strict=True)))
    # a few ulps of the coordinates, plus the power form's own rounding near the origin
    assert worst <= 16 * np.spacing(np.abs(cp).max()) + 1e-12, worst


def test_a_bpoly_far_from_the_origin_is_the_curve_to_a_few_ulps() -> None:
    """scipy's ``PPoly.from_bernstein_basis`` rounds as the engine's old Bézier conversion did."""
    from fractions import Fraction

    from scipy.interpolate import BPoly

    rng = np.random.default_rng(3)
    bps = np.array([1.0, 2.5, 4.0])
    cx, cy = (1e6 + np.cumsum(rng.uniform(-20, 20, (8, 2)), axis=0) for _ in range(2))
    path = from_model(tr.from_scipy(BPoly(cx, bps), BPoly(cy, bps)), 0)
    worst = 0.0
    for t in np.linspace(1.0, 4.0, 41):
        j = min(int(t >= bps[1]), 1)
        w = (Fraction(t) - Fraction(bps[j])) / Fraction(bps[j + 1] - bps[j])
        exact = [de_casteljau([[Fraction(v)] for v in c[:, j]], w)[0] for c in (cx, cy)]
        got = path.at(np.array([t]))[0]
        worst = max(worst, *(abs(float(Fraction(g) - e)) for g, e in zip(got, exact, strict=True)))
    assert worst <= 16 * np.spacing(1e6), worst
