"""A sharded service as a client sees it: the tiling and the live shards (from the
replicas' shard tokens), where each write goes, and one answer from the shards' own
(docs/protocol.md#shards).

A check is asked of every live shard and merged: each obstacle appears once (its
freshest copy), and ``safe`` and the minima come from the copies taken. A part of the
square with no live replica makes a check fail with ``NoReplica``, never "safe" from
partial data.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import zenoh

from tubecast.schemas import (
    CheckRequest,
    CheckResult,
    InsufficientData,
    Intention,
    Keys,
    Observation,
    UnknownObstacle,
)
from tubecast.schemas.errors import NoReplica
from tubecast.schemas.tiling import Tiling, missing


@dataclass(frozen=True)
class Layout:
    """The tiling, the halo and each live shard's replicas, as the tokens say now."""

    tiling: Tiling
    halo: float
    shards: dict[str, tuple[str, ...]]
    """Quadkey prefix → zenoh ids of its live replicas."""

    def require(self, what: str) -> None:
        """``NoReplica`` when part of the square has no live replica."""
        gone = missing(list(self.shards))
        if gone:
            raise NoReplica(
                f"{what}: no live replica holds shard{'s' if len(gone) > 1 else ''} "
                f"{', '.join(repr(p) for p in gone)} of tiling {self.tiling}: an answer "
                "without it could miss an obstacle, and that is never 'safe'",
                details={"shards": gone},
            )

    def owner(self, xy: np.ndarray) -> list[str | None]:
        """(n, 2) positions → the live shard owning each (None: none live)."""
        out: list[str | None] = [None] * len(xy)
        for p in self.shards:
            for i in np.flatnonzero(self.tiling.under(p, xy)):
                out[i] = p
        return out

    def near(self, x: float, y: float) -> list[str]:
        """The live shards holding a position: its owner and those within their halo."""
        point = (x, y, x, y)
        return [p for p in self.shards if self.tiling.distance(p, point) <= self.halo]


class ShardMap:
    """The shard tokens alive in ``keys``'s namespace; one per client."""

    def __init__(self, keys: Keys) -> None:
        self.keys = keys
        self._lock = threading.Lock()
        self._tokens: dict[str, tuple[str, str, str, float]] = {}
        """Token key → (prefix, zid, tiling, halo)."""

    def subscribe(self, session: zenoh.Session) -> zenoh.Subscriber[Any]:
        """The liveliness subscriber that keeps this map up to date (``history``: with the
        tokens declared already)."""

        def on_token(sample: zenoh.Sample) -> None:
            key = str(sample.key_expr)
            try:
                parsed = self.keys.parse_shard_token(key)
            except ValueError:
                return
            with self._lock:
                if sample.kind == zenoh.SampleKind.DELETE:
                    self._tokens.pop(key, None)
                else:
                    self._tokens[key] = parsed

        return session.liveliness().declare_subscriber(
            self.keys.all_shard_tokens,
            zenoh.handlers.Callback(on_token, indirect=False),
            history=True,
        )

    def layout(self) -> Layout | None:
        """The service's layout now; None when no replica is sharded. Replicas that name
        another tiling than the most common one are left out (a misconfigured one)."""
        with self._lock:
            tokens = list(self._tokens.values())
        if not tokens:
            return None
        counts: dict[tuple[str, float], int] = {}
        for _, _, tiling, halo in tokens:
            counts[(tiling, halo)] = counts.get((tiling, halo), 0) + 1
        (tiling_text, halo), _ = max(counts.items(), key=lambda kv: (kv[1], kv[0]))
        shards: dict[str, set[str]] = {}
        for prefix, zid, tiling, h in tokens:
            if (tiling, h) == (tiling_text, halo):
                shards.setdefault(prefix, set()).add(zid)
        return Layout(
            Tiling.parse(tiling_text), halo, {p: tuple(sorted(z)) for p, z in shards.items()}
        )


def route(
    layout: Layout, observations: Sequence[Observation], intentions: Sequence[Intention]
) -> dict[str, tuple[list[int], list[int], list[int], list[int]]]:
    """Per live shard: (its owned observations, halo observations, owned intentions, halo
    intentions), as indices. An observation goes to its owner and to the shards whose halo
    holds it; an intention to every shard (it names no position of the obstacle now), owned
    by the first, so each item is counted once."""
    xy = np.array([o.position for o in observations], dtype=float).reshape(-1, 2)
    owners = layout.owner(xy)
    out: dict[str, tuple[list[int], list[int], list[int], list[int]]] = {
        p: ([], [], [], []) for p in layout.shards
    }
    for i, (o, owner) in enumerate(zip(observations, owners, strict=True)):
        if owner is None:
            raise NoReplica(
                f"observations.{i}: no live replica owns position {tuple(o.position)}",
                details={"index": i},
            )
        for p in layout.near(float(xy[i, 0]), float(xy[i, 1])):
            out[p][0 if p == owner else 1].append(i)
    first = min(out) if out else None
    for j in range(len(intentions)):
        for p in out:
            out[p][2 if p == first else 3].append(j)
    return {p: parts for p, parts in out.items() if any(parts)}


def merge_checks(request: CheckRequest, parts: Sequence[CheckResult]) -> CheckResult:
    """The shards' answers as one replica holding every obstacle would give it. Each
    obstacle once, from its freshest copy (newest observation, then the owner's over a
    halo's, then the higher version): a put reaches the shards at slightly different
    times. Named obstacles in the request's order, else by id; ``safe``, the first
    collision and the least distance from the obstacles taken."""
    named = None if request.obstacles is None else list(dict.fromkeys(request.obstacles))
    best: dict[str, tuple[tuple[float, bool, int], int]] = {}
    for k, part in enumerate(parts):
        halo = set(part.halo or ())
        for o in part.results[0].obstacles if part.results else []:
            rank = (-math.inf if o.as_of is None else o.as_of, o.obstacle not in halo, o.version)
            if o.obstacle not in best or rank > best[o.obstacle][0]:
                best[o.obstacle] = (rank, k)
    found = {name: k for name, (_, k) in best.items()}
    if named is not None:
        unknown = [n for n in named if n not in found]
        if unknown:
            shown = ", ".join(repr(n) for n in unknown[:8]) + (" …" if len(unknown) > 8 else "")
            raise UnknownObstacle(f"obstacles not tracked: {shown}", details={"obstacles": unknown})
        order = named
    else:
        order = sorted(found)
        if not order:
            raise InsufficientData(
                "no obstacle is tracked by any shard (none observed yet, or every one "
                "evicted by the TTL): a check against every observed obstacle would check "
                "nothing, and that is never 'safe'"
            )
    rank_of = {n: i for i, n in enumerate(order)}
    results = []
    for j, first in enumerate(parts[0].results):
        obstacles = sorted(
            (
                o
                for k, p in enumerate(parts)
                for o in p.results[j].obstacles
                if found[o.obstacle] == k
            ),
            key=lambda o: rank_of[o.obstacle],
        )
        starts = [o.intervals[0][0] for o in obstacles if o.intervals]
        # the first obstacle (in the merged order) at the least distance, as one replica
        least = min(obstacles, key=lambda o: o.min_distance, default=None)
        results.append(
            first.model_copy(
                update={
                    "safe": not starts,
                    "first_collision": min(starts) if starts else None,
                    "min_distance": None if least is None else least.min_distance,
                    "min_distance_time": None if least is None else least.min_distance_time,
                    "obstacles": obstacles,
                }
            )
        )
    tubes = None
    if request.include_tubes:
        by_name = {
            t.obstacle: t
            for k, p in enumerate(parts)
            for t in p.tubes or []
            if found.get(t.obstacle) == k
        }
        tubes = [by_name[n] for n in order if n in by_name]
    unobserved = sorted({n for p in parts for n in p.unobserved or []} - set(found))
    return CheckResult(
        results=results,
        tubes=tubes,
        unobserved=unobserved or None,
        ignored=parts[0].ignored,
    )
