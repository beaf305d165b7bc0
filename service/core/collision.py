"""Exact collision sets between agent paths and tubes (docs/collisions.md).

Every (tube, path) pair is cut at the union of both breakpoints inside the
checked span, so on each piece the error ``e = ψ − μ`` and the variance ``S``
are single polynomials on ``z ∈ [0, 1]``. ``pair_search.check`` then finds, in one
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

import threading
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from . import pair_search, search_layout
from .intervals import Interval, merge
from .trajectory import Path
from .tube import TubeModel

EPS_T = search_layout.EPS_T
MIN_TOL = search_layout.MIN_TOL


NONE: tuple[()] = ()
"""The interval list of a set that is empty (shared and immutable: most sets are)."""


@dataclass(slots=True)
class PairResult:
    """Everything docs/collisions.md asks for, for one path against one tube (absolute times).

    Interval lists are sorted, disjoint and closed; an empty one is ``NONE``,
    so a check of many far-apart pairs does not allocate four lists per pair
    (otherwise the garbage collector would cost more than the search).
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


Sets = tuple[Sequence[Interval], Sequence[Interval], Sequence[Interval], Sequence[Interval]]
"""One pair's (x, y, box, Euclidean) intervals."""


@dataclass(slots=True)
class Solution:
    """One compiled pass over ``n`` pairs, as plain Python data that is cheap to slice.

    The sets of pair ``k`` are ``ends[cuts[4k + s] : cuts[4k + s + 1]]`` for
    ``s`` = 0 (x), 1 (y), 2 (box), 3 (Euclidean); ``ends`` is a tuple, so an
    empty slice is the shared empty tuple and far-apart pairs allocate nothing.
    """

    lo: list[float]
    """(n,) starts of the checked spans."""
    hi: list[float]
    """(n,) their ends; ``hi < lo`` where the span is empty (two lists: pairing them
    would cost a small call noticeably)."""
    empty: int
    """How many spans are empty."""
    least: list[float]
    """(n,) minimum distances (inf on an empty span)."""
    where: list[float]
    """(n,) their times."""
    cuts: list[int]
    """(4n + 1,) offsets into ``ends``."""
    ends: tuple[Interval, ...]
    """Every interval of every set, in pair then set order."""
    touched: dict[int, Sets]
    """Pairs whose minimum reached Δ where the set search found nothing, their sets with it."""

    def sets(self, k: int) -> Sets:
        """(x, y, box, Euclidean) intervals of pair ``k``."""
        fixed = self.touched.get(k)
        if fixed is not None:
            return fixed
        c, e, i = self.cuts, self.ends, 4 * k
        return (
            e[c[i] : c[i + 1]],
            e[c[i + 1] : c[i + 2]],
            e[c[i + 2] : c[i + 3]],
            e[c[i + 3] : c[i + 4]],
        )


_PACKED: OrderedDict[tuple[int, ...], tuple[Any, ...]] = OrderedDict()
_PACKED_SIZE = 32
_PACKED_BYTES = 16 * 2**20
"""The packings kept stay under this; the tubes they hold alive are about as large again."""
_PACKED_LOCK = threading.Lock()
_packed_bytes = 0


def _tube_rows(tubes: list[TubeModel]) -> np.ndarray:
    """Tubes concatenated for ``pair_search``: their ``TubeModel.packed`` rows, joined.

    Agents of one fleet ask about the same obstacles between observations, so
    the last few packings are kept (at most 32 and 16 MB), keyed by the
    tubes' identities (the entry holds the tubes, so no id is reused while it
    lives).
    """
    if len(tubes) == 1:
        return tubes[0].packed
    key = tuple(map(id, tubes))
    hit = _PACKED.get(key)  # no lock: with the GIL each OrderedDict call is atomic
    if hit is not None:
        try:
            _PACKED.move_to_end(key)
        except KeyError:  # evicted by another thread just now: it was still valid
            pass
        return hit[2]
    out = np.concatenate([t.packed for t in tubes])
    if out.nbytes > _PACKED_BYTES // 4:
        return out  # a huge check: packing it again costs little next to its search
    with _PACKED_LOCK:
        global _packed_bytes
        if key in _PACKED:  # another worker packed the same tubes meanwhile: keep its entry
            return out
        _PACKED[key] = (out.nbytes, tuple(tubes), out)
        _packed_bytes += out.nbytes
        while len(_PACKED) > _PACKED_SIZE or _packed_bytes > _PACKED_BYTES:
            _packed_bytes -= _PACKED.popitem(last=False)[1][0]
    return out


def _path_rows(paths: list[Path]) -> np.ndarray:
    """The paths' rows (``Path.rows``) concatenated for ``pair_search``."""
    return paths[0].rows if len(paths) == 1 else np.concatenate([p.rows for p in paths])


ROOM = 64
"""Intervals a set may have on one piece before ``search`` retries with more room."""

SMALL = 64
"""Checks of at most this many pairs reuse their thread's buffers (``_Work``)."""


class _Work(threading.local):
    """This thread's buffers for ``pair_search.check`` for the last few small pair counts
    (allocating them per call would dominate a small check's Python).

    What ``search`` returns from them holds until this thread's next search: every
    caller turns it into lists or bytes first.
    """

    def __init__(self) -> None:
        self.buffers: dict[int, search_layout.Buffers] = {}

    def get(self, n: int) -> search_layout.Buffers:
        """Buffers for ``n`` pairs: 16n + 64 intervals, ``ROOM`` a piece."""
        out = self.buffers.get(n)
        if out is None:
            out = search_layout.buffers(n, 16 * n + 64, ROOM)
            if n <= SMALL:
                if len(self.buffers) >= 8:  # ≤ 8 × 70 kB a thread, whatever is asked
                    self.buffers.clear()
                self.buffers[n] = out
        return out


_WORK = _Work()


_EVER = (-np.inf, np.inf)
"""No horizon."""


Raw = tuple[np.ndarray, np.ndarray, int, np.ndarray, tuple[int, ...], int]
"""What the compiled pass wrote for ``n`` pairs (``pair_search.check``): ``res`` (4, n) span
start and end, minimum distance and its time; ``ends`` (≥ count, 2) every interval
of every set in pair then set order; ``count`` rows of it in use; ``cuts`` (4n + 1,)
the offsets of pair k's set s at ``4k + s``; the touched pairs (minimum at Δ where
the set search found nothing, usually none); how many spans are empty. A plain
tuple: it is built once per call, and a class would add overhead to every small check."""


class SearchBudget(ValueError):
    """A check whose exact search needed far more work than its size allows (``pair_search``'s
    split budget): refused, never answered "safe"."""


def search(
    tubes: list[TubeModel],
    paths: list[Path],
    delta: float,
    kappa: float = 2.0,
    horizon: tuple[float, float] | None = None,
) -> Raw:
    """The compiled pass of ``solve``, its arrays as written (for ``check_reply``).

    Small checks write into this thread's arrays (``_Work``): read them before the
    thread's next search.
    """
    if not delta > 0:
        raise ValueError(f"expected a safety distance > 0, got {delta!r}")
    if not kappa >= 0:
        raise ValueError(f"expected kappa ≥ 0, got {kappa!r}")
    width = len(tubes)
    n = width * len(paths)
    if not n:
        return np.empty((4, 0)), np.empty((0, 2)), 0, np.zeros(1, np.int64), (), 0
    ints, floats, res, ends, cuts, touched = _WORK.get(n)
    rows, prows = _tube_rows(tubes), _path_rows(paths)
    h_lo, h_hi = (float(horizon[0]), float(horizon[1])) if horizon is not None else _EVER
    room = ROOM
    while True:
        status, count, n_touched, n_empty = pair_search.check(
            rows, prows, ints, floats, width, h_lo, h_hi, float(kappa), float(delta), room,
            len(ends),
        )  # fmt: skip
        if status == search_layout.STATUS_OK:
            pairs = tuple(touched[:n_touched].tolist()) if n_touched else ()
            return res, ends, count, cuts, pairs, n_empty
        if status == search_layout.STATUS_BUDGET:
            raise SearchBudget(
                "the exact search ran out of its budget: a candidate rides a tube's boundary "
                "(d = Δ to rounding) over many pieces; check fewer pieces at a time, or keep "
                "the candidates a nanometre off Δ"
            )
        # a pair with more intervals than the buffers hold (rare): retry, allocating
        room *= 8
        ints, floats, res, ends, cuts, touched = search_layout.buffers(n, 8 * len(ends), room)


def solution(
    res: np.ndarray,
    ends: np.ndarray,
    count: int,
    cuts: np.ndarray,
    touched: tuple[int, ...],
    n_empty: int,
) -> Solution:
    """A ``Raw`` as plain Python data, with the touched pairs' sets mended."""
    lo, hi, least, where = res.tolist()
    sol = Solution(
        lo,
        hi,
        n_empty,
        least,
        where,
        cuts.tolist(),
        tuple(map(tuple, ends[:count].tolist())) if count else NONE,
        {},
    )
    for k in touched:
        # the minimum search touched Δ where the set search found nothing: report it
        t = sol.where[k]
        x, y, box, hit = (merge([*s, (t, t)]) for s in sol.sets(k))
        sol.touched[k] = (x, y, box, hit)
    return sol


def solve(
    tubes: list[TubeModel],
    paths: list[Path],
    delta: float,
    kappa: float = 2.0,
    horizon: tuple[float, float] | None = None,
) -> Solution:
    """The collision sets (docs/collisions.md) of every pair, path-major (pair
    ``j · len(tubes) + i`` is tube i against path j), in one compiled pass."""
    return solution(*search(tubes, paths, delta, kappa, horizon))


def check_pairs(
    tubes: list[TubeModel],
    paths: list[Path],
    pairs: list[tuple[int, int]],
    delta: float,
    kappa: float = 2.0,
    horizon: tuple[float, float] | None = None,
) -> list[PairResult]:
    """The collision sets (docs/collisions.md) of every ``(tube index, path index)`` in
    ``pairs``, one ``PairResult`` each (every pair is searched: the compiled pass takes them
    all)."""
    sol = solve(tubes, paths, delta, kappa, horizon)
    c, out, width = sol.cuts, [], len(tubes)
    for i, j in pairs:
        k = j * width + i
        lo, hi, d, t = sol.lo[k], sol.hi[k], sol.least[k], sol.where[k]
        span = (lo, hi) if hi >= lo else None
        if c[4 * k] == c[4 * k + 4] and k not in sol.touched:
            out.append(PairResult(span, d, t))  # far apart: every set empty
        else:
            out.append(PairResult(span, d, t, *(list(s) if s else NONE for s in sol.sets(k))))
    return out


def warm_up() -> None:
    """Compile (or load from the on-disk cache) the numba kernels before the first check."""
    from .trajectory import from_waypoints
    from .tube import build_tube

    one = np.ones((1, 2))
    tube = build_tube(np.zeros(1), one, one, one, one)
    check_pairs([tube], [from_waypoints([0.0, 1.0], [[0.0, 0.0], [1.0, 1.0]])], [(0, 0)], 1.0)
