"""``Server``: serves one ``Predictor`` on one zenoh session, from start to stop.

It declares the routes of one explicit table (``Server.routes``), in two
steps: ingest, status and state before the first state sync (acknowledged
writes must reach this replica while it syncs, an operator sees it syncing,
and peers starting with it sync from it), the check and tube routes after.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Any

import zenoh

from tubecast.schemas import Keys, Status

from ..metrics import Metrics
from ..predictor import Predictor
from . import maintenance
from .config import COUNTERS, ServerConfig
from .handlers import Handlers
from .lanes import Lanes
from .puts import Puts
from .routes import Route
from .sync import StateSync
from .tap import CheckTap

log = logging.getLogger("tubecast.server")

OTHER_VERSIONS = ("@v0", "@v2", "@v3")
"""Neighbouring protocol versions, each answered ``unsupported_version``: verbatim chunks
match only themselves, so an outdated or newer client learns why nobody speaks its version."""


class Server:
    """Serves one ``Predictor`` on one zenoh session; ``start()``/``stop()`` or ``with``.

    ``lanes`` is the admission seam: the ``Lanes`` class (or a subclass) this server
    builds its lanes with.
    """

    def __init__(
        self,
        predictor: Predictor,
        session: zenoh.Session,
        config: ServerConfig | None = None,
        lanes: type[Lanes] = Lanes,
    ) -> None:
        self.predictor = predictor
        self.session = session
        self.config = config or ServerConfig()
        self.keys = Keys(self.config.namespace)
        self.zid = str(session.info.zid())
        self.metrics = Metrics()
        for name in COUNTERS:  # every key from the start: a dashboard sees 0, not a gap
            self.metrics.inc(name, 0)
        self.lanes = lanes(self.metrics, self.zid, self.config.queue_size, self.config.max_wait)
        self._stop = threading.Event()
        self.sync = StateSync(
            session, self.keys, self.zid, predictor, self.config, self.metrics, self._stop
        )
        self.handlers = Handlers(predictor, self.keys, self.metrics, self.sync)
        self.puts = Puts(predictor, self.keys, self.metrics)
        self._declared: list[tuple[Any, threading.Event]] = []
        """Queryables, each with the event its drop callback sets."""
        self._subscribers: list[Any] = []
        self._token: Any = None
        self._shard_tokens: list[Any] = []
        self._tap: CheckTap | None = None
        self._life = threading.Lock()
        """Held while ``start`` declares its routes, so a ``stop`` meanwhile waits for them."""
        self._stopped = False

    @property
    def synced(self) -> bool:
        """Whether a state sync completed (until then every check is refused)."""
        return self.sync.synced

    @property
    def sync_report(self) -> dict[str, int]:
        """Totals of every sync round so far."""
        return self.sync.report

    def status(self) -> Status:
        """This replica's ``Status``, as its ``status`` key answers it."""
        return self.handlers.status()

    def routes(self) -> tuple[list[Route], list[Route]]:
        """The route table: the routes declared before the first sync, and those after."""
        k, h = self.keys, self.handlers
        early = [
            Route("ingest", k.ingest, h.ingest, "data"),
            Route("status", k.status, h.status_reply, "admin", parameters=("encoding",)),
            Route(
                "state",
                k.state,
                h.state,
                "admin",
                parameters=("encoding", "tiling", "shards", "halo"),
            ),
        ]
        tube = ("until", "kappa", "confidence", "encoding")
        serving = [
            Route("tube", k.all_tubes, h.tube, "data", parameters=tube),
            Route("check", k.check, h.check, "check", complete=True, timed=True),
            Route("check", k.replica_check(self.zid), h.check, "check", timed=True),
        ]
        region = self.predictor.region
        for prefix in region.prefixes if region is not None else ():
            early.append(Route("ingest", k.shard_ingest(prefix), h.ingest, "data"))
            serving.append(
                Route(
                    "check", k.shard_check(prefix), h.shard_check(prefix), "check",
                    complete=True, timed=True,
                )
            )  # fmt: skip
        for other in OTHER_VERSIONS:
            key = f"{self.config.namespace}/{other}/**"
            serving.append(Route("unsupported", key, h.unsupported, "data", parameters=None))
        return early, serving

    # --- lifecycle --------------------------------------------------------------

    def __enter__(self) -> Server:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def start(self) -> None:
        """Declare the early routes, sync from the peers, then serve checks."""
        early, serving = self.routes()
        with self._life:  # a stop() meanwhile waits, then releases all of it
            if self._stopped:
                return
            self._subscribers = self.puts.declare(self.session, self.config.history)
            self.lanes.start(self.config.workers)
            for route in early:
                self._declare(route)
        self.sync.first()
        with self._life:  # stop() waits for this block, then undeclares all it declared
            if self._stop.is_set():
                log.info("stopped while syncing: replica %s never served checks", self.zid)
                return
            self._serve(serving)

    def _serve(self, serving: list[Route]) -> None:
        """Declare the check routes, the token and the background threads (``start``)."""
        if self.config.publish_checks > 0:
            self._tap = CheckTap(self.session, self.keys, self.zid, self.config.publish_checks)
            self.handlers.tap = self._tap
        for route in serving:
            self._declare(route)
        liveliness = self.session.liveliness()
        self._token = liveliness.declare_token(self.keys.replica(self.zid))
        region = self.predictor.region
        if region is not None:  # one token per prefix, carrying the layout
            self._shard_tokens = [
                liveliness.declare_token(
                    self.keys.shard_token(p, self.zid, str(region.tiling), region.halo)
                )
                for p in region.prefixes
            ]
        # a peer that appears later (this replica restarted with nobody reachable to sync
        # from, or a partition healed) is synced from then: else checks here miss its data;
        # one that leaves may have been the one an unsynced replica waited for
        self._subscribers.append(
            liveliness.declare_subscriber(self.keys.all_replicas, self.sync.on_peer, history=False)
        )
        p, m, stop = self.predictor, self.metrics, self._stop
        loops: list[tuple[str, Any, tuple[Any, ...]]] = [
            ("resync", self.sync.loop, ()),
            ("evict", maintenance.evict, (stop, p, self.config.evict_every)),
            ("fit", maintenance.refit, (stop, p, m)),
        ]
        if p.calibrator is not None:
            p.calibrate_inline = False  # here, on its own thread
            loops.append(("calibrate", maintenance.calibrate, (stop, p, m)))
        for name, target, args in loops:
            threading.Thread(target=target, args=args, name=f"tubecast-{name}", daemon=True).start()
        log.info("serving namespace %r as replica %s", self.config.namespace, self.zid)

    def request_stop(self) -> None:
        """Ask a starting or running server to stop: sets flags only (a signal handler may
        call it); ``start`` then declares nothing more, and ``stop`` releases the rest."""
        self._stop.set()
        self.sync.wake()  # the resync thread ends

    def stop(self, timeout: float = 5.0) -> None:
        """Stop taking queries, answer those already queued, then release zenoh entities."""
        with self._life:
            if self._stopped:
                return
            self._stopped = True
            self.request_stop()
        if self._token is not None:
            self._token.undeclare()
        for token in self._shard_tokens:
            token.undeclare()
        for q, _ in self._declared:
            q.undeclare()
        deadline = time.monotonic() + timeout
        # undeclare returns before zenoh's last calls of on_query: a query put in a lane
        # after its end marker would never be answered (its caller waits out the timeout)
        for _, dropped in self._declared:
            dropped.wait(max(0.0, deadline - time.monotonic()))
        self.lanes.stop(deadline)
        for s in self._subscribers:
            s.undeclare()
        if self._tap is not None:
            self._tap.close()
        log.info("stopped replica %s", self.zid)

    def _declare(self, route: Route) -> None:
        """A queryable on ``route.key`` whose queries its lane's workers answer."""
        dropped = threading.Event()  # zenoh is done calling on_query: see stop()
        # on zenoh's dispatch thread (the default), not its network thread, where waiting
        # for the GIL costs every query more CPU (docs/performance.md)
        callback = zenoh.handlers.Callback(self.lanes.admit(route), dropped.set)
        queryable = self.session.declare_queryable(route.key, callback, complete=route.complete)
        self._declared.append((queryable, dropped))
