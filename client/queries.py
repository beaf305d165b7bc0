"""The one path every query takes: tries within a retry budget, each a hedged round.

A ``Query`` says what to ask (keys, payload, parameters), whether one answer or
every replica's is wanted, what the replies mean (``decide``), and which errors are
worth another try. ``Queries.ask`` runs it: each try asks the keys known then, in one
round (``Hedger``), and ``decide`` turns its ``Replies`` into an answer, an error or
silence; ``RetryBudget`` tries again or gives up.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Generic, TypeVar

import zenoh

from tubecast.schemas import TubecastError, errors

from .hedging import Hedger
from .replies import Replies
from .retry import RetryBudget

T = TypeVar("T")


def retry_overloaded(e: TubecastError) -> bool:
    """Retry what the service says is worth retrying (``RETRYABLE_CODES``)."""
    return e.code in errors.RETRYABLE_CODES


@dataclass(frozen=True)
class Query(Generic[T]):
    """What one call asks, and how to read the replies."""

    keys: Callable[[], Sequence[str]]
    """The keys to ask, in order, read again at each try: a replica that came up during
    the first try's timeout, or the rest after a crash, is asked at once. A second key
    is a hedge."""
    decide: Callable[[Replies], T | TubecastError | None]
    """The answer the round's replies give, an error, or None (silence)."""
    payload: bytes | None = None
    params: str = ""
    every: bool = False
    """Every replica's reply, on one key, rather than the first good one."""
    retryable: Callable[[TubecastError], bool] = retry_overloaded
    """Whether an error ``decide`` returns is worth another try (else it is raised)."""
    tries: int | None = None
    """Tries in all; the client's ``retries + 1`` unless given."""
    silence: Callable[[], T] | None = None
    """The answer when no try got one; unless given, silence is ``Timeout`` or
    ``NoReplica``."""


class Queries:
    """Runs ``Query``s: ``ready()`` before the first try (closed? replicas discovered?),
    ``check()`` whenever a closing client may explain what happened."""

    def __init__(
        self,
        hedger: Hedger,
        budget: RetryBudget,
        ready: Callable[[], None],
        check: Callable[[], None],
    ) -> None:
        self._hedger = hedger
        self._budget = budget
        self._ready = ready
        self._check = check

    def ask(self, query: Query[T]) -> T:
        """The answer to ``query``, or the error that ends its tries."""
        self._ready()
        asked: list[str] = []

        def once(deadline: float) -> T | TubecastError | None:
            keys = query.keys()
            asked.extend(k for k in keys if k not in asked)
            replies = Replies(query.every)
            try:
                self._hedger.round(keys, query.payload, query.params, deadline, replies)
            except zenoh.ZError:
                self._check()  # closed by another thread while this query was out
                raise
            if query.every:  # a closing session ends the replies: not every replica's
                self._check()
            return query.decide(replies)

        return self._budget.run(
            once, lambda: ", ".join(asked), query.retryable, query.tries, query.silence
        )


def at(key: str) -> Callable[[], Sequence[str]]:
    """``Query.keys`` for one fixed key."""
    keys = (key,)
    return lambda: keys
