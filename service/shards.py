"""The part of the tiling a sharded replica owns, and what it holds besides
(docs/protocol.md#shards).

A replica started with ``--tiling`` and ``--shards`` owns the obstacles whose newest
observation lies in a tile under one of its prefixes, and also holds, unowned, those
within ``halo`` metres of them: an obstacle that crosses into its tiles has then been
here for its whole window. A shard's check answers for the obstacles that shard owns,
and a client merges the shards' answers; every obstacle has exactly one owner, since
the tiles partition the plane (positions outside the square belong to the nearest edge
tile).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import zenoh

from tubecast.schemas import strict
from tubecast.schemas.errors import InvalidRequest
from tubecast.schemas.tiling import Tiling, check_prefix, parse_shards

from . import checks
from .store import ObstacleStore

if TYPE_CHECKING:
    from tubecast.schemas.strict import AnyCheckRequest

    from .predictor import Predictor


class OutsideShard(InvalidRequest):
    """An observation too far from this replica's shards to be held here (a put every
    shard receives: counted, not logged; an ingest routed here: rejected)."""


@dataclass(frozen=True)
class ShardRegion:
    """``tiling``'s tiles under ``prefixes``, held with a ``halo`` (m) around them."""

    tiling: Tiling
    prefixes: tuple[str, ...] = ("",)
    halo: float = 100.0

    def __post_init__(self) -> None:
        if not self.prefixes:
            raise ValueError("expected at least one quadkey prefix, got none")
        for p in self.prefixes:
            check_prefix(p, self.tiling.depth)
        if not self.halo >= 0:
            raise ValueError(f"expected halo >= 0, got {self.halo}")

    @property
    def everything(self) -> bool:
        """Whether this replica owns the whole square (a tiling, one shard)."""
        return "" in self.prefixes

    def admits(self, x: float, y: float) -> bool:
        """Whether a position is in the tiles or within the halo of them: an observation
        there is held here."""
        if self.everything:
            return True
        point = (x, y, x, y)
        return any(self.tiling.distance(p, point) <= self.halo for p in self.prefixes)

    def admit(self, x: float, y: float) -> None:
        """``OutsideShard`` unless ``admits(x, y)``."""
        if not self.admits(x, y):
            raise OutsideShard(
                f"position ({x:g}, {y:g}) is more than the halo of {self.halo:g} m from this "
                f"replica's shards {', '.join(repr(p) for p in self.prefixes)}: it belongs "
                "to another shard"
            )

    def newest(self, store: ObstacleStore, names: Iterable[str]) -> tuple[list[str], np.ndarray]:
        """The obstacles of ``names`` with an observation, and their newest positions (n, 2)."""
        held, xy = store.newest_positions(names)
        return held, np.asarray(xy, dtype=float).reshape(-1, 2)

    @property
    def parameters(self) -> str:
        """The selector parameters a syncing replica asks its peers' ``state`` with."""
        return f"tiling={self.tiling};shards={','.join(self.prefixes)};halo={self.halo!r}"

    @classmethod
    def from_parameters(cls, params: zenoh.Parameters) -> ShardRegion | None:
        """The region a ``state`` query's ``parameters`` name; None when they name none."""
        tiling, shards, halo = (params.get(k) for k in ("tiling", "shards", "halo"))
        if tiling is None and shards is None and halo is None:
            return None
        try:
            t = Tiling.parse(tiling or "")
            return cls(t, parse_shards(shards or "", t.depth), float(halo or "nan"))
        except ValueError as e:
            raise InvalidRequest(f"state: tiling, shards and halo: {e}") from None

    def keeps(self, entry: Any) -> bool:
        """Whether a peer's ``state`` entry belongs here: its newest row is admitted, or it
        has no rows (an intention alone goes to every shard)."""
        window = entry.get("window") if isinstance(entry, dict) else None
        if not isinstance(window, list) or not window:
            return True
        last = window[-1]
        try:
            return self.admits(float(last[1]), float(last[2]))
        except (TypeError, ValueError, IndexError):
            return True  # the store's own validation refuses it


def unowned(region: ShardRegion, store: ObstacleStore, names: Iterable[str]) -> set[str]:
    """Those of ``names`` this replica holds observations of (in its halo) but owns under
    none of its prefixes: their owner answers for them."""
    if region.everything:
        return set()
    held, xy = region.newest(store, names)
    if not held:
        return set()
    keep = np.zeros(len(held), dtype=bool)
    for p in region.prefixes:
        keep |= region.tiling.under(p, xy)
    return {n for n, k in zip(held, keep, strict=True) if not k}


def answered_by(
    region: ShardRegion, store: ObstacleStore, prefix: str, names: Iterable[str]
) -> tuple[list[str], list[str]]:
    """Those of ``names`` this replica holds that its shard ``prefix`` answers for (each
    held obstacle is answered on one of the replica's prefixes: the one it lies under, or
    the nearest), and which of them are in the halo only."""
    held, xy = region.newest(store, names)
    if not held:
        return [], []
    if len(region.prefixes) == 1:
        under = region.tiling.under(prefix, xy)
        return held, [n for n, u in zip(held, under, strict=True) if not u]
    owner = np.full(len(held), -1)
    for k, p in enumerate(region.prefixes):
        owner[(owner < 0) & region.tiling.under(p, xy)] = k
    for i in np.flatnonzero(owner < 0):  # in the halo: the nearest prefix answers
        x, y = float(xy[i, 0]), float(xy[i, 1])
        dist = [region.tiling.distance(p, (x, y, x, y)) for p in region.prefixes]
        owner[i] = len(region.prefixes) + int(np.argmin(dist))
    k = region.prefixes.index(prefix)
    mine_ = [n for n, o in zip(held, owner, strict=True) if o % len(region.prefixes) == k]
    halo = [n for n, o in zip(held, owner, strict=True) if o == k + len(region.prefixes)]
    return mine_, halo


def check_shard(predictor: Predictor, prefix: str, request: AnyCheckRequest) -> dict[str, Any]:
    """A check's wire dict for the obstacles shard ``prefix`` answers for: every one it
    holds (owned, or in its halo: listed in ``halo``), or the named ones among them (the
    others in ``elsewhere``). Shards' copies of one obstacle can differ while a put is
    on its way to some of them, so a client takes each obstacle's freshest copy, the
    owner's among equals, and never misses one that any shard holds."""
    region = predictor.region
    if region is None or prefix not in region.prefixes:
        raise InvalidRequest(f"this replica does not serve shard {prefix!r}")
    store = predictor.store
    store.sweep_if_due()
    unseen: list[str] = []
    if request.obstacles is None:
        seen, unseen = store.partition()
        names, halo = answered_by(region, store, prefix, seen)
        elsewhere = None
    else:
        named = list(dict.fromkeys(request.obstacles))
        names, halo = answered_by(region, store, prefix, named)
        here = set(names)
        elsewhere = [n for n in named if n not in here]
    if names:
        out = predictor.check_wire(strict.replace(request, obstacles=names))
    else:
        checks.check_bounds(request)
        out = {
            "results": [
                {"trajectory": t.name if t.name is not None else i, "safe": True, "obstacles": []}
                for i, t in enumerate(request.trajectories)
            ]
        }
        if request.include_tubes:
            out["tubes"] = []
    out["shard"] = prefix
    out["halo"] = halo or None
    out["elsewhere"] = elsewhere
    out["unobserved"] = unseen or None
    return out
