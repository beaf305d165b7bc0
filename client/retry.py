"""The retry budget of one call: how many tries, how long in all, and what silence means."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import TypeVar

from tubecast.schemas import NoReplica, Timeout, TubecastError

T = TypeVar("T")


class RetryBudget:
    """Up to ``retries + 1`` tries of ``timeout`` s each, within ``timeout × (retries + 1)``
    in all, with backoff between them. ``check()`` raises once the client is closed, and
    ``closing`` ends a backoff early; ``where`` (appended to "no service answered")
    says where the client looks."""

    def __init__(
        self,
        timeout: float,
        retries: int,
        closing: threading.Event,
        check: Callable[[], None],
        where: str = "",
    ) -> None:
        self.timeout = timeout
        self.retries = retries
        self._closing = closing
        self._check = check
        self._where = where

    def run(
        self,
        once: Callable[[float], T | TubecastError | None],
        asked: Callable[[], str],
        retryable: Callable[[TubecastError], bool],
        tries: int | None = None,
        silence: Callable[[], T] | None = None,
    ) -> T:
        """``once(deadline)`` up to ``tries`` times (``retries + 1`` unless given): it
        returns an answer, an error (raised unless ``retryable``; the last one is raised
        when the tries run out) or None (silence: ``silence()`` when given, else
        ``Timeout`` past the deadline, else ``NoReplica``). ``asked()`` names the keys
        asked, for those errors."""
        tries = self.retries + 1 if tries is None else tries
        budget = self.timeout * tries
        deadline = time.monotonic() + budget
        last: TubecastError | None = None
        for attempt in range(tries):
            if attempt:  # closed meanwhile, also when its session was given and stays open
                self._check()
            outcome = once(deadline)
            if isinstance(outcome, TubecastError):
                if not retryable(outcome):
                    raise outcome
                last = outcome
            elif outcome is not None:
                return outcome
            left = deadline - time.monotonic()
            if attempt == tries - 1 or left <= 0:  # no sleep after the last try
                break
            self._closing.wait(min(0.05 * 2 ** (attempt + 1), 0.5, left))  # close() ends it
        self._check()  # closed by another thread: the silence was not the replicas'
        if last is not None:
            raise last
        if silence is not None:
            return silence()
        if time.monotonic() >= deadline:
            raise Timeout(
                f"no reply from {asked()} within {budget:g} s "
                f"({tries} tries of up to {self.timeout:g} s)"
            )
        raise NoReplica(
            f"no tubecast service answered on {asked()}{self._where}: is one running there?"
        )
