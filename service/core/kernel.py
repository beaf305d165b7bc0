"""The shifted cubic-spline kernel of docs/model.md and its derivative blocks (dense form).

The engine itself uses the equivalent state-space form (``statespace``), which is
O(N) and better conditioned; these blocks state the model, build dense Gram
matrices for small problems, and are what the tests hold the engine to.
"""

from __future__ import annotations

import numpy as np

from .hyper import AxisHyper


def blocks(
    u: np.ndarray, w: np.ndarray, hyper: AxisHyper
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``k(u, w)``, ``cov(f(u), f'(w))``, ``cov(f'(u), f(w))``, ``cov(f'(u), f'(w))``.

    ``u`` (a,) and ``w`` (b,) are kernel arguments ``s + τ``; each block is (a, b).
    """
    uu, ww = np.meshgrid(np.asarray(u, float), np.asarray(w, float), indexing="ij")
    m = np.minimum(uu, ww)
    tf, tv = hyper.theta_f, hyper.theta_v
    kff = tf**2 * (m**3 / 3 + np.abs(uu - ww) * m**2 / 2)
    kfg = tf * tv * np.where(uu < ww, uu**2 / 2, uu * ww - ww**2 / 2)
    kgf = tf * tv * np.where(ww < uu, ww**2 / 2, uu * ww - uu**2 / 2)
    kgg = tv**2 * m
    return kff, kfg, kgf, kgg


def gram(s: np.ndarray, rp: np.ndarray, rv: np.ndarray, hyper: AxisHyper) -> np.ndarray:
    """(2n, 2n) covariance of ``[positions, velocities]`` observed at local times ``s``."""
    u = np.asarray(s, float) + hyper.tau
    kff, kfg, kgf, kgg = blocks(u, u, hyper)
    return np.block([[kff, kfg], [kgf, kgg]]) + np.diag(np.concatenate([rp, rv]))
