"""Online calibration: the service scores its own predictions against the observations
that follow them, and learns per category θ, a noise scale and a per-horizon variance
correction (docs/calibration.md#online-calibration).

The hot path (``Calibrator.observed``, once per accepted observation) only copies a
window now and then and appends later positions to it; every fit and every score runs
in ``Calibrator.calibrate``, which the service calls from its background thread, so no
check waits for calibration work.

A sample is the window at an anchor observation and the positions observed in the
``REACH`` seconds after it. An obstacle holds up to ``OPEN_PER_OBSTACLE`` open samples,
anchored at least ``REACH / OPEN_PER_OBSTACLE`` apart; when a later observation falls past
``REACH`` a sample closes and joins its pool.
"""

from __future__ import annotations

import math
import random
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from ..core.correction import NODES
from ..core.fit import Bounds, Window, fit_axis_noise, forecasts
from ..core.hyper import AxisHyper, Hyper
from ..core.tube import PriorMean, prior_origin
from .pools import (
    _CLOSE_AFTER,
    _OPEN_EVERY,
    BINS,
    DEFAULT_POOL,
    NOMINAL,
    OPEN_PER_OBSTACLE,
    OUTLIER_SCALE_Q,
    OUTLIER_TRACK_SHARE,
    OUTLIER_Z,
    REACH,
    Z_AT_SCALE_Q,
    Pool,
    PoolParams,
    Sample,
)

HIT_MEMORY = 4000
BUDGET_CAP = 5.0
"""CPU seconds of budget that may pile up while no pass is due."""


@dataclass
class CalibrationConfig:
    """Settings of online calibration (docs/calibration.md)."""

    min_samples: int = 60
    """Closed samples a pool needs before its own parameters replace the configured θ."""
    max_samples: int = 3000
    """Samples a pool keeps; when full, the obstacle holding the most gives one up."""
    per_obstacle: int = 100
    """Samples a pool keeps of one obstacle, drawn uniformly from all it closed (a
    reservoir): a few long-lived obstacles must not make up the pool while the fleet is
    many (30 of them fill it), and an obstacle's samples span its life, not its last
    minute (an aircraft's landing is not its flight)."""
    score_samples: int = 3000
    """Samples a pass scores to set the factors and find outliers (the newest)."""
    fit_windows: int = 300
    """Clean samples, spread over the pool, whose windows θ and the noise scale are
    fitted to."""
    max_open: int = 4096
    """Samples open at once (obstacles being followed), across pools."""
    pool_open: int = 256
    """Samples a pool holds open at most: a pool of thousands of obstacles needs no more to
    stay current (about 75 close a second at 10 Hz), and for most of its observations the
    write path is then a dictionary look-up."""
    min_fresh: int = 20
    """New samples a pool needs before it is calibrated again."""
    interval: float = 5.0
    """Least seconds between calibration passes (the service's background loop)."""
    cpu_per_observation: float = 1.0e-6
    """CPU seconds the passes may spend per accepted observation, on average: each
    observation adds this to a budget, and a pass waits until the budget holds what the
    last one cost. It keeps calibration a small share of ingest (benchmarks/
    calibration_cost.py) however fast observations come."""
    bounds: Bounds = field(default_factory=Bounds)
    """Search box of θ."""
    seed_noise: tuple[float, float] = (1.0, 1.0)
    """A pool's noise scale before its first fit: ``tubecast fit``'s, loaded with ``serve
    --hyper`` (the configured θ is the other half of that starting state)."""


class Calibrator:
    """Pools of scored predictions, and the parameters learnt from them. Thread-safe."""

    def __init__(
        self,
        hyper: Hyper,
        prior_mean: PriorMean,
        config: CalibrationConfig | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.hyper = hyper
        self.prior_mean = prior_mean
        self.config = config or CalibrationConfig()
        self.clock = clock
        """Monotonic seconds: when samples opened and passes ran (a replay of recorded
        data at its own pace sets its stream time here)."""
        self._lock = threading.Lock()
        self._rng = random.Random(0)
        """Reservoir draws (``per_obstacle``); seeded: the same stream, the same pools."""
        self._work = threading.Lock()  # one calibration pass at a time
        self._open: dict[str, tuple[str, list[Sample]]] = {}
        self._pool_open: dict[str, int] = {}
        """Open samples per pool (``pool_open``)."""
        self._n_open = 0
        self._pools: dict[str, Pool] = {}
        self._params: dict[str, PoolParams] = {}
        """Read without the lock (a dict read is atomic): what tubes are made with."""
        self.last_pass = -math.inf
        self._seen = 0
        """Observations accepted so far (each earns the passes ``cpu_per_observation``)."""
        self._spent = 0.0
        """CPU seconds the passes have spent, less what the cap let go unearned."""
        self.last_cost = 0.0
        """CPU seconds the last pass took."""

    @property
    def budget(self) -> float:
        """CPU seconds the next passes may spend (``cpu_per_observation`` each accepted
        observation, at most ``BUDGET_CAP`` piled up); below zero after a pass that spent
        more than had piled up."""
        earned = self._seen * self.config.cpu_per_observation
        if earned - self._spent > BUDGET_CAP:
            self._spent = earned - BUDGET_CAP
        return earned - self._spent

    @budget.setter
    def budget(self, value: float) -> None:
        self._spent = self._seen * self.config.cpu_per_observation - value

    # --- the hot path -----------------------------------------------------------

    def params(self, category: str | None) -> PoolParams:
        name = category or DEFAULT_POOL
        found = self._params.get(name)
        return found if found is not None else self._cold(name)

    def _cold(self, name: str) -> PoolParams:
        return PoolParams(name, noise=self.config.seed_noise)

    def observed(
        self,
        obstacle: str,
        category: str | None,
        t: float,
        x: float,
        y: float,
        window: Callable[[str], Sequence[Sequence[float]]],
    ) -> None:
        """An observation was accepted; ``window(obstacle)`` gives the obstacle's window
        rows now (called only when a sample opens)."""
        with self._lock:
            self._seen += 1
            held = self._open.get(obstacle)
            if held is not None:
                pool, samples = held
                while samples and t - samples[0].t_b > _CLOSE_AFTER:
                    self._close(pool, samples.pop(0))
                point = (t, x, y)
                for sample in samples:
                    sample.future.append(point)
                if samples and (
                    len(samples) >= OPEN_PER_OBSTACLE or t - samples[-1].t_b < _OPEN_EVERY
                ):
                    return
            pool = category or DEFAULT_POOL
            if (
                self._n_open >= self.config.max_open
                or self._pool_open.get(pool, 0) >= self.config.pool_open
            ):
                return
        rows = np.array(window(obstacle), dtype=float)
        if len(rows) < 2 or rows[-1, 0] != t:
            return
        with self._lock:
            if (
                self._n_open < self.config.max_open
                and self._pool_open.get(pool, 0) < self.config.pool_open
            ):
                pool, samples = self._open.setdefault(obstacle, (pool, []))
                samples.append(Sample(obstacle, rows, t, self.clock()))
                self._n_open += 1
                self._pool_open[pool] = self._pool_open.get(pool, 0) + 1

    def _close(self, pool: str, sample: Sample) -> None:
        """Under the lock: a finished sample joins its pool."""
        self._n_open -= 1
        self._pool_open[pool] -= 1
        if not sample.future:
            return
        sample.points = np.array(sample.future)
        sample.future = []
        found = self._pools.get(pool)
        if found is None:
            found = Pool(
                pool,
                self._params.get(pool) or self._cold(pool),
                hits=[[deque(maxlen=HIT_MEMORY) for _ in range(2)] for _ in NODES],
            )
            self._pools[pool] = found
        if found.add(sample, self.config.per_obstacle, self.config.max_samples, self._rng):
            found.fresh += 1

    # --- the background pass ------------------------------------------------------

    def due(self) -> bool:
        """Whether a pass may run: ``interval`` since the last, and the budget holds what
        that one cost."""
        return (
            self.clock() - self.last_pass >= self.config.interval and self.budget >= self.last_cost
        )

    def calibrate(self) -> int:
        """Score every pool's samples and refit those with enough new ones; returns how
        many pools got new parameters."""
        with self._work:
            began = time.thread_time()
            try:
                return self._pass()
            finally:
                cost = time.thread_time() - began
                with self._lock:
                    self.last_cost = cost
                    self._spent += cost

    def _pass(self) -> int:
        """One pass: close stale samples, judge the new ones, refit the pools due."""
        self.last_pass = self.clock()
        with self._lock:
            stale = [
                k
                for k, (_, held) in self._open.items()
                if not held or self.last_pass - held[-1].opened > 10 * REACH
            ]
            for k in stale:  # an obstacle that went quiet: close what it has
                name, held = self._open.pop(k)
                for sample in held:
                    self._close(name, sample)
            pools = [
                (p, [s for s in p.samples if not s.dropped])
                for p in self._pools.values()
                if p.fresh >= min(self.config.min_fresh, self.config.min_samples)
            ]
            for p, _ in pools:
                p.fresh = 0
        updated = 0
        for pool, samples in pools:
            self._judge(pool, samples)
            if len(samples) >= self.config.min_samples:
                params = self._fit(pool, samples)
                with self._lock:
                    pool.params = params
                    self._params[pool.name] = params
                updated += 1
        return updated

    def _judge(self, pool: Pool, samples: list[Sample]) -> None:
        """Coverage of the samples not judged yet, under the parameters in force."""
        new = [s for s in samples if not s.judged]
        if not new:
            return
        h, z, _ = self._scores(new, pool.params, corrected=True)
        for s in new:
            s.judged = True
        pool.scored += len(h)
        for j, (lo, hi) in enumerate(BINS):
            inside = (h >= lo) & (h <= hi)
            for a in (0, 1):
                pool.hits[j][a].extend((np.abs(z[inside, a]) <= 2.0).tolist())

    def _scores(
        self, samples: list[Sample], params: PoolParams, *, corrected: bool
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Horizons (k,), standardised errors (k, 2) and the index of the sample (k,) of
        every future point, from each window's forecast (``fit.forecasts``: the tube's last
        piece, every point being after its window's newest observation)."""
        if not samples:
            return np.zeros(0), np.zeros((0, 2)), np.zeros(0, dtype=int)
        hyper = params.hyper or self.hyper
        points = [np.zeros((0, 3)) if s.points is None else s.points for s in samples]
        idx = np.repeat(np.arange(len(samples)), [len(p) for p in points])
        fut = np.concatenate(points)
        x = fut[:, 0] - np.array([s.t_b for s in samples])[idx]
        h = np.round(x, 6)
        z = np.empty((len(fut), 2))
        for a in (0, 1):
            c = forecasts(self._windows(samples, a), (hyper.x, hyper.y)[a], params.noise[a])
            origin = np.array([s.rows[0, 1 + a] for s in samples]) * (self.prior_mean == "window")
            c = c[idx]
            mu = origin[idx] + c[:, 0] + c[:, 1] * x
            var = c[:, 2] + x * (c[:, 3] + x * (c[:, 4] + x * c[:, 5]))
            if corrected and params.factors is not None:
                var = var * np.interp(h, (0.0, *NODES), (1.0, *params.factors[a]))
            with np.errstate(divide="ignore", invalid="ignore"):
                z[:, a] = (fut[:, 1 + a] - mu) / np.sqrt(np.maximum(var, 0.0))
        return h, np.where(np.isfinite(z), z, np.inf), idx

    def _windows(self, samples: list[Sample], axis: int) -> list[Window]:
        """One axis's (s, p, v, rp, rv) of each sample's window, positions relative to the
        prior mean (as the tube and the fits see them)."""
        out: list[Window] = []
        for s in samples:
            r = s.rows
            p = r[:, 1 + axis] - prior_origin(r[0, 1:3], self.prior_mean)[axis]
            s_ = r[:, 0] - r[0, 0]
            if self.prior_mean == "window":
                # the offsets of a shifted frame differ in their last bits, and a likelihood
                # maximum on a flat ridge moves by far more than that: on a grid (1 % of the
                # declared σ, 0.1 ms) both frames fit the same numbers, and the grid's error
                # is 1e-5 of the declared variance
                grid = 0.01 * math.sqrt(max(float(r[0, 5 + axis]), 1e-12))
                p = np.round(p / grid) * grid
                s_ = np.round(s_, 4)
            out.append((s_, p, r[:, 3 + axis], r[:, 5 + axis], r[:, 7 + axis]))
        return out

    def _outliers(
        self,
        samples: list[Sample],
        h: np.ndarray,
        z: np.ndarray,
        owner: np.ndarray,
        *,
        tracks_only: bool = False,
    ) -> np.ndarray:
        """(len(samples),) True for the samples left out: a point past ``OUTLIER_Z`` robust
        standard deviations of its horizon, or an obstacle mostly made of such samples;
        with ``tracks_only``, only the latter (garbage, not a rare manoeuvre)."""
        bad = np.zeros(len(samples), dtype=bool)
        for lo, hi in BINS:
            inside = (h >= lo) & (h <= hi)
            if inside.sum() < 10:
                continue
            for a in (0, 1):
                za = np.abs(z[inside, a])
                finite = za[np.isfinite(za)]
                scale = np.quantile(finite, OUTLIER_SCALE_Q) / Z_AT_SCALE_Q if len(finite) else 0
                if scale > 0:
                    bad[owner[inside][za > OUTLIER_Z * scale]] = True
        if bad.any():
            by: dict[str, list[bool]] = {}
            for s, b in zip(samples, bad, strict=True):
                by.setdefault(s.obstacle, []).append(bool(b))
            worst = {k for k, v in by.items() if sum(v) >= OUTLIER_TRACK_SHARE * len(v)}
            whole = np.array([s.obstacle in worst for s in samples])
            if tracks_only:
                return whole
            bad |= whole
        return bad

    def _fit(self, pool: Pool, samples: list[Sample]) -> PoolParams:
        """New parameters: θ and noise by likelihood on clean windows, then per-node factors
        from the quantile of the standardised errors of the other samples (so μ ± 2σ holds
        95.45 %)."""
        old = pool.params
        samples = samples[-self.config.score_samples :]
        h, z, owner = self._scores(samples, old, corrected=False)
        out = self._outliers(samples, h, z, owner)
        clean = [s for s, b in zip(samples, out, strict=True) if not b]
        if len(clean) < self.config.min_samples // 2:
            clean = samples  # more outliers than data: nothing better to learn from
        step = max(1, len(clean) // self.config.fit_windows)
        chosen = clean[::-step][: self.config.fit_windows]  # spread over the pool
        axes: list[AxisHyper] = []
        noise: list[float] = []
        start = old.hyper or self.hyper
        for a in (0, 1):
            windows = self._windows(chosen, a)
            axis, c = fit_axis_noise(
                windows,
                start=(start.x, start.y)[a],
                start_noise=old.noise[a],
                bounds=self.config.bounds,
            )
            axes.append(axis)
            noise.append(c)
        fitted = PoolParams(
            pool.name, old.version + 1, True, Hyper(axes[0], axes[1]), (noise[0], noise[1])
        )
        # the width is set by split conformal: on samples the fit did not see (when the pool
        # is large enough to spare them), and with single far points kept: a rare swerve is
        # motion the tube must cover, and a quantile is robust to a few points of garbage;
        # only obstacles mostly made of outliers (garbage tracks) are left out
        fitted_on = {id(s) for s in chosen}
        rest = [s for s in samples if id(s) not in fitted_on]
        if len(rest) < len(samples) // 2:
            rest = samples
        h, z, owner = self._scores(rest, fitted, corrected=False)
        keep = ~self._outliers(rest, h, z, owner, tracks_only=True)[owner]
        factors = np.ones((2, len(NODES)))
        have = np.zeros(len(NODES), dtype=bool)
        for j, (lo, hi) in enumerate(BINS):
            inside = keep & (h >= lo) & (h <= hi)
            if inside.sum() < 30:
                continue
            have[j] = True
            # split-conformal's finite-sample level, counted in samples (a sample's points
            # are one draw of its window's error): the plain quantile of n draws covers a
            # new one less often than its level
            n = len(np.unique(owner[inside]))
            level = min(1.0, NOMINAL * (n + 1) / n)
            for a in (0, 1):
                q = float(np.quantile(np.abs(z[inside, a]), level))
                factors[a, j] = min(max((q / 2.0) ** 2, 1e-4), 1e4)
        if have.any():  # a node without data takes its nearest neighbour's factor
            idx = np.flatnonzero(have)
            for gap in np.flatnonzero(~have):
                factors[:, gap] = factors[:, idx[np.argmin(np.abs(idx - gap))]]
        return replace(fitted, factors=factors if have.any() else None)

    # --- reading and moving the state ----------------------------------------------

    def status(self) -> list[dict[str, Any]]:
        """Each pool as ``PoolStatus`` fields, by name."""
        with self._lock:
            pools = sorted(self._pools.values(), key=lambda p: p.name)
            out = []
            for p in pools:
                q = p.params
                hyper = q.hyper or self.hyper
                coverage = {}
                for j, node in enumerate(NODES):
                    x, y = p.hits[j]
                    if x:
                        coverage[f"{node:g}"] = (sum(x) / len(x), sum(y) / len(y))
                out.append(
                    {
                        "pool": p.name,
                        "calibrated": q.calibrated,
                        "version": q.version,
                        "samples": p.live,
                        "scored": p.scored,
                        "coverage": coverage,
                        "theta": {k: vars(getattr(hyper, k)) for k in ("x", "y")},
                        "noise_scale": q.noise,
                        "horizon_factor": {}
                        if q.factors is None
                        else {
                            f"{node:g}": (float(q.factors[0, j]), float(q.factors[1, j]))
                            for j, node in enumerate(NODES)
                        },
                    }
                )
            return out

    def export(self) -> list[dict[str, Any]]:
        """The pools' parameters, for a replica starting later (``absorb``)."""
        return [
            {
                "pool": q.pool,
                "version": q.version,
                "hyper": None if q.hyper is None else [vars(q.hyper.x), vars(q.hyper.y)],
                "noise": list(q.noise),
                "factors": None if q.factors is None else q.factors.tolist(),
            }
            for q in list(self._params.values())
            if q.calibrated
        ]

    def absorb(self, pools: Any) -> int:
        """Take a peer's calibrated parameters where they are newer than ours; returns how
        many pools were taken. Malformed entries are skipped."""
        taken = 0
        for entry in pools if isinstance(pools, list) else ():
            try:
                params = _params_of(entry)
            except (TypeError, ValueError, KeyError):
                continue
            with self._lock:
                held = self._params.get(params.pool)
                if held is not None and held.version >= params.version:
                    continue
                self._params[params.pool] = params
                pool = self._pools.get(params.pool)
                if pool is not None:
                    pool.params = params
                taken += 1
        return taken


def _params_of(entry: Any) -> PoolParams:
    """A peer's exported pool, held to the same bounds as our own fits."""
    from tubecast.schemas.keys import check_obstacle_id

    pool = str(entry["pool"])
    if pool != DEFAULT_POOL:
        check_obstacle_id(pool)
    version = int(entry["version"])
    axes = [
        AxisHyper(**{k: float(a[k]) for k in ("theta_f", "theta_v", "tau")}) for a in entry["hyper"]
    ]
    noise = tuple(float(c) for c in entry["noise"])
    if len(axes) != 2 or len(noise) != 2 or not all(0 < c < math.inf for c in noise):
        raise ValueError("expected two axes and two positive noise factors")
    factors = None
    if entry.get("factors") is not None:
        factors = np.array(entry["factors"], dtype=float)
        if factors.shape != (2, len(NODES)) or not (
            np.isfinite(factors).all() and (factors > 0).all()
        ):
            raise ValueError("expected (2, 4) positive factors")
    return PoolParams(pool, version, True, Hyper(axes[0], axes[1]), (noise[0], noise[1]), factors)
