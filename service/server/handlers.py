"""The query handlers: each turns one query into its replies (docs/protocol.md#keys).

A handler gets the query and the reply encoding and returns its main reply
and any further ones; raising a ``TubecastError`` answers that coded error.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from typing import Any

import zenoh

from tubecast.schemas import (
    CheckRequest,
    IngestRequest,
    InsufficientData,
    InvalidRequest,
    Keys,
    PoolStatus,
    Status,
    TubecastError,
    UnknownObstacle,
    UnsupportedVersion,
    codec,
    strict,
)
from tubecast.schemas.strict import AnyCheckRequest

from ..checks import check_width
from ..confidence import axis_kappa
from ..metrics import CHECK_STAGES, Metrics
from ..predictor import Predictor
from ..shards import ShardRegion, check_shard, unowned
from .config import STATE_ROWS, VERSION
from .itemwise import ingest_itemwise
from .routes import Extra
from .selectors import float_param, payload, request_encoding
from .sync import StateSync


class Handlers:
    """The handlers of one replica, over its predictor and its sync state."""

    def __init__(self, predictor: Predictor, keys: Keys, metrics: Metrics, sync: StateSync) -> None:
        self.predictor = predictor
        self.keys = keys
        self.metrics = metrics
        self.sync = sync
        self.replica = sync.replica
        self.started = time.monotonic()
        self.tap: Callable[[bytes, str, bytes, str], None] | None = None
        """Told each answered check (request and result bytes, with their encodings)."""

    def ingest(self, query: zenoh.Query, enc: str) -> tuple[bytes, Extra]:
        if str(query.key_expr) == self.keys.ingest:
            self._partial("send acknowledged writes to")
        data, penc = payload(query), request_encoding(query)
        counts: dict[str, int] = {}
        try:
            reply = self.predictor.ingest(strict.decode(IngestRequest, data, penc), counts=counts)
        except InvalidRequest as whole:  # some items are bad: store the others
            reply = ingest_itemwise(self.predictor, codec.loads(data, penc), whole, counts)
        for r in reply.rejected:
            key = f"{r.item}.rejected"
            counts[key] = counts.get(key, 0) + 1
        for key, n in counts.items():
            self.metrics.inc(key, n)
        return codec.encode(reply, enc), []

    def tube(self, query: zenoh.Query, enc: str) -> tuple[bytes | None, Extra]:
        params = query.parameters
        until = float_param(params, "until")
        kappa = float_param(params, "kappa")
        confidence = float_param(params, "confidence")
        if confidence is not None:
            if kappa is not None:
                raise InvalidRequest("kappa: give kappa or confidence, not both")
            if not 0.0 < confidence < 1.0:
                raise InvalidRequest(f"confidence: expected 0 < p < 1, got {confidence!r}")
            kappa = axis_kappa(confidence)
        kappa = 2.0 if kappa is None else kappa
        key = str(query.key_expr)
        if "*" in key:
            return None, self._tubes(key, until, kappa, enc)
        try:
            obstacle, _ = self.keys.parse_obstacle(key)
        except ValueError as e:
            raise InvalidRequest(f"key: {e}") from None
        self._owner(obstacle)
        self.metrics.inc("tubes")
        return codec.encode(self.predictor.tube(obstacle, until, kappa), enc), []

    def _owner(self, obstacle: str) -> None:
        """On a sharded replica, ``UnknownObstacle`` for an obstacle it holds but does not
        own: its owner answers (a halo's copy may hold a shorter window)."""
        region = self.predictor.region
        if region is not None and unowned(region, self.predictor.store, [obstacle]):
            raise UnknownObstacle(
                f"obstacle {obstacle!r} is not in this replica's shards: its owner answers",
                details={"obstacles": [obstacle], "retry_elsewhere": True},
            )

    def _tubes(self, key: str, until: float | None, kappa: float, enc: str) -> Extra:
        """A wildcard tube query: one reply per tracked obstacle it matches."""
        kx = zenoh.KeyExpr(key)
        # every tracked one: an intention alone is told it has no tube yet
        matched = [n for n in self.predictor.tracked if kx.intersects(self.keys.tube(n))]
        region = self.predictor.region
        if region is not None:  # the owners answer for the others
            others = unowned(region, self.predictor.store, matched)
            matched = [n for n in matched if n not in others]
        # bounded: each tube costs the ingest lane time and memory
        check_width(len(matched), key, "narrow it, e.g. to obstacles/car-$*/tube")
        if not matched:
            raise UnknownObstacle(f"{key}: no tracked obstacle matches")
        out: Extra = []
        for name in matched:
            try:
                tube = self.predictor.tube(name, until, kappa)
            except TubecastError as e:  # said, not skipped: "no such obstacle" is not
                # "until too early" (an error reply carries no key: it names the obstacle)
                details = {**(e.details or {}), "obstacle": name}
                out.append(("", type(e)(f"{name}: {e.message}", details=details)))
                continue
            out.append((self.keys.tube(name), codec.encode(tube, enc)))
        self.metrics.inc("tubes", sum(not isinstance(d, TubecastError) for _, d in out))
        return out

    def _partial(self, what: str) -> None:
        """A sharded replica holds part of the obstacles: on a key meant for one holding
        them all, its answer would pass for the whole service's."""
        region = self.predictor.region
        if region is not None and not region.everything:
            raise InvalidRequest(
                f"replica {self.replica} holds shards {', '.join(map(repr, region.prefixes))} "
                f"of a sharded service only: {what} each shard on "
                f"{self.keys.root}/shards/q<prefix>/... (the Python client does)",
                details={"sharded": True, "shards": list(region.prefixes)},
            )

    def _unsynced(self) -> None:
        if not self.sync.synced:
            # named obstacles too: what a peer acknowledged (an intention, later rows) may
            # be missing here while an older copy is held, and that check would say "safe"
            raise InsufficientData(
                f"replica {self.replica} has not synced the state of its peers: its data may "
                "lack what they hold, for any obstacle, and that is never 'safe'; ask "
                "another replica",
                details={"synced": False, "retry_elsewhere": True},
            )

    def shard_check(self, prefix: str) -> Callable[[zenoh.Query, str], tuple[bytes, Extra]]:
        """The handler of shard ``prefix``'s check key (``shards.check_shard``)."""

        def solve(req: AnyCheckRequest, enc: str) -> tuple[bytes, float, int]:
            result = check_shard(self.predictor, prefix, req)
            checked = time.perf_counter()
            pairs = sum(len(r["obstacles"]) for r in result["results"])
            return codec.dumps(result, enc), checked, pairs

        def answer(query: zenoh.Query, enc: str) -> tuple[bytes, Extra]:
            return self._check(query, enc, solve, shared=False)

        return answer

    def check(self, query: zenoh.Query, enc: str) -> tuple[bytes, Extra]:
        return self._check(query, enc, self._solve, shared=True)

    def _solve(self, req: AnyCheckRequest, enc: str) -> tuple[bytes, float, int]:
        """A check of the whole store's obstacles (``check``'s ``solve``)."""
        # the store's size stands in for the default list (O(1); it counts unobserved ones too)
        width = len(self.predictor.store if req.obstacles is None else set(req.obstacles))
        pairs = len(req.trajectories) * width
        if enc == codec.MSGPACK:  # the check writes the reply's bytes itself
            data = self.predictor.check_bytes(req)
            return data, time.perf_counter(), pairs
        result = self.predictor.check_wire(req)
        checked = time.perf_counter()
        return codec.dumps(result, enc), checked, pairs

    def _check(
        self,
        query: zenoh.Query,
        enc: str,
        solve: Callable[[AnyCheckRequest, str], tuple[bytes, float, int]],
        *,
        shared: bool,
    ) -> tuple[bytes, Extra]:
        """A check query: decoded, refused where this replica may not answer it, solved by
        ``solve`` (the reply's bytes, when the check was done, the pairs checked), timed
        by stage and told to the tap. ``shared``: on a key meant for the whole service."""
        start = time.perf_counter()
        raw, penc = payload(query), request_encoding(query)
        req = strict.decode(CheckRequest, raw, penc)
        decoded = time.perf_counter()
        if shared:
            self._partial("ask")
        self._unsynced()
        data, checked, pairs = solve(req, enc)
        end = time.perf_counter()
        self.metrics.observe(
            service=end - start, decode=decoded - start, check=checked - decoded,
            encode=end - checked,
        )  # fmt: skip
        self.metrics.inc("checks")
        self.metrics.inc("checks.pairs", pairs)
        if self.tap is not None:
            self.tap(raw, penc, data, enc)
        return data, []

    def unsupported(self, query: zenoh.Query, enc: str) -> tuple[bytes, Extra]:
        raise UnsupportedVersion(
            f"{query.key_expr}: this service speaks protocol @v1 only",
            details={"supported": ["@v1"]},
        )

    def status(self) -> Status:
        """This replica's ``Status``."""
        counters = self.metrics.counters()
        # the store counts the TTL's evictions and the writes of new obstacles its cap refused
        store = self.predictor.store
        counters["evictions"] = counters["evictions.ttl"] = store.evictions
        counters["obstacles.refused"] = store.refusals
        # a copy made under the GIL: the first sync adds its keys while status is answered
        for key, value in list(self.sync.report.items()):
            counters[f"sync.{key}"] = value
        # the whole process's CPU: a load test's CPU per check, for a replica anywhere
        counters["process.cpu_ms"] = round(time.process_time() * 1e3)
        return Status(
            version=VERSION,
            replica=self.replica,
            obstacles=len(self.predictor.obstacles),
            uptime_s=time.monotonic() - self.started,
            synced=self.sync.synced,
            prior_mean=store.config.prior_mean,
            calibration=self.predictor.config.calibration,
            pools=[PoolStatus.model_validate(p) for p in self.predictor.pools()],
            counters=counters,
            latency_ms=self.metrics.summary_ms("service"),
            stages_ms={n: s for n in CHECK_STAGES if (s := self.metrics.summary_ms(n))},
        )

    def status_reply(self, query: zenoh.Query, enc: str) -> tuple[bytes, Extra]:
        return codec.encode(self.status(), enc), []

    def state(
        self, query: zenoh.Query, enc: str
    ) -> tuple[bytes, Iterator[tuple[str, bytes | TubecastError]]]:
        """The store's windows and intentions, in parts of about ``STATE_ROWS`` rows (one
        reply of a large store would pass every payload cap)."""
        size = max(1, STATE_ROWS // max(1, self.predictor.store.config.window))
        count, chunks = self.predictor.store.export_parts(size)
        asking = ShardRegion.from_parameters(query.parameters)
        calibrator = self.predictor.calibrator
        pools = calibrator.export() if calibrator is not None else []
        key, synced = str(query.key_expr), self.sync.synced

        def part(i: int, obstacles: dict[str, Any]) -> bytes:
            if asking is not None:  # a peer of a shard: what its tiles and halo hold
                obstacles = {k: v for k, v in obstacles.items() if asking.keeps(v)}
            body = {
                "replica": self.replica, "synced": synced, "part": i, "parts": count,
                "obstacles": obstacles, **({"pools": pools} if i == 0 and pools else {}),
            }  # fmt: skip
            return codec.dumps(body, enc)

        # each part made as it goes out: a peer syncing hears from this one at once, and
        # waits on each part for the silence it allows, not for the whole state at once
        parts = enumerate(chunks)
        return part(*next(parts)), ((key, part(i, c)) for i, c in parts)
