"""What the obstacle store holds: rows, tracks, snapshots and its bounds."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from ..core.hyper import Hyper
from ..core.tube import PriorMean, TubeModel
from ..settings import default

if TYPE_CHECKING:
    from .window import Window

FAR_FROM_ORIGIN = 1e4
"""Positions farther than this (m) from the origin, under the zero prior mean, are pulled
towards it by more than a centimetre at one observation: ``ObstacleStore`` warns once."""

Row = tuple[float, float, float, float, float, float, float, float, float]
"""(t, px, py, vx, vy, pvar_x, pvar_y, vvar_x, vvar_y)"""
IntentionRow = tuple[
    float, tuple[float, float], tuple[float, float], tuple[float, float], tuple[float, float]
]


def as_pair(v: Any) -> tuple[float, float]:
    """Two finite floats from any pair-like value (``ValueError`` otherwise)."""
    a, b = (float(x) for x in v)
    if not (np.isfinite(a) and np.isfinite(b)):
        raise ValueError("expected finite values")
    return (a, b)


MIN_SPACING_S = 5e-7
"""Observations (and an intention) of one obstacle must be this far apart, s: closer ones
are one measurement twice, and times a float step apart make the tube's divisions by
their gaps blow up. Half a microsecond, so that 1 µs apart passes at Unix-epoch times,
where floats step by 0.24 µs (1.7e9 + 1e-6 − 1.7e9 = 0.95e-6)."""


class StaleObservation(ValueError):
    """An observation not after the newest one of its obstacle (and not a duplicate of it),
    or less than ``MIN_SPACING_S`` after it."""


@dataclass(slots=True)
class Track:
    """One obstacle's state. Mutated only under the store's lock."""

    window: Window
    intention: IntentionRow | None = None
    intention_at: float = -math.inf
    """When the current intention, or its clearing (a tombstone), was sent (wall-clock
    seconds: a put's timestamp, else when this replica took it); an older one, by a
    put or a sync, is ignored."""
    version: int = 0
    hyper: Hyper | None = None
    last_seen: float = 0.0
    tube: TubeModel | None = None
    added: int = 0
    """Observations accepted so far (the window keeps only the last ``window``)."""
    fitted: int = 0
    """``added`` when the hyperparameters were last fitted to the window."""
    mode: str | None = None
    """``fixed`` or ``fitted`` for this obstacle; None: the service's mode."""
    category: str | None = None
    """The calibration pool its observations last named (None: the default pool)."""


@dataclass
class Snapshot:
    """A consistent copy of one obstacle, taken under the lock."""

    obstacle: str
    rows: list[Row]
    intention: IntentionRow | None
    version: int
    hyper: Hyper | None
    tube: TubeModel | None
    added: int = 0
    category: str | None = None


@dataclass
class StoreConfig:
    """Bounds of the store (docs/configuration.md)."""

    window: int = default("window")
    """Observations kept per obstacle (the paper's n)."""
    max_age: float | None = default("max_age")
    """Drop observations older than ``t_b − max_age`` from the window, s."""
    ttl: float | None = default("ttl")
    """Evict obstacles not updated for this many wall-clock seconds (None: never)."""
    max_obstacles: int = default("max_obstacles")
    """Track at most this many obstacles; a new one past them is refused (``Overloaded``),
    since evicting a tracked one would lose accepted data. The TTL frees idle ones."""
    hyper: Hyper = field(default_factory=Hyper)
    """Service-wide kernel hyperparameters; per-obstacle overrides win."""
    prior_mean: PriorMean = default("prior_mean")  # noqa: RUF009 - a str, immutable
    """The GP's prior mean of position (``tube.PRIOR_MEANS``): ``window``, the oldest
    observation's position, so tubes do not depend on the frame's origin; or ``zero``, the
    paper's (docs/calibration.md#translation-invariance)."""
