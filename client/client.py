"""``Client``: the ``Predictor`` surface over zenoh (SPEC §5).

Many agents may share one service; one ``Client`` may be shared by many
threads. Writes go through zenoh advanced publishers (a per-key cache and
miss detection, so a replica that starts late recovers recent samples from
the publishers themselves); queries go to a replica chosen from the
liveliness tokens, failing over to the others.
"""

from __future__ import annotations

import itertools
import queue
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any, TypeVar

import zenoh
from pydantic import BaseModel
from zenoh import ext as zext

from tubecast.schemas import (
    CheckRequest,
    CheckResult,
    Error,
    IngestReply,
    IngestRequest,
    Intention,
    Keys,
    NoReplica,
    Observation,
    Status,
    Timeout,
    TransportError,
    Tube,
    TubecastError,
    codec,
    errors,
)

from .config import DEFAULT_ENDPOINT, zenoh_config

M = TypeVar("M", bound=BaseModel)


class Client:
    """Talk to tubecast replicas over zenoh.

    >>> with Client(connect=["tcp/127.0.0.1:7447"]) as c:   # doctest: +SKIP
    ...     c.observe(Observation(obstacle="car", t=0.0, position=(0, 0), velocity=(1, 0)))
    ...     result = c.check(request)

    Options are keyword-only. Without ``connect``, ``listen`` or ``config``
    the client connects to ``tcp/127.0.0.1:7447``, where ``tubecast serve``
    listens by default.
    """

    def __init__(
        self,
        *,
        connect: Sequence[str] = (),
        listen: Sequence[str] = (),
        mode: str = "peer",
        namespace: str = "tubecast",
        timeout: float = 5.0,
        config: str | Path | zenoh.Config | None = None,
        encoding: str = codec.MSGPACK,
        retries: int = 3,
        hedge_after: float = 0.5,
        cache: int = 10,
        session: zenoh.Session | None = None,
    ) -> None:
        if encoding not in (codec.MSGPACK, codec.JSON):
            raise ValueError(
                f"expected encoding {codec.MSGPACK!r} or {codec.JSON!r}, got {encoding!r}"
            )
        if not timeout > 0:
            raise ValueError(f"expected a timeout > 0, got {timeout!r}")
        self.keys = Keys(namespace)
        self.timeout = float(timeout)
        self.encoding = encoding
        self._encoding = zenoh.Encoding(encoding)
        self.retries = max(0, int(retries))
        self.hedge_after = float(hedge_after)
        self._cache = max(1, int(cache))
        if session is None:
            if not connect and not listen and config is None:
                connect = [DEFAULT_ENDPOINT]
            session = zenoh.open(
                zenoh_config(mode=mode, connect=connect, listen=listen, config=config)
            )
            self._owns_session = True
        else:
            self._owns_session = False
        self.session = session
        self._lock = threading.Lock()
        self._publishers: dict[str, Any] = {}
        self._replicas: dict[str, float] = {}
        self._suspect: dict[str, float] = {}
        self._rr = itertools.count()
        self._closed = False
        self._liveliness = session.liveliness().declare_subscriber(
            self.keys.all_replicas, self._on_replica, history=True
        )

    # --- lifecycle ----------------------------------------------------------------

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Undeclare publishers and close the session (when this client opened it)."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            pubs = list(self._publishers.values())
            self._publishers.clear()
        for p in pubs:
            p.undeclare()
        self._liveliness.undeclare()
        if self._owns_session:
            self.session.close()

    # --- replicas -------------------------------------------------------------------

    def _on_replica(self, sample: zenoh.Sample) -> None:
        try:
            zid = self.keys.parse_replica(str(sample.key_expr))
        except ValueError:
            return
        with self._lock:
            if sample.kind == zenoh.SampleKind.DELETE:
                self._replicas.pop(zid, None)
            else:
                self._replicas[zid] = time.monotonic()
                self._suspect.pop(zid, None)

    @property
    def replicas(self) -> list[str]:
        """Zenoh ids of the replicas currently alive (from their liveliness tokens)."""
        with self._lock:
            return sorted(self._replicas)

    def _check_targets(self) -> list[str]:
        """Replica check keys, round-robin, suspects last, then the shared key."""
        with self._lock:
            now = time.monotonic()
            alive = sorted(self._replicas)
            fresh = [z for z in alive if now - self._suspect.get(z, -1e9) > 2.0]
            stale = [z for z in alive if z not in fresh]
        if fresh:
            k = next(self._rr) % len(fresh)
            fresh = fresh[k:] + fresh[:k]
        return [self.keys.replica_check(z) for z in fresh + stale] + [self.keys.check]

    def _mark_suspect(self, key: str) -> None:
        try:
            zid = self.keys.parse_replica(key)
        except ValueError:
            return
        with self._lock:
            self._suspect[zid] = time.monotonic()

    # --- queries ----------------------------------------------------------------------

    def _get_once(
        self, selector: str, payload: bytes | None, timeout: float, *, every: bool = False
    ) -> list[zenoh.Reply]:
        kwargs: dict[str, Any] = {"timeout": timeout}
        if every:  # replicas reply on one key; the default consolidation would keep one
            kwargs["consolidation"] = zenoh.ConsolidationMode.NONE
        if payload is not None:
            kwargs["payload"] = payload
            kwargs["encoding"] = self._encoding
        return list(self.session.get(selector, **kwargs))

    def _query(
        self, keys: Sequence[str], payload: bytes | None, model: type[M], params: str = ""
    ) -> M:
        """First good reply among ``keys``, hedged, with bounded retries.

        The first key is asked at once. When it has not answered within
        ``hedge_after`` seconds (a hung replica then costs ``hedge_after``, not
        the whole timeout) the other keys are asked, hedged: each next one
        joins when the previous has been silent for ``hedge_after``, the first
        key last. The first successful reply wins. Empty answers are retried
        with backoff.
        """
        deadline = time.monotonic() + self.timeout * (self.retries + 1)
        last: TubecastError | None = None
        outcome = self._first(keys[0], payload, params)
        if isinstance(outcome, zenoh.Sample):
            return codec.decode(
                model, outcome.payload.to_bytes(), codec.media_type(outcome.encoding)
            )
        start = 0
        if isinstance(outcome, TubecastError):
            if outcome.code not in errors.RETRYABLE_CODES:
                raise outcome
            last, start = outcome, 1
            time.sleep(0.1)
        else:  # silent for hedge_after: hedge, the others first and this key again
            self._mark_suspect(keys[0])
            keys = [*keys[1:], keys[0]]
        for attempt in range(start, self.retries + 1):
            outcome = self._hedged(keys, payload, params, deadline)
            if isinstance(outcome, zenoh.Sample):
                return codec.decode(
                    model, outcome.payload.to_bytes(), codec.media_type(outcome.encoding)
                )
            if isinstance(outcome, TubecastError):
                if outcome.code not in errors.RETRYABLE_CODES:
                    raise outcome
                last = outcome
            if time.monotonic() >= deadline:
                break
            time.sleep(min(0.05 * 2 ** (attempt + 1), 0.5))
        if last is not None:
            raise last
        if time.monotonic() >= deadline:
            raise Timeout(
                f"no reply from {list(keys)} within {self.timeout} s ({self.retries} retries)"
            )
        raise NoReplica(f"no tubecast service answered on {list(keys)}")

    def _first(
        self, key: str, payload: bytes | None, params: str
    ) -> zenoh.Sample | TubecastError | None:
        """The common case: ``key`` answers within ``hedge_after``.

        zenoh's own channel, so no Python callback runs per reply (that costs
        ~0.1 ms of CPU per query); when it is silent, ``_hedged`` takes over.
        """
        kwargs: dict[str, Any] = {"timeout": min(self.hedge_after, self.timeout)}
        if payload is not None:
            kwargs["payload"] = payload
            kwargs["encoding"] = self._encoding
        for reply in self.session.get(f"{key}?{params}" if params else key, **kwargs):
            if reply.ok is not None:
                return reply.ok
            if reply.err is not None and not _zenoh_timeout(reply.err):
                return _error_from(reply.err)
        return None

    def _hedged(
        self, keys: Sequence[str], payload: bytes | None, params: str, deadline: float
    ) -> zenoh.Sample | TubecastError | None:
        """One round over ``keys``: a Sample, the first error reply, or None (silence)."""
        inbox: queue.Queue[tuple[str, zenoh.Reply | None]] = queue.Queue()
        pending: set[str] = set()
        answered: set[str] = set()
        first_error: TubecastError | None = None
        todo = list(keys)

        def launch() -> None:
            key = todo.pop(0)
            pending.add(key)
            kwargs: dict[str, Any] = {
                "timeout": max(0.01, min(self.timeout, deadline - time.monotonic()))
            }
            if payload is not None:
                kwargs["payload"] = payload
                kwargs["encoding"] = self._encoding
            selector = f"{key}?{params}" if params else key

            def on_reply(reply: zenoh.Reply) -> None:
                inbox.put((key, reply))

            def on_done() -> None:
                inbox.put((key, None))

            # direct: the callbacks only enqueue, so a Python thread per query is not worth it
            handler = zenoh.handlers.Callback(on_reply, on_done, indirect=False)
            self.session.get(selector, handler, **kwargs)

        launch()
        while pending:
            wait = deadline - time.monotonic()
            if todo:
                wait = min(wait, self.hedge_after)
            try:
                key, reply = inbox.get(timeout=max(wait, 0.0))
            except queue.Empty:
                if todo and time.monotonic() < deadline:
                    launch()
                    continue
                return first_error
            if reply is None:  # that query is finished
                pending.discard(key)
                if key not in answered:
                    self._mark_suspect(key)
                    if todo:
                        launch()
                continue
            if reply.err is not None and _zenoh_timeout(reply.err):
                continue  # zenoh's own "no reply in time": silence, not an answer
            answered.add(key)
            if reply.ok is not None:
                return reply.ok
            if reply.err is not None and first_error is None:
                first_error = _error_from(reply.err)
                if first_error.code not in errors.RETRYABLE_CODES:
                    return first_error
        return first_error

    def check(self, request: CheckRequest) -> CheckResult:
        """Check candidate trajectories against the tubes (SPEC §3)."""
        return self._query(self._check_targets(), codec.encode(request, self.encoding), CheckResult)

    def tube(self, obstacle: str, until: float | None = None, kappa: float = 2.0) -> Tube:
        """The exact tube of one obstacle."""
        params = [f"kappa={kappa!r}"]
        if until is not None:
            params.append(f"until={until!r}")
        if self.encoding == codec.JSON:
            params.append("encoding=json")
        return self._query([self.keys.tube(obstacle)], None, Tube, ";".join(params))

    def ingest(self, request: IngestRequest) -> IngestReply:
        """Acknowledged write: every item stored or rejected with its reason."""
        return self._query([self.keys.ingest], codec.encode(request, self.encoding), IngestReply)

    def status(self) -> list[Status]:
        """``Status`` of every replica that answers within the timeout."""
        params = "encoding=json" if self.encoding == codec.JSON else ""
        selector = f"{self.keys.status}?{params}" if params else self.keys.status
        out = []
        for reply in self._get_once(selector, None, self.timeout, every=True):
            if reply.ok is not None:
                out.append(
                    codec.decode(
                        Status, reply.ok.payload.to_bytes(), codec.media_type(reply.ok.encoding)
                    )
                )
        return out

    # --- writes ------------------------------------------------------------------------

    def _publisher(self, key: str) -> Any:
        with self._lock:
            if self._closed:
                raise TransportError("client is closed")
            pub = self._publishers.get(key)
            if pub is None:
                pub = zext.declare_advanced_publisher(
                    self.session,
                    key,
                    encoding=zenoh.Encoding(self.encoding),
                    cache=zext.CacheConfig(self._cache),
                    sample_miss_detection=zext.MissDetectionConfig(
                        heartbeat=0.5, sporadic_heartbeat=None
                    ),
                    publisher_detection=True,
                )
                self._publishers[key] = pub
            return pub

    def observe(self, observation: Observation | Sequence[Observation]) -> int:
        """Publish observations (fire and forget, cached for late joiners); returns the count."""
        items = [observation] if isinstance(observation, Observation) else list(observation)
        by_obstacle: dict[str, list[Observation]] = {}
        for obs in items:
            if obs.obstacle is None:
                raise errors.InvalidRequest(
                    "observation.obstacle: an observation must name its obstacle"
                )
            by_obstacle.setdefault(obs.obstacle, []).append(obs)
        for name, group in by_obstacle.items():
            pub = self._publisher(self.keys.observation(name))
            for obs in group:  # one sample each, so the per-key cache holds the window
                pub.put(codec.encode(obs, self.encoding))
        return len(items)

    def set_intention(self, intention: Intention) -> None:
        """Publish an obstacle's intention (replaces the previous one)."""
        if intention.obstacle is None:
            raise errors.InvalidRequest("intention.obstacle: an intention must name its obstacle")
        self._publisher(self.keys.intention(intention.obstacle)).put(
            codec.encode(intention, self.encoding)
        )

    def clear_intention(self, obstacle: str) -> None:
        """Delete an obstacle's intention."""
        self._publisher(self.keys.intention(obstacle)).delete()


def _zenoh_timeout(err: zenoh.ReplyError) -> bool:
    """zenoh answers a query that outlived its timeout with this error, not with silence."""
    return err.payload.to_bytes() == b"Timeout"


def _error_from(err: zenoh.ReplyError) -> TubecastError:
    try:
        e = codec.decode(Error, err.payload.to_bytes(), codec.media_type(err.encoding))
    except TubecastError:
        return errors.Internal(f"undecodable error reply: {err.payload.to_bytes()[:200]!r}")
    return errors.exception_for(e.code, e.message, e.details)
