"""Thread-safe obstacle store: windows, intentions, versions, a tube cache, bounded size."""

from __future__ import annotations

import bisect
import logging
import math
import threading
import time
from collections import OrderedDict, deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from tubecast.schemas.errors import Overloaded
from tubecast.schemas.keys import is_obstacle_id
from tubecast.schemas.models import Intention, Observation

from .core.hyper import Hyper
from .core.tube import PRIOR_MEANS, PriorMean, TubeModel, build_tube

if TYPE_CHECKING:
    from .calibration import PoolParams

log = logging.getLogger("tubecast.store")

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


def _synced_row(raw: Any) -> Row | None:
    """A peer's window row, held to the rules of an observation put (its schema), or None."""
    try:
        t, px, py, vx, vy, pvx, pvy, vvx, vvy = raw
        o = Observation(
            t=t,
            position=(px, py),
            velocity=(vx, vy),
            position_variance=(pvx, pvy),
            velocity_variance=(vvx, vvy),
        )
    except (TypeError, ValueError):  # pydantic's ValidationError is a ValueError
        return None
    pv, vv = o.position_variance or (0.0, 0.0), o.velocity_variance or (0.0, 0.0)  # both set
    return (o.t, *o.position, *o.velocity, *pv, *vv)


def _synced_intention(raw: Any) -> IntentionRow | None:
    """A peer's intention, held to the rules of an intention put (its schema), or None."""
    try:
        t, pos, vel, pv, vv = raw
        i = Intention(t=t, position=pos, velocity=vel, position_variance=pv, velocity_variance=vv)
    except (TypeError, ValueError):
        return None
    return (i.t, i.position, i.velocity, i.position_variance, i.velocity_variance)


def _idleness(entry: Any) -> float:
    """How long a peer's entry has been idle: its ``idle_s``, 0 when it says nothing valid."""
    idle = entry.get("idle_s", 0.0) if isinstance(entry, dict) else 0.0
    return float(idle) if isinstance(idle, (int, float)) and idle >= 0 else 0.0


class StaleObservation(ValueError):
    """An observation not after the newest one of its obstacle (and not a duplicate of it),
    or less than ``MIN_SPACING_S`` after it."""


@dataclass
class Track:
    """One obstacle's state. Mutated only under the store's lock."""

    window: deque[Row]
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
    """Bounds of the store (docs/reference.md)."""

    window: int = 10
    """Observations kept per obstacle (the paper's n)."""
    max_age: float | None = None
    """Drop observations older than ``t_b − max_age`` from the window, s."""
    ttl: float | None = 300.0
    """Evict obstacles not updated for this many wall-clock seconds (None: never)."""
    max_obstacles: int = 10_000
    """Track at most this many obstacles; a new one past them is refused (``Overloaded``),
    since evicting a tracked one would lose accepted data. The TTL frees idle ones."""
    hyper: Hyper = field(default_factory=Hyper)
    """Service-wide kernel hyperparameters; per-obstacle overrides win."""
    prior_mean: PriorMean = "window"
    """The GP's prior mean of position (``tube.PRIOR_MEANS``): ``window``, the oldest
    observation's position, so tubes do not depend on the frame's origin; or ``zero``, the
    paper's (docs/calibration.md#translation-invariance)."""


class ObstacleStore:
    """Per-obstacle windows with a version that increases with every accepted update.

    All public methods are thread-safe. Tubes are built outside the lock from
    a snapshot and cached against the version they were built from.
    """

    def __init__(
        self,
        config: StoreConfig | None = None,
        clock: Callable[[], float] = time.monotonic,
        wall: Callable[[], float] = time.time,
        pools: Callable[[str | None], PoolParams] | None = None,
    ) -> None:
        self.config = config or StoreConfig()
        self._pools = pools
        """The calibration state of a category (``Calibrator.params``), or None: off."""
        if self.config.window < 1:
            raise ValueError(
                f"expected a window of at least 1 observation, got {self.config.window}"
            )
        if self.config.prior_mean not in PRIOR_MEANS:
            raise ValueError(
                f"expected prior_mean in {PRIOR_MEANS}, got {self.config.prior_mean!r}"
            )
        self._warned_far = False
        self._clock = clock
        self._wall = wall
        """Stamps intentions; replicas compare the stamps, so it is the hosts' shared clock."""
        self._lock = threading.Lock()
        self._tracks: OrderedDict[str, Track] = OrderedDict()
        self.evictions = 0
        """Obstacles evicted so far, by the TTL (the cap refuses, it does not evict)."""
        self.refusals = 0
        """New obstacles the cap refused so far (each write of one counts)."""
        self._refused: OrderedDict[str, float] = OrderedDict()
        """Obstacles the cap refused, by when it last did (``refused``)."""
        self._swept = clock()
        self._floor = 0
        """The highest version of any obstacle evicted so far: one seen again starts above it,
        so a version never names two different windows of one obstacle."""
        self.modes_set = False
        """Whether any obstacle ever got its own mode (else a fixed service never fits)."""

    # --- writes ---------------------------------------------------------------

    def _track(self, obstacle: str) -> Track:
        track = self._tracks.get(obstacle)
        if track is None:
            cap = self.config.max_obstacles
            if len(self._tracks) >= cap:
                self.refusals += 1
                self._refused[obstacle] = self._clock()
                self._refused.move_to_end(obstacle)
                if len(self._refused) > cap:  # bounded like the tracks
                    self._refused.popitem(last=False)
                ttl = self.config.ttl
                raise Overloaded(
                    f"obstacle {obstacle!r} is not tracked: the service holds its cap of "
                    f"{cap:,} obstacles (max_obstacles) and evicts none to make room; "
                    + (
                        f"those idle for {ttl:g} s (the TTL) leave"
                        if ttl is not None
                        else "with no TTL, none leaves"
                    ),
                    details={"obstacle": obstacle, "cap": cap},
                )
            track = Track(window=deque(maxlen=self.config.window), version=self._floor)
            self._tracks[obstacle] = track
            self._refused.pop(obstacle, None)
        else:
            self._tracks.move_to_end(obstacle)
        track.last_seen = self._clock()
        return track

    def add(self, obstacle: str, row: Row, category: str | None = None) -> bool:
        """Append an observation; False for an exact duplicate of the newest one.

        Raises ``StaleObservation`` for a time not after the newest observation, and
        ``Overloaded`` for a new obstacle past ``max_obstacles``.
        """
        with self._lock:
            track = self._tracks.get(obstacle)
            if track is not None and track.window:
                newest = track.window[-1]
                if row[0] <= newest[0]:
                    if row == newest or row in track.window:
                        return False
                    twin = next(
                        (r for r in track.window if abs(r[0] - row[0]) < MIN_SPACING_S), None
                    )
                    if twin is not None:  # a resend whose values (or time's last bits) differ
                        raise StaleObservation(
                            f"observation at t={row[0]!r} differs from the stored one of "
                            f"{obstacle!r} at t={twin[0]!r} (within {MIN_SPACING_S * 1e6:g} µs): "
                            "one time, two measurements; only an exact duplicate is ignored"
                        )
                    raise StaleObservation(
                        f"observation at t={row[0]!r} is not after the newest one of "
                        f"{obstacle!r} (t={newest[0]!r})"
                    )
                if row[0] - newest[0] < MIN_SPACING_S:
                    raise StaleObservation(
                        f"observation at t={row[0]!r} is less than {MIN_SPACING_S * 1e6:g} µs "
                        f"after the newest one of {obstacle!r} (t={newest[0]!r})"
                    )
            track = self._track(obstacle)
            track.window.append(row)
            track.added += 1
            if category is not None:
                track.category = category
            if track.intention is not None and track.intention[0] - row[0] < MIN_SPACING_S:
                track.intention = None  # its time has passed: the data speaks for itself now
            track.version += 1
            track.tube = None
            return True

    def set_intention(
        self,
        obstacle: str,
        intention: IntentionRow,
        at: float | None = None,
        category: str | None = None,
    ) -> bool:
        """Set an intention sent at ``at`` (wall-clock seconds; None: now); False when it
        was ignored: one sent before the intention or clearing held loses (a publisher's
        cache replays its last intention to a starting replica, which may have synced a
        newer one already). A stamp ahead of this replica's clock counts as now."""
        with self._lock:
            track = self._tracks.get(obstacle)
            stamp = self._stamp(at)
            if track is not None and stamp < track.intention_at:
                return False
            if (
                track is not None
                and track.window
                and (intention[0] - track.window[-1][0] < MIN_SPACING_S)
            ):
                newest = track.window[-1][0]
                raise StaleObservation(
                    f"intention at t={intention[0]!r} is "
                    + (
                        "not after"
                        if intention[0] <= newest
                        else f"less than {MIN_SPACING_S * 1e6:g} µs after"
                    )
                    + f" the newest observation of {obstacle!r} (t={newest!r})"
                )
            if track is not None and track.intention == intention:
                self._track(obstacle)  # a resend is a sign of life (the TTL), not new data
                return True
            track = self._track(obstacle)
            if category is not None:
                track.category = category
            track.intention = intention
            track.intention_at = stamp
            track.version += 1
            track.tube = None
            return True

    def _stamp(self, at: float | None) -> float:
        """When an intention (or its clearing) was sent: ``at``, but never after now. A
        publisher whose clock ran 10 minutes ahead pinned its intention that long: every
        newer one, every clear, and acknowledged writes (stamped now) lost to it."""
        now = self._wall()
        return now if at is None else min(at, now)

    def clear_intention(self, obstacle: str, at: float | None = None) -> bool:
        """Drop the obstacle's intention (cleared at ``at``, as ``set_intention``); False when
        it had none, or one set after ``at``."""
        with self._lock:
            track = self._tracks.get(obstacle)
            if track is None or track.intention is None:
                return False
            stamp = self._stamp(at)
            if stamp < track.intention_at:
                return False
            track.intention = None
            track.intention_at = stamp
            track.version += 1
            track.tube = None
            return True

    def set_hyper(self, obstacle: str, hyper: Hyper | None, fitted: int | None = None) -> None:
        """Per-obstacle hyperparameters (None: the service's).

        ``fitted``: the ``added`` count of the snapshot they were fitted to; such a fit
        of an obstacle evicted meanwhile is dropped (it brought the obstacle back, empty).
        """
        with self._lock:
            if fitted is not None and obstacle not in self._tracks:
                return
            track = self._track(obstacle)
            track.hyper = hyper
            if fitted is not None:
                track.fitted = fitted
            track.version += 1
            track.tube = None

    def set_mode(self, obstacle: str, mode: str | None) -> None:
        """This obstacle's hyperparameter mode (``fixed``, ``fitted``; None: the service's)."""
        with self._lock:
            self._track(obstacle).mode = mode
            self.modes_set = True

    def due_for_fit(self, every: int, min_window: int, default: str = "fixed") -> list[str]:
        """Obstacles in ``fitted`` mode with ``every`` new observations since their last fit."""
        with self._lock:
            return [
                name
                for name, track in self._tracks.items()
                if (track.mode or default) == "fitted"
                and track.added - track.fitted >= every
                and len(track.window) >= min_window
            ]

    def refused(self) -> list[str]:
        """Obstacles the cap refused that may still be live: refused within the TTL (as a
        tracked one would be kept; for ever without a TTL) and not taken in since. A
        check of every known obstacle would miss them: a slow writer's, or one a sync
        brought, is not refused again every few seconds."""
        with self._lock:
            ttl = self.config.ttl
            if ttl is not None:
                cutoff = self._clock() - ttl
                while self._refused and next(iter(self._refused.values())) < cutoff:
                    self._refused.popitem(last=False)
            return list(self._refused)

    def evict_expired(self) -> int:
        """Drop obstacles not updated within the TTL; returns how many went."""
        ttl = self.config.ttl
        if ttl is None:
            return 0
        cutoff = self._clock() - ttl
        gone = 0
        with self._lock:
            # every entry, not up to the first live one: an obstacle a sync brought in goes
            # last with its peer's older idle time, so the order is not the age
            for name in [n for n, t in self._tracks.items() if t.last_seen < cutoff]:
                self._floor = max(self._floor, self._tracks.pop(name).version)
                gone += 1
            self.evictions += gone
            self._swept = self._clock()
        return gone

    def sweep_if_due(self) -> None:
        """``evict_expired`` when a tenth of the TTL (at most 5 s) has passed since the last
        sweep: a predictor in process has no service's sweeper thread, and its checks kept
        obstacles long dead."""
        ttl = self.config.ttl
        if ttl is not None and self._clock() - self._swept >= min(5.0, ttl / 10):
            self.evict_expired()

    # --- reads ----------------------------------------------------------------

    def __len__(self) -> int:
        return len(self._tracks)

    def __contains__(self, obstacle: object) -> bool:
        return obstacle in self._tracks

    def names(self) -> list[str]:
        """Every tracked obstacle, including those with an intention but no observation."""
        with self._lock:
            return list(self._tracks)

    def observed(self) -> list[str]:
        """The obstacles with at least one observation: those that have a tube."""
        return self.partition()[0]

    def partition(self) -> tuple[list[str], list[str]]:
        """(observed, not observed yet): the second have an intention but no observation, so
        no tube (a track with neither, e.g. a θ set ahead, is in neither list)."""
        seen: list[str] = []
        unseen: list[str] = []
        with self._lock:
            for name, track in self._tracks.items():
                if track.window:
                    seen.append(name)
                elif track.intention is not None:
                    unseen.append(name)
        return seen, unseen

    def window_rows(self, snap: Snapshot) -> list[Row]:
        """The rows of ``snap`` its tube (and a fit) uses: the window, bounded by ``max_age``."""
        rows = snap.rows
        if rows and self.config.max_age is not None:
            oldest = rows[-1][0] - self.config.max_age
            rows = [r for r in rows if r[0] >= oldest]
        return rows

    def snapshot(self, obstacle: str) -> Snapshot | None:
        with self._lock:
            track = self._tracks.get(obstacle)
            if track is None:
                return None
            return Snapshot(
                obstacle,
                list(track.window),
                track.intention,
                track.version,
                track.hyper,
                track.tube,
                track.added,
                track.category,
            )

    def rows(self, obstacle: str) -> list[Row]:
        """The obstacle's window rows now (those its tube uses), or [] when untracked."""
        snap = self.snapshot(obstacle)
        return [] if snap is None else self.window_rows(snap)

    def tube(self, obstacle: str) -> TubeModel | None:
        """The obstacle's tube at its current version (built on demand, cached).

        None when the obstacle is unknown; ``ValueError`` when it has no
        usable observation.
        """
        with self._lock:  # the common case: cached, no copy of the window
            track = self._tracks.get(obstacle)
            if track is None:
                return None
            if track.tube is not None:
                return track.tube
        snap = self.snapshot(obstacle)
        if snap is None:
            return None
        if snap.tube is not None:
            return snap.tube
        tube = self._build(snap)
        with self._lock:
            track = self._tracks.get(obstacle)
            if track is not None and track.version == snap.version:
                track.tube = tube
        return tube

    def _build(self, snap: Snapshot) -> TubeModel:
        rows = self.window_rows(snap)
        if not rows:
            raise ValueError(f"obstacle {snap.obstacle!r} has no observation in its window")
        a = np.array(rows, dtype=float)
        intent = None
        if snap.intention is not None and snap.intention[0] > a[-1, 0]:
            ti, pos, vel, pv, vv = snap.intention
            intent = (ti, np.array(pos), np.array(vel), np.array(pv), np.array(vv))
        if self.config.prior_mean == "zero" and not self._warned_far:
            far = max(abs(a[-1, 1]), abs(a[-1, 2]))  # the newest: every build asks (0.4 µs)
            if far > FAR_FROM_ORIGIN:
                self._warned_far = True  # once: a fleet in world coordinates is all far
                log.warning(
                    "obstacle %r is observed %.3g m from the origin: under the zero prior "
                    "mean (SPEC §2) its tube is pulled towards the origin, by about 1e-6 of "
                    "that distance with one observation; send positions in a local frame "
                    "or use the window prior mean (--prior-mean window)",
                    snap.obstacle,
                    far,
                )
        hyper = snap.hyper or self.config.hyper
        calibrated: dict[str, Any] = {}
        if self._pools is not None and snap.hyper is None:  # an obstacle's own θ wins
            params = self._pools(snap.category)
            hyper = params.hyper or hyper
            calibrated = {
                "noise_scale": params.noise,
                "correction": params.factors,
                "calibration": params.stamp,
            }
        try:
            tube = build_tube(
                a[:, 0],
                a[:, 1:3],
                a[:, 3:5],
                a[:, 5:7],
                a[:, 7:9],
                hyper,
                intent,
                obstacle=snap.obstacle,
                version=snap.version,
                prior_mean=self.config.prior_mean,
                **calibrated,
            )
        except (ArithmeticError, np.linalg.LinAlgError) as e:
            # ingestion keeps such data out (spacing, magnitudes); should any get past it,
            # the obstacle's checks say why instead of answering "internal"
            raise ValueError(
                f"obstacle {snap.obstacle!r}: its data gives no tube ({type(e).__name__}: {e})"
            ) from None
        if not (np.isfinite(tube.mean).all() and np.isfinite(tube.var).all()):
            raise ValueError(f"obstacle {snap.obstacle!r}: its data gives a tube that overflows")
        return tube

    def absorb(self, state: dict[str, Any]) -> tuple[int, int]:
        """Merge another replica's ``export()``; returns (observations, intentions) taken.

        A peer's rows join the window wherever their times fall, not only after
        the newest: a replica that restarted misses the writes acknowledged by
        its peers while its writers relinked, and a later sync fills that gap.
        Exact duplicates are skipped, and a row within ``MIN_SPACING_S`` of one
        held here loses to it (one time, two measurements). Nothing changes,
        not even the version, when the peer holds nothing new; an obstacle
        that changes takes at least the peer's version, so replicas that hold
        the same data agree on its number.
        """
        rows = intents = 0
        # the least idle first: near the cap, live obstacles rather than ones about to leave
        for name, entry in sorted(state.items(), key=lambda item: _idleness(item[1])):
            if not isinstance(name, str) or not is_obstacle_id(name) or not isinstance(entry, dict):
                continue
            idle = _idleness(entry)
            if self.config.ttl is not None and idle >= self.config.ttl:
                continue  # the peer would evict it at its next sweep
            window = entry.get("window", [])
            if self._holds(name, window, entry.get("intention"), entry.get("version")):
                self._take_category(name, entry.get("category"))
                continue  # what it has already (every resync, mostly): no validation
            peer = [r for r in map(_synced_row, window if isinstance(window, list) else []) if r]
            raw_i = entry.get("intention")
            intention = _synced_intention(raw_i) if raw_i else None
            version = entry.get("version")
            if not isinstance(version, int) or isinstance(version, bool) or version < 0:
                version = 0
            at = entry.get("intention_at")
            at = float(at) if isinstance(at, (int, float)) and math.isfinite(at) else -math.inf
            at = self._stamp(at)  # a peer's clock ahead of this one, as a put's
            try:
                with self._lock:
                    took = self._merge(name, peer, intention, at, version, idle)
            except Overloaded:  # counted in ``refusals``; the obstacles already held merge on
                continue
            rows += took[0]
            intents += took[1]
            self._take_category(name, entry.get("category"))
        return rows, intents

    def _take_category(self, name: str, category: Any) -> None:
        """A peer's category for an obstacle that has none here (its calibration pool)."""
        if not (isinstance(category, str) and is_obstacle_id(category)):
            return
        with self._lock:
            track = self._tracks.get(name)
            if track is not None and track.category is None:
                track.category = category
                track.tube = None

    def _holds(self, name: str, window: Any, intention: Any, version: Any) -> bool:
        """Whether a peer's entry is exactly what is held here, at no newer version (then
        absorbing it would change nothing; 10,000 obstacles took 1.1 s to find that out)."""
        with self._lock:
            track = self._tracks.get(name)
            if track is None or not isinstance(version, int) or version > track.version:
                return False
            held = track.intention
            mine = None if held is None else [held[0], *map(list, held[1:])]
            return window == [list(r) for r in track.window] and intention == mine

    def _merge(
        self,
        name: str,
        peer: list[Row],
        intention: IntentionRow | None,
        intention_at: float,
        version: int,
        idle: float,
    ) -> tuple[int, int]:
        """``absorb`` of one obstacle, under the lock.

        The newer intention wins, the clearing of one too (its stamp stays behind): a
        peer that missed an intention put, or a clear, offered the older one, and a
        mutual sync swapped two replicas' intentions. Peers that send no stamps (older
        versions) are taken as before, when neither side has one.
        """
        track = self._tracks.get(name)
        old = list(track.window) if track is not None else []
        times = [r[0] for r in old]
        held = set(old)
        fresh: list[Row] = []
        for row in sorted(set(peer)):
            if row in held:
                continue
            i = bisect.bisect_left(times, row[0])
            near = [times[j] for j in (i - 1, i) if 0 <= j < len(times)]
            if any(abs(t - row[0]) < MIN_SPACING_S for t in near):
                continue  # a near twin of a row held here: ours stays
            if fresh and row[0] - fresh[-1][0] < MIN_SPACING_S:
                continue
            fresh.append(row)
        maxlen = self.config.window
        merged = sorted(old + fresh)[-maxlen:] if fresh else old
        newest = merged[-1][0] if merged else None
        current = track.intention if track is not None else None
        if current is not None and newest is not None and current[0] - newest < MIN_SPACING_S:
            current = None  # a row the peer had has passed it (as ``add`` would)
        held_at = track.intention_at if track is not None else -math.inf
        newer = intention_at > held_at or intention_at == held_at == -math.inf
        take_intention = (
            newer
            and intention is not None
            and intention != current
            and (newest is None or intention[0] - newest >= MIN_SPACING_S)
        )
        take_clear = intention is None and current is not None and intention_at > held_at
        wanted = intention if take_intention else None if take_clear else current
        kept = set(merged)
        taken = sum(1 for r in fresh if r in kept)
        if merged == old and (track is None or wanted == track.intention):
            if track is not None and version > track.version:
                # the same data under a newer number (history from the publishers' caches
                # came first): take the peer's, so replicas holding the same data agree
                track.version = version
                track.tube = None
            return 0, 0
        if track is None:
            track = self._track(name)  # the cap may refuse it; the clock says idle
            track.last_seen = self._clock() - idle
        else:  # renewed no more than the peer's idle time says (rows from a dead obstacle)
            self._tracks.move_to_end(name)
            track.last_seen = max(track.last_seen, self._clock() - idle)
        track.window = deque(merged, maxlen=maxlen)
        track.added += taken
        track.intention = wanted
        if take_intention or take_clear:
            track.intention_at = intention_at
        track.version = max(track.version + 1, version)
        track.tube = None
        return taken, int(take_intention)

    def export(self) -> dict[str, Any]:
        """Windows and intentions of every obstacle, as plain data (for state sync), with
        how long each has been idle (so a synced copy leaves when the TTL says)."""
        now = self._clock()
        with self._lock:  # a copy of immutable rows only: the plain data is built after it
            # (built under the lock, 10,000 obstacles held every write and check 132 ms)
            held = [
                (
                    name,
                    tuple(t.window),
                    t.intention,
                    t.intention_at,
                    t.version,
                    t.last_seen,
                    t.category,
                )
                for name, t in self._tracks.items()
            ]
        return {
            name: {
                "window": [list(r) for r in window],
                "intention": intention,
                "intention_at": at if at > -math.inf else None,
                "version": version,
                "idle_s": now - seen,
                **({"category": category} if category is not None else {}),
            }
            for name, window, intention, at, version, seen, category in held
        }
