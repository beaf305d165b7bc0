"""The route table's row: which key a queryable serves, and how its queries are handled."""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Literal

import zenoh

from tubecast.schemas import TubecastError

Extra = list[tuple[str, bytes | TubecastError]]
"""A handler's further replies: on a key, or an error (one obstacle of a wildcard tube)."""
Handler = Callable[
    [zenoh.Query, str], tuple[bytes | None, Iterable[tuple[str, bytes | TubecastError]]]
]
"""Answers one query in the reply encoding given: its main reply (or None) and the rest
(an iterable: a long answer is made part by part while the first parts go out)."""
LaneName = Literal["check", "data", "admin"]


@dataclass(frozen=True)
class Route:
    """One queryable: ``key`` answered by ``handler`` from ``lane``.

    Lanes keep kinds of work apart: a burst of checks never starves writes,
    and a burst of writes never starves health probes or a peer's sync.
    """

    name: str
    """What error messages call it (``tube``, ``check``, …)."""
    key: str
    handler: Handler
    lane: LaneName
    complete: bool = False
    """Declared complete: zenoh may send a BEST_MATCHING query to this one queryable."""
    parameters: tuple[str, ...] | None = ()
    """Selector parameters it takes; None: not checked (a neighbouring version's query is
    told ``unsupported_version`` whatever its parameters)."""
    timed: bool = False
    """Its queue wait and reply time go to the stage metrics (the check's)."""
