"""Polynomials as rows of 2-D arrays, in Bernstein form: the compiled search's arithmetic.

A piece's polynomials (degree ≤ 7, ``W`` coefficients) are re-based to [0, 1]
(``_shift``), turned into Bernstein coefficients (``_to_bernstein``, by
``TABLES``), split by de Casteljau (``_split``, ``_restrict``) and bounded by
the ranges of their coefficients and of their differences (``_range1``,
``_ranges``), which hold every value of the polynomial and of its derivatives
on the node. Scalar loops, compiled with numba when it is installed.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from .statespace import njit

W = 8
"""Coefficients per polynomial (degree ≤ 7)."""


def _bernstein_tables() -> np.ndarray:
    """(W, W, W): ``m[n, j, i]`` takes power coefficient j to Bernstein i at degree n."""
    m = np.zeros((W, W, W))
    for n in range(W):
        for i in range(n + 1):
            for j in range(i + 1):
                m[n, j, i] = math.comb(i, j) / math.comb(n, j)
    return m


TABLES = _bernstein_tables()


# --- one polynomial, as a row of a 2-D array --------------------------------------
# Rows are passed as (array, row index), never as slices: in compiled code a
# slice is a reference-counted view, counted with atomic instructions.


def _degree(c: Any, r: int) -> int:
    n = W - 1
    while n > 0 and c[r, n] == 0.0:
        n -= 1
    return n


def _shift(c: Any, r: int, n: int, o: float, h: float, out: Any, ro: int) -> None:
    """``out[ro]`` = power coefficients of ``c[r](o + h y)`` (degree n, rest zeroed)."""
    for j in range(W):
        out[ro, j] = c[r, j] if j <= n else 0.0
    for k in range(n):
        for j in range(n - 1, k - 1, -1):
            out[ro, j] += o * out[ro, j + 1]
    hp = 1.0
    for j in range(n + 1):
        out[ro, j] *= hp
        hp *= h


def _to_bernstein(c: Any, r: int, n: int, m: Any, out: Any, ro: int) -> None:
    for i in range(n + 1):
        b = 0.0
        for j in range(i + 1):
            b += c[r, j] * m[n, j, i]
        out[ro, i] = b


def _split(b: Any, rs: int, rl: int, n: int, t: float) -> None:
    """de Casteljau at ``t`` in place: row ``rs`` becomes [t, 1], row ``rl`` gets [0, t].

    After round r entry n − r of ``rs`` is final, so no scratch is needed.
    """
    b[rl, 0] = b[rs, 0]
    u = 1.0 - t
    for r in range(1, n + 1):
        for i in range(n - r + 1):
            b[rs, i] = u * b[rs, i] + t * b[rs, i + 1]
        b[rl, r] = b[rs, 0]


def _restrict(src: Any, r: int, n: int, zl: float, zr: float, out: Any, ro: int, work: Any) -> None:
    """``out[ro]`` = Bernstein coefficients of ``src[r]`` on [zl, zr] ⊆ [0, 1]."""
    for i in range(n + 1):
        work[0, i] = src[r, i]
    if zr < 1.0:
        _split(work, 0, 1, n, zr)  # row 1: [0, zr]
    else:
        for i in range(n + 1):
            work[1, i] = work[0, i]
    if zl > 0.0:
        _split(work, 1, 0, n, zl / zr)  # row 1: [zl, zr]
    for i in range(n + 1):
        out[ro, i] = work[1, i]


def _range1(b: Any, r: int, n: int) -> tuple[float, float, float, float]:
    """Bernstein ranges of row ``r`` (degree n) and of its derivative."""
    lo = hi = b[r, 0]
    d1lo = d1hi = 0.0
    for i in range(1, n + 1):
        lo, hi = min(lo, b[r, i]), max(hi, b[r, i])
        d = n * (b[r, i] - b[r, i - 1])
        d1lo, d1hi = (d, d) if i == 1 else (min(d1lo, d), max(d1hi, d))
    return lo, hi, d1lo, d1hi


def _ranges(b: Any, r: int, n: int) -> tuple[float, float, float, float, float, float]:
    """Bernstein ranges of row ``r`` and of its first and second derivatives."""
    lo, hi, d1lo, d1hi = _range1(b, r, n)
    d2lo = d2hi = 0.0
    for i in range(2, n + 1):
        d = n * (n - 1) * (b[r, i] - 2 * b[r, i - 1] + b[r, i - 2])
        d2lo, d2hi = (d, d) if i == 2 else (min(d2lo, d), max(d2hi, d))
    return lo, hi, d1lo, d1hi, d2lo, d2hi


if njit is not None:
    # helpers called per node are inlined, so numba can drop the rows' reference counts
    _fn = njit(cache=True, error_model="numpy")
    _inline = njit(cache=True, error_model="numpy", inline="always")
    for _name in ("_degree", "_shift", "_to_bernstein", "_split", "_range1", "_ranges"):
        globals()[_name] = _inline(globals()[_name])
    globals()["_restrict"] = _fn(_restrict)
