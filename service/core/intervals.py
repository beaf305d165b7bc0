"""Closed intervals as sorted lists of ``(start, end)`` pairs."""

from __future__ import annotations

from collections.abc import Iterable

Interval = tuple[float, float]
Intervals = list[Interval]


def merge(items: Iterable[tuple[float, float]], gap: float = 0.0) -> Intervals:
    """Sort and merge intervals that overlap or are at most ``gap`` apart."""
    out: Intervals = []
    for a, b in sorted(items):
        if out and a <= out[-1][1] + gap:
            if b > out[-1][1]:
                out[-1] = (out[-1][0], b)
        else:
            out.append((a, b))
    return out
