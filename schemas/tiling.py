"""The service-wide quadtree that shards own parts of (docs/protocol.md#shards).

A ``Tiling`` is a square ``[x0, x0 + extent] × [y0, y0 + extent]`` (m) cut ``depth``
times into quarters. A tile is named by its quadkey: one digit per level, 0 = low x /
high y, 1 = high x / high y, 2 = low x / low y, 3 = high x / low y (the web-map order
with y up). A shard is a set of quadkey prefixes; the empty prefix is the whole square.
Positions outside the square belong to the nearest edge tile.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np

PREFIX = re.compile(r"^[0-3]*$")
MAX_DEPTH = 24
"""Levels at most: tiles of a 40,000 km square are then 2.4 m wide."""

Box = tuple[float, float, float, float]
"""``(xmin, ymin, xmax, ymax)``, m."""


@dataclass(frozen=True)
class Tiling:
    """The quadtree over ``[x0, x0 + extent] × [y0, y0 + extent]`` with ``depth`` levels."""

    x0: float
    y0: float
    extent: float
    depth: int

    def __post_init__(self) -> None:
        for name in ("x0", "y0", "extent"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"expected a finite {name}, got {getattr(self, name)}")
        if not self.extent > 0:
            raise ValueError(f"expected extent > 0, got {self.extent}")
        if isinstance(self.depth, bool) or not 1 <= self.depth <= MAX_DEPTH:
            raise ValueError(f"expected depth in 1..{MAX_DEPTH}, got {self.depth}")

    @classmethod
    def parse(cls, text: str) -> Tiling:
        """``"X0,Y0,EXTENT,DEPTH"`` (the ``--tiling`` flag) as a ``Tiling``."""
        parts = [p.strip() for p in text.split(",")]
        if len(parts) != 4:
            raise ValueError(f"expected X0,Y0,EXTENT,DEPTH, got {text!r}")
        try:
            x0, y0, extent = (float(p) for p in parts[:3])
            depth = int(parts[3])
        except ValueError:
            raise ValueError(f"expected X0,Y0,EXTENT,DEPTH as numbers, got {text!r}") from None
        return cls(x0, y0, extent, depth)

    def __str__(self) -> str:
        return f"{self.x0!r},{self.y0!r},{self.extent!r},{self.depth}"

    def tile(self, x: float, y: float) -> str:
        """The quadkey (``depth`` digits) of the tile holding ``(x, y)``; outside the square,
        of the nearest edge tile."""
        i, j = (int(c) for c in self.cells(np.array([[x, y]]))[0])  # j counts up in y
        digits = []
        for level in range(self.depth - 1, -1, -1):
            right, up = (i >> level) & 1, (j >> level) & 1
            digits.append("0123"[(0 if up else 2) + right])
        return "".join(digits)

    def cells(self, xy: np.ndarray) -> np.ndarray:
        """(n, 2) positions → (n, 2) integer cells ``(i, j)`` at full depth, i along x and j
        along y, clamped to the edge (as ``tile``)."""
        n = 1 << self.depth
        xy = np.asarray(xy, dtype=float).reshape(-1, 2)
        with np.errstate(invalid="ignore", over="ignore"):
            k = np.floor((xy - (self.x0, self.y0)) / self.extent * n)
        k = np.where(np.isnan(k), 0, k)
        return np.clip(k, 0, n - 1).astype(np.int64)

    def under(self, prefix: str, xy: np.ndarray) -> np.ndarray:
        """(n,) True for the positions whose tile lies under ``prefix`` (as ``tile``)."""
        check_prefix(prefix, self.depth)
        i = j = 0
        for d in prefix:
            k = int(d)
            i, j = 2 * i + (k in (1, 3)), 2 * j + (k in (0, 1))
        cells = self.cells(xy) >> (self.depth - len(prefix))
        return (cells[:, 0] == i) & (cells[:, 1] == j)

    def box(self, prefix: str) -> Box:
        """The square a prefix covers, ``(xmin, ymin, xmax, ymax)``."""
        check_prefix(prefix, self.depth)
        xmin, ymin, size = self.x0, self.y0, self.extent
        for d in prefix:
            size /= 2
            k = int(d)
            if k in (1, 3):
                xmin += size
            if k in (0, 1):
                ymin += size
        return (xmin, ymin, xmin + size, ymin + size)

    def distance(self, prefix: str, box: Box) -> float:
        """Euclidean distance from ``box`` to the region a prefix owns: its square, grown to
        infinity on the sides that are the tiling's edge (outside positions belong to
        the nearest edge tile). 0 when they meet."""
        xmin, ymin, xmax, ymax = self.box(prefix)
        if xmin <= self.x0:
            xmin = -math.inf
        if ymin <= self.y0:
            ymin = -math.inf
        if xmax >= self.x0 + self.extent:
            xmax = math.inf
        if ymax >= self.y0 + self.extent:
            ymax = math.inf
        dx = max(xmin - box[2], box[0] - xmax, 0.0)
        dy = max(ymin - box[3], box[1] - ymax, 0.0)
        return math.hypot(dx, dy)


def check_prefix(prefix: str, depth: int) -> str:
    """``prefix`` when it is a quadkey prefix of at most ``depth`` digits."""
    if not isinstance(prefix, str) or not PREFIX.match(prefix) or len(prefix) > depth:
        raise ValueError(f"expected a quadkey of at most {depth} digits 0-3, got {prefix!r}")
    return prefix


def owns(prefixes: Iterable[str], quadkey: str) -> bool:
    """Whether a tile (or a longer prefix) lies under one of ``prefixes``."""
    return any(quadkey.startswith(p) for p in prefixes)


def parse_shards(text: str, depth: int) -> tuple[str, ...]:
    """``"PREFIX[,PREFIX…]"`` (the ``--shards`` flag) as prefixes, none under another."""
    prefixes = tuple(check_prefix(p.strip(), depth) for p in text.split(",") if p.strip())
    if not prefixes:
        raise ValueError(f"expected at least one quadkey prefix, got {text!r}")
    for a in prefixes:
        for b in prefixes:
            if a is not b and b.startswith(a):
                raise ValueError(f"expected prefixes none of which is under another, got {text!r}")
    return prefixes


def covers(prefixes: Sequence[str]) -> bool:
    """Whether ``prefixes`` between them cover the whole square."""
    return not missing(prefixes)


def missing(prefixes: Sequence[str]) -> list[str]:
    """The largest prefixes no one of ``prefixes`` covers (empty when they cover all)."""
    live = set(prefixes)
    out: list[str] = []

    def walk(p: str) -> None:
        if p in live or any(p.startswith(q) for q in live):
            return
        if not any(q.startswith(p) for q in live):
            out.append(p)
            return
        for d in "0123":
            walk(p + d)

    walk("")
    return out
