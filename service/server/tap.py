"""Some of a replica's checks, published with their results for ``tubecast view``.

Off unless ``--publish-checks`` asks for it. At most that many checks a second
are put, after their reply, each as the request's and the result's bytes as
they were (nothing is encoded again), dropped by zenoh rather than queued when
the link is congested.
"""

from __future__ import annotations

import logging
import time
from typing import Any

import msgpack
import zenoh

from tubecast.schemas import Keys

from ..metrics import Throttle

log = logging.getLogger("tubecast.server")


class CheckTap:
    """Publishes up to ``rate`` checks a second on ``keys.checks``."""

    def __init__(self, session: zenoh.Session, keys: Keys, replica: str, rate: float) -> None:
        self.replica = replica
        self.every = 1.0 / rate
        self._next = 0.0
        self._warned = Throttle(10.0)
        self._publisher: Any = session.declare_publisher(
            keys.checks, congestion_control=zenoh.CongestionControl.DROP
        )

    def __call__(self, request: bytes, request_encoding: str, result: bytes, encoding: str) -> None:
        """One answered check; published when its turn has come (called by one worker at a
        time per lane, so the turn needs no lock)."""
        now = time.monotonic()
        if now < self._next:
            return
        self._next = now + self.every
        try:
            self._publisher.put(
                msgpack.packb(
                    {
                        "replica": self.replica,
                        "at": time.time(),
                        "request": request,
                        "request_encoding": request_encoding,
                        "result": result,
                        "result_encoding": encoding,
                    }
                )
            )
        except Exception as e:  # the check was answered; its copy for a view may be lost
            suffix = self._warned("tap")
            if suffix is not None:
                log.warning("could not publish a check: %s%s", e, suffix)

    def close(self) -> None:
        self._publisher.undeclare()
