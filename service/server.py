"""The zenoh server: a thin layer over ``Predictor`` (SPEC §4).

Queries arrive through callbacks that only enqueue them, into one of three
bounded lanes: checks; ingest and tubes; status and state. So a burst of
checks never starves writes, and a burst of writes never starves health
probes or a peer's sync. Worker threads answer each lane; a full lane is
answered at once with ``overloaded``, and so is a query that waited in its
lane longer than ``max_wait``, instead of computing what nobody awaits.

One check worker is the default, and on a small machine it is the fastest:
the check kernel releases the GIL, but the Python around it does not, and
with four workers their contention for the GIL cost 0.15–0.2 ms of CPU per
check (1,400 vs 1,900 checks/s for 16 agents on 2 cores).
"""

from __future__ import annotations

import logging
import queue
import re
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
    InsufficientData,
    Intention,
    Internal,
    InvalidRequest,
    Keys,
    Observation,
    Overloaded,
    PoolStatus,
    Rejection,
    Status,
    TubecastError,
    UnknownObstacle,
    UnsupportedVersion,
    WireModel,
    codec,
)
from tubecast.schemas import errors as codes
from tubecast.schemas.models import MAX_IGNORED, MAX_INGEST_ITEMS, ignored_fields

from .metrics import CHECK_STAGES, Metrics, Throttle
from .predictor import Predictor, axis_kappa, check_width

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


@dataclass
class ServerConfig:
    """Knobs of the network layer (docs/reference.md)."""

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
    """How long one sync round waits for the peers' ``state``, s."""
    sync_wait: float = 15.0
    """How long a starting replica retries a sync that no live peer completed before it
    serves anyway, refusing every check until a later sync succeeds (its data may lack
    what the peers hold, for any obstacle), s. A stopped peer's token goes with its lease (10 s);
    one whose process runs but cannot answer keeps it, so syncs go on while unsynced."""
    catch_up: tuple[float, ...] = (2.0, 6.0)
    """Seconds after start of extra syncs: writes the peers acknowledged while this
    replica's writers were still relinking to it reach it only through them."""
    max_wait: float | None = 5.0
    """A query that waited longer than this in its lane is answered ``overloaded`` without
    being computed (its caller, at the client's default timeout of 5 s, is gone), s; None:
    every query is answered however long it waited."""


Extra = list[tuple[str, bytes | TubecastError]]
"""A handler's further replies: on a key, or an error (one obstacle of a wildcard tube)."""
Handler = Callable[[zenoh.Query, str], tuple[bytes | None, Extra]]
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
            name: queue.Queue(self.config.queue_size) for name in ("check", "control", "admin")
        }
        self._warned = Throttle(10.0)
        self._workers: list[tuple[threading.Thread, Lane]] = []
        self._declared: list[tuple[Any, threading.Event]] = []
        """Queryables, each with the event its drop callback sets."""
        self._subscribers: list[Any] = []
        self._token: Any = None
        self._stop = threading.Event()
        self._life = threading.Lock()
        """Held while ``start`` declares its routes, so a ``stop`` meanwhile waits for them."""
        self._stopped = False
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
        with self._life:  # a stop() meanwhile waits, then releases all of it
            if self._stopped:
                return
            k = self.keys
            history = zext.HistoryConfig(
                detect_late_publishers=True, max_samples=self.config.history
            )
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
            lanes = [self._lanes["check"]] * max(1, self.config.workers)
            lanes += [self._lanes["control"], self._lanes["admin"]]
            for lane in lanes:
                t = threading.Thread(
                    target=self._work, args=(lane,), name="tubecast-worker", daemon=True
                )
                t.start()
                self._workers.append((t, lane))
            # before syncing: acknowledged writes (one that came in between the peers' snapshots
            # and this queryable would reach every replica but this one), status (an operator
            # sees a replica still syncing) and state (peers starting with it sync from it)
            early: list[tuple[str, Handler]] = [
                (k.ingest, self._ingest), (k.status, self._status), (k.state, self._state)
            ]  # fmt: skip
            for key, answer in early:
                self._declare(key, answer)
        self._first_sync()
        with self._life:  # stop() waits for this block, then undeclares all it declared
            if self._stop.is_set():
                log.info("stopped while syncing: replica %s never served checks", self.zid)
                return
            self._serve()

    def _serve(self) -> None:
        """Declare the check routes, the token and the background threads (``start``)."""
        k = self.keys
        routes: list[tuple[str, Handler, bool]] = [
            (k.all_tubes, self._tube, False),
            (k.check, self._check, True),
            (k.replica_check(self.zid), self._check, False),
        ]
        # Verbatim chunks match only themselves, so neighbouring versions get their own
        # queryables: an outdated or newer client learns why nobody speaks its version.
        for other in ("@v0", "@v2", "@v3"):
            routes.append((f"{self.config.namespace}/{other}/**", self._unsupported, False))
        for key, handler, complete in routes:
            self._declare(key, handler, complete)
        self._token = self.session.liveliness().declare_token(k.replica(self.zid))
        # a peer that appears later (this replica restarted with nobody reachable to sync
        # from, or a partition healed) is synced from then: else checks here miss its data;
        # one that leaves may have been the one an unsynced replica waited for
        self._subscribers.append(
            self.session.liveliness().declare_subscriber(
                k.all_replicas, self._on_peer, history=False
            )
        )
        threading.Thread(target=self._resync_loop, name="tubecast-resync", daemon=True).start()
        threading.Thread(target=self._evict_loop, name="tubecast-evict", daemon=True).start()
        # cheap when nothing is in fitted mode (see Predictor.refit)
        threading.Thread(target=self._fit_loop, name="tubecast-fit", daemon=True).start()
        if self.predictor.calibrator is not None:
            self.predictor.calibrate_inline = False  # here, on its own thread
            threading.Thread(
                target=self._calibrate_loop, name="tubecast-calibrate", daemon=True
            ).start()
        log.info("serving namespace %r as replica %s", self.config.namespace, self.zid)

    def request_stop(self) -> None:
        """Ask a starting or running server to stop: sets flags only (a signal handler may
        call it); ``start`` then declares nothing more, and ``stop`` releases the rest."""
        self._stop.set()
        self._peer_appeared.set()  # the resync thread ends

    def stop(self, timeout: float = 5.0) -> None:
        """Stop taking queries, answer those already queued, then release zenoh entities."""
        with self._life:
            if self._stopped:
                return
            self._stopped = True
            self.request_stop()
        if self._token is not None:
            self._token.undeclare()
        for q, _ in self._declared:
            q.undeclare()
        deadline = time.monotonic() + timeout
        # undeclare returns before zenoh's last calls of on_query: a query put in a lane
        # after its end marker would never be answered (its caller waits out the timeout)
        for _, dropped in self._declared:
            dropped.wait(max(0.0, deadline - time.monotonic()))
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
        if handler == self._check:
            lane = self._lanes["check"]
        elif handler in (self._status, self._state):
            lane = self._lanes["admin"]
        else:
            lane = self._lanes["control"]
        dropped = threading.Event()  # zenoh is done calling on_query: see stop()
        # on zenoh's dispatch thread (the default): on its network thread, waiting for the
        # GIL, one agent's check was 3.0–3.1× an empty query instead of 2.7–2.8×
        callback = zenoh.handlers.Callback(self._enqueue(handler, lane, key), dropped.set)
        queryable = self.session.declare_queryable(key, callback, complete=complete)
        self._declared.append((queryable, dropped))

    def _on_peer(self, sample: zenoh.Sample) -> None:
        try:
            zid = self.keys.parse_replica(str(sample.key_expr))
        except ValueError:
            return
        if zid == self.zid:
            return
        # a peer that appears brings data; one that leaves matters only to a replica still
        # waiting for a complete sync (it may have been the peer it waited for)
        if sample.kind == zenoh.SampleKind.PUT or not self.synced:
            self._peer_appeared.set()

    def _first_sync(self) -> None:
        """Sync before serving checks, retrying while live peers exist and none completed.

        A replica that served checks without its peers' windows answered "safe" for
        obstacles it had not heard of. After ``sync_wait`` it serves anyway, says so,
        and refuses every check until a later sync succeeds.
        """
        deadline = time.monotonic() + self.config.sync_wait
        pause = 0.25
        while True:
            report = self._sync()
            self._count(report)
            if _complete(report):
                self.synced = True
                return
            left = deadline - time.monotonic()
            if self._stop.is_set() or left <= 0:
                break
            log.warning(
                "no live peer completed a state sync (%d live, %d failed): retrying in %.2g s",
                report["expected"], report["failed"], min(pause, left),
            )  # fmt: skip
            self._stop.wait(min(pause, left))
            pause = min(2 * pause, 2.0)
        log.warning(
            "serving without a state sync after %g s: every check is refused until a "
            "sync succeeds (status: synced false)",
            self.config.sync_wait,
        )

    def _count(self, report: dict[str, int]) -> None:
        for key, value in report.items():
            self.sync_report[key] = self.sync_report.get(key, 0) + value

    def _resync_loop(self) -> None:
        """Sync again each time peers appear (several at once: one sync), and at the
        ``catch_up`` times after start."""
        start = time.monotonic()
        due = sorted(self.config.catch_up)
        retry = RETRY_S[0]
        while True:
            wait = max(0.0, start + due[0] - time.monotonic()) if due else None
            if not self.synced:  # keep trying: a replica alone now must not refuse for ever
                wait = retry if wait is None else min(wait, retry)
            appeared = self._peer_appeared.wait(wait)  # stop() sets it too
            if self._stop.is_set():
                return
            if appeared:
                self._stop.wait(0.2)  # the peer's queryables come with its token
                self._peer_appeared.clear()
            elif due and time.monotonic() >= start + due[0]:
                due.pop(0)
            if not self.synced:
                retry = min(2 * retry, RETRY_S[1])
            if self._stop.is_set():
                return
            try:
                report = self._sync()
            except Exception:  # a bug or a hostile peer: this thread must keep syncing
                log.exception("state sync round failed")
                continue
            self.metrics.inc("sync.rounds")
            self._count(report)
            if _complete(report) and not self.synced:
                log.info("synced now: checks of every obstacle are answered again")
                self.synced = True

    def _live_peers(self) -> set[str]:
        """The other replicas whose liveliness tokens are up."""
        found = set()
        for reply in self.session.liveliness().get(
            self.keys.all_replicas, timeout=self.config.sync_timeout
        ):
            if reply.ok is not None:
                try:
                    found.add(self.keys.parse_replica(str(reply.ok.key_expr)))
                except ValueError:
                    pass
        found.discard(self.zid)
        return found

    def _sync(self) -> dict[str, int]:
        """Merge the ``state`` of live peer replicas into the store.

        Advanced subscribers already asked the publishers' caches for history
        (what ``Client.observe`` published); this asks the peers for their
        windows, which also covers what plain puts delivered to them. A peer
        sends its state in parts (``STATE_ROWS`` rows each); it counts in
        ``peers`` when every part arrived. ``expected`` counts the live tokens.
        """
        report = {
            "expected": 0, "peers": 0, "unsynced_peers": 0, "observations": 0,
            "intentions": 0, "failed": 0, "refused": 0,
        }  # fmt: skip
        refusals = self.predictor.store.refusals
        try:
            expected = self._live_peers()
            replies = list(
                self.session.get(
                    self.keys.state,
                    timeout=self.config.sync_timeout,
                    consolidation=zenoh.ConsolidationMode.NONE,
                    allowed_destination=zenoh.Locality.REMOTE,  # not its own state
                )
            )
        except Exception as e:  # sync is best effort; serving without it is still correct
            log.warning("state sync failed: %s", e)
            report["failed"] += 1
            return report
        report["expected"] = len(expected)
        parts: dict[str, tuple[int, set[int]]] = {}
        whole: dict[str, tuple[int, set[int]]] = {}  # the unsynced peers' parts
        for reply in replies:
            if reply.ok is None:  # a peer that could not answer (overloaded, say)
                report["failed"] += 1
                log.warning("a peer's state reply is an error: %s", _error_text(reply.err))
                continue
            try:
                data = codec.loads(
                    reply.ok.payload.to_bytes(), codec.media_type(reply.ok.encoding), cap=None
                )
                replica = str(data.get("replica"))
                part, count = data.get("part", 0), data.get("parts", 1)
                if not (_index(part) and _index(count)):  # a list part killed the sync
                    raise ValueError(f"expected integer part and parts, got {part!r}, {count!r}")
                got = self.predictor.store.absorb(data.get("obstacles", {}))
                if self.predictor.calibrator is not None and "pools" in data:
                    self.predictor.calibrator.absorb(data["pools"])
            except Exception as e:
                log.warning("ignored a malformed state reply: %s", e)
                report["failed"] += 1
                continue
            # an unsynced peer's rows are taken, but it may lack what a failed peer holds:
            # alone it completes nothing (nor fails)
            synced = data.get("synced", True) is True
            held = (parts if synced else whole).setdefault(replica, (count, set()))
            held[1].add(part)
            if not synced:
                continue
            report["observations"] += got[0]
            report["intentions"] += got[1]
        report["refused"] = self.predictor.store.refusals - refusals
        if report["refused"]:  # checks of every known obstacle say so too (store.refused)
            log.warning(
                "the obstacle cap (%d) refused %d obstacle(s) of the peers' state",
                self.predictor.store.config.max_obstacles,
                report["refused"],
            )
        for replica, (count, seen) in parts.items():
            if _whole(count, seen):
                report["peers"] += 1
            else:
                report["failed"] += 1
                log.warning(
                    "state of replica %s incomplete: %d of %s parts", replica, len(seen), count
                )
        # every live peer sent all it holds, none synced (they started together, or the one
        # they waited for is gone): this replica now holds all that exists, as they will
        complete = {r for r, (n, seen) in whole.items() if _whole(n, seen)}
        if expected and not report["failed"] and not report["peers"] and expected <= complete:
            report["unsynced_peers"] = len(complete)
        silent = sorted(expected - set(parts) - set(whole))
        if silent:
            log.log(
                logging.INFO if report["peers"] else logging.WARNING,
                "no state from live replica(s) %s within %g s",
                ", ".join(silent), self.config.sync_timeout,
            )  # fmt: skip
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
            try:  # now, not once it has waited: a lane of 256 would hold GBs (twenty of 50 MB
                # held 1 GB, which stayed)
                codec.check_size(0 if query.payload is None else len(query.payload))
            except TubecastError as e:
                with query:
                    self._refuse(query, e, _reply_encoding(query))
                return
            try:
                lane.put_nowait((query, handler, time.perf_counter()))
            except queue.Full:
                with query:
                    self._overloaded(query, f"replica {self.zid} has a full queue")

        return on_query

    def _overloaded(self, query: zenoh.Query, message: str) -> None:
        """Answer ``overloaded`` (the query's context is the caller's), and say so in the log
        now and then."""
        self._refuse(query, Overloaded(message), codec.media_type(query.encoding))
        suffix = self._warned("overloaded")
        if suffix is not None:
            log.warning("overloaded: %s (%s)%s", message, query.key_expr, suffix)

    def _refuse(self, query: zenoh.Query, e: TubecastError, enc: str) -> None:
        """Answer a coded error, counted by its code."""
        self.metrics.inc(f"errors.{e.code}")
        query.reply_err(
            codec.encode(Error(code=e.code, message=e.message, details=e.details), enc),
            encoding=enc,
        )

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
        limit = self.config.max_wait
        if limit is not None and started - enqueued > limit:  # its caller has likely gone
            waited = started - enqueued
            self._overloaded(query, f"waited {waited:.1f} s in the queue of replica {self.zid}")
            return
        enc = _reply_encoding(query)
        try:
            _parameters(query, handler.__name__)
            payload, extra = handler(query, enc)
        except TubecastError as e:
            self._refuse(query, e, enc)
            return
        except Exception as e:  # a bug: answer it, log it, keep serving
            log.exception("internal error on %s", query.key_expr)
            self._refuse(query, Internal(f"{type(e).__name__}: {e}"), enc)
            return
        handled = time.perf_counter()
        if payload is not None:
            query.reply(str(query.key_expr), payload, encoding=enc)
        for key, data in extra:
            if isinstance(data, TubecastError):
                self._refuse(query, data, enc)
            else:
                query.reply(key, data, encoding=enc)
        if handler == self._check:
            self.metrics.observe(reply=time.perf_counter() - handled)

    def _evict_loop(self) -> None:
        while not self._stop.wait(self.config.evict_every):
            self.predictor.store.evict_expired()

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

    def _calibrate_loop(self) -> None:
        """Online calibration's passes, off the query path (docs/calibration.md)."""
        calibrator = self.predictor.calibrator
        assert calibrator is not None
        while not self._stop.wait(1.0):
            if not calibrator.due():
                continue
            try:
                done = self.predictor.calibrate()
            except Exception:  # a bad pass must not end the loop
                log.exception("calibration pass failed")
                done = 0
            self.metrics.inc("calibration.passes")
            self.metrics.inc("calibration.cpu_ms", round(calibrator.last_cost * 1e3))
            if done:
                self.metrics.inc("calibrations", done)

    # --- subscriptions --------------------------------------------------------------

    def _on_observation(self, sample: zenoh.Sample) -> None:
        try:
            obstacle, _ = self.keys.parse_obstacle(str(sample.key_expr))
            data = codec.loads(sample.payload.to_bytes(), codec.media_type(sample.encoding))
        except (TubecastError, ValueError) as e:
            self.metrics.inc("observations.rejected")
            self._drop_warning("observation", "dropped observation on %s: %s", sample.key_expr, e)
            return
        items = data if isinstance(data, list) else [data]
        if len(items) > MAX_INGEST_ITEMS:
            self.metrics.inc("observations.rejected", len(items))
            self._drop_warning(
                "observation",
                "dropped %d observations on %s: over the cap",
                len(items),
                sample.key_expr,
            )
            return
        bad, first = 0, ""
        for i, item in enumerate(items):  # a bad item drops itself, not its neighbours
            try:
                obs = codec.validate(Observation, item)
                new = self.predictor.observe(obs, obstacle=obstacle)
                self.metrics.inc("observations.accepted" if new else "observations.duplicate")
                self._ignored("observation", sample, obs)
            except (TubecastError, ValueError) as e:
                bad, first = bad + 1, first or f"{i}: {e}"
        if bad:  # one line per sample, however many of its items were bad
            self.metrics.inc("observations.rejected", bad)
            self._drop_warning(
                "observation",
                "dropped %d of %d observations on %s (%s)",
                bad,
                len(items),
                sample.key_expr,
                first,
            )

    def _on_intention(self, sample: zenoh.Sample) -> None:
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
                intention = codec.validate(Intention, data)
                applied = self.predictor.set_intention(intention, obstacle=obstacle, at=at)
                self._ignored("intention", sample, intention)
            self.metrics.inc("intentions.accepted" if applied else "intentions.superseded")
        except (TubecastError, ValueError) as e:
            self.metrics.inc("intentions.rejected")
            self._drop_warning("intention", "dropped intention on %s: %s", sample.key_expr, e)

    def _drop_warning(self, kind: str, message: str, *args: object) -> None:
        """A rejected put, logged at most every 10 s per kind (the counters have every one)."""
        suffix = self._warned(f"dropped {kind}")
        if suffix is not None:
            log.warning(message + "%s", *args, suffix)

    def _ignored(self, kind: str, sample: zenoh.Sample, item: WireModel) -> None:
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

    # --- queryables -----------------------------------------------------------------

    def _ingest(self, query: zenoh.Query, enc: str) -> tuple[bytes, Extra]:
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

    def _tube(self, query: zenoh.Query, enc: str) -> tuple[bytes | None, Extra]:
        params = query.parameters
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
            # every tracked one: an intention alone is told it has no tube yet
            names = self.predictor.tracked
            matched = [n for n in names if kx.intersects(self.keys.tube(n))]
            # 10,000 took 2.3 s and 22 MB of the ingest lane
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
            return None, out
        self.metrics.inc("tubes")
        return codec.encode(self.predictor.tube(obstacle, until, kappa), enc), []

    def _check(self, query: zenoh.Query, enc: str) -> tuple[bytes, Extra]:
        start = time.perf_counter()
        req = codec.decode(CheckRequest, _payload(query), _request_encoding(query))
        decoded = time.perf_counter()
        if not self.synced:
            # named obstacles too: what a peer acknowledged (an intention, later rows) may
            # be missing here while an older copy is held, and that check said "safe"
            raise InsufficientData(
                f"replica {self.zid} has not synced the state of its peers: its data may "
                "lack what they hold, for any obstacle, and that is never 'safe'; ask "
                "another replica",
                details={"synced": False, "retry_elsewhere": True},
            )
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

    def _unsupported(self, query: zenoh.Query, enc: str) -> tuple[bytes, Extra]:
        raise UnsupportedVersion(
            f"{query.key_expr}: this service speaks protocol @v1 only",
            details={"supported": ["@v1"]},
        )

    def status(self) -> Status:
        counters = self.metrics.counters()
        # the store counts the TTL's evictions ("evictions.ttl" too, from when the cap
        # evicted as well) and the writes of new obstacles its cap refused
        store = self.predictor.store
        counters["evictions"] = counters["evictions.ttl"] = store.evictions
        counters["obstacles.refused"] = store.refusals
        # a copy made under the GIL: the first sync adds its keys while status is answered
        for key, value in list(self.sync_report.items()):
            counters[f"sync.{key}"] = value
        return Status(
            version=VERSION,
            replica=self.zid,
            obstacles=len(self.predictor.obstacles),
            uptime_s=time.monotonic() - self._started,
            synced=self.synced,
            prior_mean=self.predictor.store.config.prior_mean,
            calibration=self.predictor.config.calibration,
            pools=[PoolStatus.model_validate(p) for p in self.predictor.pools()],
            counters=counters,
            latency_ms=self.metrics.summary_ms("service"),
            stages_ms={n: s for n in CHECK_STAGES if (s := self.metrics.summary_ms(n))},
        )

    def _status(self, query: zenoh.Query, enc: str) -> tuple[bytes, Extra]:
        return codec.encode(self.status(), enc), []

    def _state(self, query: zenoh.Query, enc: str) -> tuple[bytes, Extra]:
        """The store's windows and intentions, in parts of about ``STATE_ROWS`` rows (one
        reply held 870 B per obstacle: 10,000 of them were past every payload cap)."""
        items = list(self.predictor.store.export().items())
        size = max(1, STATE_ROWS // max(1, self.predictor.store.config.window))
        chunks = [items[i : i + size] for i in range(0, len(items), size)] or [[]]
        calibrator = self.predictor.calibrator
        pools = calibrator.export() if calibrator is not None else []
        replies = [
            codec.dumps(
                {
                    "replica": self.zid,
                    "synced": self.synced,
                    "part": i,
                    "parts": len(chunks),
                    "obstacles": dict(c),
                    **({"pools": pools} if i == 0 and pools else {}),
                },
                enc,
            )
            for i, c in enumerate(chunks)
        ]
        return replies[0], [(str(query.key_expr), r) for r in replies[1:]]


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
    ignored = [str(k) for k in data if k not in IngestRequest.model_fields]
    for path in reply.ignored or ():
        kind, j, name = path.split(".", 2)
        ignored.append(f"{kind}.{where[kind][int(j)]}.{name}")
    reply.ignored = ignored[:MAX_IGNORED] or None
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


def _index(x: Any) -> bool:
    """A part number or count as a peer must send it: a non-negative int (not a bool)."""
    return type(x) is int and x >= 0


def _whole(count: int, seen: set[int]) -> bool:
    """Whether parts ``seen`` are each of the ``count`` a peer announced (a count alone let
    parts 0 and 5 of 2 pass; the length test first keeps a huge ``count`` cheap). ``_sync``
    took only counts and parts that pass ``_index``."""
    return 0 < count <= len(seen) and seen >= set(range(count))


def _complete(report: dict[str, int]) -> bool:
    """Whether a sync round leaves nothing to wait for: a synced peer sent all of its
    state, every live peer did though none is synced, or there is no peer (no live token,
    no reply)."""
    if report["peers"] or report["unsynced_peers"]:
        return True
    return not (report["expected"] or report["failed"])


RETRY_S = (2.0, 30.0)
"""First and longest pause between the syncs of a replica serving unsynced (doubling)."""

CLOCK_AHEAD_S = 1.0
"""An intention put stamped further than this ahead of the replica's clock is dropped
(counted and logged); a smaller lead counts as now."""
STATE_ROWS = 4000
"""Window rows per ``state`` reply (about 350 kB in msgpack)."""


def _error_text(err: zenoh.ReplyError | None) -> str:
    """What an error reply says, for a log line."""
    if err is None:
        return "(none)"
    try:
        data = codec.loads(err.payload.to_bytes(), codec.media_type(err.encoding))
        return f"{data.get('code')}: {data.get('message')}"
    except Exception:
        return repr(err.payload.to_bytes()[:200])


PARAMETERS: dict[str, tuple[str, ...]] = {
    "_tube": ("until", "kappa", "confidence", "encoding"),
    "_status": ("encoding",),
    "_state": ("encoding",),
    "_check": (),
    "_ingest": (),
}
"""Selector parameters each query takes, by handler (docs/reference.md, semantics); a check and an
ingest take none: their options are fields of the payload, whose encoding the reply's
follows. Other handlers are not asked (a neighbouring version's query is told
``unsupported_version`` whatever its parameters)."""
REPLY_ENCODINGS = {
    "json": codec.JSON,
    codec.JSON: codec.JSON,
    "msgpack": codec.MSGPACK,
    codec.MSGPACK: codec.MSGPACK,
}
"""What ``?encoding=`` may ask for, and the encoding each names."""


def _reply_encoding(query: zenoh.Query) -> str:
    """The request's encoding; for payload-less gets, ``?encoding=json`` may ask for JSON."""
    if query.payload is not None:
        return codec.media_type(query.encoding)
    asked = query.parameters.get("encoding")
    return REPLY_ENCODINGS.get(asked or "", codec.MSGPACK)


def _parameters(query: zenoh.Query, handler: str) -> None:
    """Refuse the selector parameters a query does not take, or gives twice, and an
    ``encoding`` it cannot name: ignored, ``kapa=3`` gave a tube at the default κ, and a
    check's ``?kappa=3`` a verdict at κ = 2. Names starting with "_" are zenoh's own
    (``_time``, ``_anyke``)."""
    text = str(query.parameters)
    if not text or handler not in PARAMETERS:  # the common case, a check's: nothing to parse
        return
    allowed = PARAMETERS[handler]
    what = handler.lstrip("_")
    names = [kv.split("=", 1)[0] for kv in text.split(";") if kv]
    unknown = [k for k in names if k not in allowed and not k.startswith("_")]
    if unknown:
        listed = ", ".join(map(repr, unknown))
        if not allowed:
            raise InvalidRequest(
                f"{what} parameters {listed} unknown: {what} takes none (its options are "
                "fields of the request, and its reply is in the request's encoding)"
            )
        raise InvalidRequest(f"{what} parameters {listed} unknown: expected " + ", ".join(allowed))
    twice = sorted({k for k in names if names.count(k) > 1})
    if twice:  # `kappa=3;kappa=500` was a tube at the first, silently
        raise InvalidRequest(f"{what} parameters {', '.join(map(repr, twice))} given twice")
    asked = query.parameters.get("encoding")
    if asked is not None and asked not in REPLY_ENCODINGS:
        raise InvalidRequest(
            f"encoding: expected {' or '.join(REPLY_ENCODINGS)}, got {asked!r}",
            details={"supported": list(REPLY_ENCODINGS)},
        )


_NUMBER = re.compile(r"[+-]?(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][+-]?[0-9]+)?")
"""A number in a selector parameter: JSON's, with an optional + and bare dot allowed."""


def _float_param(params: zenoh.Parameters, name: str) -> float | None:
    raw = params.get(name)
    if raw is None:
        return None
    if raw == "":  # a bare `kappa` was a tube at the default κ
        raise InvalidRequest(f"{name}: expected a number, got nothing")
    if not _NUMBER.fullmatch(raw):  # float() alone also read "1_000", " 2" and "infinity"
        raise InvalidRequest(f"{name}: expected a number, got {raw!r}")
    value = float(raw)
    if value != value or value in (float("inf"), float("-inf")):
        raise InvalidRequest(f"{name}: expected a finite number, got {raw!r}")
    return value
