"""One query round over a list of keys, hedged: the next key is asked while one is silent.

The first key is asked at once; when it has not answered within ``hedge_after`` the
next is asked too, and so on, so a hung replica costs ``hedge_after``, not the whole
timeout. A round with one key is a plain query. What the replies mean, and when they
settle the round, is ``Replies``'s to say.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import zenoh

from .replies import Answer, Replies, answer_of

log = logging.getLogger("tubecast.client")


@dataclass(eq=False)
class Round:
    """One query round: its remaining keys, and the hedges in flight."""

    todo: list[str]
    payload: bytes | None
    params: str
    deadline: float
    due: float
    """When the hedger asks the next key."""
    replies: Replies
    token: zenoh.CancellationToken = field(default_factory=zenoh.CancellationToken)
    """Cancels the wait on the first key (a hedge settled the round)."""
    inbox: queue.Queue[tuple[str, zenoh.Reply | None]] | None = None
    """Replies of the hedges (made with the first hedge: most rounds have none)."""
    pending: set[str] = field(default_factory=set)
    answered: set[str] = field(default_factory=set)
    won: Answer | None = None
    won_key: str = ""
    """A hedge's answer that settles the round, and its key."""
    sending: int = 0
    """Hedges the hedger thread is sending right now (outside its lock)."""


def selector(key: str, params: str) -> str:
    return f"{key}?{params}" if params else key


def unclaim(r: Round, key: str) -> None:
    """``key`` of ``r`` was not asked after all: it is next again."""
    r.pending.discard(key)
    r.todo.insert(0, key)


class Hedger:
    """Runs query rounds on ``session``; a thread of its own launches the hedges of rounds
    whose first key stays silent. ``silent(key)`` and ``answered(key)`` hear how each key
    did (the replicas' suspicion); once ``closing`` is set no hedge is sent."""

    def __init__(
        self,
        session: zenoh.Session,
        encoding: str,
        timeout: float,
        hedge_after: float,
        closing: threading.Event,
        silent: Callable[[str], None],
        answered: Callable[[str], None],
    ) -> None:
        self._session = session
        self._encoding = zenoh.Encoding(encoding)
        self._timeout = timeout
        self.hedge_after = hedge_after
        self._closing = closing
        self._silent = silent
        self._answered = answered
        self._lock = threading.Lock()
        self._cv = threading.Condition(self._lock)
        self._rounds: set[Round] = set()
        self._thread: threading.Thread | None = None

    def join(self, timeout: float) -> None:
        """Wait for the hedger thread, once ``closing`` is set, to end."""
        with self._lock:
            thread = self._thread
        if thread is not None:
            thread.join(timeout)

    def round(
        self,
        keys: Sequence[str],
        payload: bytes | None,
        params: str,
        deadline: float,
        replies: Replies,
    ) -> Replies:
        """One round over ``keys``, its replies recorded in ``replies`` (returned).

        The first key is asked on zenoh's own channel, so no Python callback runs per
        reply in the common case. While it is silent the hedger thread asks the next
        keys; a hedge that settles the round ends the wait on the first key (its
        cancellation token).
        """
        now = time.monotonic()
        r = Round(list(keys[1:]), payload, params, deadline, now + self.hedge_after, replies)
        channel = self._session.get(
            selector(keys[0], params), cancellation_token=r.token, **self._get_args(r)
        )
        watched = bool(r.todo)
        if watched:  # only now: a hedge must not cancel a query not yet asked
            self._watch(r)
        replied = False
        try:
            for reply in channel:
                answer = answer_of(reply)
                if answer is None:
                    continue
                replied = True
                if isinstance(answer, zenoh.Sample):
                    self._answered(keys[0])
                if replies.add(reply, answer):
                    return replies
        finally:
            if watched:
                self._unwatch(r)
        if not replied:  # silent until a hedge settled the round, or the timeout
            self._silent(keys[0])
        if r.won is not None:
            self._answered(r.won_key)
            replies.settle(r.won)
            return replies
        self._finish(r)
        return replies

    def _get_args(self, r: Round) -> dict[str, Any]:
        kwargs: dict[str, Any] = {
            "timeout": max(0.01, min(self._timeout, r.deadline - time.monotonic()))
        }
        consolidation = r.replies.consolidation
        if consolidation is not None:
            kwargs["consolidation"] = consolidation
        if r.payload is not None:
            kwargs["payload"] = r.payload
            kwargs["encoding"] = self._encoding
        return kwargs

    def _claim(self, r: Round) -> tuple[str, zenoh.handlers.Callback]:
        """Take the next key of ``r`` and the handler its replies go through (to ``r.inbox``)."""
        key = r.todo.pop(0)
        if r.inbox is None:
            r.inbox = queue.Queue()
        inbox = r.inbox

        def on_reply(reply: zenoh.Reply) -> None:
            if r.won is None:
                answer = answer_of(reply)
                if r.replies.settles(answer):  # the first key's wait ends
                    r.won_key = key  # first: whoever sees ``won`` sees its key
                    r.won = answer
                    r.token.cancel()
            inbox.put((key, reply))

        def on_done() -> None:
            inbox.put((key, None))

        r.pending.add(key)
        # direct: the callbacks only enqueue, so a Python thread per query is not worth it
        return key, zenoh.handlers.Callback(on_reply, on_done, indirect=False)

    def _send(self, r: Round, key: str, handler: zenoh.handlers.Callback) -> None:
        self._session.get(selector(key, r.params), handler, **self._get_args(r))

    def _hedge_now(self, r: Round) -> None:
        """Ask the next key of ``r`` from the caller's thread; none once closing."""
        if self._closing.is_set():  # a given session stays open after close(): no more hedges
            r.todo.clear()
            return
        key, handler = self._claim(r)
        try:
            self._send(r, key, handler)
        except Exception:
            unclaim(r, key)
            raise

    def _finish(self, r: Round) -> None:
        """The rest of a round once its first key is done: the hedges, on this thread."""
        replies = r.replies
        if r.todo and not r.pending:
            self._hedge_now(r)
        while r.pending:
            wait = r.deadline - time.monotonic()
            if r.todo:
                wait = min(wait, self.hedge_after)
            assert r.inbox is not None  # made by the claim that filled r.pending
            try:
                key, reply = r.inbox.get(timeout=max(wait, 0.0))
            except queue.Empty:
                if r.todo and time.monotonic() < r.deadline:
                    self._hedge_now(r)
                    continue
                return
            if reply is None:  # that query is finished
                r.pending.discard(key)
                if key not in r.answered:
                    self._silent(key)
                if r.todo:  # silent, or refused as another replica may not: ask the next
                    self._hedge_now(r)
                continue
            answer = answer_of(reply)
            if answer is None:
                continue
            r.answered.add(key)
            if isinstance(answer, zenoh.Sample):
                self._answered(key)
            if replies.add(reply, answer):
                return

    def _watch(self, r: Round) -> None:
        with self._lock:
            self._rounds.add(r)
            if self._thread is None:
                self._thread = threading.Thread(
                    target=self._loop, name="tubecast-hedger", daemon=True
                )
                self._thread.start()

    def _unwatch(self, r: Round) -> None:
        """After this the hedger no longer touches ``r`` (it waits for a hedge being sent)."""
        with self._cv:
            self._rounds.discard(r)
            while r.sending:
                self._cv.wait()

    def _loop(self) -> None:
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
            due: list[tuple[Round, str, zenoh.handlers.Callback]] = []
            with self._lock:
                if not self._rounds:
                    idle += tick
                    if idle >= 5.0:
                        self._thread = None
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
                    with self._lock:
                        unclaim(r, key)
                finally:
                    with self._cv:
                        r.sending -= 1
                        self._cv.notify_all()
