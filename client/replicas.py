"""The replicas a client knows of (from their liveliness tokens), and which it suspects.

Each replica declares a liveliness token; a client subscribes to them to know which
replicas are alive and to ask each on its own check key. One that stays silent is
suspected for a while: it is asked last, so a hung replica does not cost every other
check a hedge delay.
"""

from __future__ import annotations

import itertools
import math
import threading
import time
from collections.abc import Callable
from typing import Any

import zenoh

from tubecast.schemas import Keys

DISCOVERY_S = 1.0
"""Longest a fresh client waits to see a replica before its first query or put (never more
than its ``timeout``); with none in sight it goes on, and the query fails as it would."""
SETTLE_S = 0.05
"""...and then for more to appear: a mesh's tokens come in one burst, within milliseconds."""
SUSPECT_MIN_S = 2.0
"""How long a replica silent for the first time is asked last; each silence doubles it."""
SUSPECT_MAX_S = 30.0
"""Longest a silent replica is asked last (its liveliness lease usually ends it sooner)."""
_NEVER = (-math.inf, SUSPECT_MIN_S / 2)
"""The suspicion of a replica never silent: over long ago; doubled, the next lasts 2 s."""


class ReplicaSet:
    """Zenoh ids of the replicas alive in ``keys``'s namespace, the order to ask them
    in, and their suspicion. One per client: ``subscribe`` feeds it the tokens.

    ``clock`` (monotonic seconds) dates suspicions and discoveries."""

    def __init__(self, keys: Keys, clock: Callable[[], float] = time.monotonic) -> None:
        self.keys = keys
        self._clock = clock
        self._lock = threading.Lock()
        self._alive: dict[str, float] = {}
        """Replica id → when its token was last seen."""
        self._last_new = math.inf
        """When a replica not seen before appeared."""
        self._suspect: dict[str, tuple[float, float]] = {}
        """Replica id → (asked last until then, that period): silent replicas go last."""
        self._rr = itertools.count()
        self._settled = False

    # --- discovery --------------------------------------------------------------------

    def subscribe(self, session: zenoh.Session) -> zenoh.Subscriber[Any]:
        """Declare the liveliness subscriber that keeps this set up to date (with the
        tokens already declared: ``history``); undeclaring it stops the updates."""
        keys = self.keys

        def on_token(sample: zenoh.Sample) -> None:
            try:
                zid = keys.parse_replica(str(sample.key_expr))
            except ValueError:
                return
            if sample.kind == zenoh.SampleKind.DELETE:
                self.gone(zid)
            else:
                self.seen(zid)

        # direct: an indirect callback runs on a non-daemon thread, which the interpreter
        # waits for at exit, so a process that never closed its client would never end.
        # The callback refers to this set only, not to the client: zenoh holding it does
        # not keep a client that was not closed alive.
        return session.liveliness().declare_subscriber(
            keys.all_replicas, zenoh.handlers.Callback(on_token, indirect=False), history=True
        )

    def seen(self, zid: str) -> None:
        """Replica ``zid``'s token is there: alive, and no longer suspect."""
        with self._lock:
            now = self._clock()
            if zid not in self._alive:
                self._last_new = now
            self._alive[zid] = now
            self._suspect.pop(zid, None)

    def gone(self, zid: str) -> None:
        """Replica ``zid``'s token went: it is gone, suspicion and all."""
        with self._lock:
            self._alive.pop(zid, None)
            self._suspect.pop(zid, None)

    def settle(self, limit_s: float, closing: threading.Event) -> None:
        """Wait, the first time only, until a replica is known and no new one appeared for
        ``SETTLE_S``; at most ``limit_s``, and no longer once ``closing`` is set."""
        if self._settled:
            return
        deadline = time.monotonic() + limit_s
        while time.monotonic() < deadline:
            with self._lock:
                settled = bool(self._alive) and self._clock() - self._last_new >= SETTLE_S
            if settled or closing.wait(0.005):
                break
        self._settled = True

    @property
    def settled(self) -> bool:
        """Whether ``settle`` has waited already."""
        return self._settled

    def alive(self) -> list[str]:
        """Ids of the replicas alive now, sorted."""
        with self._lock:
            return sorted(self._alive)

    # --- order and suspicion --------------------------------------------------------------

    def check_keys(self) -> list[str]:
        """Replica check keys, round-robin, suspects last; the shared key when no replica is
        known (with one, a hedge to the shared key would reach the same replica, and every
        slow check would be computed twice)."""
        with self._lock:
            now = self._clock()
            alive = sorted(self._alive)
            fresh = [z for z in alive if self._suspect.get(z, _NEVER)[0] <= now]
            stale = [z for z in alive if z not in fresh]
        k = next(self._rr)
        if fresh:
            fresh = fresh[k % len(fresh) :] + fresh[: k % len(fresh)]
        if stale:  # rotated too: after a partition heals, no one replica takes every check
            stale = stale[k % len(stale) :] + stale[: k % len(stale)]
        return [self.keys.replica_check(z) for z in fresh + stale] or [self.keys.check]

    def silent(self, key: str) -> None:
        """The replica of query key ``key`` was silent: ask it last for ``SUSPECT_MIN_S``,
        twice as long each time it stays silent (up to ``SUSPECT_MAX_S``), until it answers
        or its token comes back. A key of no one replica (the shared ones) says nothing."""
        try:
            zid = self.keys.parse_replica(key)
        except ValueError:
            return
        with self._lock:
            if zid not in self._alive:  # its token is gone: kept, it would stay for good
                return
            period = min(2 * self._suspect.get(zid, _NEVER)[1], SUSPECT_MAX_S)
            self._suspect[zid] = (self._clock() + period, period)

    def answered(self, key: str) -> None:
        """The replica of query key ``key`` answered: no longer suspect."""
        if not self._suspect:  # the common case: no lock, no parsing
            return
        try:
            zid = self.keys.parse_replica(key)
        except ValueError:
            return
        with self._lock:
            self._suspect.pop(zid, None)

    def suspicion(self, zid: str) -> tuple[float, float] | None:
        """Until when replica ``zid`` is asked last, and for how long it was; None when it is
        not suspect."""
        with self._lock:
            return self._suspect.get(zid)
