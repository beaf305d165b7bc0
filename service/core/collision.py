"""Exact collision sets between agent paths and tubes (SPEC §3).

Every (tube, path) pair is cut at the union of both breakpoints inside the
checked span, so on each piece the error ``e = ψ − μ`` and the variance ``S``
are single polynomials on ``z ∈ [0, 1]``. ``bnb.check`` then finds, in one
compiled pass over all pairs:

* per axis, ``{t : d_x ≤ Δ}``: its boundaries are the roots of
  ``|e| − κσ − Δ``, isolated by certified bounds (one sign-definite slope per
  node) and placed by a bracketing root finder;
* the Euclidean set, searched inside the box set only (it is a subset);
* the certified minimum distance.

Nodes still undecided below ``EPS_T`` count as collisions: endpoints err by
at most ``EPS_T``, on the safe side, and no interval can be missed.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from . import bnb
from .intervals import Interval, merge
from .trajectory import Path
from .tube import TubeModel

EPS_T = 2e-8
"""Width (s) below which a branch-and-bound leaf is no longer split."""
TOUCH = 1e-12
"""Relative slack in ``d ≤ Δ`` so exact tangencies (``d = Δ``) count as contact."""
MIN_TOL = 1e-7
"""Absolute tolerance (m, plus the same relative) of the reported minimum distance."""


NONE: tuple[()] = ()
"""The interval list of a set that is empty (shared and immutable: most sets are)."""


@dataclass(slots=True)
class PairResult:
    """Everything SPEC §3 asks for, for one path against one tube (absolute times).

    Interval lists are sorted, disjoint and closed; an empty one is ``NONE``,
    so a check of many far-apart pairs does not allocate four lists per pair
    (the garbage collector then cost more than the search).
    """

    span: tuple[float, float] | None
    min_distance: float = float("inf")
    min_distance_time: float = float("nan")
    axis_x: Sequence[Interval] = NONE
    axis_y: Sequence[Interval] = NONE
    box: Sequence[Interval] = NONE
    intervals: Sequence[Interval] = NONE

    @property
    def collision(self) -> bool:
        return bool(self.intervals)


def _cat(blocks: list[np.ndarray]) -> np.ndarray:
    return blocks[0] if len(blocks) == 1 else np.concatenate(blocks)


def _offsets(blocks: list[np.ndarray]) -> np.ndarray:
    """(n + 1,) row offsets of ``_cat(blocks)`` (plain Python: these lists are short)."""
    out = [0]
    for b in blocks:
        out.append(out[-1] + len(b))
    return np.array(out, dtype=np.int64)


def check_pairs(
    tubes: list[TubeModel],
    paths: list[Path],
    pairs: list[tuple[int, int]],
    delta: float,
    kappa: float = 2.0,
    horizon: tuple[float, float] | None = None,
) -> list[PairResult]:
    """SPEC §3 for every ``(tube index, path index)`` in ``pairs``."""
    if not delta > 0:
        raise ValueError(f"expected a safety distance > 0, got {delta!r}")
    if not kappa >= 0:
        raise ValueError(f"expected kappa ≥ 0, got {kappa!r}")
    if not pairs:
        return []
    knots = [t.knots for t in tubes]
    tk, toff = _cat(knots), _offsets(knots)
    tmean, tvar = _cat([t.ascending[0] for t in tubes]), _cat([t.ascending[1] for t in tubes])
    asof = np.array([t.as_of for t in tubes])
    bps = [p.breakpoints for p in paths]
    pb, poff = _cat(bps), _offsets(bps)
    qoff = poff - np.arange(len(paths) + 1)  # a path has one piece fewer than breakpoints
    pcoef = _cat([p.ascending for p in paths])
    # one contiguous array per column: a strided view would be another compiled signature
    # (with one pair numpy calls the view contiguous, so warm-up would not have built it)
    idx = np.array(pairs, dtype=np.int64).reshape(-1, 2).T.copy()
    h_lo, h_hi = horizon if horizon is not None else (-np.inf, np.inf)
    lim = delta * (1.0 + TOUCH)
    n = len(pairs)
    span, best, where = np.empty((n, 2)), np.empty(n), np.empty(n)
    room, cap = 64, 16 * n + 64
    while True:
        rows, ends = np.empty((cap, 2), np.int64), np.empty((cap, 2))
        status, count = bnb.check(
            tk, toff, tmean, tvar, asof, pb, poff, qoff, pcoef, idx[0], idx[1],
            float(h_lo), float(h_hi), float(kappa), lim, EPS_T, MIN_TOL, room,
            span, best, where, rows, ends,
        )  # fmt: skip
        if status == bnb.STATUS_OK:
            break
        room, cap = room * 8, cap * 8
    least = best.tolist()
    results = [
        PairResult((lo, hi) if hi >= lo else None, d, t)
        for (lo, hi), d, t in zip(span.tolist(), least, where.tolist(), strict=True)
    ]
    kinds = ("axis_x", "axis_y", "box", "intervals")
    for (k, kind), (a, b) in zip(rows[:count].tolist(), ends[:count].tolist(), strict=True):
        r, name = results[k], kinds[kind]
        found = getattr(r, name)
        if found:
            found.append((a, b))
        else:
            setattr(r, name, [(a, b)])
    for r, d in zip(results, least, strict=True):
        if d <= lim and not r.intervals:
            # the minimum search touched Δ where the set search found nothing: report it
            t = r.min_distance_time
            for kind in kinds:
                setattr(r, kind, merge([*getattr(r, kind), (t, t)]))
    return results


def warm_up() -> None:
    """Compile (or load from the on-disk cache) the numba kernels before the first check."""
    from .trajectory import from_waypoints
    from .tube import build_tube

    one = np.ones((1, 2))
    tube = build_tube(np.zeros(1), one, one, one, one)
    check_pairs([tube], [from_waypoints([0.0, 1.0], [[0.0, 0.0], [1.0, 1.0]])], [(0, 0)], 1.0)
