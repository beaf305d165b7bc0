"""The exact tube against independent evaluations of the paper's equation (1)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.interpolate import PPoly

from tests.reference import dense_posterior, mp_posterior
from tubecast.service.core.hyper import AxisHyper, Hyper
from tubecast.service.core.tube import TubeModel, build_tube

MEAN_TOL = 1e-8  # × (1 + largest |value| in the data), docs/model.md#tube
SIGMA_TOL = 1e-6  # relative, docs/model.md#tube


def random_window(rng: np.random.Generator, n: int, epoch: float, intention: bool):
    t = epoch + np.cumsum(rng.uniform(1e-3, 0.5, size=n))
    pos = rng.normal(0.0, 30.0, size=(n, 2))
    vel = rng.normal(0.0, 8.0, size=(n, 2))
    pvar = rng.uniform(1e-4, 5.0, size=(n, 2))
    vvar = rng.uniform(1e-4, 5.0, size=(n, 2))
    intent = None
    if intention:
        intent = (
            float(t[-1] + rng.uniform(0.1, 4.0)),
            rng.normal(0.0, 30.0, size=2),
            rng.normal(0.0, 8.0, size=2),
            rng.uniform(1e-2, 20.0, size=2),
            rng.uniform(1e-2, 20.0, size=2),
        )
    return t, pos, vel, pvar, vvar, intent


def axis_data(t, pos, vel, pvar, vvar, intent, axis):
    """Local data times and values of one axis, intention appended (as
    docs/model.md#intention says)."""
    times = t if intent is None else np.append(t, intent[0])
    s = times - times[0]
    cols = [a[:, axis] for a in (pos, vel, pvar, vvar)]
    if intent is not None:
        cols = [np.append(c, intent[1 + i][axis]) for i, c in enumerate(cols)]
    return s, cols


def query_times(rng: np.random.Generator, knots: np.ndarray, k: int = 40) -> np.ndarray:
    """Absolute query times: on knots, inside pieces, and beyond the last data time."""
    inner = knots[:-1] + np.diff(knots) * rng.uniform(0.01, 0.99, size=len(knots) - 1)
    beyond = knots[-1] + np.array([1e-3, 0.3, 1.0, 2.5, 6.0])
    q = np.concatenate([knots, inner, beyond])
    return np.sort(q[rng.permutation(len(q))[:k]])


def compare(tube: TubeModel, data, hyper: Hyper, rng, *, mp: bool = False) -> tuple[float, float]:
    """Worst mean and sigma errors in units of docs/model.md's tolerances, both axes."""
    t, pos, vel, pvar, vvar, intent = data
    q_abs = query_times(rng, tube.knots)
    mean, var = tube.mean_at(q_abs), tube.var_at(q_abs)
    worst_m = worst_s = 0.0
    for axis, h in enumerate((hyper.x, hyper.y)):
        s, (p, v, rp, rv) = axis_data(t, pos, vel, pvar, vvar, intent, axis)
        q = q_abs - tube.knots[0]  # the local offsets the engine itself sees
        ref = mp_posterior if mp else dense_posterior
        mu_r, var_r = ref(s, p, v, rp, rv, q, h.theta_f, h.theta_v, h.tau)
        scale = 1.0 + np.max(np.abs(np.concatenate([p, v])))
        worst_m = max(worst_m, np.max(np.abs(mean[:, axis] - mu_r)) / scale / MEAN_TOL)
        sd, sd_r = np.sqrt(var[:, axis]), np.sqrt(var_r)
        worst_s = max(worst_s, np.max(np.abs(sd - sd_r) / sd_r) / SIGMA_TOL)
    return worst_m, worst_s


hypers = st.builds(
    AxisHyper,
    theta_f=st.floats(1.0, 40.0),
    theta_v=st.floats(1.0, 60.0),
    tau=st.floats(0.5, 30.0),
)


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    n=st.integers(1, 40),
    epoch=st.sampled_from([0.0, 1.7e9]),
    intention=st.booleans(),
    hx=hypers,
    hy=hypers,
    seed=st.integers(0, 2**32 - 1),
)
def test_matches_dense_equation_1(n, epoch, intention, hx, hy, seed) -> None:
    rng = np.random.default_rng(seed)
    data = random_window(rng, n, epoch, intention)
    hyper = Hyper(hx, hy)
    tube = build_tube(*data[:5], hyper=hyper, intention=data[5])
    worst_m, worst_s = compare(tube, data, hyper, rng)
    assert worst_m <= 1.0, f"mean error {worst_m:.3g} × tolerance"
    assert worst_s <= 1.0, f"sigma error {worst_s:.3g} × tolerance"


@pytest.mark.parametrize("n", [100, 500])
@pytest.mark.parametrize("epoch", [0.0, 1.7e9])
def test_long_windows(n: int, epoch: float) -> None:
    rng = np.random.default_rng(n)
    data = random_window(rng, n, epoch, intention=True)
    tube = build_tube(*data[:5], hyper=Hyper(), intention=data[5])
    worst_m, worst_s = compare(tube, data, Hyper(), rng)
    assert worst_m <= 1.0 and worst_s <= 1.0, (worst_m, worst_s)


@pytest.mark.parametrize("seed", range(4))
def test_matches_mpmath(seed: int) -> None:
    rng = np.random.default_rng(100 + seed)
    data = random_window(rng, 6, 1.7e9 if seed % 2 else 0.0, intention=seed < 2)
    tube = build_tube(*data[:5], hyper=Hyper(), intention=data[5])
    worst_m, worst_s = compare(tube, data, Hyper(), rng, mp=True)
    assert worst_m <= 1e-2 and worst_s <= 1e-2, (worst_m, worst_s)


def paper_window():
    rng = np.random.default_rng(7)
    t = np.linspace(0.0, 1.0, 10)
    pos = np.c_[10 * t, 3.5 - 0.5 * t] + rng.normal(0, 0.1, size=(10, 2))
    vel = np.c_[np.full(10, 10.0), np.full(10, -0.5)]
    var = np.tile([0.25, 0.01], (10, 1))
    intent = (
        3.0,
        np.array([30.0, 0.0]),
        np.array([10.0, 0.0]),
        np.array([1.0, 0.0625]),
        np.array([1.0, 0.0625]),
    )
    return t, pos, vel, var, var.copy(), intent


def dense_axis(data, axis, q):
    s, (p, v, rp, rv) = axis_data(*data, axis)
    return dense_posterior(s, p, v, rp, rv, q)


@pytest.mark.parametrize("axis", [0, 1])
def test_lemmas_degrees_on_the_intention_piece(axis: int) -> None:
    """On (t_b, t_I] the mean is a cubic and the variance a sextic — and not of lower degree."""
    data = paper_window()
    lo, hi = 1.0, 3.0
    nodes = lambda k: lo + (hi - lo) * (1 - np.cos(np.pi * (np.arange(k) + 0.5) / k)) / 2  # noqa: E731
    probe = np.linspace(lo + 0.01, hi, 37)
    mu_p, var_p = dense_axis(data, axis, probe)
    for degree, quantity, tol in ((3, 0, 1e-8), (6, 1, 1e-9)):
        x = nodes(degree + 1)
        values = dense_axis(data, axis, x)[quantity]
        exact = np.polyval(np.polyfit(x - lo, values, degree), probe - lo)
        target = (mu_p, var_p)[quantity]
        assert np.max(np.abs(exact - target)) <= tol * (1 + np.max(np.abs(target)))
        # one degree less cannot reproduce it: the test has teeth
        x = nodes(degree)
        values = dense_axis(data, axis, x)[quantity]
        lower = np.polyval(np.polyfit(x - lo, values, degree - 1), probe - lo)
        assert np.max(np.abs(lower - target)) > 1e3 * tol * (1 + np.max(np.abs(target)))


def test_extrapolation_is_linear_mean_cubic_variance() -> None:
    t, pos, vel, pv, vv, _ = paper_window()
    tube = build_tube(t, pos, vel, pv, vv)
    last_mean, last_var = tube.mean[:, :, -1], tube.var[:, :, -1]
    assert np.all(last_mean[:, :2] == 0.0)  # x³, x² rows of the mean
    assert np.all(last_var[:, :3] == 0.0)  # x⁶, x⁵, x⁴ rows of the variance
    assert np.all(last_var[:, 3] > 0.0)


@pytest.mark.parametrize("epoch", [0.0, 1.7e9])
def test_ppoly_rebuilds_what_the_engine_evaluates(epoch: float) -> None:
    t, pos, vel, pv, vv, intent = paper_window()
    intent = (intent[0] + epoch, *intent[1:])
    tube = build_tube(t + epoch, pos, vel, pv, vv, intention=intent)
    wire = tube.to_wire(until=epoch + 5.0)
    assert wire.breakpoints[0] == epoch and wire.breakpoints[-1] == epoch + 5.0
    q = np.linspace(epoch, epoch + 5.0, 301)
    for name, axis, fn in (
        ("mean_x", 0, tube.mean_at),
        ("mean_y", 1, tube.mean_at),
        ("var_x", 0, tube.var_at),
        ("var_y", 1, tube.var_at),
    ):
        rebuilt = PPoly(np.array(getattr(wire, name)), wire.breakpoints)
        np.testing.assert_allclose(rebuilt(q), fn(q)[:, axis], rtol=1e-12, atol=1e-12)
        assert len(getattr(wire, name)) == (4 if name.startswith("mean") else 7)
    ppolys = tube.to_ppoly(until=epoch + 5.0)
    np.testing.assert_allclose(ppolys["var_x"](q), tube.var_at(q)[:, 0], rtol=1e-12, atol=1e-12)


def test_variance_never_negative_on_sharp_data() -> None:
    t = np.linspace(0.0, 0.01, 50)  # 0.2 ms apart, nearly exact data
    pos = np.c_[t, -t]
    vel = np.ones((50, 2))
    tube = build_tube(t, pos, vel, np.full((50, 2), 1e-12), np.full((50, 2), 0.0))
    q = np.linspace(0.0, 0.02, 4001)
    assert np.all(tube.var_at(q) >= 0.0)
    assert np.all(np.isfinite(tube.mean_at(q)))


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda d: d[0].__setitem__(3, d[0][2]), "strictly increasing"),
        (lambda d: d[1].__setitem__((0, 0), np.nan), "finite"),
        (lambda d: d[3].__setitem__((0, 1), -1.0), "non-negative"),
        (lambda d: d.__setitem__(5, (0.5, *d[5][1:])), "after t_b"),
        (lambda d: d.__setitem__(5, (3.0, d[5][1], d[5][2], np.zeros(2), d[5][4])), "positive"),
    ],
)
def test_rejects_bad_windows(change, message: str) -> None:
    data = list(paper_window())
    change(data)
    with pytest.raises(ValueError, match=message):
        build_tube(*data[:5], intention=data[5])


@settings(max_examples=60, deadline=None)
@given(
    n=st.integers(1, 60),
    intention=st.booleans(),
    hx=hypers,
    hy=hypers,
    seed=st.integers(0, 2**32 - 1),
)
def test_compiled_kernel_equals_the_python_path(n, intention, hx, hy, seed) -> None:
    from tubecast.service.core import statespace
    from tubecast.service.core import tube as tube_module

    if not statespace.AVAILABLE:
        pytest.skip("numba is not installed")
    rng = np.random.default_rng(seed)
    data = random_window(rng, n, 1.7e9, intention)
    fast = build_tube(*data[:5], hyper=Hyper(hx, hy), intention=data[5])
    tube_module.USE_COMPILED = False
    try:
        slow = build_tube(*data[:5], hyper=Hyper(hx, hy), intention=data[5])
    finally:
        tube_module.USE_COMPILED = True
    # coefficients may differ in the last bits (summation order); what they evaluate to may not
    q = query_times(rng, slow.knots)
    scale = 1.0 + np.abs(np.concatenate([d.ravel() for d in data[1:3]])).max()
    assert np.max(np.abs(fast.mean_at(q) - slow.mean_at(q))) <= 1e-10 * scale
    np.testing.assert_allclose(fast.sigma_at(q), slow.sigma_at(q), rtol=1e-9)


@pytest.mark.parametrize("origin", [(0.0, 0.0), (4.5e5, 5.2e6), (-1e8, 3e7)])
@pytest.mark.parametrize("n", [1, 3, 12])
def test_window_prior_mean_is_equation_1_in_the_windows_frame(origin, n) -> None:
    """``prior_mean="window"``: equation (1) on the data less the oldest position, plus it
    back (so the tube moves with the data, wherever the frame's origin is)."""
    rng = np.random.default_rng(n)
    t, pos, vel, pvar, vvar, intent = random_window(rng, n, 1.7e9, intention=n > 1)
    pos = pos + np.asarray(origin)
    if intent is not None:
        intent = (intent[0], intent[1] + np.asarray(origin), *intent[2:])
    tube = build_tube(t, pos, vel, pvar, vvar, intention=intent, prior_mean="window")
    p0 = pos[0]
    q_abs = query_times(rng, tube.knots)
    mean, var = tube.mean_at(q_abs), tube.var_at(q_abs)
    for axis in (0, 1):
        local = (pos - p0, vel, pvar, vvar)
        li = None if intent is None else (intent[0], intent[1] - p0, *intent[2:])
        s, (p, v, rp, rv) = axis_data(t, *local, li, axis)
        mu_r, var_r = dense_posterior(s, p, v, rp, rv, q_abs - tube.knots[0])
        scale = 1.0 + np.max(np.abs(np.concatenate([p, v])))
        err = np.max(np.abs(mean[:, axis] - p0[axis] - mu_r))
        assert err <= MEAN_TOL * scale + 4 * np.spacing(abs(p0[axis])), (axis, err)
        np.testing.assert_allclose(np.sqrt(var[:, axis]), np.sqrt(var_r), rtol=SIGMA_TOL)


def test_zero_prior_mean_pulls_far_data_towards_the_origin() -> None:
    """Why ``window`` exists: one observation at a UTM northing, under the paper's zero prior mean,
    leaves the tube's mean metres short of where the obstacle was measured."""
    args = (np.array([1.7e9]), np.array([[4.5e5, 5.2e6]]), np.array([[10.0, 0.0]]))
    noise = (np.full((1, 2), 0.01), np.full((1, 2), 0.01))
    zero = build_tube(*args, *noise).mean_at(np.array([1.7e9]))[0]
    window = build_tube(*args, *noise, prior_mean="window").mean_at(np.array([1.7e9]))[0]
    assert 1.0 < 5.2e6 - zero[1] < 10.0  # 4.7 m towards the origin
    assert abs(window[1] - 5.2e6) < 1e-6
    with pytest.raises(ValueError, match="prior_mean"):
        build_tube(*args, *noise, prior_mean="first")  # type: ignore[arg-type]
