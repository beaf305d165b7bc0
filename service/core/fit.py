"""Hyperparameters by maximum marginal likelihood of a window (O(N) per evaluation).

The likelihood comes from the same Kalman recursion as the posterior
(``statespace``): ``log p(y) = Σ_k log N(ν_k; 0, S_k) − n log(θ_f θ_v)``, the
last term undoing the scaling of observations into state units.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from . import statespace
from .hyper import AxisHyper

_LOG2PI = math.log(2.0 * math.pi)
Data = Sequence[float] | np.ndarray
"""(n,) values of one axis."""


def log_likelihood(
    s: Data,
    p: Data,
    v: Data,
    rp: Data,
    rv: Data,
    hyper: AxisHyper,
) -> float:
    """Log marginal likelihood of one axis's position/velocity data under the kernel.

    Args:
        s: (n,) local times (oldest first); p, v: (n,) data; rp, rv: (n,) noise variances.
    """
    cols = [np.asarray(x, dtype=float) for x in (s, p, v, rp, rv)]
    starts = np.array([0, len(cols[0])])
    return _summed(*cols, starts, hyper.theta_f, hyper.theta_v, hyper.tau, 1.0)


@dataclass(frozen=True)
class Bounds:
    """Search box of the fit, from what the obstacle can physically do (defaults are loose)."""

    theta_f: tuple[float, float] = (0.05, 100.0)
    theta_v: tuple[float, float] = (0.05, 300.0)
    tau: tuple[float, float] = (0.05, 60.0)

    @classmethod
    def physical(cls, max_speed: float, max_accel: float) -> Bounds:
        """Bounds for an obstacle that never exceeds ``max_speed`` (m/s) or ``max_accel`` (m/s²).

        The velocity channel's prior spread after τ is θ_v √τ; the position
        channel's slope changes with intensity θ_f, so a 1-second change of
        velocity has standard deviation θ_f: cap both at three times the limits.
        """
        if not (max_speed > 0 and max_accel > 0):
            raise ValueError(f"expected positive limits, got {max_speed!r}, {max_accel!r}")
        return cls(
            theta_f=(0.05, 3.0 * max_accel), theta_v=(0.05, 3.0 * max_speed), tau=(0.05, 60.0)
        )


Window = tuple[Data, Data, Data, Data, Data]
"""One axis's (s, p, v, rp, rv) arrays, as ``log_likelihood`` takes them."""


def fit_axis(
    s: Data,
    p: Data,
    v: Data,
    rp: Data,
    rv: Data,
    *,
    start: AxisHyper | None = None,
    bounds: Bounds | None = None,
) -> AxisHyper:
    """Maximum-likelihood hyperparameters of one axis of one window (warm-startable)."""
    return fit_axis_windows([(s, p, v, rp, rv)], start=start, bounds=bounds)


def fit_axis_windows(
    windows: Sequence[Window],
    *,
    start: AxisHyper | None = None,
    bounds: Bounds | None = None,
    progress: Callable[[int, float], None] | None = None,
) -> AxisHyper:
    """One set for many windows (a class of obstacles): the summed log likelihood is maximised.

    L-BFGS-B in log space, inside ``bounds``, from ``start``; ``progress(iteration,
    log_likelihood)`` is called after every iteration.
    """
    from scipy.optimize import OptimizeResult, minimize

    if not windows:
        raise ValueError("expected at least one window to fit, got none")
    bounds = bounds or Bounds()
    start = start or AxisHyper()
    box = [tuple(math.log(x) for x in b) for b in (bounds.theta_f, bounds.theta_v, bounds.tau)]
    x0 = np.clip(
        np.log([start.theta_f, start.theta_v, start.tau]), [b[0] for b in box], [b[1] for b in box]
    )

    def cost(x: np.ndarray) -> float:
        tf, tv, tau = np.exp(x)
        hyper = AxisHyper(float(tf), float(tv), float(tau))
        ll = sum(log_likelihood(*w, hyper) for w in windows)
        return 1e300 if not math.isfinite(ll) else -ll

    report = None
    if progress is not None:
        step = [0]

        def report(intermediate_result: OptimizeResult) -> None:  # scipy passes the value
            step[0] += 1
            progress(step[0], -float(intermediate_result.fun))

    res = minimize(
        cost, x0, method="L-BFGS-B", bounds=box, options={"maxiter": 200}, callback=report
    )
    tf, tv, tau = np.exp(res.x)
    return AxisHyper(float(tf), float(tv), float(tau))


def _filter_windows(
    s: Any, p: Any, v: Any, rp: Any, rv: Any, starts: Any, tf: float, tv: float, tau: float,
    noise: float, out: Any,
) -> float:  # fmt: skip
    """The Kalman filter of the kernel's state ``(∫W, W)`` over windows laid end to end
    (window ``w`` is ``starts[w]:starts[w + 1]``), every noise variance times ``noise``.
    Returns ``log_likelihood`` summed over the windows (−inf if one has no state) and
    writes each window's state at its newest observation, in the kernel's units, to
    ``out[w] = (m0, m1, a, b, d)`` (mean and covariance; NaN for a window with none)."""
    tf2, tv2 = tf * tf, tv * tv
    total = 0.0
    for w in range(len(starts) - 1):
        m0 = m1 = 0.0
        a = b = d = 0.0
        prev = 0.0
        for k in range(starts[w], starts[w + 1]):
            u = s[k] + tau
            h = u - prev
            prev = u
            m0 += h * m1
            a, b, d = (a + 2.0 * h * b + h * h * d + h**3 / 3.0, b + h * d + h * h / 2.0, d + h)
            sa, sb, sd = a + noise * rp[k] / tf2, b, d + noise * rv[k] / tv2
            det = sa * sd - sb * sb
            if not det > 0.0:
                total = -math.inf
                m0 = m1 = a = b = d = math.nan
                break
            y0, y1 = p[k] / tf - m0, v[k] / tv - m1
            ia, ib, id_ = sd / det, -sb / det, sa / det
            total -= 0.5 * (
                y0 * (ia * y0 + ib * y1) + y1 * (ib * y0 + id_ * y1) + math.log(det) + 2.0 * _LOG2PI
            )
            k00, k01 = a * ia + b * ib, a * ib + b * id_
            k10, k11 = b * ia + d * ib, b * ib + d * id_
            m0, m1 = m0 + k00 * y0 + k01 * y1, m1 + k10 * y0 + k11 * y1
            a, b, d = a - (k00 * a + k01 * b), b - (k00 * b + k01 * d), d - (k10 * b + k11 * d)
        total -= (starts[w + 1] - starts[w]) * math.log(tf * tv)
        out[w, 0], out[w, 1], out[w, 2], out[w, 3], out[w, 4] = m0, m1, a, b, d
    return total


_filter: Any = (
    statespace.njit(cache=True, nogil=True)(_filter_windows)
    if statespace.njit is not None
    else _filter_windows
)


def _summed(*columns_starts_and_parameters: Any) -> float:
    """``log_likelihood`` summed over windows laid end to end: ``_filter_windows``'s
    arguments but ``out``."""
    starts = columns_starts_and_parameters[5]
    return float(_filter(*columns_starts_and_parameters, np.empty((len(starts), 5))))


def _end_to_end(windows: Sequence[Window]) -> tuple[list[np.ndarray], np.ndarray]:
    """The windows' five columns laid end to end, and where each starts (``len + 1``):
    the layout ``_filter_windows`` reads."""
    cols = [np.concatenate([np.asarray(w[j], dtype=float) for w in windows]) for j in range(5)]
    starts = np.zeros(len(windows) + 1, dtype=np.int64)
    starts[1:] = np.cumsum([len(w[0]) for w in windows])
    return cols, starts


FD_STEP = 1e-2
"""Step of the central differences of the log-parameters' gradient. Wide on purpose: its
truncation error is a function of the data's shape, the same in every frame, while the
rounding noise of the data (shifted by 1e5 m, say) is divided by it."""

NOISE_BOUNDS = (1e-3, 1e4)
"""Search range of the factor on declared measurement variances."""


def fit_axis_noise(
    windows: Sequence[Window],
    *,
    start: AxisHyper | None = None,
    start_noise: float = 1.0,
    bounds: Bounds | None = None,
) -> tuple[AxisHyper, float]:
    """θ and a factor on the declared noise variances of one axis, for a class of windows,
    by maximum summed marginal likelihood (L-BFGS-B in log space, compiled likelihood).

    Declared variances are often wrong by a factor (a sensor's datasheet against its
    mounting); the factor is fitted with θ so that θ does not absorb it. ``θ_v = θ_f``:
    the measured velocity is the derivative of the measured position (the kernel's own
    reading of it), and a free ratio leaves a ridge of near-equal likelihood along which
    the search ends anywhere.
    """
    from scipy.optimize import minimize

    if not windows:
        raise ValueError("expected at least one window to fit, got none")
    bounds = bounds or Bounds()
    start = start or AxisHyper()
    cols, starts = _end_to_end(windows)
    box = [
        tuple(math.log(x) for x in b)
        for b in (
            (max(bounds.theta_f[0], bounds.theta_v[0]), min(bounds.theta_f[1], bounds.theta_v[1])),
            bounds.tau,
            NOISE_BOUNDS,
        )
    ]
    x0 = np.clip(
        np.log([math.sqrt(start.theta_f * start.theta_v), start.tau, start_noise]),
        [b[0] for b in box],
        [b[1] for b in box],
    )
    scale = float(starts[-1])

    def cost(x: np.ndarray) -> float:
        theta, tau, c = np.exp(x)
        ll = _summed(*cols, starts, float(theta), float(theta), float(tau), float(c))
        return 1e300 if not math.isfinite(ll) else -ll / scale

    lo, hi = np.array([b[0] for b in box]), np.array([b[1] for b in box])

    def gradient(x: np.ndarray) -> np.ndarray:
        # central differences of a wide step: scipy's default (forward, 1e-8) multiplies a
        # rounding-level change of the data (a shifted frame) by 1e8 into the path taken,
        # and a flat ridge of the likelihood then ends the search visibly elsewhere
        g = np.empty(len(x))
        for i in range(len(x)):
            up, down = x.copy(), x.copy()
            up[i] = min(x[i] + FD_STEP, hi[i])
            down[i] = max(x[i] - FD_STEP, lo[i])
            g[i] = (cost(up) - cost(down)) / (up[i] - down[i])
        return g

    res = minimize(
        cost, x0, jac=gradient, method="L-BFGS-B", bounds=box,
        options={"maxiter": 500, "ftol": 1e-15, "gtol": 1e-10},
    )  # fmt: skip
    theta, tau, c = np.exp(res.x)
    return AxisHyper(float(theta), float(theta), float(tau)), float(c)


def fit_noise(windows: Sequence[Window], hyper: AxisHyper) -> float:
    """The factor on the declared noise variances of one axis that maximises the summed
    likelihood of ``windows`` under ``hyper`` (θ held): what ``tubecast fit`` writes
    beside its θ, to seed online calibration."""
    from scipy.optimize import minimize_scalar

    if not windows:
        raise ValueError("expected at least one window to fit, got none")
    cols, starts = _end_to_end(windows)
    tf, tv, tau = hyper.theta_f, hyper.theta_v, hyper.tau

    def cost(x: float) -> float:
        ll = _summed(*cols, starts, tf, tv, tau, math.exp(x))
        return 1e300 if not math.isfinite(ll) else -ll

    lo, hi = (math.log(b) for b in NOISE_BOUNDS)
    res = minimize_scalar(cost, bounds=(lo, hi), method="bounded", options={"xatol": 1e-6})
    return float(math.exp(res.x))


def warm_up() -> None:
    """Compile (or load from the on-disk cache) the summed likelihood now, so a first
    calibration pass does not pay for it."""
    one = np.zeros(1)
    starts = np.array([0, 1], dtype=np.int64)
    _summed(one, one, one, one, one, starts, 1.0, 1.0, 1.0, 1.0)
    # its first import is slow: paid here, not by the first pass
    from scipy.optimize import minimize  # noqa: F401


def forecasts(windows: Sequence[Window], hyper: AxisHyper, noise: float = 1.0) -> np.ndarray:
    """(len(windows), 6): for each window of one axis, its tube's forecast after the
    newest observation as ascending coefficients in ``x = t − t_b``: columns 0–1 the mean
    ``μ₀ + μ₁ x`` and columns 2–5 the variance ``c₀ + c₁ x + c₂ x² + c₃ x³`` (the last
    piece of ``tube.build_tube``, from the filter alone: the smoother does not change it),
    with the declared noise variances times ``noise``. A window whose data give no state
    has NaN coefficients.
    """
    cols, starts = _end_to_end(windows)
    state = np.empty((len(windows), 5))
    tf, tv = hyper.theta_f, hyper.theta_v
    _filter(*cols, starts, tf, tv, hyper.tau, noise, state)
    out = np.empty((len(windows), 6))
    out[:, 0] = tf * state[:, 0]
    out[:, 1] = tf * state[:, 1]
    out[:, 2] = tf * tf * state[:, 2]
    out[:, 3] = tf * tf * 2.0 * state[:, 3]
    out[:, 4] = tf * tf * state[:, 4]
    out[:, 5] = tf * tf / 3.0
    return out
