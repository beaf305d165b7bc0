"""The advanced publishers a client writes through, and the budget of their declarations.

Each obstacle's observations and intention go through a zenoh advanced publisher: it
caches recent samples for replicas that join late and lets them detect lost ones. A
client keeps a bounded pool of them, and a zenoh session may declare only so many in
its life, so an obstacle that gets none puts through the session instead.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Any

import zenoh
from zenoh import ext as zext

from tubecast.schemas import TransportError

log = logging.getLogger("tubecast.client")

MAX_PUBLISHERS = 256
"""Obstacle publishers a client keeps (least recently used go): each holds a cache of its
recent samples for late-joining replicas, a liveliness token and a heartbeat."""
PUBLISHER_IDLE_S = 10.0
"""The least recently used publisher gives way to a new obstacle's only once idle this long;
until then that obstacle's samples go through the session, with no publisher. Declaring a
publisher at every put of an agent that streams more obstacles than it keeps costs it and
the service memory and CPU for each, and spends ``MAX_DECLARATIONS``."""
MAX_DECLARATIONS = 30_000
"""Advanced publishers one zenoh session declares, over the clients that share it.
zenoh 1.10 gives each key expression declared on a link a 16-bit id that it keeps until
the link closes (``FaceState.local_mappings``), and once they run out a declaration spins
for ever, holding the client's lock. Past this many, samples of obstacles without a
publisher go through the session."""


class DeclarationBudget:
    """Advanced publishers each zenoh session may still declare (``MAX_DECLARATIONS``),
    counted by session id, so clients sharing a session share its budget."""

    def __init__(self, limit: int = MAX_DECLARATIONS) -> None:
        self.limit = limit
        self._spent: dict[str, int] = {}
        self._lock = threading.Lock()

    def charge(self, zid: str) -> bool:
        """Charge session ``zid`` one declaration; False, and nothing to declare, once it
        has spent ``limit`` (the first time, the log says so)."""
        with self._lock:
            n = self._spent.get(zid, 0)
            self._spent[zid] = min(n + 1, self.limit + 1)  # one past it: said
        if n == self.limit:
            log.warning(
                "zenoh session %s has declared %d publishers, zenoh's limit for a session: "
                "samples of obstacles without one now go through the session (no cache for "
                "late-joining replicas, no recovery of lost samples); a new session declares "
                "again",
                zid,
                self.limit,
            )
        return n < self.limit

    def spent(self, zid: str) -> int:
        """Declarations charged to session ``zid`` (one past ``limit`` once refused)."""
        with self._lock:
            return self._spent.get(zid, 0)


SESSION_BUDGETS = DeclarationBudget()
"""The budget every client charges unless given another: one per process, as sessions are."""


@dataclass
class PublisherLimits:
    """How many publishers a client keeps, when one gives way, and whose budget it spends.
    Read at every put, so a change applies to the next one."""

    most: int = MAX_PUBLISHERS
    idle_s: float = PUBLISHER_IDLE_S
    budget: DeclarationBudget = field(default_factory=lambda: SESSION_BUDGETS)


class SessionPuts:
    """Puts of one key through the session, for an obstacle no publisher may be declared
    for now: delivered alike, but not cached for late joiners nor recovered if lost."""

    __slots__ = ("_encoding", "_key", "_session")

    def __init__(self, session: zenoh.Session, key: str, encoding: str) -> None:
        self._session, self._key, self._encoding = session, key, encoding

    def put(self, data: bytes, **kw: Any) -> None:
        self._session.put(self._key, data, encoding=self._encoding, **kw)

    def delete(self, **kw: Any) -> None:
        self._session.delete(self._key, **kw)


def undeclare_by_dropping(publishers: list[Any]) -> None:
    """Undeclare publishers by dropping the last references to them (the list's).

    Never with ``undeclare()``: in zenoh-python 1.10 it stops an advanced publisher's
    heartbeat task holding the GIL, waiting for a zenoh thread that may itself wait for
    the GIL (the direct callbacks here), so every Python thread stalls for zenoh's 10 s.
    A drop does the same with the GIL released. One that another thread is putting on
    goes when that put ends; one left over goes with the session."""
    publishers.clear()


class PublisherPool:
    """A client's advanced publishers by key, least recently used first."""

    def __init__(
        self,
        session: zenoh.Session,
        encoding: str,
        cache: int,
        closing: threading.Event,
        limits: PublisherLimits,
    ) -> None:
        self._session = session
        self._encoding = encoding
        self._cache = cache
        self._closing = closing
        self.limits = limits
        self._zid = str(session.info.zid())
        """The session's id: what ``limits.budget`` charges."""
        self._lock = threading.Lock()
        self._held: OrderedDict[str, tuple[Any, float]] = OrderedDict()
        """Publishers by key, with when each was last used (monotonic)."""

    def begin_close(self) -> bool:
        """Set ``closing`` under the lock, so no publisher is declared after it; False when
        it was set already (closed, or released at exit)."""
        with self._lock:
            if self._closing.is_set():
                return False
            self._closing.set()
            return True

    def get(self, key: str) -> Any:
        """The advanced publisher of ``key``, or, when none may be declared for it now, a
        ``SessionPuts`` (``PublisherLimits``, ``MAX_DECLARATIONS``)."""
        evicted: list[Any] = []
        now = time.monotonic()
        limits = self.limits
        with self._lock:
            if self._closing.is_set():  # closed by another thread meanwhile
                raise TransportError("client is closed")
            held = self._held.get(key)
            if held is not None:
                self._held[key] = (held[0], now)
                self._held.move_to_end(key)
                return held[0]
            pubs = self._held
            room = len(pubs) < limits.most
            if not room:  # the least recently used gives way only when idle
                room = now - next(iter(pubs.values()))[1] >= limits.idle_s
            if not (room and limits.budget.charge(self._zid)):
                return SessionPuts(self._session, key, self._encoding)
            # least recently used first: each publisher keeps a cache, a token and a
            # heartbeat, so a tracker of ever new ids would grow without bound
            while len(pubs) >= limits.most:
                evicted.append(pubs.popitem(last=False)[1])
            pub = zext.declare_advanced_publisher(
                self._session,
                key,
                encoding=zenoh.Encoding(self._encoding),
                cache=zext.CacheConfig(self._cache),
                sample_miss_detection=zext.MissDetectionConfig(
                    heartbeat=0.5, sporadic_heartbeat=None
                ),
                publisher_detection=True,
            )
            pubs[key] = (pub, now)
        undeclare_by_dropping(evicted)
        return pub

    def keys(self) -> list[str]:
        """The keys publishers are held for, least recently used first."""
        with self._lock:
            return list(self._held)

    def release(self) -> None:
        """Let go of every publisher. They leave the dict under its lock: each drop lets
        other threads run, and one evicting meanwhile would find the dict changing."""
        with self._lock:
            pubs = list(self._held.values())
            self._held.clear()
        undeclare_by_dropping(pubs)
