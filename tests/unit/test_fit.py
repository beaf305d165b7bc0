"""Marginal likelihood against the dense Gaussian density; the fit recovers known parameters."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import multivariate_normal

from tests.reference import _blocks, dense_posterior
from tubecast.service.core.fit import (
    Bounds,
    fit_axis,
    fit_axis_noise,
    fit_axis_windows,
    fit_noise,
    forecasts,
    log_likelihood,
)
from tubecast.service.core.hyper import AxisHyper


def dense_cov(s, rp, rv, h: AxisHyper) -> np.ndarray:
    u = np.asarray(s) + h.tau
    kff, kfg, kgf, kgg = _blocks(u, u, h.theta_f, h.theta_v)
    return np.block([[kff, kfg], [kgf, kgg]]) + np.diag(np.concatenate([rp, rv]))


@pytest.mark.parametrize("seed", range(5))
def test_log_likelihood_equals_the_dense_density(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 15))
    s = np.cumsum(rng.uniform(0.05, 0.3, n)) - 0.05
    s -= s[0]
    p, v = rng.normal(0, 5, n), rng.normal(0, 2, n)
    rp, rv = rng.uniform(0.01, 1, n), rng.uniform(0.01, 1, n)
    h = AxisHyper(float(rng.uniform(1, 20)), float(rng.uniform(1, 40)), float(rng.uniform(1, 15)))
    ref = multivariate_normal(np.zeros(2 * n), dense_cov(s, rp, rv, h)).logpdf(np.r_[p, v])
    assert log_likelihood(s, p, v, rp, rv, h) == pytest.approx(ref, rel=1e-9, abs=1e-7)


def test_fit_recovers_the_generating_hyperparameters() -> None:
    rng = np.random.default_rng(3)
    truth = AxisHyper(4.0, 2.0, 3.0)
    s = np.linspace(0.0, 4.0, 40)
    noise = np.full(40, 0.01)
    cov = dense_cov(s, noise, noise, truth)
    fits = []
    for _ in range(12):
        y = rng.multivariate_normal(np.zeros(80), cov)
        fits.append(fit_axis(s, y[:40], y[40:], noise, noise, bounds=Bounds()))
    med = np.median([[f.theta_f, f.theta_v] for f in fits], axis=0)
    np.testing.assert_allclose(med, [truth.theta_f, truth.theta_v], rtol=0.35)
    ll = [log_likelihood(s, y[:40], y[40:], noise, noise, h) for h in (fits[-1], AxisHyper())]
    assert ll[0] >= ll[1], "the fit is at least as likely as the paper's defaults"


def test_physical_bounds() -> None:
    b = Bounds.physical(max_speed=15.0, max_accel=3.0)
    assert b.theta_v == (0.05, 45.0) and b.theta_f == (0.05, 9.0)
    with pytest.raises(ValueError, match="positive"):
        Bounds.physical(0.0, 1.0)


def test_kernel_module_matches_the_reference_and_is_psd() -> None:
    from tubecast.service.core.kernel import blocks, gram

    rng = np.random.default_rng(9)
    h = AxisHyper(10.0, 30.0, 11.0)
    u, w = rng.uniform(5, 20, 7), rng.uniform(5, 20, 5)
    for mine, ref in zip(blocks(u, w, h), _blocks(u, w, h.theta_f, h.theta_v), strict=True):
        np.testing.assert_allclose(mine, ref, rtol=1e-14)
    s = np.sort(rng.uniform(0, 2, 12))
    k = gram(s, np.zeros(12), np.zeros(12), h)
    np.testing.assert_allclose(k, k.T, rtol=1e-14)
    assert np.linalg.eigvalsh(k).min() > -1e-9 * np.abs(k).max()


def sample_windows(rng, truth: AxisHyper, count: int, n: int = 10):
    """``count`` windows of n observations drawn from the kernel itself (dense, exact)."""
    s = np.linspace(0.0, 0.9, n)
    noise = np.full(n, 0.01)
    cov = dense_cov(s, noise, noise, truth)
    return [
        (s, *np.split(rng.multivariate_normal(np.zeros(2 * n), cov), 2), noise, noise)
        for _ in range(count)
    ]


def test_class_fit_of_many_windows_recovers_what_one_window_cannot() -> None:
    rng = np.random.default_rng(8)
    truth = AxisHyper(4.0, 2.0, 3.0)
    many = sample_windows(rng, truth, 60)
    fit = fit_axis_windows(many, bounds=Bounds())
    np.testing.assert_allclose([fit.theta_f, fit.theta_v], [truth.theta_f, truth.theta_v], rtol=0.2)
    total = lambda h: sum(log_likelihood(*w, h) for w in many)  # noqa: E731
    assert total(fit) >= total(truth) >= total(AxisHyper())
    one = fit_axis(*many[0], bounds=Bounds())
    assert one == fit_axis_windows(many[:1], bounds=Bounds())
    with pytest.raises(ValueError, match="at least one window"):
        fit_axis_windows([])


@pytest.mark.parametrize("seed", range(4))
def test_forecasts_are_the_dense_posterior_after_the_newest_observation(seed: int) -> None:
    """Each window's forecast coefficients, evaluated at times after its newest
    observation, equal the dense GP posterior with the declared noise times ``noise``."""
    rng = np.random.default_rng(seed)
    h = AxisHyper(float(rng.uniform(1, 20)), float(rng.uniform(1, 40)), float(rng.uniform(1, 15)))
    noise = float(rng.uniform(0.5, 8.0))
    windows = []
    for _ in range(3):
        n = int(rng.integers(2, 12))
        s = np.cumsum(rng.uniform(0.05, 0.3, n))
        s -= s[0]
        windows.append(
            (s, rng.normal(0, 5, n), rng.normal(0, 2, n), rng.uniform(0.01, 1, n),
             rng.uniform(0.01, 1, n))
        )  # fmt: skip
    coef = forecasts(windows, h, noise)
    assert coef.shape == (3, 6)
    x = np.linspace(0.0, 3.0, 13)
    for (s, p, v, rp, rv), c in zip(windows, coef, strict=True):
        mean, var = dense_posterior(
            s, p, v, rp * noise, rv * noise, s[-1] + x, h.theta_f, h.theta_v, h.tau
        )
        np.testing.assert_allclose(c[0] + c[1] * x, mean, rtol=1e-9, atol=1e-8)
        np.testing.assert_allclose(np.polyval(c[:1:-1], x), var, rtol=1e-7, atol=1e-8)


def test_the_noise_fit_finds_the_factor_the_declared_variances_are_off_by() -> None:
    rng = np.random.default_rng(4)
    truth = AxisHyper(4.0, 4.0, 3.0)
    declared = np.full(10, 0.01)
    s = np.linspace(0.0, 0.9, 10)
    cov = dense_cov(s, 6.0 * declared, 6.0 * declared, truth)  # the sensor is 6× worse
    windows = [
        (s, *np.split(rng.multivariate_normal(np.zeros(20), cov), 2), declared, declared)
        for _ in range(150)
    ]
    assert fit_noise(windows, truth) == pytest.approx(6.0, rel=0.25)
    axis, c = fit_axis_noise(windows, bounds=Bounds())
    assert c == pytest.approx(6.0, rel=0.4) and axis.theta_f == pytest.approx(4.0, rel=0.3)
    with pytest.raises(ValueError, match="at least one window"):
        fit_noise([], truth)
