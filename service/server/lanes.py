"""Admission and lanes: queries are enqueued by zenoh's callback and answered by workers.

zenoh calls a queryable's callback on its dispatch thread, serially; so the
callback only admits a query into a bounded lane and returns. A full lane is
answered ``overloaded`` at once, and so is a query that waited in its lane
longer than ``max_wait``, instead of computing what nobody awaits.

One check worker is the default: the check kernel releases the GIL but the
Python around it does not, so on a small machine more workers contend for the
GIL and cost CPU per check (docs/performance.md).
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable
from typing import get_args

import zenoh

from tubecast.schemas import Error, Internal, Overloaded, TubecastError, codec
from tubecast.schemas import errors as codes

from ..metrics import Metrics, Throttle
from . import selectors
from .routes import LaneName, Route

log = logging.getLogger("tubecast.server")

Item = tuple[zenoh.Query, Route, float] | None
"""A query, its route and when it was admitted (``perf_counter``); None ends a worker."""


class Lanes:
    """The bounded queues of one replica and the workers that answer them."""

    NAMES: tuple[LaneName, ...] = get_args(LaneName)

    def __init__(self, metrics: Metrics, replica: str, size: int, max_wait: float | None) -> None:
        self.metrics = metrics
        self.replica = replica
        self.max_wait = max_wait
        self.queues: dict[str, queue.Queue[Item]] = {n: queue.Queue(size) for n in self.NAMES}
        self.warned = Throttle(10.0)
        self._workers: list[tuple[threading.Thread, queue.Queue[Item]]] = []

    def start(self, check_workers: int) -> None:
        """Start ``check_workers`` threads on the check lane and one on each other lane."""
        lanes = [self.queues["check"]] * max(1, check_workers)
        lanes += [self.queues["data"], self.queues["admin"]]
        for lane in lanes:
            t = threading.Thread(target=self._work, args=(lane,), name="tubecast-worker")
            t.daemon = True
            t.start()
            self._workers.append((t, lane))

    def stop(self, deadline: float) -> None:
        """Let the workers answer what is queued, then end them, by ``deadline``
        (``time.monotonic``); a worker still busy then is a daemon and is left."""
        for _, lane in self._workers:
            try:  # a full lane: its workers are daemons, the deadline still holds
                lane.put(None, timeout=max(0.0, deadline - time.monotonic()))
            except queue.Full:
                pass
        for t, _ in self._workers:
            t.join(max(0.0, deadline - time.monotonic()))

    def depths(self) -> dict[str, int]:
        """Queries waiting in each lane now."""
        return {name: q.qsize() for name, q in self.queues.items()}

    @property
    def running(self) -> bool:
        """Whether any worker thread is alive."""
        return any(t.is_alive() for t, _ in self._workers)

    def admit(self, route: Route) -> Callable[[zenoh.Query], None]:
        """The callback zenoh calls with each query of ``route``'s queryable."""
        declared = zenoh.KeyExpr(route.key)
        lane = self.queues[route.lane]

        def on_query(query: zenoh.Query) -> None:
            if "*" in str(query.key_expr) and not declared.includes(query.key_expr):
                # a wildcard query is answered only by a queryable whose key includes it
                # (docs/protocol.md#keys): tubecast/@v1/** must not reach check, ingest,
                # state or the tubes past an ACL written for their key expressions
                self.metrics.inc("queries.wildcard_ignored")
                with query:
                    if "*" in route.key:  # the tube queryable says why; the others stay silent
                        enc = codec.media_type(query.encoding)
                        message = (
                            f"a wildcard query must be within {route.key}, got {query.key_expr}"
                        )
                        query.reply_err(
                            codec.encode(Error(code=codes.INVALID_REQUEST, message=message), enc),
                            encoding=enc,
                        )
                    return
            try:  # on admission, not once it has waited: a full lane of big payloads holds GBs
                codec.check_size(0 if query.payload is None else len(query.payload))
            except TubecastError as e:
                with query:
                    self.refuse(query, e, selectors.reply_encoding(query))
                return
            try:
                lane.put_nowait((query, route, time.perf_counter()))
            except queue.Full:
                with query:
                    self.overloaded(query, f"replica {self.replica} has a full queue")

        return on_query

    def overloaded(self, query: zenoh.Query, message: str) -> None:
        """Answer ``overloaded`` (the query's context is the caller's), and say so in the log
        now and then."""
        self.refuse(query, Overloaded(message), codec.media_type(query.encoding))
        suffix = self.warned("overloaded")
        if suffix is not None:
            log.warning("overloaded: %s (%s)%s", message, query.key_expr, suffix)

    def refuse(self, query: zenoh.Query, e: TubecastError, enc: str) -> None:
        """Answer a coded error, counted by its code."""
        self.metrics.inc(f"errors.{e.code}")
        query.reply_err(
            codec.encode(Error(code=e.code, message=e.message, details=e.details), enc),
            encoding=enc,
        )

    def _work(self, lane: queue.Queue[Item]) -> None:
        while True:
            item = lane.get()
            if item is None:
                return
            query, route, enqueued = item
            key = "?"
            try:
                key = str(query.key_expr)
                with query:
                    self._answer(query, route, enqueued)
            except Exception:  # e.g. replying to a query whose caller is gone: keep the worker
                self.metrics.inc("replies.failed")
                log.warning("could not answer %s", key, exc_info=True)

    def _answer(self, query: zenoh.Query, route: Route, enqueued: float) -> None:
        started = time.perf_counter()
        if route.timed:
            self.metrics.observe(wait=started - enqueued)
        if self.max_wait is not None and started - enqueued > self.max_wait:
            waited = started - enqueued  # its caller has likely gone
            self.overloaded(query, f"waited {waited:.1f} s in the queue of replica {self.replica}")
            return
        enc = selectors.reply_encoding(query)
        try:
            if route.parameters is not None:
                selectors.check_parameters(query, route.name, route.parameters)
            payload, extra = route.handler(query, enc)
        except TubecastError as e:
            self.refuse(query, e, enc)
            return
        except Exception as e:  # a bug: answer it, log it, keep serving
            log.exception("internal error on %s", query.key_expr)
            self.refuse(query, Internal(f"{type(e).__name__}: {e}"), enc)
            return
        handled = time.perf_counter()
        if payload is not None:
            query.reply(str(query.key_expr), payload, encoding=enc)
        for key, data in extra:
            if isinstance(data, TubecastError):
                self.refuse(query, data, enc)
            else:
                query.reply(key, data, encoding=enc)
        if route.timed:
            self.metrics.observe(reply=time.perf_counter() - handled)
