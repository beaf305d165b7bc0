"""The collision engine against brute force on an independent dense oracle."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.interpolate import PPoly
from scipy.special import comb

from tests.reference import DenseWorld, de_casteljau
from tubecast.service.core.collision import MIN_TOL, check_pairs
from tubecast.service.core.trajectory import from_bernstein, from_ppoly, from_waypoints
from tubecast.service.core.tube import build_tube

ENDPOINT_TOL = 1e-6  # s, docs/collisions.md#exactness


def window(rng: np.random.Generator, intention: bool):
    n = int(rng.integers(2, 12))
    t = np.sort(rng.uniform(0.0, 1.0, n))
    t = t[np.r_[True, np.diff(t) > 1e-3]]
    v0 = rng.normal(0, 6, 2)
    pos = t[:, None] * v0 + rng.normal(0, 0.3, (len(t), 2))
    vel = np.tile(v0 * 10 / 30, (len(t), 1)) + rng.normal(0, 0.3, (len(t), 2))
    pvar = rng.uniform(0.01, 1.0, (len(t), 2))
    vvar = rng.uniform(0.01, 1.0, (len(t), 2))
    intent = None
    if intention:
        intent = (
            t[-1] + rng.uniform(0.5, 3.0),
            v0 * 3 + rng.normal(0, 2, 2),
            v0 + rng.normal(0, 1, 2),
            rng.uniform(0.1, 4, 2),
            rng.uniform(0.1, 4, 2),
        )
    return t, pos, vel, pvar, vvar, intent


def bernstein_eval(t0, t1, cp, q):
    cp = np.asarray(cp)
    n = len(cp) - 1
    w = (q - t0) / (t1 - t0)
    basis = np.stack([comb(n, i) * w**i * (1 - w) ** (n - i) for i in range(n + 1)], axis=1)
    return basis @ cp


def random_path(rng: np.random.Generator, tube, t_lo: float, t_hi: float, kind: str):
    """A path that wanders around the tube's mean, with its own independent evaluator."""
    if kind == "bernstein":
        k = int(rng.integers(1, 8))
        ts = np.linspace(t_lo, t_hi, k + 1)
        cp = tube.mean_at(np.maximum(ts, tube.t_a)) + rng.normal(0, 4, (k + 1, 2))
        return from_bernstein(t_lo, t_hi, cp), lambda q: bernstein_eval(t_lo, t_hi, cp, q)
    inner = np.sort(rng.uniform(t_lo + 1e-2, t_hi - 1e-2, int(rng.integers(0, 5))))
    inner = inner[np.r_[True, np.diff(inner) > 1e-2]] if len(inner) else inner
    ts = np.r_[t_lo, inner, t_hi]
    pts = tube.mean_at(np.maximum(ts, tube.t_a)) + rng.normal(0, 4, (len(ts), 2))
    if kind == "waypoints":
        return from_waypoints(ts, pts), lambda q: np.stack(
            [np.interp(q, ts, pts[:, 0]), np.interp(q, ts, pts[:, 1])], axis=1
        )
    # ppoly: random continuous cubics (a jump would make the minimum an unattained infimum)
    m = len(ts) - 1
    cx = rng.normal(0, 2, (4, m))
    cy = rng.normal(0, 2, (4, m))
    cx[-1, 0], cy[-1, 0] = pts[0]
    for i in range(1, m):
        h = ts[i] - ts[i - 1]
        cx[-1, i], cy[-1, i] = np.polyval(cx[:, i - 1], h), np.polyval(cy[:, i - 1], h)
    px, py = PPoly(cx, ts), PPoly(cy, ts)
    return from_ppoly(ts, cx, cy), lambda q: np.stack([px(q), py(q)], axis=1)


def assert_same(engine, oracle, what):
    assert len(engine) == len(oracle), f"{what}: engine {engine} vs oracle {oracle}"
    for (a, b), (c, d) in zip(engine, oracle, strict=True):
        assert abs(a - c) <= ENDPOINT_TOL and abs(b - d) <= ENDPOINT_TOL, (
            f"{what}: engine {(a, b)} vs oracle {(c, d)}"
        )


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 2**32 - 1),
    kind=st.sampled_from(["bernstein", "waypoints", "ppoly"]),
    intention=st.booleans(),
    kappa=st.sampled_from([1.0, 2.0, 3.0]),
)
def test_random_worlds_match_brute_force(seed, kind, intention, kappa) -> None:
    rng = np.random.default_rng(seed)
    data = window(rng, intention)
    tube = build_tube(*data[:5], intention=data[5])
    t_lo = data[0][-1] - rng.uniform(0, 0.5)
    t_hi = data[0][-1] + rng.uniform(0.5, 4.0)
    path, path_fn = random_path(rng, tube, t_lo, t_hi, kind)
    delta = float(rng.uniform(0.3, 4.0))
    (res,) = check_pairs([tube], [path], [(0, 0)], delta, kappa)
    lo, hi = res.span
    assert lo == max(t_lo, data[0][-1]) and hi == t_hi
    knots = np.concatenate([tube.knots, path.breakpoints])
    oracle = DenseWorld(data, path_fn).sets(lo, hi, delta, kappa, extra=knots)
    assert_same(res.axis_x, oracle["x"], "axis x")
    assert_same(res.axis_y, oracle["y"], "axis y")
    assert_same(res.intervals, oracle["d"], "euclidean")
    dmin, _ = oracle["min"]
    # an attained value (never below the true minimum) within MIN_TOL above it
    assert abs(res.min_distance - dmin) <= 2 * MIN_TOL * (1 + dmin)
    assert res.collision == bool(oracle["d"])
    assert res.collision == (res.min_distance <= delta)  # the two never disagree


def paper_tube(intention: bool = True, origin: float = 0.0):
    t = np.linspace(0.0, 1.0, 10)
    pos = np.c_[origin + 10 * t, origin + 3.5 + 0 * t]
    vel = np.c_[np.full(10, 10.0), np.zeros(10)]
    var = np.tile([0.25, 0.01], (10, 1))
    intent = (
        (
            3.0,
            np.array([origin + 30.0, origin + 3.5]),
            np.array([10.0, 0.0]),
            np.array([1.0, 0.0625]),
            np.array([1.0, 0.0625]),
        )
        if intention
        else None
    )
    data = (t, pos, vel, var, var.copy(), intent)
    return build_tube(*data[:5], intention=intent), data


def band_taylor(tube, t_star: float, kappa: float, sign: float = 1.0):
    """Value, slope and curvature at t* of μ ± κσ on both axes (exact from the pieces)."""
    i = int(np.searchsorted(tube.knots, t_star, side="right") - 1)
    x = t_star - tube.knots[i]
    out = np.zeros((3, 2))
    for a in (0, 1):
        mu = np.poly1d(tube.mean[a][:, i])
        var = np.poly1d(tube.var[a][:, i])
        s0, s1, s2 = var(x), var.deriv(1)(x), var.deriv(2)(x)
        sd = np.sqrt(s0)
        sd1 = s1 / (2 * sd)
        sd2 = (s2 * sd - s1 * sd1) / (2 * s0)
        out[:, a] = [
            mu(x) + sign * kappa * sd,
            mu.deriv(1)(x) + sign * kappa * sd1,
            mu.deriv(2)(x) + sign * kappa * sd2,
        ]
    return out


def graze_path(
    tube,
    t_star: float,
    delta: float,
    depth: float,
    direction,
    kappa: float = 2.0,
    curvature: float = 50.0,
):
    """A quadratic path whose distance to the box corner region is Δ − depth + c s² + O(s³)."""
    direction = np.asarray(direction, float) / np.hypot(*direction)
    c0, c1, c2 = band_taylor(tube, t_star, kappa)
    lo, hi = t_star - 0.05, t_star + 0.05
    # p(t) = c0 + c1 s + (c2/2) s² + (Δ − depth + curvature s²) · direction, s = t − t*
    a0 = c0 + (delta - depth) * direction
    a1 = c1
    a2 = c2 / 2 + curvature * direction
    # PPoly on [lo, hi] with local variable t − lo: re-centre the quadratic at lo
    d = lo - t_star
    coef = np.stack([a2, a1 + 2 * a2 * d, a0 + a1 * d + a2 * d * d])  # (3, 2)
    path = from_ppoly([lo, hi], coef[:, :1], coef[:, 1:])
    return path, lambda q: np.stack(
        [np.polyval(coef[:, 0], q - lo), np.polyval(coef[:, 1], q - lo)], axis=1
    )


@pytest.mark.parametrize("direction", [(1.0, 0.0), (0.0, 1.0), (1.0, 1.0), (0.6, 0.8)])
def test_graze_just_inside_is_a_collision(direction) -> None:
    tube, data = paper_tube()
    delta, t_star = 2.0, 1.9
    path, fn = graze_path(tube, t_star, delta, 1e-6, direction)
    (res,) = check_pairs([tube], [path], [(0, 0)], delta)
    assert res.collision, res
    assert res.box and res.intervals
    ((a, b),) = res.intervals
    assert a < t_star < b and b - a < 1e-3
    oracle = DenseWorld(data, fn).sets(a - 0.01, b + 0.01, delta, 2.0, samples=20_001)
    assert_same(res.intervals, oracle["d"], "graze")
    assert delta - 1.1e-6 <= res.min_distance <= delta - 0.9e-6
    assert abs(res.min_distance_time - t_star) < 1e-3


@pytest.mark.parametrize("direction", [(1.0, 0.0), (1.0, 1.0)])
def test_graze_just_outside_is_not(direction) -> None:
    tube, _ = paper_tube()
    path, _ = graze_path(tube, 1.9, 2.0, -1e-6, direction)
    (res,) = check_pairs([tube], [path], [(0, 0)], 2.0)
    assert not res.collision and not res.intervals
    assert 2.0 + 0.9e-6 <= res.min_distance <= 2.0 + 1.1e-6


@pytest.mark.parametrize("direction", [(1.0, 0.0), (0.6, 0.8)])
def test_exact_tangency_counts_as_contact(direction) -> None:
    tube, _ = paper_tube()
    path, _ = graze_path(tube, 1.9, 2.0, 0.0, direction)
    (res,) = check_pairs([tube], [path], [(0, 0)], 2.0)
    assert res.collision
    ((a, b),) = res.intervals
    assert a <= 1.9 + 1e-6 and b >= 1.9 - 1e-6 and b - a < 1e-4
    assert abs(res.min_distance - 2.0) < 1e-9


@pytest.mark.parametrize("origin", [1e5, 1e6, 1e9])
@pytest.mark.parametrize("direction", [(1.0, 0.0), (0.6, 0.8), (0.0, 1.0)])
def test_far_from_the_origin_a_graze_a_few_ulps_deep_is_found(origin, direction) -> None:
    """docs/collisions.md: far out, grazes deeper than the coordinates' rounding are found,
    and a clearance as small is not taken for one."""
    tube, _ = paper_tube(origin=origin)
    ulp = float(np.spacing(origin))
    path, _ = graze_path(tube, 1.9, 2.0, 8 * ulp, direction)
    (res,) = check_pairs([tube], [path], [(0, 0)], 2.0)
    assert res.collision and res.min_distance <= 2.0
    assert abs(res.min_distance_time - 1.9) < 1e-3
    path, _ = graze_path(tube, 1.9, 2.0, -8 * ulp, direction)
    (res,) = check_pairs([tube], [path], [(0, 0)], 2.0)
    assert not res.collision
    assert abs(res.min_distance - (2.0 + 8 * ulp)) < 8 * ulp


def test_a_degree_7_bezier_graze_far_from_the_origin_is_found() -> None:
    """Found by review: 2·10⁻⁹ m deep at 10⁶ m (16 ulps), and "safe" while the control points
    went to powers by alternating sums. The truth here is the tube's PPoly and de Casteljau
    on the control points at 50 digits."""
    import mpmath as mp

    from tubecast.schemas import BernsteinTrajectory, CheckRequest, Observation
    from tubecast.service import Predictor

    x0, pr = 1e6, Predictor()
    for t in (0.0, 0.5, 1.0):
        v = (10.0, 2.0)
        pr.observe(Observation(obstacle="car", t=t, position=(x0 + 10 * t, x0 + 2 * t), velocity=v))
    cp = [
        [1000039.7425208689, 1000001.9935948551], [1000029.1832755168, 1000002.2793853962],
        [1000025.7096641108, 1000002.5651759374], [1000028.6923025609, 1000002.8509664785],
        [1000037.6685487246, 1000003.1367570197], [1000052.342502406, 1000003.4225475608],
        [1000072.5850053559, 1000003.7083381019], [1000098.4336412725, 1000003.9941286431],
    ]  # fmt: skip
    traj = BernsteinTrajectory(t0=1.0, t1=4.0, control_points=cp)
    r = pr.check(CheckRequest(trajectories=[traj], safety_distance=1.0)).results[0]
    tube = pr.tube("car", until=5.0)
    assert tube.breakpoints[-2] <= 1.0  # after t_b: the last piece

    def horner(coefs: list[float], x: mp.mpf) -> mp.mpf:  # highest power first
        out = mp.mpf(0)
        for c in coefs:
            out = out * x + mp.mpf(c)
        return out

    def d(t: float) -> mp.mpf:
        i = len(tube.breakpoints) - 2
        x, w = mp.mpf(t) - mp.mpf(tube.breakpoints[i]), (mp.mpf(t) - 1) / 3
        here = de_casteljau([[mp.mpf(a), mp.mpf(b)] for a, b in cp], w)
        out = []
        for ax, (mc, vc) in enumerate(((tube.mean_x, tube.var_x), (tube.mean_y, tube.var_y))):
            mu = horner([row[i] for row in mc], x)
            sd = mp.sqrt(horner([row[i] for row in vc], x))
            out.append(max(mp.mpf(0), abs(here[ax] - mu) - 2 * sd))
        return mp.sqrt(out[0] ** 2 + out[1] ** 2)

    with mp.workdps(50):
        truth = float(d(r.min_distance_time) - 1)
    assert truth < -1.9e-9  # the graze is real, and the engine's time is inside it
    assert not r.safe and abs((r.min_distance - 1.0) - truth) < 1e-10


@pytest.mark.parametrize(
    ("kappa", "x"),
    [
        (2.0, [0.27484132699328756, -1.27510831579398, 6.833719091354119, 11.970065084782318,
               7.6581678784878235]),
        (1000.0, [137.42066349664378, -637.55415789699, 2917.8595456770595, 6151.27802359613,
                  2044.1192461923038]),
    ],
)  # fmt: skip
def test_a_near_graze_of_one_axis_adds_no_axis_or_box_intervals(kappa: float, x: list) -> None:
    """Found by review: d_x stays 10⁻⁷ m (κ = 2) or 10⁻⁵ m (κ = 1000) above Δ near t = 2, yet
    the axis set's plain range bounds left nodes undecided down to leaves, reported as 9 and
    3,891 spurious x and box intervals (the Euclidean set was right)."""
    from tubecast.schemas import CheckRequest, Observation, PPolyTrajectory
    from tubecast.service import Predictor

    pr = Predictor()
    for t in (0.0, 0.5, 1.0):
        pr.observe(Observation(obstacle="car", t=t, position=(2 * t, 0.4 * t), velocity=(2, 0.4)))
    y = [[0.0], [0.0], [0.0], [0.13336854460722616], [0.46541669460986296]]  # on mean_y
    path = PPolyTrajectory(breakpoints=[1.5, 2.5], x=[[c] for c in x], y=y)
    req = CheckRequest(trajectories=[path], safety_distance=1.0, kappa=kappa)
    o = pr.check(req).results[0].obstacles[0]
    tube = pr.tube("car", until=3.0)
    q = np.linspace(1.9, 2.1, 200_001)  # the near graze, densely: it never reaches Δ
    mean, var = (
        PPoly(np.array(tube.mean_x), tube.breakpoints),
        PPoly(np.array(tube.var_x), tube.breakpoints),
    )
    dx = np.abs(PPoly(np.array([[c] for c in x]), [1.5, 2.5])(q) - mean(q)) - kappa * np.sqrt(
        var(q)
    )
    assert dx.min() - 1.0 > 0.5 * (1e-7 if kappa == 2 else 1e-5)
    near = [iv for iv in o.axis_intervals.x if iv[1] > 1.9]
    assert near == [] and all(b < 1.9 for _, b in o.box_intervals)
    assert len(o.axis_intervals.x) == len(o.box_intervals) == (0 if kappa == 2 else 1)
    # the other way: moved 10⁻⁹ m inside Δ, the mean-value bound must not drop the graze
    t_star = float(q[np.argmin(dx)])
    inside = [*x[:-1], x[-1] - (dx.min() - 1.0) - 1e-9]
    path = PPolyTrajectory(breakpoints=[1.5, 2.5], x=[[c] for c in inside], y=y)
    req = CheckRequest(trajectories=[path], safety_distance=1.0, kappa=kappa)
    o = pr.check(req).results[0].obstacles[0]
    for sets in (o.axis_intervals.x, o.box_intervals, o.intervals):
        assert any(a - 1e-6 <= t_star <= b + 1e-6 for a, b in sets), sets


@pytest.mark.parametrize("speed", [1e2, 1e3, 1e4, 1e5])
def test_a_path_through_a_box_corner_reports_its_minimum(speed: float) -> None:
    """Found by review: through a corner of the κσ box d has a V-shaped zero (one axis is 0
    on each side), which no bound settles; the leaf's middle was reported, off by the leaf's
    2·10⁻⁸ s times the speed (2.4·10⁻⁶ m at 1 km/s), past the 10⁻⁷ m promised."""
    t = np.array([0.0, 0.5, 1.0])
    var = np.full((3, 2), 0.01)
    tube = build_tube(t, t[:, None] * [2.0, 0.4], np.tile([2.0, 0.4], (3, 1)), var, var)
    tc = 2.0123
    at = np.array([tc])
    corner = tube.mean_at(at)[0] + 2.0 * tube.sigma_at(at)[0]
    for angle in np.linspace(0.2, 1.3, 12):
        step = speed * np.array([np.cos(angle), -np.sin(angle)])
        path = from_waypoints([tc - 0.3, tc + 0.7], [corner - 0.3 * step, corner + 0.7 * step])
        (res,) = check_pairs([tube], [path], [(0, 0)], 1.0, 2.0)
        gap = np.maximum(0, np.abs(path.at(at)[0] - tube.mean_at(at)[0]) - 2 * tube.sigma_at(at)[0])
        truth = float(np.hypot(*gap))  # the path is on the corner at tc: ≈ 0
        assert res.collision and 0 <= res.min_distance <= truth + MIN_TOL, angle


def test_agent_inside_the_tube_for_the_whole_span() -> None:
    tube, _ = paper_tube(intention=False)
    ts = np.array([1.0, 4.0])
    path = from_waypoints(ts, tube.mean_at(ts))  # the mean is linear after t_b: identical
    (res,) = check_pairs([tube], [path], [(0, 0)], 0.5)
    assert res.intervals == [(1.0, 4.0)] == res.box
    assert res.axis_x == [(1.0, 4.0)] == res.axis_y
    assert res.min_distance == 0.0


def test_intervals_touch_the_span_ends_and_cross_pieces() -> None:
    tube, data = paper_tube()
    # waypoints through the tube at both ends, far away in the middle, across t_I = 3
    ts = np.array([0.5, 1.2, 1.8, 2.8, 3.4, 4.0])
    off = np.array([[0, 0], [0, 0], [0, 9], [0, 9], [0, 9], [0, 0.0]])
    pts = tube.mean_at(ts) + off
    path = from_waypoints(ts, pts)
    fn = lambda q: np.stack([np.interp(q, ts, pts[:, 0]), np.interp(q, ts, pts[:, 1])], axis=1)  # noqa: E731
    (res,) = check_pairs([tube], [path], [(0, 0)], 1.0)
    assert res.span == (1.0, 4.0)
    assert res.intervals[0][0] == 1.0 and res.intervals[-1][1] == 4.0
    assert len(res.intervals) == 2
    oracle = DenseWorld(data, fn).sets(1.0, 4.0, 1.0, 2.0)
    assert_same(res.intervals, oracle["d"], "ends")


def test_hundreds_of_intervals_are_all_reported() -> None:
    """More intervals than the kernel's first buffers hold: it must grow them, not drop any."""
    tube, data = paper_tube()
    ts = np.linspace(1.0, 4.0, 601)  # in and out of the tube every 5 ms
    off = np.where(np.arange(len(ts)) % 2 == 0, 0.0, 9.0)
    pts = tube.mean_at(ts) + off[:, None] * np.array([0.0, 1.0])
    path = from_waypoints(ts, pts)
    fn = lambda q: np.stack([np.interp(q, ts, pts[:, 0]), np.interp(q, ts, pts[:, 1])], axis=1)  # noqa: E731
    (res,) = check_pairs([tube], [path], [(0, 0)], 1.0)
    assert len(res.intervals) > 250
    oracle = DenseWorld(data, fn).sets(1.0, 4.0, 1.0, 2.0)
    assert_same(res.intervals, oracle["d"], "many")
    assert_same(res.axis_y, oracle["y"], "many y")


def test_threads_searching_at_once_agree_with_one_thread() -> None:
    """The compiled pass runs without the GIL on a per-thread scratch: no thread sees another's."""
    import threading

    from tubecast.service.core.collision import solve

    rng = np.random.default_rng(11)
    worlds = []
    for _ in range(6):
        ws = [window(rng, bool(k % 2)) for k in range(4)]
        tubes = [build_tube(*w[:5], intention=w[5]) for w in ws]
        t_b = max(t.as_of for t in tubes)
        paths = [random_path(rng, tubes[0], t_b, t_b + 3.0, "bernstein") for _ in range(3)]
        worlds.append((tubes, paths))
    serial = [solve(tubes, [p for p, _ in paths], 1.5) for tubes, paths in worlds]
    assert sum(len(s.ends) for s in serial) > 0, "the worlds should have intervals to compare"
    found: dict[int, list] = {}

    def run(w: int) -> None:
        tubes, paths = worlds[w]
        found[w] = [solve(tubes, [p for p, _ in paths], 1.5) for _ in range(40)]

    threads = [threading.Thread(target=run, args=(w,)) for w in range(len(worlds))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for w, want in enumerate(serial):
        for got in found[w]:
            assert (got.ends, got.cuts, got.least, got.where) == (
                want.ends,
                want.cuts,
                want.least,
                want.where,
            )


def test_horizon_and_past_trajectories() -> None:
    tube, _ = paper_tube(intention=False)
    ts = np.array([1.0, 4.0])
    path = from_waypoints(ts, tube.mean_at(ts))
    (res,) = check_pairs([tube], [path], [(0, 0)], 1.0, horizon=(2.0, 2.5))
    assert res.span == (2.0, 2.5) and res.intervals == [(2.0, 2.5)]
    past = from_waypoints([0.0, 0.5], [[0, 0], [1, 1]])
    (res,) = check_pairs([tube], [past], [(0, 0)], 1.0)
    assert res.span is None and not res.intervals


@pytest.mark.parametrize(
    "build",
    [
        lambda: from_waypoints([1.0, 1.0], [[0, 0], [1, 1]]),
        lambda: from_bernstein(2.0, 2.0, [[0, 0], [1, 1]]),
        lambda: from_ppoly([1.0, 1.0], [[1.0]], [[1.0]]),
        lambda: from_ppoly([1.0, 2.0], np.zeros((9, 1)), np.zeros((9, 1))),
        lambda: from_waypoints([1.0, 2.0], [[0, np.nan], [1, 1]]),
    ],
)
def test_bad_trajectories_are_rejected(build) -> None:
    with pytest.raises(ValueError, match="expected"):
        build()


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), kappa=st.floats(0.0, 3.0))
def test_box_contains_the_euclidean_set(seed, kappa) -> None:
    rng = np.random.default_rng(seed)
    data = window(rng, bool(seed % 2))
    tube = build_tube(*data[:5], intention=data[5])
    path, _ = random_path(rng, tube, data[0][-1], data[0][-1] + 3.0, "bernstein")
    (res,) = check_pairs([tube], [path], [(0, 0)], float(rng.uniform(0.3, 4.0)), kappa)
    for a, b in res.intervals:
        assert any(c <= a and b <= d for c, d in res.box), (res.intervals, res.box)
    for a, b in res.box:
        assert any(c <= a and b <= d for c, d in res.axis_x)
        assert any(c <= a and b <= d for c, d in res.axis_y)


def test_compiled_search_equals_the_interpreted_one() -> None:
    """The numba kernel and the same code run by the interpreter give the same answers."""
    script = textwrap.dedent(
        """
        import json, sys
        import numpy as np
        from tests.unit.test_collision import random_path, window
        from tubecast.service.core.collision import check_pairs
        from tubecast.service.core.tube import build_tube

        rng = np.random.default_rng(5)
        out = []
        for seed in range(3):
            data = window(rng, True)
            tube = build_tube(*data[:5], intention=data[5])
            path, _ = random_path(rng, tube, data[0][-1], data[0][-1] + 2.0, "bernstein")
            (r,) = check_pairs([tube], [path], [(0, 0)], 2.5)
            out.append([r.axis_x, r.axis_y, r.box, r.intervals, r.min_distance])
        json.dump(out, sys.stdout)
        """
    )
    runs = []
    for disable in ("0", "1"):
        env = {**os.environ, "NUMBA_DISABLE_JIT": disable}
        done = subprocess.run(
            [sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=600,
            cwd=Path(__file__).resolve().parents[2],  # the script imports the tests package
        )  # fmt: skip
        assert done.returncode == 0, done.stderr
        runs.append(json.loads(done.stdout))
    fast, slow = runs
    assert any(row[0] for row in fast), "the worlds should have axis sets to compare"
    for f, s in zip(fast, slow, strict=True):
        for kind in range(4):
            assert np.allclose(np.ravel(f[kind]), np.ravel(s[kind]), atol=1e-12), kind
        assert f[4] == pytest.approx(s[4], abs=1e-12)


def test_warm_up_compiles_what_real_checks_run() -> None:
    """One compiled signature serves every check: none compiles on a live query."""
    from tubecast.service.core import pair_search
    from tubecast.service.core.collision import warm_up

    if not hasattr(pair_search.check, "signatures"):
        pytest.skip("numba is not installed")
    warm_up()
    rng = np.random.default_rng(2)
    tubes = [build_tube(*window(rng, bool(k % 2))[:5]) for k in range(3)]
    t_b = max(t.as_of for t in tubes)
    paths = [from_waypoints([t_b, t_b + 2.0], rng.normal(0, 5, (2, 2))) for _ in range(2)]
    check_pairs(tubes, paths, [(i, j) for j in range(2) for i in range(3)], 1.0, horizon=(0, 9))
    assert len(pair_search.check.signatures) == 1, pair_search.check.signatures


def test_packed_tubes_are_reused_only_for_the_same_tubes() -> None:
    """Any order, subset or repeat of tubes answers as each tube alone (the packing cache)."""
    rng = np.random.default_rng(5)
    tubes = [build_tube(*window(rng, bool(k % 2))[:5]) for k in range(3)]
    t_b = max(t.as_of for t in tubes)
    path = from_waypoints([t_b, t_b + 3.0], rng.normal(0, 3, (2, 2)))
    alone = [check_pairs([t], [path], [(0, 0)], 2.0)[0] for t in tubes]
    for order in ([0, 1, 2], [2, 0, 1], [1], [0, 1, 2], [2, 1]):
        got = check_pairs(
            [tubes[i] for i in order], [path], [(k, 0) for k in range(len(order))], 2.0
        )
        for k, i in enumerate(order):
            assert got[k].intervals == alone[i].intervals, (order, k)
            assert got[k].axis_x == alone[i].axis_x and got[k].axis_y == alone[i].axis_y
            assert got[k].min_distance == alone[i].min_distance
    assert any(r.axis_x or r.axis_y for r in alone), "the world should have sets to compare"


def test_the_packing_cache_stays_bounded() -> None:
    from tubecast.service.core import collision

    rng = np.random.default_rng(6)
    tubes = [build_tube(*window(rng, False)[:5]) for _ in range(40)]
    for t in tubes:  # 40 different tube lists (one tube alone is its own packing)
        collision._tube_rows([t, tubes[0]])
    assert len(collision._PACKED) == collision._PACKED_SIZE, "the cache should fill and evict"
    big = tubes * 200  # 8,000 tubes: several MB packed
    before = dict(collision._PACKED)
    collision._tube_rows(big)
    assert dict(collision._PACKED).keys() == before.keys(), "a huge packing is not kept"
    held = sum(entry[0] for entry in collision._PACKED.values())
    assert held == collision._packed_bytes <= collision._PACKED_BYTES


def _rider_world():
    """A predictor tracking obstacle "o" (10 observations on [0, 0.9]) and its tube."""
    from tubecast.schemas import Observation
    from tubecast.service import Predictor

    p = Predictor()
    for i in range(10):
        t = 0.1 * i
        p.observe(
            Observation(
                obstacle="o", t=t, position=(2 * t, 1.0), velocity=(2.0, 0.3),
                position_variance=(0.04, 0.04), velocity_variance=(0.09, 0.09),
            )
        )  # fmt: skip
    return p, p.tube("o", until=20.0)


def _edge(tube, kappa: float, t: float, offset: float = 0.0) -> list:
    """Taylor coefficients at ``t`` (lowest power first, degree 7, 40 digits, as mpmath
    numbers) of μ_x + κσ_x + Δ + ``offset`` with Δ = 1, on the tube's last piece."""
    import mpmath as mp

    with mp.workdps(40):
        var = [mp.mpf(c) for c in np.array(tube.var_x)[:, -1]]
        mx = [mp.mpf(c) for c in np.array(tube.mean_x)[:, -1]]

        def poly(c, x):
            return sum(a * x ** (len(c) - 1 - i) for i, a in enumerate(c))

        def edge(x):
            return poly(mx, x) + kappa * mp.sqrt(poly(var, x)) + 1 + offset

        return list(mp.taylor(edge, mp.mpf(t) - tube.as_of, 7))


def _mean_y(tube, t0: float) -> list[float]:
    """The mean's y on its last piece as a cubic in t − ``t0`` (highest power first)."""
    c = np.array(tube.mean_y)[:, -1]
    h = t0 - tube.as_of
    return [c[0], 3 * c[0] * h + c[1], 3 * c[0] * h**2 + 2 * c[1] * h + c[2], np.polyval(c, h)]


def _riding(kappa: float, pieces: int, offset: float):
    """A predictor and a candidate whose x is μ_x + κσ_x + Δ + ``offset`` (Δ = 1) over
    ``pieces`` pieces of 1 ms from t = 1.4, exact to double rounding; y on the mean.
    Found by review."""
    from tubecast.schemas import PPolyTrajectory

    p, tube = _rider_world()
    ts = np.linspace(1.4, 1.4 + pieces / 1000.0, pieces + 1)
    x = [[float(c) for c in _edge(tube, kappa, t, offset)[::-1]] for t in ts[:-1]]
    y = [_mean_y(tube, t) for t in ts[:-1]]
    return p, PPolyTrajectory(
        breakpoints=ts.tolist(), x=np.transpose(x).tolist(), y=np.transpose(y).tolist()
    )


@pytest.mark.parametrize("kappa", [2.0, 1000.0])
def test_a_candidate_riding_the_boundary_is_contact_and_its_search_is_bounded(kappa) -> None:
    """On Δ along an arc (to rounding), the set search split down to 2·10⁻⁸ s leaves all
    along it: 3 ms per 1 ms piece at κ = 2, 25 ms at κ = 1000, so 64 × 1,024 such pieces
    held a worker for minutes, and at κ = 1000 a 1 s arc came back as 116,140 intervals.
    Now a short arc is still searched in full (contact along it), a check past its split
    budget is ``too_large`` (never "safe"), and the same arc 10⁻⁷ m off Δ is exact and
    unaffected."""
    from tubecast.schemas import CheckRequest, TooLarge

    p, on = _riding(kappa, 4, 0.0)
    x = p.check(CheckRequest(trajectories=[on], safety_distance=1.0, kappa=kappa))
    o = x.results[0].obstacles[0]
    assert o.collision and o.axis_intervals.x[0][0] == 1.4, o.axis_intervals.x
    assert o.intervals and o.intervals[0][0] == 1.4 and o.intervals[-1][1] == 1.404
    p, long = _riding(kappa, 400, 0.0)
    with pytest.raises(TooLarge, match="budget"):
        p.check(CheckRequest(trajectories=[long], safety_distance=1.0, kappa=kappa))
    p, off = _riding(kappa, 400, 1e-7)
    o = p.check(CheckRequest(trajectories=[off], safety_distance=1.0, kappa=kappa))
    o = o.results[0].obstacles[0]
    assert not o.collision and o.axis_intervals.x == [] and o.min_distance > 1.0


@pytest.mark.parametrize(
    ("kappa", "eps", "curv"), [(1000.0, 1e-6, 1e-2), (1000.0, 1e-7, 1e-4), (2.0, 1e-7, 1e-4)]
)
def test_a_flat_near_graze_at_high_kappa_stays_exact(kappa, eps, curv) -> None:
    """x = μ_x + κσ_x + Δ + ε + c (t − 2)², so d_min = Δ + ε: never a collision. A
    per-piece split cap with coarse leaves (tried, then dropped) reported these as
    contact with min_distance Δ; the check's budget alone leaves the search exact.
    Found by review."""
    import mpmath as mp

    from tubecast.schemas import CheckRequest, PPolyTrajectory

    p, tube = _rider_world()
    with mp.workdps(40):
        c = _edge(tube, kappa, 2.0)
        c[0] += eps
        c[2] += curv
        co = [mp.mpf(0)] * 8  # re-based at t0 = 1.95
        for i, ci in enumerate(c):
            for j in range(i + 1):
                co[j] += ci * mp.binomial(i, j) * mp.mpf(-0.05) ** (i - j)
        cx = [float(v) for v in co[::-1]]
    y = _mean_y(tube, 1.95)
    path = PPolyTrajectory(breakpoints=[1.95, 2.05], x=[[v] for v in cx], y=[[v] for v in y])
    o = p.check(CheckRequest(trajectories=[path], safety_distance=1.0, kappa=kappa))
    o = o.results[0].obstacles[0]
    assert not o.collision and o.intervals == [] and o.axis_intervals.x == []
    assert o.min_distance - 1.0 == pytest.approx(eps, rel=1e-3), o.min_distance
