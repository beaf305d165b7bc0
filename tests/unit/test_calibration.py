"""Online calibration: the exact correction, translation invariance, pools that learn,
and pools that outliers do not wreck."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tubecast.schemas import Intention, Observation
from tubecast.service import Predictor
from tubecast.service.calibration import NOMINAL, CalibrationConfig, Calibrator
from tubecast.service.core.correction import NODES, correct_forecast
from tubecast.service.core.hyper import Hyper
from tubecast.service.core.tube import build_tube
from tubecast.service.predictor import PredictorConfig


def _window(rng: np.random.Generator, n: int = 10, t0: float = 0.0):
    t = t0 + np.arange(n) * 0.1
    v = np.cumsum(rng.normal(0, 0.3, (n, 2)), 0) + np.array([8.0, 1.0])
    p = np.cumsum(v * 0.1, 0) + rng.normal(0, 0.3, (n, 2))
    var = np.full((n, 2), 0.09)
    return t, p, v, var


def test_the_correction_multiplies_the_forecast_variance_exactly_and_nothing_else() -> None:
    """Against a dense evaluation of σ² × g: g is 1 at t_b, linear between the nodes through
    the factors, constant after the last; the mean and the window's pieces are untouched."""
    rng = np.random.default_rng(3)
    t, p, v, var = _window(rng, t0=1.7e9)
    plain = build_tube(t, p, v, var, var)
    factors = np.array([[1.7, 2.5, 3.0, 0.6], [0.4, 0.9, 1.3, 5.0]])
    fixed = build_tube(t, p, v, var, var, correction=factors)
    assert len(fixed.knots) == len(plain.knots) + len(NODES)
    after = t[-1] + np.linspace(0.0, 8.0, 4001)
    g = np.stack(
        [np.interp(after - t[-1], (0.0, *NODES), (1.0, *factors[a])) for a in (0, 1)], axis=-1
    )
    np.testing.assert_allclose(fixed.var_at(after), plain.var_at(after) * g, rtol=1e-9)
    np.testing.assert_allclose(fixed.mean_at(after), plain.mean_at(after), rtol=0, atol=1e-6)
    inside = np.linspace(t[0], t[-1], 500, endpoint=False)
    np.testing.assert_array_equal(fixed.var_at(inside), plain.var_at(inside))


def test_the_correction_refuses_bad_factors() -> None:
    knots, mean, var = np.zeros(1), np.zeros((2, 4, 1)), np.zeros((2, 7, 1))
    with pytest.raises(ValueError, match="expected"):
        correct_forecast(knots, mean, var, np.ones((2, 3)))
    with pytest.raises(ValueError, match="expected"):
        correct_forecast(knots, mean, var, -np.ones((2, len(NODES))))


def test_an_intention_tube_keeps_its_bridge_uncorrected() -> None:
    rng = np.random.default_rng(4)
    t, p, v, var = _window(rng)
    intent = (t[-1] + 2.0, p[-1] + 16.0, v[-1], np.ones(2), np.ones(2))
    plain = build_tube(t, p, v, var, var, intention=intent)
    fixed = build_tube(t, p, v, var, var, intention=intent, correction=np.full((2, 4), 3.0))
    np.testing.assert_array_equal(fixed.var, plain.var)


def _fleet(
    rng: np.random.Generator, tracks: int, seconds: float, *, t0: float = 0.0, swerves: float = 0
):
    """Vehicles at 10 Hz: a random walk of velocity, observed with the declared noise; a
    ``swerves`` share of the steps also change the velocity by several m/s at once."""
    out = []
    for k in range(tracks):
        n = int(seconds * 10)
        steps = rng.normal(0, 0.15, (n, 2))
        steps += (rng.random((n, 1)) < swerves) * rng.normal(0, 4.0, (n, 2))
        v = np.array([rng.uniform(4, 12), rng.uniform(-1, 1)]) + np.cumsum(steps, 0)
        p = rng.uniform(-500, 500, 2) + np.cumsum(v * 0.1, 0)
        t = t0 + np.arange(n) * 0.1
        out.append((f"car{k}", t, p, v))
    return out


def _observe(pred: Predictor, fleet, *, noise: float, rng, shift=(0.0, 0.0), dt=0.0) -> None:
    """Interleaved in time, as a service sees them; noise of variance ``noise`` is added,
    and declared as a tenth of it (declared variances are often wrong)."""
    steps = len(fleet[0][1])
    for i in range(steps):
        for name, t, p, v in fleet:
            pred.observe(
                Observation(
                    obstacle=name,
                    t=float(t[i] + dt),
                    position=tuple(p[i] + np.array(shift) + rng.normal(0, math.sqrt(noise), 2)),
                    velocity=tuple(v[i] + rng.normal(0, math.sqrt(noise), 2)),
                    position_variance=(noise / 10, noise / 10),
                    velocity_variance=(noise / 10, noise / 10),
                )
            )


def _coverage(pred: Predictor, fleet, horizon: float, noise: float) -> tuple[float, float]:
    """Per-axis share of observed positions ``horizon`` s ahead inside μ ± 2σ of the
    window's tube, over rolling windows of held-out tracks observed as in training (scored
    outside the predictor, so nothing of them reaches its pools)."""
    params = pred.calibrator.params(None)
    rng = np.random.default_rng(12)
    hits, total = np.zeros(2), 0
    ahead = round(horizon * 10)
    for _, t, p, v in fleet:
        seen_p = p + rng.normal(0, math.sqrt(noise), p.shape)
        seen_v = v + rng.normal(0, math.sqrt(noise), v.shape)
        for end in range(10, len(t) - ahead, 7):
            rows = slice(end - 10, end)
            var = np.full((10, 2), noise / 10)
            tube = build_tube(
                t[rows], seen_p[rows], seen_v[rows], var, var, params.hyper,
                prior_mean="window", noise_scale=params.noise, correction=params.factors,
            )  # fmt: skip
            at = t[end - 1 + ahead]
            z = np.abs(seen_p[end - 1 + ahead] - tube.mean_at(at)) / tube.sigma_at(at)
            hits += z <= 2.0
            total += 1
    return tuple(hits / total)


def test_a_default_predictor_learns_its_pool_and_says_so() -> None:
    rng = np.random.default_rng(5)
    pred = Predictor()
    assert pred.config.calibration == "online" and pred.config.store.prior_mean == "window"
    assert pred.pools() == []
    _observe(pred, _fleet(rng, 12, 30.0), noise=0.09, rng=rng)
    pred.calibrate()
    (pool,) = pred.pools()
    assert pool["pool"] == "default" and pool["calibrated"] and pool["version"] >= 1
    assert pool["samples"] >= 60 and pool["scored"] > 0
    assert set(pool["coverage"]) == {"0.5", "1", "2", "3"}
    assert pool["noise_scale"][0] > 2.0  # the declared tenth of the noise, found out
    tube = pred.tube("car0")
    assert tube.calibration is not None and tube.calibration.calibrated
    assert tube.calibration.version == pool["version"]
    off = Predictor(calibration="off")
    _observe(off, _fleet(rng, 2, 5.0), noise=0.09, rng=rng)
    assert off.pools() == [] and off.tube("car0").calibration is None


def test_categories_are_pools_of_their_own() -> None:
    pred = Predictor(PredictorConfig(calibration_settings=CalibrationConfig(min_samples=1)))
    for i in range(80):
        t = i * 0.1
        for name, cat in (("a", "car"), ("b", None), ("c", "pedestrian")):
            pred.observe(
                Observation(
                    obstacle=name, t=t, position=(t, 0.0), velocity=(1.0, 0.0), category=cat
                )
            )
    pred.calibrate()
    assert [p["pool"] for p in pred.pools()] == ["car", "default", "pedestrian"]
    assert pred.tube("c").calibration.pool == "pedestrian"
    pred.set_intention(
        Intention(
            obstacle="b", t=20.0, position=(20.0, 0.0), velocity=(1.0, 0.0),
            position_variance=(1.0, 1.0), velocity_variance=(1.0, 1.0), category="car",
        )
    )  # fmt: skip
    assert pred.tube("b").calibration.pool == "car"


@pytest.mark.parametrize("horizon", [1.0, 2.0])
def test_held_out_coverage_is_near_nominal_and_outliers_do_not_move_it(horizon) -> None:
    """A pool fed 5 % outlier tracks (1 km jumps, a stuck sensor, garbage) covers held-out
    clean tracks as one fed clean tracks only: within 3 points of each other and of 95.45 %."""
    rng = np.random.default_rng(6)
    train = _fleet(rng, 38, 40.0)
    clean = Predictor()
    _observe(clean, train, noise=0.09, rng=np.random.default_rng(1))
    clean.calibrate()
    dirty = Predictor()
    bad = _fleet(rng, 2, 40.0)
    jumpy = bad[0][2].copy()
    jumpy[::25] += 1000.0  # a 1 km jump every 2.5 s
    bad[0] = ("jumpy", bad[0][1], jumpy, bad[0][3])
    bad[1] = ("stuck", bad[1][1], np.full_like(bad[1][2], 7.0), bad[1][3])
    _observe(dirty, train + bad, noise=0.09, rng=np.random.default_rng(1))
    dirty.calibrate()
    test = _fleet(np.random.default_rng(7), 40, 20.0)
    a, b = _coverage(clean, test, horizon, 0.09), _coverage(dirty, test, horizon, 0.09)
    for axis in (0, 1):
        assert abs(a[axis] - NOMINAL) < 0.03, (a, b)
        assert abs(b[axis] - a[axis]) < 0.03, (a, b)


@pytest.mark.parametrize("horizon", [1.0, 2.0])
def test_a_heavy_tailed_fleet_keeps_its_tails_in_the_width(horizon) -> None:
    """Obstacles that swerve now and then make errors far beyond the rest: they are motion,
    not garbage, so the width keeps them and held-out tracks of the same fleet are covered
    at the nominal rate (a width from the errors without them covers fewer)."""
    train = _fleet(np.random.default_rng(16), 40, 40.0, swerves=0.01)
    pred = Predictor()
    _observe(pred, train, noise=0.09, rng=np.random.default_rng(17))
    pred.calibrate()
    test = _fleet(np.random.default_rng(18), 40, 40.0, swerves=0.01)
    cover = _coverage(pred, test, horizon, 0.09)
    assert abs(np.mean(cover) - NOMINAL) < 0.01, cover
    for axis in (0, 1):
        assert abs(cover[axis] - NOMINAL) < 0.02, cover


@settings(max_examples=25, deadline=None)
@given(
    dx=st.floats(-1e5, 1e5),
    dy=st.floats(-1e5, 1e5),
    dt=st.floats(0.0, 1e6),
)
def test_predictions_do_not_depend_on_the_frame_origin(dx, dy, dt) -> None:
    """Shifting every position by (dx, dy) and every time by dt shifts μ by the same and
    leaves σ as it was, with online calibration on (and learnt)."""
    rng = np.random.default_rng(8)
    fleet = _fleet(rng, 4, 25.0)
    config = PredictorConfig(calibration_settings=CalibrationConfig(min_samples=10))
    here, there = Predictor(config), Predictor(config)
    _observe(here, fleet, noise=0.04, rng=np.random.default_rng(2))
    _observe(there, fleet, noise=0.04, rng=np.random.default_rng(2), shift=(dx, dy), dt=dt)
    here.calibrate()
    there.calibrate()
    for name in ("car0", "car3"):
        a, b = here.model(name), there.model(name)
        assert a.calibration == b.calibration and a.calibration[2]
        ts = a.as_of + np.linspace(-0.5, 4.0, 37)
        np.testing.assert_allclose(b.mean_at(ts + dt) - (dx, dy), a.mean_at(ts), rtol=0, atol=1e-6)
        np.testing.assert_allclose(b.sigma_at(ts + dt), a.sigma_at(ts), rtol=1e-6, atol=1e-9)


def test_exported_pools_start_a_replica_warm_and_bad_entries_are_skipped() -> None:
    rng = np.random.default_rng(9)
    pred = Predictor()
    _observe(pred, _fleet(rng, 12, 30.0), noise=0.09, rng=rng)
    pred.calibrate()
    state = pred.calibrator.export()
    fresh = Calibrator(Hyper(), "window")
    garbage = [{"pool": "x"}, {"pool": "*", "version": 1}, 3, {**state[0], "noise": [-1, 1]}]
    assert fresh.absorb([*garbage, *state]) == 1
    assert fresh.params(None).calibrated
    assert fresh.params(None).hyper == pred.calibrator.params(None).hyper
    assert fresh.absorb(state) == 0  # not newer


def test_passes_wait_for_the_interval_and_for_the_budget_the_last_one_spent() -> None:
    """A pass runs ``interval`` after the last and once the observations since have paid
    for what that one cost, so calibration stays a bounded share of ingest."""
    now = [0.0]
    settings_ = CalibrationConfig(min_samples=20, interval=5.0, cpu_per_observation=1e-4)
    pred = Predictor(PredictorConfig(calibration_settings=settings_))
    pred.calibrate_inline = False
    cal = pred.calibrator
    cal.clock = lambda: now[0]
    assert cal.due()  # nothing spent yet
    _observe(
        pred, _fleet(np.random.default_rng(3), 8, 20.0), noise=0.09, rng=np.random.default_rng(4)
    )
    assert cal.calibrate() == 1
    cost = cal.last_cost
    assert cost > 0 and cal.budget <= settings_.cpu_per_observation * 1600 - cost + 1e-12
    now[0] = 4.9
    assert not cal.due()  # too soon
    now[0] = 5.0
    owed = cost - cal.budget  # observations must pay this before the next pass
    assert (owed > 0) == (not cal.due())
    n = 0
    while not cal.due():
        pred.observe(
            Observation(obstacle="late", t=100 + n * 0.1, position=(n, 0.0), velocity=(10, 0.0))
        )
        n += 1
        assert n < 1e6
    assert n == pytest.approx(max(owed, 0) / settings_.cpu_per_observation, abs=2)
    cal.budget = 1e9
    pred.observe(Observation(obstacle="late", t=1e4, position=(0, 0.0), velocity=(10, 0.0)))
    assert cal.budget <= 5.0  # what piles up while no pass is due is capped


def test_a_pool_keeps_a_spread_of_each_obstacles_samples_up_to_its_share() -> None:
    """A few long-lived obstacles must not make up a pool, nor their last minute: each
    keeps ``per_obstacle`` samples drawn from its whole life, the pool ``max_samples``."""
    config = CalibrationConfig(min_samples=1, per_obstacle=8, max_samples=20)
    pred = Predictor(PredictorConfig(calibration_settings=config))
    pred.calibrate_inline = False
    fleet = _fleet(np.random.default_rng(2), 3, 60.0)
    _observe(pred, fleet, noise=0.04, rng=np.random.default_rng(3))
    pred.calibrate()
    (pool,) = pred.pools()
    assert pool["samples"] == 20
    held = pred.calibrator._pools["default"]
    live = [s for s in held.samples if not s.dropped]
    assert len(live) == 20 and all(len(v) <= 8 for v in held.own.values())
    assert {id(s) for s in live} == {id(s) for v in held.own.values() for s in v}
    spans = [max(s.t_b for s in v) - min(s.t_b for s in v) for v in held.own.values()]
    assert min(spans) > 20.0, spans  # of 60 s each, not the newest 8 × 0.85 s
