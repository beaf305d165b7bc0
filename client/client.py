"""``Client``: the ``Predictor`` surface over zenoh (docs/api.md).

Many agents may share one service; one ``Client`` may be shared by many
threads. Writes go through zenoh advanced publishers (a per-key cache and
miss detection, so a replica that starts late recovers recent samples from
the publishers themselves); queries go to a replica chosen from the
liveliness tokens, failing over to the others.

``Client`` builds requests and reads answers; the rest is delegated: the session
(``session``), the replicas alive and suspect (``replicas``), the one query path
(``queries``, over ``hedging`` and ``retry``), what replies say (``replies``), and
the publishers (``publishers``).
"""

from __future__ import annotations

import threading
import warnings
import weakref
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any, TypeVar

import zenoh
from pydantic import BaseModel

from tubecast.schemas import (
    CheckRequest,
    CheckResult,
    IngestReply,
    IngestRequest,
    Intention,
    Keys,
    Observation,
    Rejection,
    Status,
    TransportError,
    Tube,
    TubecastError,
    codec,
    errors,
    ignored_fields,
)

from .hedging import Hedger
from .publishers import PublisherLimits, PublisherPool
from .queries import Queries, Query, at
from .replicas import DISCOVERY_S, ReplicaSet
from .replies import Replies, acknowledgement, decode_reply, first_refusal, is_final
from .retry import RetryBudget
from .session import (
    Guard,
    check_endpoints,
    check_options,
    default_connect,
    open_session,
    release,
    whereabouts,
)
from .shards import Layout, ShardMap, merge_checks, route

T = TypeVar("T")


def _encode(model: BaseModel, encoding: str) -> bytes:
    """``codec.encode``, warning first about fields no message defines: the service ignores
    them, so a misspelt optional one (``kapa``) takes its default."""
    names = ignored_fields(model)
    if names:
        warnings.warn(
            f"{type(model).__name__}: {', '.join(names)} not part of the message: the service "
            "ignores them (a misspelt optional field takes its default)",
            UserWarning,
            stacklevel=3,
        )
    return codec.encode(model, encoding)


class Client:
    """Talk to tubecast replicas over zenoh.

    >>> with Client(connect=["tcp/127.0.0.1:7447"]) as c:   # doctest: +SKIP
    ...     c.ingest(IngestRequest(observations=[
    ...         Observation(obstacle="car", t=0.0, position=(0, 0), velocity=(1, 0))]))
    ...     result = c.check(request)   # sees the observation: ingest was acknowledged

    (``observe`` publishes without an acknowledgement, so a check right after it may
    not see it yet.)

    Options are keyword-only. Without ``connect``, ``listen`` or ``config``
    the client connects to ``tcp/127.0.0.1:7447``, where ``tubecast serve``
    listens by default. A client listens on nothing unless ``listen`` (or
    the config file) says so: it only ever connects out.

    A fresh client's first query or put waits, up to ``DISCOVERY_S``, until
    it has seen a replica and no new one for ``SETTLE_S``: sent earlier, an
    ``ingest`` would reach only the replicas already known, and be acknowledged.

    ``publisher_limits`` bounds the publishers it keeps and says whose declaration
    budget it spends (``PublisherLimits``; read at every put). ``replica_set`` is the
    ``ReplicaSet`` it keeps its replicas in (one per client, of its namespace), one of
    its own unless given.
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
        publisher_limits: PublisherLimits | None = None,
        replica_set: ReplicaSet | None = None,
    ) -> None:
        check_options(encoding, timeout)
        self.keys = Keys(namespace)
        if replica_set is not None and replica_set.keys != self.keys:
            raise ValueError(
                f"expected a replica set of namespace {namespace!r}, "
                f"got one of {replica_set.keys.namespace!r}"
            )
        self.timeout = float(timeout)
        self.encoding = encoding
        self.retries = max(0, int(retries))
        self.hedge_after = float(hedge_after)
        where = ""  # where this client looks, for "nobody answered" messages
        self._owns_session = session is None
        if session is None:
            check_endpoints(connect, listen)
            connect = default_connect(connect, listen, config)
            where = whereabouts(connect, namespace)
            session = open_session(mode, connect, listen, config, self.timeout)
        self.session = session
        self._guard = guard = Guard(session)
        closing = guard.closing
        self._replicas = replicas = replica_set or ReplicaSet(self.keys)
        self._ready = _readiness(guard, replicas, min(DISCOVERY_S, self.timeout))
        """Raise once closed; the first time, wait for the replicas' tokens."""
        limits = publisher_limits or PublisherLimits()
        self._publishers = PublisherPool(session, encoding, max(1, int(cache)), closing, limits)
        self._hedger = Hedger(
            session,
            encoding,
            self.timeout,
            self.hedge_after,
            closing,
            replicas.silent,
            replicas.answered,
        )
        budget = RetryBudget(self.timeout, self.retries, closing, guard.check, where)
        self._queries = Queries(self._hedger, budget, self._ready, guard.check)
        self._shards = ShardMap(self.keys)
        self._pool: ThreadPoolExecutor | None = None
        """Threads asking the shards of a sharded service at once (made when first needed)."""
        self._pool_lock = threading.Lock()
        self._liveliness = (replicas.subscribe(session), self._shards.subscribe(session))
        # and a session left open at exit (an uncaught exception, say) is closed then
        owned = session if self._owns_session else None
        self._held = (closing, self._publishers, self._liveliness, owned)
        """What ``release`` lets go of (none of it refers back to the client)."""
        self._finalizer = weakref.finalize(self, release, *self._held, quiet=True)

    # --- lifecycle ----------------------------------------------------------------

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Undeclare publishers and close the session (when this client opened it)."""
        if not self._publishers.begin_close():  # closed, or released at exit
            return
        if self._pool is not None:
            self._pool.shutdown(wait=True)
        self._hedger.join(1.0)
        if self._finalizer.detach() is not None:  # not released at exit meanwhile
            release(*self._held)

    @property
    def replicas(self) -> list[str]:
        """Zenoh ids of the replicas currently alive (from their liveliness tokens); none
        once the client is closed (it no longer hears of them). The first call waits, as a
        first query does, for the tokens to arrive (up to ``DISCOVERY_S``): read right
        after the client opened, it could list one replica of two, or none."""
        closing = self._guard.closing
        if not closing.is_set():
            self._replicas.settle(min(DISCOVERY_S, self.timeout), closing)
        alive = self._replicas.alive()
        return [] if closing.is_set() else alive

    # --- queries ----------------------------------------------------------------------

    def check(self, request: CheckRequest) -> CheckResult:
        """Check candidate trajectories against the tubes (docs/collisions.md); of a sharded
        service, every live shard is asked and the answers merged (docs/protocol.md#shards)."""

        def decide(replies: Replies) -> CheckResult | TubecastError | None:
            first = replies.first
            return decode_reply(CheckResult, first) if isinstance(first, zenoh.Sample) else first

        payload = _encode(request, self.encoding)
        layout = self._layout()
        if layout is None:
            return self._queries.ask(Query(self._replicas.check_keys, decide, payload))
        layout.require("check")
        prefixes = sorted(layout.shards)
        parts = self._each([Query(at(self.keys.shard_check(p)), decide, payload) for p in prefixes])
        return merge_checks(request, parts)

    def _layout(self) -> Layout | None:
        """The sharded service's layout, once the tokens are in; None when not sharded."""
        self._ready()
        return self._shards.layout()

    def _each(self, queries: Sequence[Query[T]]) -> list[T]:
        """Ask ``queries`` at once (the first on this thread, the others on the client's
        pool); their answers in order, or the first one's error."""
        if len(queries) == 1:
            return [self._queries.ask(queries[0])]
        with self._pool_lock:
            if self._pool is None:  # threads kept: a thread started per check costs more
                self._pool = ThreadPoolExecutor(8, thread_name_prefix="tubecast-shards")
            pool = self._pool
        rest = [pool.submit(self._queries.ask, q) for q in queries[1:]]
        first: list[Any] = []
        error: BaseException | None = None
        try:
            first.append(self._queries.ask(queries[0]))
        except BaseException as e:  # the others finish first: none left running
            error = e
        out = first + [f.result() if error is None else f.exception() for f in rest]
        if error is not None:
            raise error
        return out

    def tube(self, obstacle: str, until: float | None = None, kappa: float = 2.0) -> Tube:
        """The exact tube of one obstacle: the newest any replica holds (every replica is
        asked; one that does not track it yet does not hide another's)."""
        # float(): numpy 2 writes a np.float64's repr as "np.float64(5.0)"
        params = [f"kappa={float(kappa)!r}"]
        if until is not None:
            params.append(f"until={float(until)!r}")
        if self.encoding == codec.JSON:
            params.append("encoding=json")
        key = _obstacle_key(self.keys.tube, obstacle)

        def newest(replies: Replies) -> Tube | TubecastError | None:
            tubes = [decode_reply(Tube, s) for s in replies.good.values()]
            if tubes:
                return max(tubes, key=lambda t: (t.as_of, t.version))
            refusal = first_refusal(replies.bad)
            return None if refusal is None else refusal[1]

        return self._queries.ask(
            Query(at(key), newest, params=";".join(params), every=True, retryable=_not_final)
        )

    def ingest(self, request: IngestRequest) -> IngestReply:
        """Acknowledged write: every item stored or rejected with its reason (one that names
        no obstacle too, as ``Predictor.ingest`` rejects it), by every live replica.

        Every replica answers the write; it is acknowledged when each replica alive
        stored it (a retry is harmless: duplicates count as accepted). One that refused
        it (``overloaded``) or stayed silent is asked again, and when it never
        acknowledges the write the error says which replicas have it.
        """
        layout = self._layout()
        if layout is not None:
            return self._ingest_shards(request, layout)
        payload = _encode(request, self.encoding)
        total = len(request.observations) + len(request.intentions)

        acknowledged = acknowledgement(total, lambda: self.replicas)
        return self._queries.ask(
            Query(at(self.keys.ingest), acknowledged, payload, every=True, retryable=_not_final)
        )

    def _ingest_shards(self, request: IngestRequest, layout: Layout) -> IngestReply:
        """``ingest`` of a sharded service: each item to the shards that hold it (one
        request per shard, in the items' order), acknowledged by every live replica of
        those shards. ``duplicates`` counts each shard's share of its own items: exact for
        a fresh write and for a retried one."""
        obs, intents = request.observations, request.intentions
        sends = []
        for prefix, (own, halo, own_i, halo_i) in route(layout, obs, intents).items():
            o, i = sorted(own + halo), sorted(own_i + halo_i)
            sends.append((prefix, len(own) + len(own_i), o, i))
        queries = [
            self._shard_write(
                prefix,
                layout.shards[prefix],
                IngestRequest(observations=[obs[k] for k in o], intentions=[intents[k] for k in i]),
            )
            for prefix, _, o, i in sends
        ]
        replies = self._each(queries) if queries else []
        rejected: dict[tuple[str, int], Rejection] = {}
        duplicates = 0.0
        for (_, owned, o, i), reply in zip(sends, replies, strict=True):
            duplicates += reply.duplicates * owned / max(1, len(o) + len(i))
            for r in reply.rejected:
                index = (o if r.item == "observations" else i)[r.index]
                rejected.setdefault((r.item, index), r.model_copy(update={"index": index}))
        order = sorted(rejected, key=lambda k: (k[0] != "observations", k[1]))
        return IngestReply(
            accepted=len(obs) + len(intents) - len(rejected),
            duplicates=round(duplicates),
            rejected=[rejected[k] for k in order],
            ignored=ignored_fields(request) or None,
        )

    def _shard_write(
        self, prefix: str, replicas: Sequence[str], part: IngestRequest
    ) -> Query[IngestReply]:
        """The acknowledged write of ``part`` to shard ``prefix``: every one of its live
        ``replicas`` must store it."""
        total = len(part.observations) + len(part.intentions)
        acknowledged = acknowledgement(total, lambda: replicas, f"write to shard {prefix!r}")
        return Query(
            at(self.keys.shard_ingest(prefix)),
            acknowledged,
            _encode(part, self.encoding),
            every=True,
            retryable=_not_final,
        )

    def status(self) -> list[Status]:
        """``Status`` of every replica that answers within the timeout (one try)."""
        params = "encoding=json" if self.encoding == codec.JSON else ""

        def statuses(replies: Replies) -> list[Status] | None:
            return [decode_reply(Status, s) for s in replies.samples] or None

        return self._queries.ask(
            Query(at(self.keys.status), statuses, params=params, every=True, tries=1, silence=list)
        )

    # --- writes ------------------------------------------------------------------------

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
                self._put(pub, _encode(obs, self.encoding))
        return len(items)

    def set_intention(self, intention: Intention) -> None:
        """Publish an obstacle's intention (replaces the previous one)."""
        if intention.obstacle is None:
            raise errors.InvalidRequest("intention.obstacle: an intention must name its obstacle")
        key = self.keys.intention(intention.obstacle)
        self._put(self._publisher(key), _encode(intention, self.encoding), True)

    def clear_intention(self, obstacle: str) -> None:
        """Delete an obstacle's intention."""
        key = _obstacle_key(self.keys.intention, obstacle)
        self._put(self._publisher(key), None, True)

    def _publisher(self, key: str) -> Any:
        """The publisher of ``key`` (``PublisherPool.get``), once the replicas are known."""
        self._ready()  # the first put waits for the replicas (not under the pool's lock)
        return self._publishers.get(key)

    def _put(self, pub: Any, data: bytes | None, stamped: bool = False) -> None:
        """``data`` on ``pub`` (None: a delete). One that another thread's new obstacles
        evicted meanwhile still sends: it lives while this thread holds it
        (``undeclare_by_dropping``).

        ``stamped``: with this session's timestamp, which the publisher's cache keeps, so
        a replica that gets it replayed later knows how old it is (intentions)."""
        kwargs = {"timestamp": self.session.new_timestamp()} if stamped else {}
        try:
            if data is None:
                pub.delete(**kwargs)
            else:
                pub.put(data, **kwargs)
        except zenoh.ZError:
            self._guard.check()  # closed by another thread meanwhile: TransportError
            raise


def _readiness(guard: Guard, replicas: ReplicaSet, discovery_s: float) -> Callable[[], None]:
    """What a call checks first: ``TransportError`` once the client or its session is
    closed; the first time, a wait (up to ``discovery_s``) for the replicas' tokens. It
    refers to no client, so the client holds it without a reference cycle."""

    def ready() -> None:
        guard.check()
        replicas.settle(discovery_s, guard.closing)

    return ready


def _not_final(e: TubecastError) -> bool:
    """A fan-out asks again a replica still silent or refusing (``TransportError``,
    ``overloaded``): only an error no retry would change is raised at once."""
    return not is_final(e) or isinstance(e, TransportError)


def _obstacle_key(key: Callable[[str], str], obstacle: str) -> str:
    """``key(obstacle)``; an id that is not one is ``InvalidRequest``, as the service says."""
    try:
        return key(obstacle)
    except ValueError as e:
        raise errors.InvalidRequest(f"obstacle: {e}", details={"obstacle": obstacle}) from None
