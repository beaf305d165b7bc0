"""``ObstacleStore``: thread-safe windows, intentions, versions, a tube cache, bounded size."""

from __future__ import annotations

import logging
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Iterable
from typing import TYPE_CHECKING, Any

import numpy as np

from tubecast.schemas.errors import Overloaded

from ..core.hyper import Hyper
from ..core.tube import PRIOR_MEANS, TubeModel, build_tube
from .exchange import StateExchange
from .rows import (
    FAR_FROM_ORIGIN,
    MIN_SPACING_S,
    IntentionRow,
    Row,
    Snapshot,
    StaleObservation,
    StoreConfig,
    Track,
)
from .window import Window

if TYPE_CHECKING:
    from ..calibration import PoolParams

log = logging.getLogger("tubecast.store")


class ObstacleStore(StateExchange):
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
            track = Track(window=Window(maxlen=self.config.window), version=self._floor)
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
        """When an intention (or its clearing) was sent: ``at``, but never after now, so a
        publisher whose clock runs ahead cannot pin its intention over every newer one,
        every clear and acknowledged writes (stamped now)."""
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
        sweep: a predictor in process has no service's sweeper thread, and without this its
        checks would keep obstacles long dead."""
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

    def newest_positions(self, names: Iterable[str]) -> tuple[list[str], list[tuple[float, float]]]:
        """Those of ``names`` with an observation, and their newest positions (a sharded
        replica's owner test)."""
        held: list[str] = []
        xy: list[tuple[float, float]] = []
        with self._lock:
            for name in names:
                track = self._tracks.get(name)
                if track is not None and track.window:
                    row = track.window[-1]
                    held.append(name)
                    xy.append((row[1], row[2]))
        return held, xy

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
            far = max(abs(a[-1, 1]), abs(a[-1, 2]))  # the newest: every build asks (cheap)
            if far > FAR_FROM_ORIGIN:
                self._warned_far = True  # once: a fleet in world coordinates is all far
                log.warning(
                    "obstacle %r is observed %.3g m from the origin: under the zero prior "
                    "mean (docs/model.md) its tube is pulled towards the origin, by about 1e-6 of "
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
