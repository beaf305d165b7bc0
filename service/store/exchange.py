"""State exchange between replicas: a store's ``export`` and its ``absorb`` of a peer's.

A peer's rows are held to the rules of a put (its schema), join the window
wherever their times fall, and never replace what is held here for the same
time; the newer intention (or its clearing) wins (docs/reliability.md).
"""

from __future__ import annotations

import bisect
import math
import threading
from collections import OrderedDict
from collections.abc import Callable, Iterator
from typing import Any

from tubecast.schemas.errors import Overloaded
from tubecast.schemas.keys import is_obstacle_id
from tubecast.schemas.models import Intention, Observation

from .rows import MIN_SPACING_S, IntentionRow, Row, StoreConfig, Track
from .window import Window, rows_of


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


class StateExchange:
    """``absorb`` and ``export`` of ``ObstacleStore``, over the attributes it declares."""

    config: StoreConfig
    _lock: threading.Lock
    _tracks: OrderedDict[str, Track]
    _clock: Callable[[], float]

    def _track(self, obstacle: str) -> Track:
        raise NotImplementedError

    def _stamp(self, at: float | None) -> float:
        raise NotImplementedError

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
        absorbing it would change nothing, and it is skipped)."""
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

        The newer intention wins, the clearing of one too (its stamp stays behind), so a
        peer that missed an intention put or a clear cannot bring back the older one, nor
        a mutual sync swap two replicas' intentions. Entries without stamps (from older
        versions) are taken when neither side has one.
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
        track.window = Window(merged, maxlen=maxlen)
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
        _, parts = self.export_parts(max(1, len(self._tracks)))
        out: dict[str, Any] = {}
        for part in parts:
            out.update(part)
        return out

    def export_parts(self, size: int) -> tuple[int, Iterator[dict[str, Any]]]:
        """``export`` in parts of ``size`` obstacles: how many parts, and the parts, each
        built as it is taken (a peer syncing gets the first at once, not after the whole
        store has been turned into plain data)."""
        now = self._clock()
        with self._lock:  # a copy of the packed rows only: the plain data is built after it
            # (building it under the lock would stall every write and check of a large store)
            held = [
                (
                    name,
                    t.window.packed(),
                    t.intention,
                    t.intention_at,
                    t.version,
                    t.last_seen,
                    t.category,
                )
                for name, t in self._tracks.items()
            ]
        chunks = [held[i : i + size] for i in range(0, len(held), size)] or [[]]

        def plain(chunk: list[Any]) -> dict[str, Any]:
            return {
                name: {
                    "window": [list(r) for r in rows_of(window)],
                    "intention": intention,
                    "intention_at": at if at > -math.inf else None,
                    "version": version,
                    "idle_s": now - seen,
                    **({"category": category} if category is not None else {}),
                }
                for name, window, intention, at, version, seen, category in chunk
            }

        return len(chunks), (plain(c) for c in chunks)
