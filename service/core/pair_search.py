"""The compiled search of ``collision``: every (tube, path) pair in one call, ``check``.

For each pair the checked span is cut at both sets of breakpoints; on each piece the
error ``e = ψ − μ`` and the variance ``S = σ²`` are re-based to ``z ∈ [0, 1]`` and
turned into Bernstein coefficients (``bernstein``), and ``piece_search`` finds the
piece's axis sets, its Euclidean set (inside their box set only) and the minimum of d.
That minimum is seeded first from the ends and middle of every piece of the span, so a
piece far from the closest approach is pruned at its root. The pieces' intervals join
into the pair's, written with its span and minimum into the buffers ``search_layout``
describes.

Without numba the same code runs interpreted: exact, only slower.
"""

from __future__ import annotations

import math
from typing import Any

from .bernstein import TABLES, W, _degree, _shift, _to_bernstein
from .piece_search import CAP, _append, _axis_set, _euclid_set, _minimum
from .search_layout import (
    EPS_T,
    MIN_TOL,
    SPLITS_FIXED,
    SPLITS_PER_CUT,
    STATUS_BUDGET,
    STATUS_OK,
    STATUS_OVERFLOW,
    TOUCH,
)
from .separation import _axis_d, _value
from .statespace import njit


def _at(a: float, b: float, z: float) -> float:
    """Absolute time of z on [a, b]; the ends map exactly onto the breakpoints."""
    if z <= 0.0:
        return a
    if z >= 1.0:
        return b
    return a + (b - a) * z


def _d_at_time(tubes: Any, paths: Any, kt: int, kp: int, t: float, kappa: float) -> float:
    """d at absolute time ``t`` from tube piece ``kt`` and path piece ``kp``'s raw rows."""
    total = 0.0
    xt, xp = t - tubes[kt, 0], t - paths[kp, 0]
    for ax in range(2):
        e = s = 0.0
        for j in range(W - 1, -1, -1):
            e = e * xp + paths[kp, 2 + ax * W + j]
        mu = 0.0
        for j in range(W - 1, -1, -1):
            mu = mu * xt + tubes[kt, 3 + ax * W + j]
            s = s * xt + tubes[kt, 3 + (2 + ax) * W + j]
        d = _axis_d(e - mu, s, kappa)
        total += d * d
    return math.sqrt(total)


def _preseed(
    tubes: Any, paths: Any, kt: int, k1: int, kp: int, j1: int, lo: float, hi: float,
    kappa: float,
) -> tuple[float, float]:  # fmt: skip
    """The least d at the ends and middle of every piece of [lo, hi]: a first bound for
    the minimum search, so pieces far from the closest approach are pruned at their root."""
    best, best_t = _d_at_time(tubes, paths, kt, kp, lo, kappa), lo
    a = lo
    while True:
        b, kt_next, kp_next = _cut(tubes, paths, kt, k1, kp, j1, hi)
        for g in range(2):
            t = b if g else 0.5 * (a + b)
            d = _d_at_time(tubes, paths, kt, kp, t, kappa)
            if d < best:
                best, best_t = d, t
        if b >= hi:
            break
        kt, kp, a = kt_next, kp_next, b
    return best, best_t


def _cut(
    tubes: Any, paths: Any, kt: int, k1: int, kp: int, j1: int, hi: float
) -> tuple[float, int, int]:
    """The end of the piece that starts in tube piece ``kt`` and path piece ``kp`` (the
    next knot, breakpoint or ``hi``), and the tube and path pieces of the next one."""
    nt = tubes[kt + 1, 0] if kt + 1 < k1 else math.inf
    np_ = paths[kp + 1, 0] if kp + 1 < j1 - 1 else math.inf
    b = min(nt, np_, hi)
    return b, kt + (b == nt), kp + (b == np_)


def _check(
    tubes: Any, paths: Any, ints: Any, floats: Any, width: int, h_lo: float, h_hi: float,
    kappa: float, delta: float, room: int, n_ends: int,
) -> tuple[int, int, int, int]:  # fmt: skip
    """Every pair of ``width`` tubes and the paths: span, the four interval lists and the
    minimum distance.

    Tubes: rows of ``TUBE_COLUMNS`` (``search_layout``), one per knot, each tube's block ending in a
    flagged row (piece ``i`` starts at knot ``i``; a tube's last piece extends to
    infinity). Paths: rows of ``PATH_COLUMNS``, one per breakpoint, each path's block
    ending in a flagged row (a path has one piece fewer than breakpoints). Pair
    ``k = j · width + i`` is tube i against path j. Few arrays, because each array a
    compiled call is handed is unboxed on every call.

    ``floats`` (≥ ``float_size``) gets ``res`` (4, n) first: each pair's span start
    and end, minimum distance and its time; then ``bounds`` (n_ends, 2) the intervals
    [a, b], pair k's set s (0 x, 1 y, 2 box, 3 Euclidean) in rows ``cuts[4k + s] :
    cuts[4k + s + 1]``; the rest is scratch. ``ints`` (≥ ``int_size``) gets ``cuts``
    (5n + 1,): after those 4n + 1 offsets it lists the pairs whose minimum is
    ≤ Δ (1 + ``TOUCH``) with no Euclidean interval; the rest is scratch. A pair that
    collides reports a minimum ≤ ``delta``, at a time inside its collision set (the
    minimum's tolerance is coarser than the set's, so it is also taken at each
    interval's middle, and at most Δ). Returns (status, interval count, count of
    those pairs, count of pairs with an empty span).
    """
    m = TABLES
    eps_t, tol = EPS_T, MIN_TOL
    lim = delta * (1.0 + TOUCH)
    n_paths = 0
    for r in range(paths.shape[0]):
        if paths[r, 1] != 0.0:
            n_paths += 1
    n_pairs = width * n_paths
    ob = 4 * n_pairs  # res (4, n) flat before it: span start, end, minimum, its time
    # few views (each is made anew on every call); contiguous slices keep numba's C
    # layout
    o = ob + 2 * n_ends
    lists = floats[o : o + 16 * room].reshape((8, room, 2))  # 0-3: the piece's, 4-7: the pair's
    o += 16 * room
    rows = floats[o : o + (4 * CAP + 18) * W].reshape((4 * CAP + 18, W))
    pw = rows  # rows 0-3: e_x, e_y, S_x, S_y (powers); 4: scratch; 5-7: the raw pieces
    b0, work, st = rows[8:12], rows[12:14], rows[14:]
    o += (4 * CAP + 18) * W
    sl, sr = floats[o : o + CAP + 1], floats[o + CAP + 1 : o + 2 * CAP + 2]
    oc = 5 * n_pairs + 1  # ints: cuts before it, then the 8 lists' counts, the tube offsets
    counts = ints[oc : oc + 8]
    ot = oc + 8
    ints[ot] = 0
    i = 0
    for r in range(tubes.shape[0]):
        if tubes[r, 2] != 0.0:
            i += 1
            ints[ot + i] = r + 1
    out = n_touched = n_empty = 0
    spent, allowed = 0, SPLITS_FIXED
    ints[0] = 0
    j0 = j1 = 0
    for k in range(n_pairs):
        ti = k % width
        if ti == 0:  # the next path: its rows run to its flagged row
            j0 = j1
            while paths[j1, 1] == 0.0:
                j1 += 1
            j1 += 1
        k0, k1 = ints[ot + ti], ints[ot + ti + 1]
        lo = max(paths[j0, 0], tubes[k0, 1], h_lo)
        hi = min(paths[j1 - 1, 0], h_hi)
        floats[k], floats[n_pairs + k] = lo, hi
        least, at = math.inf, math.nan  # the minimum distance and its time, so far
        if hi < lo:
            n_empty += 1
            floats[2 * n_pairs + k], floats[3 * n_pairs + k] = least, at
            for kind in range(4):
                ints[4 * k + kind + 1] = out
            continue
        for kind in range(4):
            counts[4 + kind] = 0
        mid_d, mid_t = math.inf, math.nan  # the least d at a Euclidean interval's middle
        kt = k0
        while kt + 1 < k1 and tubes[kt + 1, 0] <= lo:
            kt += 1
        kp = j0
        while kp + 1 < j1 - 1 and paths[kp + 1, 0] <= lo:
            kp += 1
        if hi > lo:
            least, at = _preseed(tubes, paths, kt, k1, kp, j1, lo, hi, kappa)
        a = lo
        while True:
            b, kt_next, kp_next = _cut(tubes, paths, kt, k1, kp, j1, hi)
            w = b - a
            ne = ns = 0
            for ax in range(2):
                for i in range(W):
                    rows[5, i], rows[6, i], rows[7, i] = (
                        paths[kp, 2 + ax * W + i],
                        tubes[kt, 3 + ax * W + i],
                        tubes[kt, 3 + (2 + ax) * W + i],
                    )
                _shift(rows, 5, _degree(rows, 5), a - paths[kp, 0], w, pw, ax)
                _shift(rows, 6, _degree(rows, 6), a - tubes[kt, 0], w, rows, 4)
                for i in range(W):
                    pw[ax, i] -= pw[4, i]
                _shift(rows, 7, _degree(rows, 7), a - tubes[kt, 0], w, pw, 2 + ax)
                ne, ns = max(ne, _degree(pw, ax)), max(ns, _degree(pw, 2 + ax))
            if w <= 0.0:  # a single instant
                for ax in range(3):
                    if _value(pw, ne, ns, ax, 0.0, kappa) <= lim:
                        _append(lists, counts, 4 + (ax if ax < 2 else 3), a, a)
                if counts[4] > 0 and counts[5] > 0:
                    _append(lists, counts, 6, a, a)
                least, at = _value(pw, ne, ns, 2, 0.0, kappa), a
                mid_d, mid_t = least, a
                break
            for ax in range(2):
                _to_bernstein(pw, ax, ne, m, b0, ax)
                _to_bernstein(pw, 2 + ax, ns, m, b0, 2 + ax)
            eps_z, tol_z = eps_t / w, max(1e-13 / w, 4e-16)
            for kind in range(4):
                counts[kind] = 0
            ok = True
            splits = 0  # the piece's (axis and Euclidean searches), for the budget
            for ax in range(2):
                done, splits = _axis_set(
                    pw, b0, ne, ns, ax, kappa, lim, eps_z, tol_z, lists, counts, st, sl, sr,
                    splits,
                )  # fmt: skip
                ok &= done
            ix = iy = 0
            while ix < counts[0] and iy < counts[1]:
                za = max(lists[0, ix, 0], lists[1, iy, 0])
                zb = min(lists[0, ix, 1], lists[1, iy, 1])
                if za <= zb:
                    ok &= _append(lists, counts, 2, za, zb)
                    done, splits = _euclid_set(
                        pw, b0, ne, ns, kappa, lim, za, zb, eps_z, tol_z, lists, counts,
                        st, sl, sr, work, splits,
                    )  # fmt: skip
                    ok &= done
                if lists[0, ix, 1] < lists[1, iy, 1]:
                    ix += 1
                else:
                    iy += 1
            if not ok:
                return STATUS_OVERFLOW, out, n_touched, n_empty
            spent, allowed = spent + splits, allowed + SPLITS_PER_CUT
            if spent > allowed:
                return STATUS_BUDGET, out, n_touched, n_empty
            d, z = _minimum(
                pw, b0, ne, ns, kappa, eps_z, tol, least, -1.0, st, sl, sr, tol_z,
            )  # fmt: skip
            if z >= 2.0:
                least, at = d, _at(a, b, z - 2.0)
            for i in range(counts[3]):
                z = 0.5 * (lists[3, i, 0] + lists[3, i, 1])
                d = _value(pw, ne, ns, 2, z, kappa)
                if d < mid_d:
                    mid_d, mid_t = d, _at(a, b, z)
            for kind in range(4):
                for i in range(counts[kind]):
                    ta, tb = _at(a, b, lists[kind, i, 0]), _at(a, b, lists[kind, i, 1])
                    if not _append(lists, counts, 4 + kind, ta, tb):
                        return STATUS_OVERFLOW, out, n_touched, n_empty
            if b >= hi:
                break
            kt, kp, a = kt_next, kp_next, b
        for kind in range(4):
            for i in range(counts[4 + kind]):
                if out >= n_ends:
                    return STATUS_OVERFLOW, out, n_touched, n_empty
                floats[ob + 2 * out], floats[ob + 2 * out + 1] = (
                    lists[4 + kind, i, 0],
                    lists[4 + kind, i, 1],
                )
                out += 1
            ints[4 * k + kind + 1] = out
        if mid_d < least:
            least, at = mid_d, mid_t
        if counts[7] > 0 and least > delta:  # a contact within the slack, or a leaf
            least, at = delta, mid_t
        if least <= lim and counts[7] == 0:
            ints[4 * n_pairs + 1 + n_touched] = k
            n_touched += 1
            least = min(least, delta)  # its contact, [t, t], is added by the caller
        floats[2 * n_pairs + k], floats[3 * n_pairs + k] = least, at
    return STATUS_OK, out, n_touched, n_empty


if njit is not None:
    # Every array handed to a compiled call is reference-counted with atomic
    # instructions; helpers called per node are inlined so numba can drop those
    # counts. Per-piece work stays in functions. ``check`` holds the helpers it calls
    # from sibling modules, so ``numba_cache.drop_stale`` clears every module's cache
    # when any module's source changes (numba checks only the kernel's own file).
    _fn = njit(cache=True, error_model="numpy")
    _inline = njit(cache=True, error_model="numpy", inline="always")
    for _name in ("_d_at_time", "_preseed", "_cut"):
        globals()[_name] = _inline(globals()[_name])
    globals()["_at"] = _fn(_at)
    check: Any = njit(cache=True, error_model="numpy", nogil=True)(_check)
else:  # pragma: no cover - the same code, interpreted (slow but exact)
    check = _check
