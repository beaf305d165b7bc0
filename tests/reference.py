"""Independent references for the numerics: equation (1) of the paper, evaluated densely.

Written from docs/model.md alone (the kernel blocks and the joint position/velocity
posterior), sharing no code with ``tubecast.service``.
"""

from __future__ import annotations

from itertools import pairwise

import mpmath
import numpy as np
from scipy.optimize import minimize_scalar


def de_casteljau(points, w):
    """The Bézier curve of ``points`` (rows of numbers of any exact kind: ``Fraction``,
    ``mpmath.mpf``) at ``w`` in [0, 1], computed in that kind's arithmetic."""
    pts = [list(p) for p in points]
    while len(pts) > 1:
        pts = [[(1 - w) * a + w * b for a, b in zip(p, q, strict=True)] for p, q in pairwise(pts)]
    return pts[0]


def _blocks(u: np.ndarray, w: np.ndarray, tf: float, tv: float):
    uu, ww = np.meshgrid(u, w, indexing="ij")
    m = np.minimum(uu, ww)
    kff = tf**2 * (m**3 / 3 + np.abs(uu - ww) * m**2 / 2)
    kfg = tf * tv * np.where(uu < ww, uu**2 / 2, uu * ww - ww**2 / 2)  # cov(f(u), f'(w))
    kgf = tf * tv * np.where(ww < uu, ww**2 / 2, uu * ww - uu**2 / 2)  # cov(f'(u), f(w))
    kgg = tv**2 * m
    return kff, kfg, kgf, kgg


def dense_posterior(s, p, v, rp, rv, query, tf=10.0, tv=30.0, tau=11.0, refine=3):
    """Posterior mean and variance of position at local times ``query`` (one axis).

    ``s`` are local data times (observations and intention), ``p, v`` the data,
    ``rp, rv`` their noise variances. The Gram matrix and residuals are formed
    in extended precision (``np.longdouble``) and the double Cholesky solves
    are refined ``refine`` times, so the reference stays accurate where the
    windows are long and the plain double evaluation of equation (1) is not.
    """
    ld = np.longdouble
    s, query = np.asarray(s, ld), np.asarray(query, ld)
    tf, tv = ld(tf), ld(tv)
    u, uq = s + ld(tau), query + ld(tau)
    kff, kfg, kgf, kgg = _blocks(u, u, tf, tv)
    k = np.block([[kff, kfg], [kgf, kgg]]) + np.diag(np.concatenate([rp, rv]).astype(ld))
    qff, qfg, _, _ = _blocks(uq, u, tf, tv)
    ks = np.hstack([qff, qfg])  # (q, 2n)
    y = np.concatenate([p, v]).astype(ld)
    chol = np.linalg.cholesky(k.astype(float))

    def solve(rhs: np.ndarray) -> np.ndarray:
        x = np.linalg.solve(chol.T, np.linalg.solve(chol, rhs.astype(float))).astype(ld)
        for _ in range(refine):
            r = rhs - k @ x
            x = x + np.linalg.solve(chol.T, np.linalg.solve(chol, r.astype(float)))
        return x

    alpha = solve(y)
    kinv_ks = solve(ks.T)
    mean = ks @ alpha
    var = tf**2 * uq**3 / 3 - np.einsum("qi,iq->q", ks, kinv_ks)
    return mean.astype(float), var.astype(float)


def mp_posterior(s, p, v, rp, rv, query, tf=10.0, tv=30.0, tau=11.0, dps=50):
    """The same in ``mpmath`` at ``dps`` digits: the high-precision reference."""
    with mpmath.workdps(dps):
        f = mpmath.mpf
        u = [f(x) + f(tau) for x in s]
        n = len(u)
        tf, tv = f(tf), f(tv)

        def kff(a, b):
            m = min(a, b)
            return tf**2 * (m**3 / 3 + abs(a - b) * m**2 / 2)

        def kfg(a, b):
            return tf * tv * (a**2 / 2 if a < b else a * b - b**2 / 2)

        def kgg(a, b):
            return tv**2 * min(a, b)

        k = mpmath.matrix(2 * n, 2 * n)
        for i in range(n):
            for j in range(n):
                k[i, j] = kff(u[i], u[j])
                k[i, n + j] = kfg(u[i], u[j])
                k[n + i, j] = kfg(u[j], u[i])
                k[n + i, n + j] = kgg(u[i], u[j])
            k[i, i] += f(rp[i])
            k[n + i, n + i] += f(rv[i])
        y = mpmath.matrix([f(x) for x in p] + [f(x) for x in v])
        alpha = mpmath.lu_solve(k, y)
        means, varss = [], []
        for q in query:
            uq = f(q) + f(tau)
            ks = mpmath.matrix([kff(uq, x) for x in u] + [kfg(uq, x) for x in u])
            means.append(float(sum(ks[i] * alpha[i] for i in range(2 * n))))
            kinv = mpmath.lu_solve(k, ks)
            varss.append(float(tf**2 * uq**3 / 3 - sum(ks[i] * kinv[i] for i in range(2 * n))))
        return np.array(means), np.array(varss)


class DenseWorld:
    """The test's own evaluation of the tube (equation (1), double precision) and distances.

    ``data`` is a window ``(t, pos, vel, pvar, vvar, intent)`` as the engine takes it;
    ``path`` maps absolute times (q,) to positions (q, 2), computed independently.
    """

    def __init__(self, data, path, hyper=(10.0, 30.0, 11.0)):
        t, pos, vel, pvar, vvar, intent = data
        times = t if intent is None else np.append(t, intent[0])
        self.t_a = float(times[0])
        self.s = times - times[0]
        self.cols = []
        for axis in (0, 1):
            cols = [a[:, axis] for a in (pos, vel, pvar, vvar)]
            if intent is not None:
                cols = [np.append(c, intent[1 + i][axis]) for i, c in enumerate(cols)]
            self.cols.append(cols)
        self.path = path
        self.hyper = hyper

    def axis_distances(self, q: np.ndarray, kappa: float) -> np.ndarray:
        """(q, 2) per-axis distances d_x, d_y at absolute times."""
        local = q - self.t_a
        out = np.empty((len(q), 2))
        psi = self.path(q)
        for axis in (0, 1):
            p, v, rp, rv = self.cols[axis]
            mu, var = dense_posterior(self.s, p, v, rp, rv, local, *self.hyper, refine=0)
            out[:, axis] = np.maximum(
                0.0, np.abs(psi[:, axis] - mu) - kappa * np.sqrt(np.maximum(var, 0.0))
            )
        return out

    def sets(
        self, lo: float, hi: float, delta: float, kappa: float, samples: int = 100_001, extra=()
    ):
        """Brute force: intervals of d_x ≤ Δ, d_y ≤ Δ and d ≤ Δ, plus min d, on [lo, hi].

        Sampled at ``samples`` points plus ``extra`` ones (breakpoints, where a
        discontinuous path may reach its minimum), each boundary refined by
        bisection to 1e-11 s.
        """
        extra = np.asarray(extra, dtype=float)
        q = np.union1d(np.linspace(lo, hi, samples), extra[(extra >= lo) & (extra <= hi)])
        dd = self.axis_distances(q, kappa)
        fns = {
            "x": lambda z: self.axis_distances(z, kappa)[:, 0],
            "y": lambda z: self.axis_distances(z, kappa)[:, 1],
            "d": lambda z: np.hypot(*self.axis_distances(z, kappa).T),
        }
        vals = {"x": dd[:, 0], "y": dd[:, 1], "d": np.hypot(dd[:, 0], dd[:, 1])}
        out = {}
        for key, val in vals.items():
            inside = val <= delta
            out[key] = _runs(q, inside, lambda z, f=fns[key]: f(np.atleast_1d(z))[0] <= delta)
        i = int(np.argmin(vals["d"]))
        a, b = q[max(i - 1, 0)], q[min(i + 1, len(q) - 1)]
        best = minimize_scalar(
            lambda z: float(fns["d"](np.atleast_1d(z))[0]),
            bounds=(a, b),
            method="bounded",
            options={"xatol": 1e-12},
        )
        out["min"] = min((float(vals["d"][i]), float(q[i])), (float(best.fun), float(best.x)))
        return out


def _runs(q, inside, pred):
    runs = []
    n = len(q)
    i = 0
    while i < n:
        if not inside[i]:
            i += 1
            continue
        j = i
        while j + 1 < n and inside[j + 1]:
            j += 1
        a = q[i] if i == 0 else _bisect(q[i - 1], q[i], pred, want_left=False)
        b = q[j] if j == n - 1 else _bisect(q[j], q[j + 1], pred, want_left=True)
        runs.append((a, b))
        i = j + 1
    return runs


def _bisect(a, b, pred, want_left):
    """Boundary between ``a`` and ``b``; ``want_left``: pred(a) true, pred(b) false."""
    for _ in range(60):
        if b - a < 1e-11:
            break
        m = 0.5 * (a + b)
        if pred(m) == want_left:
            a = m
        else:
            b = m
    return a if want_left else b
