"""Knobs and constants of the zenoh server (docs/configuration.md)."""

from __future__ import annotations

from dataclasses import dataclass
from importlib.metadata import PackageNotFoundError, version

from tubecast.schemas import errors as codes

from ..settings import default

try:
    VERSION = version("tubecast")
except PackageNotFoundError:  # pragma: no cover - running from a source tree
    VERSION = "0+unknown"


@dataclass
class ServerConfig:
    """Knobs of the network layer (docs/configuration.md)."""

    namespace: str = default("namespace")
    workers: int = default("workers")
    """Threads answering checks (one more answers the other queries)."""
    queue_size: int = 256
    """Queries waiting in a lane before new ones get ``overloaded``."""
    history: int = 10
    """Samples per observation key asked from advanced publishers' caches on start."""
    evict_every: float = 5.0
    """Seconds between TTL sweeps of the store."""
    sync_timeout: float = default("sync_timeout")
    """How long a sync round waits for the next part of the peers' ``state``, s."""
    sync_wait: float = default("sync_wait")
    """How long a starting replica retries a sync that no live peer completed before it
    serves anyway, refusing every check until a later sync succeeds (its data may lack
    what the peers hold, for any obstacle), s. A stopped peer's token goes with its lease (10 s);
    one whose process runs but cannot answer keeps it, so syncs go on while unsynced."""
    catch_up: tuple[float, ...] = (2.0, 6.0)
    """Seconds after start of extra syncs: writes the peers acknowledged while this
    replica's writers were still relinking to it reach it only through them."""
    publish_checks: float = default("publish_checks")
    """Checks a second published on ``ns/@v1/checks`` with their results (0: none)."""
    max_wait: float | None = default("max_wait")
    """A query that waited longer than this in its lane is answered ``overloaded`` without
    being computed (its caller, at the client's default timeout of 5 s, is gone), s; None:
    every query is answered however long it waited."""


COUNTERS = (
    "checks",
    "checks.pairs",
    "tubes",
    "observations.accepted",
    "observations.duplicate",
    "observations.rejected",
    "observations.elsewhere",
    "intentions.accepted",
    "intentions.superseded",
    "intentions.rejected",
    "intentions.clock_ahead",
    "observations.ignored_fields",
    "intentions.ignored_fields",
    "evictions.ttl",
    "fits",
    "replies.failed",
    "queries.wildcard_ignored",
    "sync.rounds",
    *(f"errors.{code}" for code in codes.ERROR_CODES),
)
"""The counters of ``Status``, reported from the start (0 until they happen)."""

RETRY_S = (2.0, 30.0)
"""First and longest pause between the syncs of a replica serving unsynced (doubling)."""
CLOCK_AHEAD_S = 1.0
"""An intention put stamped further than this ahead of the replica's clock is dropped
(counted and logged); a smaller lead counts as now."""
SYNC_CAP_S = 120.0
"""Longest one sync round waits for its peers' states, however steadily the parts come."""
STATE_ROWS = 4000
"""Window rows per ``state`` reply (about 350 kB in msgpack)."""
