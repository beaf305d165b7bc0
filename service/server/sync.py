"""State sync between replicas: a starting replica merges its live peers' windows.

Advanced subscribers already ask the publishers' caches for history (what
``Client.observe`` published); a sync asks the peers for their windows, which
also covers what plain puts and acknowledged ingests delivered to them. A
replica that served checks without its peers' windows would answer "safe" for
obstacles it had not heard of, so it refuses checks until a sync completes
(docs/reliability.md).
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Any

import zenoh

from tubecast.schemas import Keys, codec

from ..metrics import Metrics
from ..predictor import Predictor
from .config import RETRY_S, SYNC_CAP_S, ServerConfig

log = logging.getLogger("tubecast.server")


class StateSync:
    """Whether this replica has synced, the running totals of its sync rounds, and the
    rounds themselves: the first before checks are served, then one each time peers
    appear and at the ``catch_up`` times."""

    def __init__(
        self,
        session: zenoh.Session,
        keys: Keys,
        replica: str,
        predictor: Predictor,
        config: ServerConfig,
        metrics: Metrics,
        stop: threading.Event,
    ) -> None:
        self.session = session
        self.keys = keys
        self.replica = replica
        self.predictor = predictor
        self.config = config
        self.metrics = metrics
        self.stop = stop
        self.synced = False
        self.report: dict[str, int] = {}
        """Totals over every round, by field of ``round``'s report."""
        self._peer_appeared = threading.Event()

    def wake(self) -> None:
        """End a wait of ``loop`` now (a peer appeared, or the server stops)."""
        self._peer_appeared.set()

    def on_peer(self, sample: zenoh.Sample) -> None:
        """A replica's liveliness token came or went."""
        try:
            zid = self.keys.parse_replica(str(sample.key_expr))
        except ValueError:
            return
        if zid == self.replica:
            return
        # a peer that appears brings data; one that leaves matters only to a replica still
        # waiting for a complete sync (it may have been the peer it waited for)
        if sample.kind == zenoh.SampleKind.PUT or not self.synced:
            self._peer_appeared.set()

    def first(self) -> None:
        """Sync before serving checks, retrying while live peers exist and none completed.

        After ``sync_wait`` the replica serves anyway, says so, and refuses
        every check until a later sync succeeds.
        """
        deadline = time.monotonic() + self.config.sync_wait
        pause = 0.25
        while True:
            report = self.round()
            self._count(report)
            if complete(report):
                self.synced = True
                return
            left = deadline - time.monotonic()
            if self.stop.is_set() or left <= 0:
                break
            log.warning(
                "no live peer completed a state sync (%d live, %d failed): retrying in %.2g s",
                report["expected"], report["failed"], min(pause, left),
            )  # fmt: skip
            self.stop.wait(min(pause, left))
            pause = min(2 * pause, 2.0)
        log.warning(
            "serving without a state sync after %g s: every check is refused until a "
            "sync succeeds (status: synced false)",
            self.config.sync_wait,
        )

    def loop(self) -> None:
        """Sync again each time peers appear (several at once: one sync), at the
        ``catch_up`` times after start, and, while unsynced, at doubling pauses."""
        start = time.monotonic()
        due = sorted(self.config.catch_up)
        retry = RETRY_S[0]
        while True:
            wait = max(0.0, start + due[0] - time.monotonic()) if due else None
            if not self.synced:  # keep trying: a replica alone now must not refuse for ever
                wait = retry if wait is None else min(wait, retry)
            appeared = self._peer_appeared.wait(wait)  # stopping sets it too
            if self.stop.is_set():
                return
            if appeared:
                self.stop.wait(0.2)  # the peer's queryables come with its token
                self._peer_appeared.clear()
            elif due and time.monotonic() >= start + due[0]:
                due.pop(0)
            if not self.synced:
                retry = min(2 * retry, RETRY_S[1])
            if self.stop.is_set():
                return
            try:
                report = self.round()
            except Exception:  # a bug or a hostile peer: this thread must keep syncing
                log.exception("state sync round failed")
                continue
            self.metrics.inc("sync.rounds")
            self._count(report)
            if complete(report) and not self.synced:
                log.info("synced now: checks of every obstacle are answered again")
                self.synced = True

    def _count(self, report: dict[str, int]) -> None:
        for key, value in report.items():
            self.report[key] = self.report.get(key, 0) + value

    def _ours(self, obstacles: Any) -> Any:
        """A peer's obstacles this replica holds: on a sharded one, those its shards (and
        their halo) admit; the peers of other shards answer the same query."""
        region = self.predictor.region
        if region is None or region.everything or not isinstance(obstacles, dict):
            return obstacles
        return {k: v for k, v in obstacles.items() if region.keeps(v)}

    def _collect(self, selector: str) -> list[zenoh.Reply]:
        """Every peer's reply to a ``state`` query. A peer streams its state in parts, so
        this waits while parts keep coming, until ``sync_timeout`` passes with none (a
        hung peer) or every peer is done, and at most ``SYNC_CAP_S`` in all: a large
        state takes as long as it takes, a silent peer costs ``sync_timeout``."""
        got: list[zenoh.Reply] = []
        ended = threading.Event()
        news = threading.Condition()

        def on_reply(reply: zenoh.Reply) -> None:
            with news:
                got.append(reply)
                news.notify()

        def on_end() -> None:
            with news:
                ended.set()
                news.notify()

        self.session.get(
            selector,
            zenoh.handlers.Callback(on_reply, on_end),
            timeout=SYNC_CAP_S,
            consolidation=zenoh.ConsolidationMode.NONE,
            allowed_destination=zenoh.Locality.REMOTE,  # not its own state
        )
        with news:
            while not ended.is_set():
                seen = len(got)
                news.wait(self.config.sync_timeout)
                if len(got) == seen and not ended.is_set():
                    break  # silence: what came is what there is
            return list(got)

    def live_peers(self) -> set[str]:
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
        found.discard(self.replica)
        return found

    def round(self) -> dict[str, int]:
        """Merge the ``state`` of live peer replicas into the store.

        A peer sends its state in parts (``STATE_ROWS`` rows each); it counts in
        ``peers`` when every part arrived. ``expected`` counts the live tokens.
        """
        report = {
            "expected": 0, "peers": 0, "unsynced_peers": 0, "observations": 0,
            "intentions": 0, "failed": 0, "refused": 0,
        }  # fmt: skip
        store = self.predictor.store
        refusals = store.refusals
        try:
            expected = self.live_peers()
            region = self.predictor.region
            # a sharded replica asks only for what its tiles and halo hold
            wanted = region.parameters if region is not None and not region.everything else ""
            replies = self._collect(f"{self.keys.state}?{wanted}" if wanted else self.keys.state)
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
                log.warning("a peer's state reply is an error: %s", error_text(reply.err))
                continue
            try:
                data = codec.loads(
                    reply.ok.payload.to_bytes(), codec.media_type(reply.ok.encoding), cap=None
                )
                replica = str(data.get("replica"))
                part, count = data.get("part", 0), data.get("parts", 1)
                if not (_index(part) and _index(count)):  # a list part would end the sync
                    raise ValueError(f"expected integer part and parts, got {part!r}, {count!r}")
                got = store.absorb(self._ours(data.get("obstacles", {})))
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
        report["refused"] = store.refusals - refusals
        if report["refused"]:  # checks of every known obstacle say so too (store.refused)
            log.warning(
                "the obstacle cap (%d) refused %d obstacle(s) of the peers' state",
                store.config.max_obstacles,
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
        done = {r for r, (n, seen) in whole.items() if _whole(n, seen)}
        if expected and not report["failed"] and not report["peers"] and expected <= done:
            report["unsynced_peers"] = len(done)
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


def complete(report: dict[str, int]) -> bool:
    """Whether a sync round leaves nothing to wait for: a synced peer sent all of its
    state, every live peer did though none is synced, or there is no peer (no live token,
    no reply)."""
    if report["peers"] or report["unsynced_peers"]:
        return True
    return not (report["expected"] or report["failed"])


def _index(x: Any) -> bool:
    """A part number or count as a peer must send it: a non-negative int (not a bool)."""
    return type(x) is int and x >= 0


def _whole(count: int, seen: set[int]) -> bool:
    """Whether parts ``seen`` are each of the ``count`` a peer announced (a count alone
    would let parts 0 and 5 of 2 pass; the length test first keeps a huge ``count``
    cheap). ``round`` takes only counts and parts that pass ``_index``."""
    return 0 < count <= len(seen) and seen >= set(range(count))


def error_text(err: zenoh.ReplyError | None) -> str:
    """What an error reply says, for a log line."""
    if err is None:
        return "(none)"
    try:
        data = codec.loads(err.payload.to_bytes(), codec.media_type(err.encoding))
        return f"{data.get('code')}: {data.get('message')}"
    except Exception:
        return repr(err.payload.to_bytes()[:200])
