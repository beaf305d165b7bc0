"""Calibration pools: the scored samples of one category, and what was learnt from them.

A sample is the window at an anchor observation and the positions observed in
the ``REACH`` seconds after it; a pool keeps a uniform reservoir of each
obstacle's samples (docs/calibration.md#online-calibration).
"""

from __future__ import annotations

import math
import random
from collections import deque
from dataclasses import dataclass, field
from statistics import NormalDist

import numpy as np

from ..core.hyper import Hyper

DEFAULT_POOL = "default"
"""The pool of obstacles that name no category."""

BINS: tuple[tuple[float, float], ...] = ((0.4, 0.6), (0.8, 1.2), (1.7, 2.3), (2.6, 3.4))
"""Horizons (s after the window's newest observation) scored for each of ``NODES``."""
REACH = BINS[-1][1]
"""How long after its anchor a sample collects positions, s."""
SLACK = 5e-7
"""Offsets meet ``REACH`` with this slack, and the bins after rounding to the
microsecond: at 10 Hz an offset lands on 3.4 s exactly, and the rounding of a shifted
clock must not decide which side it falls."""
_CLOSE_AFTER = REACH + SLACK
NOMINAL = math.erf(2.0 / math.sqrt(2.0))
"""Per-axis coverage of μ ± 2σ, 0.9545."""
OPEN_PER_OBSTACLE = 4
"""Overlapping samples an obstacle holds open: four times the scored windows of back to
back ones, for the same observations."""
_OPEN_EVERY = REACH / OPEN_PER_OBSTACLE - SLACK
OUTLIER_Z = 8.0
"""A scored point this many robust standard deviations out marks its sample an outlier
(a Gaussian gets there once in 10¹⁵): jumps, stuck sensors and garbage tracks."""
OUTLIER_SCALE_Q = 0.9
"""The robust standard deviation is this quantile of ``|z|`` over its Gaussian value:
up to 10 % of the points may be garbage without moving it, and a heavy-tailed pool
(aircraft that turn, a fleet whose obstacles differ) keeps its tails, which a median
would call outliers and the factors would then leave out."""
Z_AT_SCALE_Q = NormalDist().inv_cdf(0.5 + OUTLIER_SCALE_Q / 2)
"""The standard normal's ``|z|`` at ``OUTLIER_SCALE_Q``."""
OUTLIER_TRACK_SHARE = 0.5
"""An obstacle with at least this share of outlier samples is left out whole."""


@dataclass(frozen=True)
class PoolParams:
    """What a pool's tubes are made with."""

    pool: str
    version: int = 0
    calibrated: bool = False
    hyper: Hyper | None = None
    """None: the configured θ (cold start)."""
    noise: tuple[float, float] = (1.0, 1.0)
    factors: np.ndarray | None = None
    """(2, len(NODES)) variance factors at ``NODES``, or None."""

    @property
    def stamp(self) -> tuple[str, int, bool]:
        return (self.pool, self.version, self.calibrated)


@dataclass(slots=True)
class Sample:
    """A window and the positions observed after it."""

    obstacle: str
    rows: np.ndarray
    """(n, 9) window rows (t, p, v, declared variances)."""
    t_b: float
    """Its newest row's time."""
    opened: float
    """Monotonic clock when it opened."""
    future: list[tuple[float, float, float]] = field(default_factory=list)
    """(t, x, y) observed after the window's newest row, within ``REACH``."""
    points: np.ndarray | None = None
    """``future`` as an (k, 3) array, once the sample is closed."""
    judged: bool = False
    """Whether its points have entered the pool's coverage record."""
    dropped: bool = False
    """Whether it left the pool (its obstacle's reservoir, or room for others) while still
    in the pool's deque."""


@dataclass
class Pool:
    name: str
    params: PoolParams
    samples: deque[Sample] = field(default_factory=deque)
    """Samples in the order they joined; some may be ``dropped``."""
    own: dict[str, list[Sample]] = field(default_factory=dict)
    """Each obstacle's samples in the pool: a uniform reservoir of all it closed."""
    closed: dict[str, int] = field(default_factory=dict)
    """Samples each obstacle in ``own`` has closed so far."""
    by_count: dict[int, dict[str, None]] = field(default_factory=dict)
    """Obstacles by how many samples they hold, each in the order it got that count."""
    top: int = 0
    """The largest count in ``by_count``."""
    live: int = 0
    """Samples in the pool (not dropped)."""
    scored: int = 0
    fresh: int = 0
    """Samples closed since the last calibration."""
    hits: list[list[deque[bool]]] = field(default_factory=list)
    """Per node and axis: whether μ ± 2σ held each point scored under the parameters then
    in force (the last ``HIT_MEMORY``)."""

    def add(self, sample: Sample, per_obstacle: int, most: int, rng: random.Random) -> bool:
        """A closed sample joins (or, past its obstacle's share, may not: a reservoir);
        past ``most`` the obstacle holding the most gives one up at random, the one longest
        at that count first (so obstacles gone before others leave first). O(1)."""
        name = sample.obstacle
        own = self.own.get(name)
        if own is None:
            own = self.own[name] = []
            self.closed[name] = 0
        self.closed[name] += 1
        # each of the samples closed so far is held with equal chance (a sample given up
        # for room does not let the next one in for sure: that would favour the newest)
        n = self.closed[name]
        j = len(own) if n <= per_obstacle else rng.randrange(n)
        if j >= per_obstacle:
            return False
        if j < len(own):
            own[j].dropped = True
            own[j] = sample
        else:
            self._count(name, len(own), len(own) + 1)
            own.append(sample)
            self.live += 1
        self.samples.append(sample)
        while self.live > most:
            self._give_up(rng)
        while self.samples and self.samples[0].dropped:
            self.samples.popleft()
        if len(self.samples) > 2 * most:  # dropped ones in the middle
            self.samples = deque(s for s in self.samples if not s.dropped)
        return True

    def _give_up(self, rng: random.Random) -> None:
        name = next(iter(self.by_count[self.top]))
        own = self.own[name]
        k = rng.randrange(len(own))
        own[k].dropped = True
        own[k] = own[-1]
        own.pop()
        self.live -= 1
        self._count(name, len(own) + 1, len(own))
        if not own:
            del self.own[name], self.closed[name]

    def _count(self, name: str, old: int, new: int) -> None:
        if old:
            bucket = self.by_count[old]
            del bucket[name]
            if not bucket:
                del self.by_count[old]
        if new:
            self.by_count.setdefault(new, {})[name] = None
        self.top = max(new, self.top)
        while self.top and self.top not in self.by_count:
            self.top -= 1
