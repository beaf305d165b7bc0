"""Branch and bound on one piece: its axis and Euclidean sets, and d's certified minimum.

A node is a block of Bernstein rows on a depth-first stack in the caller's
scratch, split at ½ (``_push``). For the sets ``{z : d_a ≤ lim}`` and
``{z : d ≤ lim}`` a node is dropped, kept, or, when its slope bounds exclude
zero, holds one boundary that ``roots`` places. Nodes still undecided below
``eps_z`` (or deeper than ``CAP``) count as inside: endpoints err by at most
``eps_z`` on the safe side and no set is ever missed. The minimum search prunes
on the same bounds to ``tol`` (absolute plus relative) and settles a node on
which d is certified monotone, or d² convex, exactly: at an end, or at the root
of the slope.
"""

from __future__ import annotations

import math
from typing import Any

from .bernstein import W, _restrict, _split
from .roots import _cross, _golden, _valley
from .separation import _axis, _convexity, _joint, _value
from .statespace import njit

CAP = 160
"""Depth-first stack size; deeper nodes are settled on the safe side."""

SEEDS = 8
"""Grid intervals per piece that seed the minimum search (so pruning starts early)."""


# --- interval lists -------------------------------------------------------------


def _append(buf: Any, count: Any, k: int, a: float, b: float) -> bool:
    """Append [a, b] to sorted list ``k``, merging with the last one; False when full."""
    n = count[k]
    if n > 0 and a <= buf[k, n - 1, 1]:
        if b > buf[k, n - 1, 1]:
            buf[k, n - 1, 1] = b
        return True
    if n >= buf.shape[1]:
        return False
    buf[k, n, 0], buf[k, n, 1] = a, b
    count[k] = n + 1
    return True


# --- searches on one piece ------------------------------------------------------
# The stack ``st`` holds node k in rows 4k … 4k + 3 (e_x, e_y, S_x, S_y; an axis
# search uses rows 4k and 4k + 1). Splitting node k in place leaves its right
# half in block k and its left half in block k + 1, so the left half is next.


def _push(st: Any, sl: Any, sr: Any, top: int, rows: int, ne: int, ns: int) -> int:
    """Split node ``top`` at ½: its right half stays in block top, the left goes to top + 1."""
    base = 4 * top
    for r in range(rows):
        n = ne if (r < 2 and rows == 4) or (r == 0 and rows == 2) else ns
        _split(st, base + r, base + 4 + r, n, 0.5)
    zl, zr = sl[top], sr[top]
    zm = 0.5 * (zl + zr)
    sl[top], sr[top] = zm, zr
    sl[top + 1], sr[top + 1] = zl, zm
    return top + 2


def _monotone(
    pw: Any, ne: int, ns: int, mode: int, kind: int, kappa: float, lim: float,
    zl: float, zr: float, tol_z: float, zbuf: Any, zcount: Any,
) -> bool:  # fmt: skip
    """The part of [zl, zr] where the distance (``mode`` as ``_value``), monotone there, is ≤
    ``lim``, into list ``kind``: all, none, or up to the one crossing."""
    fl = _value(pw, ne, ns, mode, zl, kappa) - lim
    fr = _value(pw, ne, ns, mode, zr, kappa) - lim
    if fl <= 0 and fr <= 0:
        return _append(zbuf, zcount, kind, zl, zr)
    if fl > 0 and fr > 0:
        return True
    z = _cross(pw, ne, ns, mode, kappa, lim, zl, zr, fl, fr, tol_z)
    return _append(zbuf, zcount, kind, zl, z) if fl <= 0 else _append(zbuf, zcount, kind, z, zr)


def _axis_set(
    pw: Any, b0: Any, ne: int, ns: int, axis: int, kappa: float, lim: float,
    eps_z: float, tol_z: float, zbuf: Any, zcount: Any, st: Any, sl: Any, sr: Any,
    splits: int,
) -> tuple[bool, int]:  # fmt: skip
    """{z : d_axis ≤ lim} on the piece into list ``axis`` of ``zbuf``; (False when full,
    the piece's splits so far: ``splits`` on entry, for the check's budget)."""
    for i in range(W):
        st[0, i], st[1, i] = b0[axis, i], b0[2 + axis, i]
    sl[0], sr[0] = 0.0, 1.0
    top = 1
    ok = True
    while top > 0:
        top -= 1
        zl, zr = sl[top], sr[top]
        dlo, dhi, _, h_lo, h_hi, definite = _axis(st, 4 * top, 4 * top + 1, ne, ns, 0.0, 0.0, kappa)
        if dlo > lim:
            continue
        if dhi <= lim:
            ok &= _append(zbuf, zcount, axis, zl, zr)
            continue
        if definite and (h_lo > 0 or h_hi < 0):
            ok &= _monotone(pw, ne, ns, axis, axis, kappa, lim, zl, zr, tol_z, zbuf, zcount)
            continue
        if h_lo > -math.inf:
            # mean-value form: near a tangency of |e| − κσ (e' = κσ' there) the ranges are
            # loose by the node's width times |e'| + κ|σ'|, this by its square; without it
            # clearances up to 10⁻⁷ m (10⁻⁴ at κ = 1000) reach leaves and count as inside
            dm = _value(pw, ne, ns, axis, 0.5 * (zl + zr), kappa)
            half = 0.5 * max(abs(h_lo), abs(h_hi))
            if dm - half > lim:
                continue
            if dm + half <= lim:
                ok &= _append(zbuf, zcount, axis, zl, zr)
                continue
        if zr - zl < eps_z or top + 2 > CAP:
            ok &= _append(zbuf, zcount, axis, zl, zr)
            continue
        splits += 1
        top = _push(st, sl, sr, top, 2, ne, ns)
    return ok, splits


def _euclid_set(
    pw: Any, b0: Any, ne: int, ns: int, kappa: float, lim: float, za: float, zb: float,
    eps_z: float, tol_z: float, zbuf: Any, zcount: Any, st: Any, sl: Any, sr: Any, work: Any,
    splits: int,
) -> tuple[bool, int]:  # fmt: skip
    """{z ∈ [za, zb] : d ≤ lim} into list 3 of ``zbuf``; as ``_axis_set``."""
    if zb <= za:
        if _value(pw, ne, ns, 2, za, kappa) <= lim:
            return _append(zbuf, zcount, 3, za, za), splits
        return True, splits
    for r in range(4):
        _restrict(b0, r, ne if r < 2 else ns, za, zb, st, r, work)
    sl[0], sr[0] = za, zb
    top = 1
    ok = True
    while top > 0:
        top -= 1
        zl, zr = sl[top], sr[top]
        lo, hi, _, num_lo, num_hi, _ = _joint(st, 4 * top, ne, ns, pw, 0.5 * (zl + zr), kappa)
        if lo > lim:
            continue
        if hi <= lim:
            ok &= _append(zbuf, zcount, 3, zl, zr)
            continue
        if num_lo > 0 or num_hi < 0:
            ok &= _monotone(pw, ne, ns, 2, 3, kappa, lim, zl, zr, tol_z, zbuf, zcount)
            continue
        if zr - zl < eps_z or top + 2 > CAP:
            ok &= _append(zbuf, zcount, 3, zl, zr)
            continue
        splits += 1
        top = _push(st, sl, sr, top, 4, ne, ns)
    return ok, splits


def _minimum(
    pw: Any, b0: Any, ne: int, ns: int, kappa: float, eps_z: float, tol: float,
    best: float, best_z: float, st: Any, sl: Any, sr: Any, tol_z: float,
) -> tuple[float, float]:  # fmt: skip
    """Certified minimum of d on the piece, or ``best`` when nothing here is lower.

    A node on which d is certified monotone, or d² convex, is settled exactly
    (an end, or the root of the slope by ``_valley``) instead of split.
    """
    for r in range(4):
        for i in range(W):
            st[r, i] = b0[r, i]
    sl[0], sr[0] = 0.0, 1.0
    lo, _, dm, num_lo, num_hi, smooth = _joint(st, 0, ne, ns, pw, 0.5, kappa)
    if lo >= best - tol * (1.0 + best):
        return best, best_z  # an earlier piece is already as close: nothing to seed here
    for g in range(SEEDS + 1):
        z = g / SEEDS
        d = _value(pw, ne, ns, 2, z, kappa)
        if d < best:
            best, best_z = d, z + 2.0  # z + 2 marks "on this piece" for the caller
    top = 1
    root = True
    while top > 0:
        top -= 1
        zl, zr = sl[top], sr[top]
        zm = 0.5 * (zl + zr)
        if root:  # the root's bounds are the ones computed above
            root = False
        else:
            lo, _, dm, num_lo, num_hi, smooth = _joint(st, 4 * top, ne, ns, pw, zm, kappa)
        if dm < best:
            best, best_z = dm, zm + 2.0
        if lo >= best - tol * (1.0 + best):
            continue
        if zr - zl < eps_z or top + 2 > CAP:
            # a leaf that may still hold less: a kink no bound settles (an axis distance
            # reaching 0, the path through a box corner), where its middle erred by the
            # leaf's width times the speed; its least attained value instead
            z, d = _golden(pw, ne, ns, kappa, zl, zr, tol_z)
            if d < best:
                best, best_z = d, z + 2.0
            continue
        if num_lo > 0 or num_hi < 0:  # monotone: the least value is at an end
            z = zl if num_lo > 0 else zr
            d = _value(pw, ne, ns, 2, z, kappa)
            if d < best:
                best, best_z = d, z + 2.0
            continue
        if not smooth:  # _convexity would say -inf
            top = _push(st, sl, sr, top, 4, ne, ns)
            continue
        curvature, gx, gy = _convexity(st, 4 * top, ne, ns, kappa)
        if curvature > 0:
            z = _valley(pw, ne, ns, gx, gy, kappa, zl, zr, tol_z)
            d = _value(pw, ne, ns, 2, z, kappa)
            if d < best:
                best, best_z = d, z + 2.0
            continue
        top = _push(st, sl, sr, top, 4, ne, ns)
    return best, best_z


if njit is not None:
    # called per node: inlined, so numba can drop the rows' reference counts; each
    # search stays a function
    _fn = njit(cache=True, error_model="numpy")
    _inline = njit(cache=True, error_model="numpy", inline="always")
    for _name in ("_append", "_push", "_monotone"):
        globals()[_name] = _inline(globals()[_name])
    for _name in ("_axis_set", "_euclid_set", "_minimum"):
        globals()[_name] = _fn(globals()[_name])
