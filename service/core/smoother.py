"""Posterior of the cubic-spline GP at its data times, in O(N).

The shifted cubic-spline kernel is the integrated Wiener process started at
``u = 0``: with a standard Brownian motion ``W``, position ``f = θ_f ∫₀ᵘ W``
and velocity ``g = θ_v W`` have exactly the covariances of SPEC §2. So the
joint position/velocity posterior of equation (1) equals a Kalman filter plus
Rauch–Tung–Striebel smoother on the state ``z = (∫W, W)`` (tests prove the
equality against a dense evaluation of equation (1)). Every 2×2 operation is
written out in floats: at these sizes that beats numpy's per-call overhead.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from .hyper import AxisHyper

Mat = tuple[float, float, float]  # symmetric 2×2 as (a, b, d) = [[a, b], [b, d]]


def _q(h: float) -> Mat:
    """Process noise of the integrated Wiener process over ``h``."""
    return (h * h * h / 3.0, h * h / 2.0, h)


def _inv(a: float, b: float, d: float) -> Mat:
    det = a * d - b * b
    if not det > 0.0:
        # Positive definite in exact arithmetic (Q(h) > 0 for h > 0); rounding on
        # extreme windows can break that, so fall back to a relative jitter.
        jitter = 1e-12 * max(abs(a), abs(d), 1e-300)
        a, d = a + jitter, d + jitter
        det = a * d - b * b
    return (d / det, -b / det, a / det)


def smooth_axis(
    u: Sequence[float],
    p: Sequence[float],
    v: Sequence[float],
    rp: Sequence[float],
    rv: Sequence[float],
    hyper: AxisHyper,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Smoothed states at the data times of one axis.

    Args:
        u: (n,) kernel arguments ``s + τ``, strictly increasing and > 0.
        p, v: (n,) observed positions and velocities.
        rp, rv: (n,) their noise variances, ≥ 0.
        hyper: the axis's kernel hyperparameters.

    Returns:
        ``(m, P, C)``: means (n, 2) and covariances (n, 2, 2) of ``z = (∫W, W)``
        given all data, and cross-covariances (n − 1, 2, 2) of ``(z_k, z_{k+1})``.
    """
    n = len(u)
    tf, tv = hyper.theta_f, hyper.theta_v
    tf2, tv2 = tf * tf, tv * tv
    mf: list[tuple[float, float]] = []
    pf: list[Mat] = []
    mp: list[tuple[float, float]] = []
    pp: list[Mat] = []
    m0, m1 = 0.0, 0.0
    a, b, d = 0.0, 0.0, 0.0
    prev = 0.0
    for k in range(n):
        h = u[k] - prev
        prev = u[k]
        # predict: F = [[1, h], [0, 1]]
        m0, m1 = m0 + h * m1, m1
        qa, qb, qd = _q(h)
        a, b, d = a + 2.0 * h * b + h * h * d + qa, b + h * d + qb, d + qd
        mp.append((m0, m1))
        pp.append((a, b, d))
        # update with y = (p/θf, v/θv), R = diag(rp/θf², rv/θv²), H = I
        ra, rd = rp[k] / tf2, rv[k] / tv2
        sa, sb, sd = _inv(a + ra, b, d + rd)
        y0, y1 = p[k] / tf - m0, v[k] / tv - m1
        # K = P S⁻¹
        k00, k01 = a * sa + b * sb, a * sb + b * sd
        k10, k11 = b * sa + d * sb, b * sb + d * sd
        m0, m1 = m0 + k00 * y0 + k01 * y1, m1 + k10 * y0 + k11 * y1
        if ra + rd < a + d:
            # P⁺ = R − R S⁻¹ R: no cancellation when the data is sharper than the prior
            a, b, d = ra - ra * sa * ra, -ra * sb * rd, rd - rd * sd * rd
        else:
            # P⁺ = P − P S⁻¹ P
            a, b, d = a - (k00 * a + k01 * b), b - (k00 * b + k01 * d), d - (k10 * b + k11 * d)
        mf.append((m0, m1))
        pf.append((a, b, d))

    ms: list[tuple[float, float]] = [mf[-1]] * n
    ps: list[Mat] = [pf[-1]] * n
    cs: list[tuple[float, float, float, float]] = [(0.0, 0.0, 0.0, 0.0)] * max(n - 1, 0)
    s0, s1 = mf[-1]
    sa_, sb_, sd_ = pf[-1]
    for k in range(n - 2, -1, -1):
        h = u[k + 1] - u[k]
        fa, fb, fd = pf[k]
        pa, pb, pd = pp[k + 1]
        ia, ib, id_ = _inv(pa, pb, pd)
        # P_f F^T, F^T = [[1, 0], [h, 1]]
        t00, t01 = fa + h * fb, fb
        t10, t11 = fb + h * fd, fd
        g00, g01 = t00 * ia + t01 * ib, t00 * ib + t01 * id_
        g10, g11 = t10 * ia + t11 * ib, t10 * ib + t11 * id_
        q0, q1 = mp[k + 1]
        e0, e1 = s0 - q0, s1 - q1
        s0n = mf[k][0] + g00 * e0 + g01 * e1
        s1n = mf[k][1] + g10 * e0 + g11 * e1
        # C = G P_s(k+1)
        cs[k] = (
            g00 * sa_ + g01 * sb_,
            g00 * sb_ + g01 * sd_,
            g10 * sa_ + g11 * sb_,
            g10 * sb_ + g11 * sd_,
        )
        # P_s(k) = P_f + G (P_s(k+1) − P_pred(k+1)) Gᵀ
        da, db, dd = sa_ - pa, sb_ - pb, sd_ - pd
        w00, w01 = g00 * da + g01 * db, g00 * db + g01 * dd
        w10, w11 = g10 * da + g11 * db, g10 * db + g11 * dd
        sa_ = fa + w00 * g00 + w01 * g01
        sb_ = fb + 0.5 * ((w00 * g10 + w01 * g11) + (w10 * g00 + w11 * g01))
        sd_ = fd + w10 * g10 + w11 * g11
        s0, s1 = s0n, s1n
        ms[k] = (s0, s1)
        ps[k] = (sa_, sb_, sd_)
    p_arr = np.array(ps)
    return (
        np.array(ms),
        p_arr[:, [0, 1, 1, 2]].reshape(n, 2, 2),
        np.array(cs).reshape(-1, 2, 2) if cs else np.empty((0, 2, 2)),
    )
