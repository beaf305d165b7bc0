"""``Client``: the ``Predictor`` surface over zenoh (SPEC §5).

Many agents may share one service; one ``Client`` may be shared by many
threads. Writes go through zenoh advanced publishers (a per-key cache and
miss detection, so a replica that starts late recovers recent samples from
the publishers themselves); queries go to a replica chosen from the
liveliness tokens, failing over to the others.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
import warnings
import weakref
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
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
    NoReplica,
    Observation,
    Status,
    Timeout,
    TransportError,
    Tube,
    TubecastError,
    codec,
    errors,
    ignored_fields,
)

from .publishers import PublisherLimits, PublisherPool
from .replicas import DISCOVERY_S, ReplicaSet
from .replies import (
    UNATTRIBUTED,
    answer_of,
    decode_reply,
    first_refusal,
    is_final,
    merge_ingest_replies,
)
from .session import (
    Guard,
    check_endpoints,
    check_options,
    default_connect,
    open_session,
    release,
    whereabouts,
)

M = TypeVar("M", bound=BaseModel)
log = logging.getLogger("tubecast.client")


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
        self._encoding = zenoh.Encoding(encoding)
        self.retries = max(0, int(retries))
        self.hedge_after = float(hedge_after)
        self._where = ""
        """Where this client looks, for "nobody answered" messages."""
        self._owns_session = session is None
        if session is None:
            check_endpoints(connect, listen)
            connect = default_connect(connect, listen, config)
            self._where = whereabouts(connect, namespace)
            session = open_session(mode, connect, listen, config, self.timeout)
        self.session = session
        self._guard = Guard(session)
        self._closing = self._guard.closing
        """Set by ``close()``, or by the release at exit of a client never closed."""
        self._replicas = replica_set or ReplicaSet(self.keys)
        self._ready = _readiness(self._guard, self._replicas, min(DISCOVERY_S, self.timeout))
        """Raise once closed; the first time, wait for the replicas' tokens."""
        self._publishers = PublisherPool(
            session,
            encoding,
            max(1, int(cache)),
            self._closing,
            publisher_limits or PublisherLimits(),
        )
        self._hedge_lock = threading.Lock()
        self._hedge_cv = threading.Condition(self._hedge_lock)
        self._rounds: set[_Round] = set()
        self._hedger: threading.Thread | None = None
        self._liveliness = self._replicas.subscribe(session)
        # and a session left open at exit (an uncaught exception, say) is closed then
        owned = session if self._owns_session else None
        self._held = (self._closing, self._publishers, self._liveliness, owned)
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
        with self._hedge_lock:
            hedger = self._hedger
        if hedger is not None:
            hedger.join(1.0)
        if self._finalizer.detach() is not None:  # not released at exit meanwhile
            release(*self._held)

    @property
    def replicas(self) -> list[str]:
        """Zenoh ids of the replicas currently alive (from their liveliness tokens); none
        once the client is closed (it no longer hears of them). The first call waits, as a
        first query does, for the tokens to arrive (up to ``DISCOVERY_S``): read right
        after the client opened, it could list one replica of two, or none."""
        if not self._closing.is_set():
            self._replicas.settle(min(DISCOVERY_S, self.timeout), self._closing)
        alive = self._replicas.alive()
        return [] if self._closing.is_set() else alive

    # --- queries ----------------------------------------------------------------------

    def _query(
        self,
        keys: Sequence[str] | Callable[[], Sequence[str]],
        payload: bytes | None,
        model: type[M],
        params: str = "",
    ) -> M:
        """First good reply among ``keys``, hedged, with bounded retries.

        The first key is asked at once; when it has not answered within
        ``hedge_after`` seconds the next key is asked too (a hung replica
        then costs ``hedge_after``, not the whole timeout), and so on. The
        first successful reply wins. Empty answers are retried with backoff.
        """

        asked: list[Sequence[str]] = []

        def once(deadline: float) -> M | TubecastError | None:
            # each attempt asks the replicas known now: one that came up during the first
            # attempt's timeout, or the rest after a crash, is tried at once
            targets = keys() if callable(keys) else keys
            asked.append(targets)
            outcome = self._round(targets, payload, params, deadline)
            return decode_reply(model, outcome) if isinstance(outcome, zenoh.Sample) else outcome

        return self._retrying(
            once,
            lambda: str(list(dict.fromkeys(k for ks in asked for k in ks))),
            lambda e: e.code in errors.RETRYABLE_CODES,
        )

    def _retrying(
        self,
        once: Callable[[float], Any],
        where: str | Callable[[], str],
        retryable: Callable[[TubecastError], bool],
    ) -> Any:
        """``once(deadline)`` up to ``retries + 1`` times, with backoff, within
        ``timeout × (retries + 1)``: it returns an answer, an error (raised unless
        ``retryable``; the last one is raised when the tries run out) or None (silence:
        ``Timeout`` past the deadline, else ``NoReplica``)."""
        self._ready()
        deadline = time.monotonic() + self.timeout * (self.retries + 1)
        last: TubecastError | None = None
        for attempt in range(self.retries + 1):
            if attempt:  # closed meanwhile, also when its session was given and stays open
                self._guard.check()
            try:
                outcome = once(deadline)
            except zenoh.ZError:
                self._guard.check()  # closed by another thread while this query was out
                raise
            if isinstance(outcome, TubecastError):
                if not retryable(outcome):
                    raise outcome
                last = outcome
            elif outcome is not None:
                return outcome
            left = deadline - time.monotonic()
            if attempt == self.retries or left <= 0:  # no sleep after the last try
                break
            self._closing.wait(min(0.05 * 2 ** (attempt + 1), 0.5, left))  # close() ends it
        self._guard.check()  # closed by another thread: the silence was not the replicas'
        if last is not None:
            raise last
        if callable(where):
            where = where()
        if time.monotonic() >= deadline:
            raise Timeout(
                f"no reply from {where} within {self.timeout * (self.retries + 1):g} s "
                f"({self.retries + 1} tries of up to {self.timeout:g} s)"
            )
        raise NoReplica(
            f"no tubecast service answered on {where}{self._where}: is one running there?"
        )

    def _round(
        self, keys: Sequence[str], payload: bytes | None, params: str, deadline: float
    ) -> zenoh.Sample | TubecastError | None:
        """One round over ``keys``: a Sample, the first error reply, or None (silence).

        The first key is asked on zenoh's own channel, so no Python callback
        runs per reply (that cost ~0.1 ms of CPU per query). While it is
        silent the hedger thread asks the next keys; the first good reply
        wins, and a hedge that wins, or fails for good, ends the wait on the
        first key (its cancellation token).
        """
        r = _Round(list(keys[1:]), payload, params, deadline, time.monotonic() + self.hedge_after)
        replies = self.session.get(
            _selector(keys[0], params), cancellation_token=r.token, **self._get_args(r)
        )
        watched = bool(r.todo)
        if watched:  # only now: a hedge must not cancel a query not yet asked
            self._watch(r)
        replied, error = False, None
        try:
            for reply in replies:
                answer = answer_of(reply)
                if isinstance(answer, zenoh.Sample):
                    self._replicas.answered(keys[0])
                    return answer
                if answer is not None:
                    replied, error = True, error or answer
                    if is_final(error):
                        return error
        finally:
            if watched:
                self._unwatch(r)
        if not replied:  # silent until a hedge won, or the timeout
            self._replicas.silent(keys[0])
        if r.won is not None:
            self._replicas.answered(r.won_key)
            return r.won
        return self._hedged(r, error)

    def _get_args(self, r: _Round) -> dict[str, Any]:
        kwargs: dict[str, Any] = {
            "timeout": max(0.01, min(self.timeout, r.deadline - time.monotonic()))
        }
        if r.payload is not None:
            kwargs["payload"] = r.payload
            kwargs["encoding"] = self._encoding
        return kwargs

    def _claim(self, r: _Round) -> tuple[str, zenoh.handlers.Callback]:
        """Take the next key of ``r`` and the handler its replies go through (to ``r.inbox``)."""
        key = r.todo.pop(0)
        if r.inbox is None:
            r.inbox = queue.Queue()
        inbox = r.inbox

        def on_reply(reply: zenoh.Reply) -> None:
            if r.won is None:
                answer = answer_of(reply)
                # a good reply, or an error no retry would change: the first key's wait ends
                if isinstance(answer, zenoh.Sample) or is_final(answer):
                    r.won_key = key  # first: whoever sees ``won`` sees its key
                    r.won = answer
                    r.token.cancel()
            inbox.put((key, reply))

        def on_done() -> None:
            inbox.put((key, None))

        r.pending.add(key)
        # direct: the callbacks only enqueue, so a Python thread per query is not worth it
        return key, zenoh.handlers.Callback(on_reply, on_done, indirect=False)

    def _send(self, r: _Round, key: str, handler: zenoh.handlers.Callback) -> None:
        self.session.get(_selector(key, r.params), handler, **self._get_args(r))

    def _launch(self, r: _Round) -> None:
        """Ask the next key of ``r`` (from the caller's thread); none once closing."""
        if self._closing.is_set():  # on a session it was given, hedges went on after close()
            r.todo.clear()
            return
        key, handler = self._claim(r)
        try:
            self._send(r, key, handler)
        except Exception:
            _unclaim(r, key)
            raise

    def _hedged(
        self, r: _Round, first_error: TubecastError | None
    ) -> zenoh.Sample | TubecastError | None:
        """The rest of a round once its first key is done: the hedges, here on this thread."""
        if r.todo and not r.pending:
            self._launch(r)
        while r.pending:
            wait = r.deadline - time.monotonic()
            if r.todo:
                wait = min(wait, self.hedge_after)
            assert r.inbox is not None  # made by the launch that filled r.pending
            try:
                key, reply = r.inbox.get(timeout=max(wait, 0.0))
            except queue.Empty:
                if r.todo and time.monotonic() < r.deadline:
                    self._launch(r)
                    continue
                return first_error
            if reply is None:  # that query is finished
                r.pending.discard(key)
                if key not in r.answered:
                    self._replicas.silent(key)
                if r.todo:  # silent, or refused as another replica may not: ask the next
                    self._launch(r)
                continue
            answer = answer_of(reply)
            if answer is None:
                continue
            r.answered.add(key)
            if isinstance(answer, zenoh.Sample):
                self._replicas.answered(key)
                return answer
            if first_error is None:
                first_error = answer
                if is_final(first_error):
                    return first_error
        return first_error

    def _watch(self, r: _Round) -> None:
        with self._hedge_lock:
            self._rounds.add(r)
            if self._hedger is None:
                self._hedger = threading.Thread(
                    target=self._hedge_loop, name="tubecast-hedger", daemon=True
                )
                self._hedger.start()

    def _unwatch(self, r: _Round) -> None:
        """After this the hedger no longer touches ``r`` (it waits for a hedge being sent)."""
        with self._hedge_cv:
            self._rounds.discard(r)
            while r.sending:
                self._hedge_cv.wait()

    def _hedge_loop(self) -> None:
        """Launch the hedges of rounds whose first key has been silent for ``hedge_after``.

        Polling (every ``hedge_after`` / 10, 5–50 ms) instead of a timer per
        query keeps the common case free of thread hand-offs. Queries are
        sent outside the lock, so a congested link stalls only its own
        round; after 5 s without rounds the thread ends (``_watch`` starts
        another).
        """
        tick = min(0.05, max(0.005, self.hedge_after / 10))
        idle = 0.0
        while not self._closing.wait(tick):
            now = time.monotonic()
            due: list[tuple[_Round, str, zenoh.handlers.Callback]] = []
            with self._hedge_lock:
                if not self._rounds:
                    idle += tick
                    if idle >= 5.0:
                        self._hedger = None
                        return
                    continue
                idle = 0.0
                for r in self._rounds:
                    if r.todo and now >= r.due and now < r.deadline:
                        r.due = now + self.hedge_after
                        r.sending += 1
                        due.append((r, *self._claim(r)))
            for r, key, handler in due:
                try:
                    self._send(r, key, handler)
                except Exception:  # e.g. closing: the caller hedges on its own
                    log.debug("hedge to %s not sent", key, exc_info=True)
                    with self._hedge_lock:
                        _unclaim(r, key)
                finally:
                    with self._hedge_cv:
                        r.sending -= 1
                        self._hedge_cv.notify_all()

    def check(self, request: CheckRequest) -> CheckResult:
        """Check candidate trajectories against the tubes (SPEC §3)."""
        return self._query(self._replicas.check_keys, _encode(request, self.encoding), CheckResult)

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

        def newest(
            good: dict[str, zenoh.Sample], bad: dict[str, TubecastError]
        ) -> Tube | TubecastError | None:
            tubes = [decode_reply(Tube, s) for s in good.values()]
            if tubes:
                return max(tubes, key=lambda t: (t.as_of, t.version))
            refusal = first_refusal(bad)
            return None if refusal is None else refusal[1]

        return self._every(key, None, ";".join(params), newest)

    def ingest(self, request: IngestRequest) -> IngestReply:
        """Acknowledged write: every item stored or rejected with its reason (one that names
        no obstacle too, as ``Predictor.ingest`` rejects it), by every live replica.

        Every replica answers the write; it is acknowledged when each replica alive
        stored it (a retry is harmless: duplicates count as accepted). One that refused
        it (``overloaded``) or stayed silent is asked again, and when it never
        acknowledges the write the error says which replicas have it.
        """
        payload = _encode(request, self.encoding)
        total = len(request.observations) + len(request.intentions)

        def acknowledged(
            good: dict[str, zenoh.Sample], bad: dict[str, TubecastError]
        ) -> IngestReply | TubecastError | None:
            replies = {zid: decode_reply(IngestReply, s) for zid, s in good.items()}
            seen = set(replies) | set(bad)
            # a reply without its replier's id (none seen here) cannot be matched to a token
            attributed = not any(z.startswith(UNATTRIBUTED) for z in seen)
            missing = sorted(set(self.replicas) - seen) if attributed else []
            refusal = first_refusal(bad)
            if (refusal or missing) and replies:
                where = f"stored by replica {', '.join(sorted(replies))}, not by "
                if refusal is not None:
                    zid, e = refusal
                    return type(e)(f"{e.message} ({where}{zid})", details=e.details)
                return Timeout(f"write {where}{', '.join(missing)} (no answer)")
            if refusal is not None:
                return refusal[1]
            return merge_ingest_replies(list(replies.items()), total) if replies else None

        return self._every(self.keys.ingest, payload, "", acknowledged)

    def _every(
        self,
        key: str,
        payload: bytes | None,
        params: str,
        decide: Callable[[dict[str, zenoh.Sample], dict[str, TubecastError]], Any],
    ) -> Any:
        """Ask every replica answering ``key`` (consolidation NONE) and let ``decide`` read
        their replies by replica: an answer, an error (raised when no retry would change
        it), or None (nothing yet); with bounded retries as ``_query``."""

        def once(deadline: float) -> Any:
            return decide(*self._replies(key, payload, params, deadline))

        # a replica still silent or refusing (TransportError, overloaded) is asked again
        return self._retrying(once, key, lambda e: not is_final(e) or isinstance(e, TransportError))

    def _replies(
        self, key: str, payload: bytes | None, params: str, deadline: float
    ) -> tuple[dict[str, zenoh.Sample], dict[str, TubecastError]]:
        """One query on ``key``: the good replies and the errors, by replica zenoh id."""
        kwargs: dict[str, Any] = {
            "timeout": max(0.01, min(self.timeout, deadline - time.monotonic())),
            # every replica replies on the same key: the default consolidation keeps one
            # (a refusal could then hide behind another replica's acknowledgement)
            "consolidation": zenoh.ConsolidationMode.NONE,
        }
        if payload is not None:
            kwargs["payload"] = payload
            kwargs["encoding"] = self._encoding
        good: dict[str, zenoh.Sample] = {}
        bad: dict[str, TubecastError] = {}
        for reply in self.session.get(_selector(key, params), **kwargs):
            answer = answer_of(reply)
            if answer is None:
                continue
            rid = reply.replier_id
            zid = str(rid.zid) if rid is not None else f"{UNATTRIBUTED}{len(good) + len(bad)}"
            if isinstance(answer, zenoh.Sample):
                good[zid] = answer
                bad.pop(zid, None)
            elif zid not in good:
                bad[zid] = answer
        return good, bad

    def status(self) -> list[Status]:
        """``Status`` of every replica that answers within the timeout."""
        self._ready()
        params = "encoding=json" if self.encoding == codec.JSON else ""
        out = []
        try:
            replies = self.session.get(
                _selector(self.keys.status, params),
                timeout=self.timeout,
                # replicas reply on one key; the default consolidation would keep one
                consolidation=zenoh.ConsolidationMode.NONE,
            )
            for reply in replies:
                if reply.ok is not None:
                    out.append(decode_reply(Status, reply.ok))
        except zenoh.ZError:
            self._guard.check()  # closed by another thread meanwhile: TransportError
            raise
        self._guard.check()  # its session closed under it: the replies stopped, not the replicas
        return out

    # --- writes ------------------------------------------------------------------------

    def _publisher(self, key: str) -> Any:
        """The publisher of ``key`` (``PublisherPool.get``), once the replicas are known."""
        self._ready()  # the first put waits for the replicas (not under the pool's lock)
        return self._publishers.get(key)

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
            key = self.keys.observation(name)
            pub = self._publisher(key)
            for obs in group:  # one sample each, so the per-key cache holds the window
                self._put(pub, _encode(obs, self.encoding))
        return len(items)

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


@dataclass(eq=False)
class _Round:
    """One query round: its remaining keys, and the hedges in flight."""

    todo: list[str]
    payload: bytes | None
    params: str
    deadline: float
    due: float
    """When the hedger asks the next key."""
    token: zenoh.CancellationToken = field(default_factory=zenoh.CancellationToken)
    """Cancels the wait on the first key (a hedge won)."""
    inbox: queue.Queue[tuple[str, zenoh.Reply | None]] | None = None
    """Replies of the hedges (made with the first hedge: most rounds have none)."""
    pending: set[str] = field(default_factory=set)
    answered: set[str] = field(default_factory=set)
    won: zenoh.Sample | TubecastError | None = None
    won_key: str = ""
    """A hedge's good reply, or its error that no retry would change."""
    sending: int = 0
    """Hedges the hedger thread is sending right now (outside its lock)."""


def _obstacle_key(key: Callable[[str], str], obstacle: str) -> str:
    """``key(obstacle)``; an id that is not one is ``InvalidRequest``, as the service says."""
    try:
        return key(obstacle)
    except ValueError as e:
        raise errors.InvalidRequest(f"obstacle: {e}", details={"obstacle": obstacle}) from None


def _selector(key: str, params: str) -> str:
    return f"{key}?{params}" if params else key


def _unclaim(r: _Round, key: str) -> None:
    """``key`` of ``r`` was not asked after all: it is next again."""
    r.pending.discard(key)
    r.todo.insert(0, key)


def _readiness(guard: Guard, replicas: ReplicaSet, discovery_s: float) -> Callable[[], None]:
    """What a call checks first: ``TransportError`` once the client or its session is
    closed; the first time, a wait (up to ``discovery_s``) for the replicas' tokens. It
    refers to no client, so the client holds it without a reference cycle."""

    def ready() -> None:
        guard.check()
        replicas.settle(discovery_s, guard.closing)

    return ready
