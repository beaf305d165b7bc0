"""Batched polynomial utilities on ascending coefficient arrays.

Shapes: ``c`` is (..., k + 1) with ``c[..., j]`` multiplying ``x**j``. PPoly's
layout (highest power first, pieces in columns) is converted at the edges.
"""

from __future__ import annotations

from functools import cache
from math import comb

import numpy as np

DEG = 7
"""Working degree of trajectories and mean errors (variances use 6 ≤ DEG)."""


def from_ppoly(c: np.ndarray, width: int = DEG + 1) -> np.ndarray:
    """PPoly columns (k + 1, m) → ascending rows (m, width), zero-padded."""
    c = np.asarray(c, dtype=float)
    k1, m = c.shape
    if k1 > width:
        raise ValueError(f"expected degree ≤ {width - 1}, got {k1 - 1}")
    out = np.zeros((m, width))
    out[:, :k1] = c[::-1].T
    return out


@cache
def _binomial(n: int) -> np.ndarray:
    b = np.zeros((n, n))
    for j in range(n):
        for k in range(j + 1):
            b[j, k] = comb(j, k)
    return b


def reparam(c: np.ndarray, origin: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """Coefficients of ``p(origin + scale * y)`` in ``y``, batched.

    ``c`` is (n, k + 1); ``origin`` and ``scale`` are (n,).
    """
    n1 = c.shape[-1]
    powers = np.arange(n1)
    diff = powers[:, None] - powers[None, :]  # j − k
    # T[n, j, k] = C(j, k) origin^(j − k) for j ≥ k, so p(o + y) = Σ_k (Σ_j c_j T_jk) y^k
    t = _binomial(n1) * np.asarray(origin, dtype=float)[:, None, None] ** np.clip(diff, 0, None)
    shifted = np.einsum("nj,njk->nk", c, t)
    return shifted * np.asarray(scale, dtype=float)[:, None] ** powers


@cache
def _to_bernstein(n1: int) -> np.ndarray:
    """(k + 1, k + 1) matrix: ascending power coefficients on [0, 1] → Bernstein coefficients."""
    k = n1 - 1
    m = np.zeros((n1, n1))
    for i in range(n1):
        for j in range(i + 1):
            m[j, i] = comb(i, j) / comb(k, j)
    return m


def bernstein(c: np.ndarray) -> np.ndarray:
    """Bernstein coefficients on [0, 1] of ascending ``c`` (..., k + 1); they bound the range."""
    return c @ _to_bernstein(c.shape[-1])


def bounds(c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Certified lower and upper bounds of ``p`` on [0, 1] (convex hull property)."""
    b = bernstein(c)
    return b.min(axis=-1), b.max(axis=-1)


def derivative(c: np.ndarray) -> np.ndarray:
    """Ascending coefficients of ``p'``, same width (top coefficient 0)."""
    n1 = c.shape[-1]
    out = np.zeros_like(c)
    out[..., :-1] = c[..., 1:] * np.arange(1, n1)
    return out


def horner(c: np.ndarray, x: np.ndarray | float) -> np.ndarray:
    """Evaluate ascending ``c`` (n, k + 1) at ``x`` (n,) row by row."""
    out = np.zeros(np.shape(x))
    for j in range(c.shape[-1] - 1, -1, -1):
        out = out * x + c[..., j]
    return out


def multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Product of two ascending coefficient rows (1-D)."""
    return np.convolve(a, b)


def roots_in_unit(c: np.ndarray, imag_tol: float = 1e-6) -> np.ndarray:
    """Real roots in [0, 1] of ascending 1-D ``c``, polished by Newton steps.

    Near-real complex roots (``|imag| ≤ imag_tol``) count as real: they are
    what a double root (a tangency) becomes after rounding, and an extra
    candidate point only costs one more evaluation.
    """
    c = np.trim_zeros(np.asarray(c, dtype=float), "b")
    scale = np.max(np.abs(c)) if c.size else 0.0
    if c.size < 2 or scale == 0.0:
        return np.empty(0)
    c = c / scale
    # drop leading coefficients that are rounding noise relative to the rest
    while c.size > 1 and abs(c[-1]) < 1e-15:
        c = c[:-1]
    if c.size < 2:
        return np.empty(0)
    r = np.roots(c[::-1])
    r = r[np.abs(r.imag) <= imag_tol * (1.0 + np.abs(r.real))].real
    r = r[(r >= -1e-9) & (r <= 1.0 + 1e-9)]
    if r.size == 0:
        return r
    d = c[1:] * np.arange(1, c.size)
    for _ in range(3):
        fx, dx = np.polyval(c[::-1], r), np.polyval(d[::-1], r)
        step = np.where(np.abs(dx) > 1e-300, fx / np.where(dx == 0, 1.0, dx), 0.0)
        ok = np.abs(step) < 1e-3
        r = np.where(ok, r - step, r)
    return np.clip(r, 0.0, 1.0)
