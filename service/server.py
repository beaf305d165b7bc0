"""The zenoh server: a thin layer over ``Predictor`` (SPEC §4).

Queries arrive through callbacks that only enqueue them, into one of two
bounded lanes: checks, and everything else (ingest, tubes, status, state),
so a burst of checks never starves writes or health probes. Worker threads
answer each lane; a full lane is answered at once with ``overloaded``
instead of letting callers wait out their timeouts.

One check worker is the default, and on a small machine it is the fastest:
the check kernel releases the GIL, but the Python around it does not, and
with four workers their contention for the GIL cost 0.15–0.2 ms of CPU per
check (1,400 vs 1,900 checks/s for 16 agents on 2 cores).
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from importlib.metadata import PackageNotFoundError, version
from typing import Any, Literal

import zenoh
from pydantic import ValidationError
from zenoh import ext as zext

from tubecast.schemas import (
    CheckRequest,
    Error,
    IngestReply,
    IngestRequest,
    Intention,
    InvalidRequest,
    Keys,
    Observation,
    Rejection,
    Status,
    TubecastError,
    UnknownObstacle,
    UnsupportedVersion,
    WireModel,
    codec,
)
from tubecast.schemas import errors as codes
from tubecast.schemas.models import MAX_INGEST_ITEMS

from .metrics import CHECK_STAGES, Metrics
from .predictor import Predictor, axis_kappa

log = logging.getLogger("tubecast.server")

try:
    VERSION = version("tubecast")
except PackageNotFoundError:  # pragma: no cover - running from a source tree
    VERSION = "0+unknown"


COUNTERS = (
    "checks",
    "checks.pairs",
    "tubes",
    "observations.accepted",
    "observations.duplicate",
    "observations.rejected",
    "intentions.accepted",
    "intentions.rejected",
    "evictions.ttl",
    "fits",
    "replies.failed",
    "queries.wildcard_ignored",
    "sync.rounds",
    *(f"errors.{code}" for code in codes.ERROR_CODES),
)
"""The counters of ``Status``, reported from the start (0 until they happen)."""


@dataclass
class ServerConfig:
    """Knobs of the network layer (documented in the README)."""

    namespace: str = "tubecast"
    workers: int = 1
    """Threads answering checks (one more answers the other queries)."""
    queue_size: int = 256
    """Queries waiting in a lane before new ones get ``overloaded``."""
    history: int = 10
    """Samples per observation key asked from advanced publishers' caches on start."""
    evict_every: float = 5.0
    """Seconds between TTL sweeps of the store."""
    sync_timeout: float = 2.0
    """How long a starting replica waits for peers' ``state`` before serving checks, s."""


Handler = Callable[[zenoh.Query, str], tuple[bytes | None, list[tuple[str, bytes]]]]
Lane = queue.Queue[tuple[zenoh.Query, Handler, float] | None]


class Server:
    """Serves one ``Predictor`` on one zenoh session; ``start()``/``stop()`` or ``with``."""

    def __init__(
        self, predictor: Predictor, session: zenoh.Session, config: ServerConfig | None = None
    ) -> None:
        self.predictor = predictor
        self.session = session
        self.config = config or ServerConfig()
        self.keys = Keys(self.config.namespace)
        self.zid = str(session.info.zid())
        self.metrics = Metrics()
        for name in COUNTERS:  # every key from the start: a dashboard sees 0, not a gap
            self.metrics.inc(name, 0)
        self._lanes: dict[str, Lane] = {
            name: queue.Queue(self.config.queue_size) for name in ("check", "control")
        }
        self._workers: list[tuple[threading.Thread, Lane]] = []
        self._declared: list[Any] = []
        self._subscribers: list[Any] = []
        self._token: Any = None
        self._stop = threading.Event()
        self._peer_appeared = threading.Event()
        self._started = time.monotonic()
        self.synced = False
        self.sync_report: dict[str, int] = {}

    # --- lifecycle --------------------------------------------------------------

    def __enter__(self) -> Server:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def start(self) -> None:
        k = self.keys
        history = zext.HistoryConfig(detect_late_publishers=True, max_samples=self.config.history)
        self._subscribers = [
            zext.declare_advanced_subscriber(
                self.session,
                k.all_observations,
                self._on_observation,
                history=history,
                recovery=zext.RecoveryConfig(periodic_queries=None, heartbeat=True),
                subscriber_detection=True,
            ),
            zext.declare_advanced_subscriber(
                self.session,
                k.all_intentions,
                self._on_intention,
                history=zext.HistoryConfig(detect_late_publishers=True, max_samples=1),
                recovery=zext.RecoveryConfig(periodic_queries=None, heartbeat=True),
                subscriber_detection=True,
            ),
        ]
        lanes = [self._lanes["check"]] * max(1, self.config.workers) + [self._lanes["control"]]
        for lane in lanes:
            t = threading.Thread(
                target=self._work, args=(lane,), name="tubecast-worker", daemon=True
            )
            t.start()
            self._workers.append((t, lane))
        # acknowledged writes are taken while syncing: one that came in between the peers'
        # snapshots and this queryable would reach every replica but this one
        self._declare(k.ingest, self._ingest)
        self.sync_report = self._sync()
        self.synced = not self.sync_report["failed"]
        routes: list[tuple[str, Handler, bool]] = [
            (k.all_tubes, self._tube, False),
            (k.check, self._check, True),
            (k.replica_check(self.zid), self._check, False),
            (k.status, self._status, False),
            (k.state, self._state, False),
        ]
        # Verbatim chunks match only themselves, so neighbouring versions get their own
        # queryables: an outdated or newer client learns why nobody speaks its version.
        for other in ("@v0", "@v2", "@v3"):
            routes.append((f"{self.config.namespace}/{other}/**", self._unsupported, False))
        for key, handler, complete in routes:
            self._declare(key, handler, complete)
        self._token = self.session.liveliness().declare_token(k.replica(self.zid))
        # a peer that appears later (this replica restarted with nobody reachable to sync
        # from, or a partition healed) is synced from then: else checks here miss its data
        self._subscribers.append(
            self.session.liveliness().declare_subscriber(k.all_replicas, self._on_peer)
        )
        threading.Thread(target=self._resync_loop, name="tubecast-resync", daemon=True).start()
        threading.Thread(target=self._evict_loop, name="tubecast-evict", daemon=True).start()
        # cheap when nothing is in fitted mode (see Predictor.refit)
        threading.Thread(target=self._fit_loop, name="tubecast-fit", daemon=True).start()
        log.info("serving namespace %r as replica %s", self.config.namespace, self.zid)

    def stop(self, timeout: float = 5.0) -> None:
        """Stop taking queries, answer those already queued, then release zenoh entities."""
        if self._stop.is_set():
            return
        self._stop.set()
        self._peer_appeared.set()  # the resync thread ends
        if self._token is not None:
            self._token.undeclare()
        for q in self._declared:
            q.undeclare()
        deadline = time.monotonic() + timeout
        for _, lane in self._workers:
            try:  # a full lane: its workers are daemons, the deadline still holds
                lane.put(None, timeout=max(0.0, deadline - time.monotonic()))
            except queue.Full:
                pass
        for t, _ in self._workers:
            t.join(max(0.0, deadline - time.monotonic()))
        for s in self._subscribers:
            s.undeclare()
        log.info("stopped replica %s", self.zid)

    def _declare(self, key: str, handler: Handler, complete: bool = False) -> None:
        """A queryable on ``key`` whose queries ``handler`` answers from its lane."""
        lane = self._lanes["check" if handler == self._check else "control"]
        self._declared.append(
            self.session.declare_queryable(
                key, self._enqueue(handler, lane, key), complete=complete
            )
        )

    def _on_peer(self, sample: zenoh.Sample) -> None:
        if sample.kind != zenoh.SampleKind.PUT:
            return
        try:
            zid = self.keys.parse_replica(str(sample.key_expr))
        except ValueError:
            return
        if zid != self.zid:
            self._peer_appeared.set()

    def _resync_loop(self) -> None:
        """Sync again each time peers appear (several at once: one sync)."""
        while True:
            self._peer_appeared.wait()  # stop() sets it too
            self._stop.wait(0.2)  # the peer's queryables come with its token
            self._peer_appeared.clear()
            if self._stop.is_set():
                return
            report = self._sync()
            self.metrics.inc("sync.rounds")
            for key, value in report.items():
                self.sync_report[key] = self.sync_report.get(key, 0) + value
            if report["peers"] and not report["failed"]:
                self.synced = True
            elif report["failed"]:
                self.synced = False

    def _sync(self) -> dict[str, int]:
        """Recover windows and intentions before answering checks.

        Advanced subscribers already asked the publishers' caches for history
        (what ``Client.observe`` published); this asks live peer replicas for
        their ``state``, which also covers what plain puts delivered to them.
        """
        report = {"peers": 0, "observations": 0, "intentions": 0, "failed": 0}
        try:
            replies = list(
                self.session.get(
                    self.keys.state,
                    timeout=self.config.sync_timeout,
                    consolidation=zenoh.ConsolidationMode.NONE,
                )
            )
        except Exception as e:  # sync is best effort; serving without it is still correct
            log.warning("state sync failed: %s", e)
            report["failed"] += 1
            return report
        for reply in replies:
            if reply.ok is None:  # a peer that could not answer (overloaded, say): not synced
                report["failed"] += 1
                continue
            try:
                data = codec.loads(reply.ok.payload.to_bytes(), codec.media_type(reply.ok.encoding))
                if data.get("replica") == self.zid:
                    continue
                got = self.predictor.store.absorb(data.get("obstacles", {}))
            except Exception as e:
                log.warning("ignored a malformed state reply: %s", e)
                report["failed"] += 1
                continue
            report["peers"] += 1
            report["observations"] += got[0]
            report["intentions"] += got[1]
        if report["peers"]:
            log.info(
                "synced from %(peers)d peer(s): %(observations)d observations, "
                "%(intentions)d intentions",
                report,
            )
        return report

    # --- plumbing -----------------------------------------------------------------

    def _enqueue(self, handler: Handler, lane: Lane, key: str) -> Callable[[zenoh.Query], None]:
        declared = zenoh.KeyExpr(key)

        def on_query(query: zenoh.Query) -> None:
            if "*" in str(query.key_expr) and not declared.includes(query.key_expr):
                # a wildcard query is answered only by a queryable whose key includes it
                # (obstacles/*/tube, SPEC §4): tubecast/@v1/** must not reach check, ingest,
                # state or the tubes past an ACL written for their key expressions
                self.metrics.inc("queries.wildcard_ignored")
                with query:
                    if "*" in key:  # the tube queryable says why; the others stay silent
                        enc = codec.media_type(query.encoding)
                        message = f"a wildcard query must be within {key}, got {query.key_expr}"
                        query.reply_err(
                            codec.encode(Error(code=codes.INVALID_REQUEST, message=message), enc),
                            encoding=enc,
                        )
                    return
            try:
                lane.put_nowait((query, handler, time.perf_counter()))
            except queue.Full:
                self.metrics.inc("errors.overloaded")
                enc = codec.media_type(query.encoding)
                with query:
                    query.reply_err(
                        codec.encode(
                            Error(
                                code=codes.OVERLOADED,
                                message=f"replica {self.zid} has a full queue",
                            ),
                            enc,
                        ),
                        encoding=enc,
                    )

        return on_query

    def _work(self, lane: Lane) -> None:
        while True:
            item = lane.get()
            if item is None:
                return
            query, handler, enqueued = item
            key = "?"
            try:
                key = str(query.key_expr)
                with query:
                    self._answer(query, handler, enqueued)
            except Exception:  # e.g. replying to a query whose caller is gone: keep the worker
                self.metrics.inc("replies.failed")
                log.warning("could not answer %s", key, exc_info=True)

    def _answer(self, query: zenoh.Query, handler: Handler, enqueued: float) -> None:
        started = time.perf_counter()
        if handler == self._check:
            self.metrics.observe(wait=started - enqueued)
        enc = _reply_encoding(query)
        try:
            payload, extra = handler(query, enc)
        except TubecastError as e:
            self.metrics.inc(f"errors.{e.code}")
            query.reply_err(
                codec.encode(Error(code=e.code, message=e.message, details=e.details), enc),
                encoding=enc,
            )
            return
        except Exception as e:  # a bug: answer it, log it, keep serving
            log.exception("internal error on %s", query.key_expr)
            self.metrics.inc(f"errors.{codes.INTERNAL}")
            query.reply_err(
                codec.encode(Error(code=codes.INTERNAL, message=f"{type(e).__name__}: {e}"), enc),
                encoding=enc,
            )
            return
        handled = time.perf_counter()
        if payload is not None:
            query.reply(str(query.key_expr), payload, encoding=enc)
        for key, data in extra:
            query.reply(key, data, encoding=enc)
        if handler == self._check:
            self.metrics.observe(reply=time.perf_counter() - handled)

    def _evict_loop(self) -> None:
        while not self._stop.wait(self.config.evict_every):
            gone = self.predictor.store.evict_expired()
            if gone:
                self.metrics.inc("evictions.ttl", gone)

    def _fit_loop(self) -> None:
        """``fitted`` mode: refit obstacles with new data, off the query path."""
        while not self._stop.is_set():
            try:
                done = self.predictor.refit(limit=32)
            except Exception:  # a fit failing must not stop the others
                log.exception("refit failed")
                done = 0
            if done:
                self.metrics.inc("fits", done)
            else:
                self._stop.wait(0.2)

    # --- subscriptions --------------------------------------------------------------

    def _on_observation(self, sample: zenoh.Sample) -> None:
        try:
            obstacle, _ = self.keys.parse_obstacle(str(sample.key_expr))
            data = codec.loads(sample.payload.to_bytes(), codec.media_type(sample.encoding))
        except (TubecastError, ValueError) as e:
            self.metrics.inc("observations.rejected")
            log.warning("dropped observation on %s: %s", sample.key_expr, e)
            return
        items = data if isinstance(data, list) else [data]
        if len(items) > MAX_INGEST_ITEMS:
            self.metrics.inc("observations.rejected", len(items))
            log.warning("dropped %d observations on %s: over the cap", len(items), sample.key_expr)
            return
        bad, first = 0, ""
        for i, item in enumerate(items):  # a bad item drops itself, not its neighbours
            try:
                obs = codec.validate(Observation, item)
                new = self.predictor.observe(obs, obstacle=obstacle)
                self.metrics.inc("observations.accepted" if new else "observations.duplicate")
            except (TubecastError, ValueError) as e:
                bad, first = bad + 1, first or f"{i}: {e}"
        if bad:  # one line per sample, however many of its items were bad
            self.metrics.inc("observations.rejected", bad)
            log.warning(
                "dropped %d of %d observations on %s (%s)", bad, len(items), sample.key_expr, first
            )

    def _on_intention(self, sample: zenoh.Sample) -> None:
        try:
            obstacle, _ = self.keys.parse_obstacle(str(sample.key_expr))
            if sample.kind == zenoh.SampleKind.DELETE:
                self.predictor.clear_intention(obstacle)
            else:
                data = codec.loads(sample.payload.to_bytes(), codec.media_type(sample.encoding))
                self.predictor.set_intention(codec.validate(Intention, data), obstacle=obstacle)
            self.metrics.inc("intentions.accepted")
        except (TubecastError, ValueError) as e:
            self.metrics.inc("intentions.rejected")
            log.warning("dropped intention on %s: %s", sample.key_expr, e)

    # --- queryables -----------------------------------------------------------------

    def _ingest(self, query: zenoh.Query, enc: str) -> tuple[bytes, list[tuple[str, bytes]]]:
        payload, penc = _payload(query), _request_encoding(query)
        counts: dict[str, int] = {}
        try:
            reply = self.predictor.ingest(codec.decode(IngestRequest, payload, penc), counts=counts)
        except InvalidRequest as whole:  # some items are bad: store the others
            reply = _itemwise(self.predictor, codec.loads(payload, penc), whole, counts)
        for r in reply.rejected:
            key = f"{r.item}.rejected"
            counts[key] = counts.get(key, 0) + 1
        for key, n in counts.items():
            self.metrics.inc(key, n)
        return codec.encode(reply, enc), []

    def _tube(self, query: zenoh.Query, enc: str) -> tuple[bytes | None, list[tuple[str, bytes]]]:
        params = query.parameters
        # a misspelt one (`kapa=3`) was ignored, and the tube came back at the default κ;
        # names starting with "_" are zenoh's own (`_time`, `_anyke`)
        names = [kv.split("=", 1)[0] for kv in str(params).split(";") if kv]  # typed, unlike iter
        unknown = [k for k in names if k not in TUBE_PARAMETERS and not k.startswith("_")]
        if unknown:
            raise InvalidRequest(
                f"tube parameters {', '.join(map(repr, unknown))} unknown: expected "
                + ", ".join(TUBE_PARAMETERS)
            )
        until = _float_param(params, "until")
        kappa = _float_param(params, "kappa")
        confidence = _float_param(params, "confidence")
        if confidence is not None:
            if kappa is not None:
                raise InvalidRequest("kappa: give kappa or confidence, not both")
            if not 0.0 < confidence < 1.0:
                raise InvalidRequest(f"confidence: expected 0 < p < 1, got {confidence!r}")
            kappa = axis_kappa(confidence)
        kappa = 2.0 if kappa is None else kappa
        key = str(query.key_expr)
        if "*" not in key:
            try:
                obstacle, _ = self.keys.parse_obstacle(key)
            except ValueError as e:
                raise InvalidRequest(f"key: {e}") from None
        else:  # a wildcard query: one reply per tracked obstacle it matches
            kx = zenoh.KeyExpr(key)
            out = []
            for name in self.predictor.obstacles:
                tkey = self.keys.tube(name)
                if kx.intersects(tkey):
                    try:
                        out.append(
                            (tkey, codec.encode(self.predictor.tube(name, until, kappa), enc))
                        )
                    except TubecastError:
                        continue
            if not out:
                raise UnknownObstacle(f"{key}: no tracked obstacle with a tube matches")
            return None, out
        self.metrics.inc("tubes")
        return codec.encode(self.predictor.tube(obstacle, until, kappa), enc), []

    def _check(self, query: zenoh.Query, enc: str) -> tuple[bytes, list[tuple[str, bytes]]]:
        start = time.perf_counter()
        req = codec.decode(CheckRequest, _payload(query), _request_encoding(query))
        decoded = time.perf_counter()
        if enc == codec.MSGPACK:  # the check writes the reply's bytes itself
            data = self.predictor.check_bytes(req)
            checked = end = time.perf_counter()
        else:
            result = self.predictor.check_wire(req)
            checked = time.perf_counter()
            data = codec.dumps(result, enc)
            end = time.perf_counter()
        self.metrics.observe(
            service=end - start,
            decode=decoded - start,
            check=checked - decoded,
            encode=end - checked,
        )
        self.metrics.inc("checks")
        # the store's size stands in for the default list (O(1); it counts unobserved ones too)
        width = len(self.predictor.store if req.obstacles is None else set(req.obstacles))
        self.metrics.inc("checks.pairs", len(req.trajectories) * width)
        return data, []

    def _unsupported(self, query: zenoh.Query, enc: str) -> tuple[bytes, list[tuple[str, bytes]]]:
        raise UnsupportedVersion(
            f"{query.key_expr}: this service speaks protocol @v1 only",
            details={"supported": ["@v1"]},
        )

    def status(self) -> Status:
        counters = self.metrics.counters()
        # the store counts every eviction (TTL and cap); "evictions.ttl" is the TTL share
        counters["evictions"] = self.predictor.store.evictions
        for key, value in self.sync_report.items():
            counters[f"sync.{key}"] = value
        return Status(
            version=VERSION,
            replica=self.zid,
            obstacles=len(self.predictor.obstacles),
            uptime_s=time.monotonic() - self._started,
            synced=self.synced,
            counters=counters,
            latency_ms=self.metrics.summary_ms("service"),
            stages_ms={n: s for n in CHECK_STAGES if (s := self.metrics.summary_ms(n))},
        )

    def _status(self, query: zenoh.Query, enc: str) -> tuple[bytes, list[tuple[str, bytes]]]:
        return codec.encode(self.status(), enc), []

    def _state(self, query: zenoh.Query, enc: str) -> tuple[bytes, list[tuple[str, bytes]]]:
        return codec.dumps(
            {"replica": self.zid, "obstacles": self.predictor.store.export()}, enc
        ), []


def _itemwise(
    predictor: Predictor, data: Any, whole: InvalidRequest, counts: dict[str, int]
) -> IngestReply:
    """Ingest the items of a request that failed as a whole, each validated on its own.

    Items that fail are rejected with their index, as items the store refuses
    are. A request whose envelope is wrong (not an object, a list that is not
    one, too many items) raises ``whole``: no item of it is stored.
    """
    if not isinstance(data, dict):
        raise whole
    kinds: tuple[tuple[Literal["observations", "intentions"], type[WireModel]], ...] = (
        ("observations", Observation),
        ("intentions", Intention),
    )
    good: dict[str, list[Any]] = {"observations": [], "intentions": []}
    where: dict[str, list[int]] = {"observations": [], "intentions": []}
    rejected: list[Rejection] = []
    lists = [(item, model, data.get(item, [])) for item, model in kinds]
    if any(not isinstance(items, list) or len(items) > MAX_INGEST_ITEMS for _, _, items in lists):
        raise whole  # before any item is looked at: an oversized list costs nothing more
    for item, model, items in lists:
        for i, entry in enumerate(items):
            try:
                good[item].append(codec.validate(model, entry))
                where[item].append(i)
            except InvalidRequest as e:
                rejected.append(Rejection(index=i, item=item, code=e.code, message=e.message))
    try:
        request = IngestRequest.model_validate(good)
    except ValidationError:
        raise whole from None
    reply = predictor.ingest(request, counts=counts)
    for r in reply.rejected:  # indices into the items that were valid: back to the request's
        r.index = where[r.item][r.index]
    # the order of the usual path: observations, then intentions, each by index
    reply.rejected = sorted(
        rejected + reply.rejected, key=lambda r: (r.item != "observations", r.index)
    )
    return reply


def _payload(query: zenoh.Query) -> bytes:
    if query.payload is None:
        raise InvalidRequest("payload: this key expects a request payload")
    return query.payload.to_bytes()


def _request_encoding(query: zenoh.Query) -> str:
    return codec.request_media_type(query.encoding)


TUBE_PARAMETERS = ("until", "kappa", "confidence", "encoding")
"""Selector parameters a ``tube`` query takes (README, Semantics)."""


def _reply_encoding(query: zenoh.Query) -> str:
    """The request's encoding; for payload-less gets, ``?encoding=json`` may ask for JSON."""
    if query.payload is not None:
        return codec.media_type(query.encoding)
    asked = query.parameters.get("encoding")
    return codec.JSON if asked in ("json", codec.JSON) else codec.MSGPACK


def _float_param(params: zenoh.Parameters, name: str) -> float | None:
    raw = params.get(name)
    if raw is None or raw == "":
        return None
    try:
        value = float(raw)
    except ValueError:
        raise InvalidRequest(f"{name}: expected a number, got {raw!r}") from None
    if value != value or value in (float("inf"), float("-inf")):
        raise InvalidRequest(f"{name}: expected a finite number, got {raw!r}")
    return value
