"""The separation d of a path from a tube on one piece: its values, and its bounds on a node.

On a piece the error ``e = ψ − μ`` and the variance ``S = σ²`` of each axis are
polynomials in ``z ∈ [0, 1]``: power coefficients in rows e_x, e_y, S_x, S_y of
``pw``, a node's Bernstein coefficients in four rows of ``b``. The axis distance
is ``d_a = max(0, |e| − κσ)`` and ``d = √(d_x² + d_y²)``. The search prunes,
settles and splits nodes by these bounds: coefficient ranges (derivative ranges
from differences) intersected with the mean-value form ``d(½) ± ½ max|d'|``,
which stays tight at grazes; d·d' (d monotone when it excludes 0); and
(d²/2)'' (d² convex when it is positive).
"""

from __future__ import annotations

import math
from typing import Any

from .bernstein import _range1, _ranges
from .statespace import njit


def _axis_d(e: float, s: float, kappa: float) -> float:
    """d_axis = max(0, |e| − κσ) from the error ``e`` and the variance ``s`` (σ²)."""
    return max(0.0, abs(e) - kappa * math.sqrt(max(s, 0.0)))


def _axis(
    b: Any, re: int, rs: int, ne: int, ns: int, em: float, sm: float, kappa: float
) -> tuple[float, float, float, float, float, bool]:
    """Bounds of d_axis on a node (e in row ``re``, S in ``rs``), its value at ½, slope
    bounds of |e| − κσ, and whether e is sign-definite."""
    elo, ehi, e1lo, e1hi = _range1(b, re, ne)
    slo, shi, s1lo, s1hi = _range1(b, rs, ns)
    sig_lo, sig_hi = math.sqrt(max(slo, 0.0)), math.sqrt(max(shi, 0.0))
    pos, neg = elo > 0, ehi < 0
    abs_lo = min(abs(elo), abs(ehi)) if (pos or neg) else 0.0
    abs_hi = max(abs(elo), abs(ehi))
    dlo = max(0.0, abs_lo - kappa * sig_hi)
    dhi = max(0.0, abs_hi - kappa * sig_lo)
    dmid = _axis_d(em, sm, kappa)
    if pos:
        a_lo, a_hi = e1lo, e1hi
    elif neg:
        a_lo, a_hi = -e1hi, -e1lo
    else:
        emax = max(abs(e1lo), abs(e1hi))
        a_lo, a_hi = -emax, emax
    if kappa == 0.0:
        return dlo, dhi, dmid, a_lo, a_hi, pos or neg
    if sig_lo > 0:
        c1, c2 = s1lo / (2 * sig_lo), s1lo / (2 * sig_hi)
        c3, c4 = s1hi / (2 * sig_lo), s1hi / (2 * sig_hi)
        r_lo, r_hi = min(c1, c2, c3, c4), max(c1, c2, c3, c4)
        return dlo, dhi, dmid, a_lo - kappa * r_hi, a_hi - kappa * r_lo, pos or neg
    return dlo, dhi, dmid, -math.inf, math.inf, pos or neg


def _joint(
    b: Any, base: int, ne: int, ns: int, pw: Any, zm: float, kappa: float
) -> tuple[float, float, float, float, float, bool]:
    """Bounds of d on a node (rows e_x, e_y, S_x, S_y from ``base``), d at its middle ``zm``
    (piece units), bounds of d·d', and whether d can be smooth there (each axis 0
    throughout, or sign-definite e, d_a > 0 and σ_a > 0: what ``_convexity`` needs first;
    when this is False it would return -inf)."""
    ex, ey, sx, sy = _rows_at(pw, ne, ns, zm)
    sq_lo = sq_hi = sq_mid = 0.0
    num_lo = num_hi = 0.0
    smooth = True
    for a in range(2):
        em, sm = (ex, sx) if a == 0 else (ey, sy)
        dlo, dhi, dmid, h_lo, h_hi, definite = _axis(
            b, base + a, base + 2 + a, ne, ns, em, sm, kappa
        )
        if dhi > 0 and (not (definite and dlo > 0) or h_lo == -math.inf):  # or σ = 0
            smooth = False
        sq_lo += dlo * dlo
        sq_hi += dhi * dhi
        sq_mid += dmid * dmid
        if dhi <= 0:
            sl = sh = 0.0
        elif dlo <= 0:
            sl, sh = min(h_lo, 0.0), max(h_hi, 0.0)
        else:
            sl, sh = h_lo, h_hi
        p1, p2, p3, p4 = dlo * sl, dlo * sh, dhi * sl, dhi * sh
        p1 = math.inf if p1 != p1 else p1
        p2 = math.inf if p2 != p2 else p2
        p3 = math.inf if p3 != p3 else p3
        p4 = math.inf if p4 != p4 else p4
        num_lo += min(p1, p2, p3, p4)
        num_hi += max(p1, p2, p3, p4)
    lo, hi, dm = math.sqrt(sq_lo), math.sqrt(sq_hi), math.sqrt(sq_mid)
    if lo > 0:
        mv = max(abs(num_lo), abs(num_hi)) / lo
        if mv == mv and mv < math.inf:
            lo = max(lo, dm - 0.5 * mv)
            hi = min(hi, dm + 0.5 * mv)
    return lo, max(hi, lo), dm, num_lo, num_hi, smooth


def _rows_at(pw: Any, ne: int, ns: int, z: float) -> tuple[float, float, float, float]:
    """e_x, e_y, S_x, S_y at ``z`` (piece units); loops inline, no array views or calls."""
    ex = ey = sx = sy = 0.0
    for j in range(ne, -1, -1):
        ex = ex * z + pw[0, j]
        ey = ey * z + pw[1, j]
    for j in range(ns, -1, -1):
        sx = sx * z + pw[2, j]
        sy = sy * z + pw[3, j]
    return ex, ey, sx, sy


def _value(pw: Any, ne: int, ns: int, mode: int, z: float, kappa: float) -> float:
    """d_x (mode 0), d_y (mode 1) or d (mode 2) at ``z`` from the piece's power coefficients."""
    if mode < 2:  # one axis: its two rows only (most calls come from its crossings)
        e = s = 0.0
        for j in range(ne, -1, -1):
            e = e * z + pw[mode, j]
        for j in range(ns, -1, -1):
            s = s * z + pw[2 + mode, j]
        return _axis_d(e, s, kappa)
    ex, ey, sx, sy = _rows_at(pw, ne, ns, z)
    dx, dy = _axis_d(ex, sx, kappa), _axis_d(ey, sy, kappa)
    return math.sqrt(dx * dx + dy * dy)


def _convexity(b: Any, base: int, ne: int, ns: int, kappa: float) -> tuple[float, float, float]:
    """Lower bound of (d²/2)'' on a node where d is smooth, else −inf.

    Each axis must be either 0 throughout (sign 0) or ``±e − κ√S > 0``
    with sign-definite e (sign ±1); then d_a'' = ±e'' − κ(√S)'' and
    (d²/2)'' = Σ d_a'² + d_a d_a'', bounded by interval arithmetic. Returns the
    bound and the two signs.
    """
    total = 0.0
    gx = gy = 0.0
    for a in range(2):
        elo, ehi, e1lo, e1hi, e2lo, e2hi = _ranges(b, base + a, ne)
        slo, shi, s1lo, s1hi, s2lo, s2hi = _ranges(b, base + 2 + a, ns)
        sig_lo, sig_hi = math.sqrt(max(slo, 0.0)), math.sqrt(max(shi, 0.0))
        dhi = max(0.0, max(abs(elo), abs(ehi)) - kappa * sig_lo)
        if dhi <= 0:
            continue
        if not (elo > 0 or ehi < 0):
            return -math.inf, 0.0, 0.0
        sg = 1.0 if elo > 0 else -1.0
        dlo = min(abs(elo), abs(ehi)) - kappa * sig_hi
        if dlo <= 0:
            return -math.inf, 0.0, 0.0
        if a == 0:
            gx = sg
        else:
            gy = sg
        if sg > 0:
            a1lo, a1hi, a2lo, a2hi = e1lo, e1hi, e2lo, e2hi
        else:
            a1lo, a1hi, a2lo, a2hi = -e1hi, -e1lo, -e2hi, -e2lo
        if kappa > 0:
            if sig_lo <= 0:
                return -math.inf, 0.0, 0.0
            # S'/(2√S), S''/(2√S) and S'²/(4 S^1.5) as intervals
            i1, i2 = 0.5 / sig_hi, 0.5 / sig_lo
            c = (s1lo * i1, s1lo * i2, s1hi * i1, s1hi * i2)
            r1lo, r1hi = min(c), max(c)
            c = (s2lo * i1, s2lo * i2, s2hi * i1, s2hi * i2)
            qlo, qhi = min(c), max(c)
            sq_lo = 0.0 if s1lo <= 0 <= s1hi else min(s1lo * s1lo, s1hi * s1hi)
            sq_hi = max(s1lo * s1lo, s1hi * s1hi)
            plo = sq_lo / (4 * shi * sig_hi)
            phi = sq_hi / (4 * slo * sig_lo)
            a1lo, a1hi = a1lo - kappa * r1hi, a1hi - kappa * r1lo
            a2lo, a2hi = a2lo - kappa * (qhi - plo), a2hi - kappa * (qlo - phi)
        slope2 = 0.0 if a1lo <= 0 <= a1hi else min(a1lo * a1lo, a1hi * a1hi)
        total += slope2 + (dlo * a2lo if a2lo >= 0 else dhi * a2lo)
    return total, gx, gy


def _slope(pw: Any, ne: int, ns: int, gx: float, gy: float, z: float, kappa: float) -> float:
    """(d²/2)' = Σ d_a d_a' at ``z`` on the axes whose sign ``g`` is ±1 (piece units)."""
    total = 0.0
    for a in range(2):
        sign = gx if a == 0 else gy
        if sign == 0:
            continue
        e = de = s = ds = 0.0
        for j in range(ne, -1, -1):
            de = de * z + e
            e = e * z + pw[a, j]
        for j in range(ns, -1, -1):
            ds = ds * z + s
            s = s * z + pw[2 + a, j]
        root = math.sqrt(max(s, 0.0))
        d = sign * e - kappa * root
        d1 = sign * de - (kappa * ds / (2 * root) if kappa > 0 else 0.0)
        total += d * d1
    return total


if njit is not None:
    # called per node: inlined, so numba can drop the rows' reference counts
    _inline = njit(cache=True, error_model="numpy", inline="always")
    for _name in ("_axis_d", "_axis", "_joint", "_rows_at", "_value", "_convexity", "_slope"):
        globals()[_name] = _inline(globals()[_name])
