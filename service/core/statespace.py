"""Posterior of the cubic-spline GP in state-space form, and its exact pieces, in O(N).

The shifted cubic-spline kernel is the integrated Wiener process started at
``u = 0``: with a standard Brownian motion ``W``, position ``f = θ_f ∫₀ᵘ W``
and velocity ``g = θ_v W`` have exactly the covariances of docs/model.md. So the
joint position/velocity posterior of equation (1) equals a Kalman filter plus
Rauch–Tung–Striebel smoother on the state ``z = (∫W, W)`` (tests prove the
equality against a dense evaluation of equation (1)). Every 2×2 operation is
written out in scalars and compiled with numba when it is installed (the
``service`` extra); without numba the same source runs interpreted.

Ill-conditioned windows: only 2×2 matrices are ever inverted (innovation and
predicted covariances, positive definite in exact arithmetic). When rounding
makes one singular, a relative jitter of 1e-12 is added to its diagonal — the
fallback in place of a failing Cholesky of a dense 2N × 2N system.
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np

from .numba_cache import drop_stale, ensure_writable

njit: Any
_cache = ensure_writable()  # before numba reads NUMBA_CACHE_DIR
drop_stale(os.path.dirname(os.path.abspath(__file__)))  # before any kernel is loaded
try:  # pragma: no cover - exercised when numba is installed
    from numba import njit
    from numba.core import config as _numba_config

    if _cache is not None:  # numba may have been imported, and read it, before us
        _numba_config.CACHE_DIR = _cache  # type: ignore[attr-defined]
except ImportError:  # pragma: no cover
    njit = None

AVAILABLE = njit is not None


def _axis_pieces(u: Any, p: Any, v: Any, rp: Any, rv: Any, tf: float, tv: float) -> tuple[Any, Any]:
    n = u.shape[0]
    tf2, tv2 = tf * tf, tv * tv
    mf = np.empty((n, 2))
    pf = np.empty((n, 3))
    mp = np.empty((n, 2))
    pp = np.empty((n, 3))
    m0 = m1 = 0.0
    a = b = d = 0.0
    prev = 0.0
    for k in range(n):
        h = u[k] - prev
        prev = u[k]
        m0 = m0 + h * m1
        a, b, d = (a + 2.0 * h * b + h * h * d + h * h * h / 3.0, b + h * d + h * h / 2.0, d + h)
        mp[k, 0], mp[k, 1] = m0, m1
        pp[k, 0], pp[k, 1], pp[k, 2] = a, b, d
        ra, rd = rp[k] / tf2, rv[k] / tv2
        xa, xb, xd = a + ra, b, d + rd
        det = xa * xd - xb * xb
        if not det > 0.0:  # PD in exact arithmetic; rounding on extreme windows: add jitter
            jit = 1e-12 * max(abs(xa), abs(xd), 1e-300)
            xa, xd = xa + jit, xd + jit
            det = xa * xd - xb * xb
        sa, sb, sd = xd / det, -xb / det, xa / det
        y0, y1 = p[k] / tf - m0, v[k] / tv - m1
        k00, k01 = a * sa + b * sb, a * sb + b * sd
        k10, k11 = b * sa + d * sb, b * sb + d * sd
        m0, m1 = m0 + k00 * y0 + k01 * y1, m1 + k10 * y0 + k11 * y1
        if ra + rd < a + d:
            a, b, d = ra - ra * sa * ra, -ra * sb * rd, rd - rd * sd * rd
        else:
            a, b, d = a - (k00 * a + k01 * b), b - (k00 * b + k01 * d), d - (k10 * b + k11 * d)
        mf[k, 0], mf[k, 1] = m0, m1
        pf[k, 0], pf[k, 1], pf[k, 2] = a, b, d
    ms = np.empty((n, 2))
    ps = np.empty((n, 3))
    cs = np.empty((max(n - 1, 1), 4))
    s0, s1 = mf[n - 1, 0], mf[n - 1, 1]
    sa_, sb_, sd_ = pf[n - 1, 0], pf[n - 1, 1], pf[n - 1, 2]
    ms[n - 1, 0], ms[n - 1, 1] = s0, s1
    ps[n - 1, 0], ps[n - 1, 1], ps[n - 1, 2] = sa_, sb_, sd_
    for k in range(n - 2, -1, -1):
        h = u[k + 1] - u[k]
        fa, fb, fd = pf[k, 0], pf[k, 1], pf[k, 2]
        pa, pb, pd = pp[k + 1, 0], pp[k + 1, 1], pp[k + 1, 2]
        det = pa * pd - pb * pb
        if not det > 0.0:
            jit = 1e-12 * max(abs(pa), abs(pd), 1e-300)
            pa, pd = pa + jit, pd + jit
            det = pa * pd - pb * pb
        ia, ib, id_ = pd / det, -pb / det, pa / det
        t00, t01 = fa + h * fb, fb
        t10, t11 = fb + h * fd, fd
        g00, g01 = t00 * ia + t01 * ib, t00 * ib + t01 * id_
        g10, g11 = t10 * ia + t11 * ib, t10 * ib + t11 * id_
        e0, e1 = s0 - mp[k + 1, 0], s1 - mp[k + 1, 1]
        s0n = mf[k, 0] + g00 * e0 + g01 * e1
        s1n = mf[k, 1] + g10 * e0 + g11 * e1
        cs[k, 0], cs[k, 1] = g00 * sa_ + g01 * sb_, g00 * sb_ + g01 * sd_
        cs[k, 2], cs[k, 3] = g10 * sa_ + g11 * sb_, g10 * sb_ + g11 * sd_
        da, db, dd = sa_ - pp[k + 1, 0], sb_ - pp[k + 1, 1], sd_ - pp[k + 1, 2]
        w00, w01 = g00 * da + g01 * db, g00 * db + g01 * dd
        w10, w11 = g10 * da + g11 * db, g10 * db + g11 * dd
        sa_ = fa + w00 * g00 + w01 * g01
        sb_ = fb + 0.5 * ((w00 * g10 + w01 * g11) + (w10 * g00 + w11 * g01))
        sd_ = fd + w10 * g10 + w11 * g11
        s0, s1 = s0n, s1n
        ms[k, 0], ms[k, 1] = s0, s1
        ps[k, 0], ps[k, 1], ps[k, 2] = sa_, sb_, sd_
    mean = np.zeros((4, n))
    var = np.zeros((7, n))
    g = np.zeros((4, 4))  # [basis function, ascending power]
    s4 = np.zeros((4, 4))
    m4 = np.zeros(4)
    for i in range(n - 1):
        h = u[i + 1] - u[i]
        ih = 1.0 / h
        ih2, ih3 = ih * ih, ih * ih * ih
        g[:, :] = 0.0
        g[0, 0], g[0, 2], g[0, 3] = 1.0, -3.0 * ih2, 2.0 * ih3
        g[1, 1], g[1, 2], g[1, 3] = 1.0, -2.0 * ih, ih2
        g[2, 2], g[2, 3] = 3.0 * ih2, -2.0 * ih3
        g[3, 2], g[3, 3] = -ih, ih2
        m4[0], m4[1], m4[2], m4[3] = ms[i, 0], ms[i, 1], ms[i + 1, 0], ms[i + 1, 1]
        s4[0, 0], s4[0, 1], s4[1, 0], s4[1, 1] = ps[i, 0], ps[i, 1], ps[i, 1], ps[i, 2]
        s4[2, 2], s4[2, 3], s4[3, 2], s4[3, 3] = (
            ps[i + 1, 0],
            ps[i + 1, 1],
            ps[i + 1, 1],
            ps[i + 1, 2],
        )
        s4[0, 2], s4[0, 3], s4[1, 2], s4[1, 3] = cs[i, 0], cs[i, 1], cs[i, 2], cs[i, 3]
        s4[2, 0], s4[3, 0], s4[2, 1], s4[3, 1] = cs[i, 0], cs[i, 1], cs[i, 2], cs[i, 3]
        asc_m = np.zeros(4)
        asc_v = np.zeros(7)
        for f in range(4):
            for q in range(4):
                asc_m[q] += m4[f] * g[f, q]
        for f in range(4):
            for e in range(4):
                sfe = s4[f, e]
                if sfe == 0.0:
                    continue
                for q in range(4):
                    gq = g[f, q] * sfe
                    if gq == 0.0:
                        continue
                    for r in range(4):
                        asc_v[q + r] += gq * g[e, r]
        asc_v[3] += 1.0 / 3.0
        asc_v[4] -= ih
        asc_v[5] += ih2
        asc_v[6] -= ih3 / 3.0
        for q in range(4):
            mean[3 - q, i] = tf * asc_m[q]
        for q in range(7):
            var[6 - q, i] = tf2 * asc_v[q]
    mean[3, n - 1] = tf * ms[n - 1, 0]
    mean[2, n - 1] = tf * ms[n - 1, 1]
    var[6, n - 1] = tf2 * ps[n - 1, 0]
    var[5, n - 1] = tf2 * 2.0 * ps[n - 1, 1]
    var[4, n - 1] = tf2 * ps[n - 1, 2]
    var[3, n - 1] = tf2 / 3.0
    return mean, var


compiled_axis_pieces = njit(cache=True)(_axis_pieces) if njit is not None else None
"""``(u, p, v, rp, rv, θ_f, θ_v) → (mean (4, n), var (7, n))`` compiled, or None."""
python_axis_pieces = _axis_pieces
"""The same function, interpreted."""
