"""Put subscribers: observations and intentions written without a reply.

A put has nobody to answer, so what goes wrong with one is counted (in
``Status.counters``) and logged at most every 10 s per kind.
"""

from __future__ import annotations

import logging
import time
from typing import Any

import zenoh
from zenoh import ext as zext

from tubecast.schemas import Intention, Keys, Observation, TubecastError, codec, strict
from tubecast.schemas.limits import MAX_INGEST_ITEMS
from tubecast.schemas.models import ignored_fields

from ..metrics import Metrics, Throttle
from ..predictor import Predictor
from ..shards import OutsideShard
from .config import CLOCK_AHEAD_S

log = logging.getLogger("tubecast.server")


class Puts:
    """Applies the puts of one namespace to a ``Predictor``."""

    def __init__(self, predictor: Predictor, keys: Keys, metrics: Metrics) -> None:
        self.predictor = predictor
        self.keys = keys
        self.metrics = metrics
        self._warned = Throttle(10.0)

    def declare(self, session: zenoh.Session, history: int) -> list[Any]:
        """The advanced subscribers of observations and intentions; they ask the
        publishers' caches for recent samples on start and detect late publishers."""
        return [
            zext.declare_advanced_subscriber(
                session,
                self.keys.all_observations,
                self.on_observation,
                history=zext.HistoryConfig(detect_late_publishers=True, max_samples=history),
                recovery=zext.RecoveryConfig(periodic_queries=None, heartbeat=True),
                subscriber_detection=True,
            ),
            zext.declare_advanced_subscriber(
                session,
                self.keys.all_intentions,
                self.on_intention,
                history=zext.HistoryConfig(detect_late_publishers=True, max_samples=1),
                recovery=zext.RecoveryConfig(periodic_queries=None, heartbeat=True),
                subscriber_detection=True,
            ),
        ]

    def on_observation(self, sample: zenoh.Sample) -> None:
        """One observation or a list of them on an obstacle's key."""
        try:
            obstacle, _ = self.keys.parse_obstacle(str(sample.key_expr))
            data = codec.loads(sample.payload.to_bytes(), codec.media_type(sample.encoding))
        except (TubecastError, ValueError) as e:
            self.metrics.inc("observations.rejected")
            self._dropped("observation", "dropped observation on %s: %s", sample.key_expr, e)
            return
        items = data if isinstance(data, list) else [data]
        if len(items) > MAX_INGEST_ITEMS:
            self.metrics.inc("observations.rejected", len(items))
            self._dropped(
                "observation",
                "dropped %d observations on %s: over the cap",
                len(items),
                sample.key_expr,
            )
            return
        bad, first = 0, ""
        for i, item in enumerate(items):  # a bad item drops itself, not its neighbours
            try:
                obs = strict.validate(Observation, item)
                new = self.predictor.observe(obs, obstacle=obstacle)
                self.metrics.inc("observations.accepted" if new else "observations.duplicate")
                self._ignored("observation", sample, obs)
            except OutsideShard:  # every shard hears every put: another one holds it
                self.metrics.inc("observations.elsewhere")
            except (TubecastError, ValueError) as e:
                bad, first = bad + 1, first or f"{i}: {e}"
        if bad:  # one line per sample, however many of its items were bad
            self.metrics.inc("observations.rejected", bad)
            self._dropped(
                "observation",
                "dropped %d of %d observations on %s (%s)",
                bad,
                len(items),
                sample.key_expr,
                first,
            )

    def on_intention(self, sample: zenoh.Sample) -> None:
        """An intention put, or its delete (the obstacle's intention is cleared)."""
        try:
            obstacle, _ = self.keys.parse_obstacle(str(sample.key_expr))
            # the publisher's own time: a sample replayed from its cache keeps it, so it
            # cannot pass a newer intention this replica synced meanwhile
            ts = sample.timestamp
            at = ts.get_time().timestamp() if ts is not None else None
            lead = 0.0 if at is None else at - time.time()
            if lead > CLOCK_AHEAD_S:
                # dropped, not taken as sent now: its cache's replay to a replica starting
                # later would be "now" there too, and pass what was acknowledged since
                self.metrics.inc("intentions.clock_ahead")
                raise ValueError(
                    f"stamped {lead:.1f} s ahead of this replica's clock (synchronise the "
                    "clocks of writers and replicas)"
                )
            applied = True
            if sample.kind == zenoh.SampleKind.DELETE:
                self.predictor.clear_intention(obstacle, at=at)
            else:
                data = codec.loads(sample.payload.to_bytes(), codec.media_type(sample.encoding))
                intention = strict.validate(Intention, data)
                applied = self.predictor.set_intention(intention, obstacle=obstacle, at=at)
                self._ignored("intention", sample, intention)
            self.metrics.inc("intentions.accepted" if applied else "intentions.superseded")
        except (TubecastError, ValueError) as e:
            self.metrics.inc("intentions.rejected")
            self._dropped("intention", "dropped intention on %s: %s", sample.key_expr, e)

    def _dropped(self, kind: str, message: str, *args: object) -> None:
        """A rejected put, logged at most every 10 s per kind (the counters have every one)."""
        suffix = self._warned(f"dropped {kind}")
        if suffix is not None:
            log.warning(message + "%s", *args, suffix)

    def _ignored(self, kind: str, sample: zenoh.Sample, item: object) -> None:
        """A put's fields no message defines: counted, and logged at most every 10 s (a put
        has no reply to list them in, and a misspelt optional field took its default)."""
        names = ignored_fields(item)
        if names:
            self.metrics.inc(f"{kind}s.ignored_fields")
            suffix = self._warned(f"ignored {kind}")
            if suffix is not None:
                log.warning(
                    "%s on %s: fields %s ignored (no message defines them: a misspelt optional "
                    "field takes its default)%s",
                    kind,
                    sample.key_expr,
                    ", ".join(names),
                    suffix,
                )
