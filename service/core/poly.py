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


def ascending_pieces(c: np.ndarray, width: int = DEG + 1) -> np.ndarray:
    """Two-axis PPoly blocks (2, k + 1, m) → (m, 2, width) ascending, zero-padded."""
    c = np.asarray(c, dtype=float)
    _, k1, m = c.shape
    if k1 > width:
        raise ValueError(f"expected degree ≤ {width - 1}, got {k1 - 1}")
    out = np.zeros((m, 2, width))
    out[:, :, :k1] = c[:, ::-1, :].transpose(2, 0, 1)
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

    ``c`` is (n, k + 1); ``origin`` and ``scale`` are (n,). A Taylor shift by
    repeated synthetic division (k(k + 1)/2 fused vector updates), then scaling.
    """
    out = np.array(c, dtype=float, copy=True)
    o = np.asarray(origin, dtype=float)
    n1 = out.shape[-1]
    for k in range(n1 - 1):
        for j in range(n1 - 2, k - 1, -1):
            out[:, j] += o * out[:, j + 1]
    return out * np.asarray(scale, dtype=float)[:, None] ** np.arange(n1)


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


def square_rows(c: np.ndarray) -> np.ndarray:
    """Ascending coefficients of ``p²`` for every row of ``c`` (n, k + 1) → (n, 2k + 1)."""
    n, n1 = c.shape
    out = np.zeros((n, 2 * n1 - 1))
    for i in range(n1):
        out[:, i : i + n1] += c[:, i : i + 1] * c
    return out


def horner_grid(c: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Evaluate row ``i`` of ascending ``c`` (n, k + 1) at every ``x[i, :]`` (n, w)."""
    out = np.zeros(x.shape)
    for j in range(c.shape[-1] - 1, -1, -1):
        out = out * x + c[:, j : j + 1]
    return out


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


def real_roots_unit_batch(c: np.ndarray, imag_tol: float = 1e-6) -> np.ndarray:
    """Real roots in [0, 1] of every ascending row of ``c`` (n, k + 1), NaN-padded (n, k).

    Rows are grouped by effective degree and solved as batched companion
    eigenvalue problems; near-real complex roots count as real (see
    ``roots_in_unit``) and every root is polished by Newton steps.
    """
    n, n1 = c.shape
    out = np.full((n, max(n1 - 1, 1)), np.nan)
    if n == 0 or n1 < 2:
        return out
    scale = np.max(np.abs(c), axis=1)
    safe = np.where(scale > 0, scale, 1.0)
    cn = c / safe[:, None]
    big = np.abs(cn) >= 1e-15
    deg = np.where(big.any(axis=1), n1 - 1 - np.argmax(big[:, ::-1], axis=1), 0)
    deg = np.where(scale > 0, deg, 0)
    for d in np.unique(deg):
        if d < 1:
            continue
        rows = np.flatnonzero(deg == d)
        lead = cn[rows, d]
        comp = np.zeros((len(rows), d, d))
        comp[:, 0, :] = -cn[rows, d - 1 :: -1][:, :d] / lead[:, None]
        if d > 1:
            idx = np.arange(d - 1)
            comp[:, idx + 1, idx] = 1.0
        r = np.linalg.eigvals(comp)
        ok = np.abs(r.imag) <= imag_tol * (1.0 + np.abs(r.real))
        x = np.where(ok, r.real, np.nan)
        x = np.where((x >= -1e-9) & (x <= 1.0 + 1e-9), x, np.nan)
        coef = cn[rows, : d + 1]
        dcoef = coef[:, 1:] * np.arange(1, d + 1)
        for _ in range(3):
            fx = horner(np.repeat(coef, x.shape[1], axis=0), x.ravel()).reshape(x.shape)
            dx = horner(np.repeat(dcoef, x.shape[1], axis=0), x.ravel()).reshape(x.shape)
            with np.errstate(divide="ignore", invalid="ignore"):
                step = fx / dx
            good = np.isfinite(step) & (np.abs(step) < 1e-3)
            x = np.where(good, x - step, x)
        out[rows, :d] = np.clip(x, 0.0, 1.0)
    return out
