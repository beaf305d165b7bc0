"""What the compiled collision search shares with Python: rows, buffers, codes, tolerances.

Tubes and paths reach ``pair_search.check`` as rows (``tube_rows``, ``path_rows``),
and it writes its answers into two buffers made ahead (``buffers``): a compiled call
unboxes every array it is handed, so it is handed few. The status codes say why a
check stopped; ``EPS_T``, ``MIN_TOL`` and ``TOUCH`` are the tolerances its answers
keep.
"""

from __future__ import annotations

import numpy as np

from .bernstein import W
from .piece_search import CAP

EPS_T = 2e-8
"""Width (s) below which a branch-and-bound leaf is no longer split."""
MIN_TOL = 1e-7
"""Absolute tolerance (m, plus the same relative) of the reported minimum distance."""

TOUCH = 1e-12
"""Relative slack in ``d ≤ Δ`` so exact tangencies (``d = Δ``) count as contact."""

STATUS_OK = 0
STATUS_OVERFLOW = 1
"""A pair produced more intervals than the buffers hold (the caller retries bigger)."""
STATUS_BUDGET = 2
"""The check spent more splits than ``SPLITS_FIXED`` + ``SPLITS_PER_CUT`` per piece searched
so far (the caller refuses it rather than compute for minutes)."""
SPLITS_FIXED = 2**20
SPLITS_PER_CUT = 16
"""A check's split budget: a random world needs fewer than 16 per piece, a near graze at
κ = 1000 about 2,000 once; a candidate riding the boundary (d = Δ to rounding along an
arc) ≈ 100,000 per 1 ms piece, all the way down to ``EPS_T`` leaves. The budget bounds
the splits a check makes beyond its size before it is refused; every answer given is the
full search's."""

TUBE_COLUMNS = 3 + 4 * W
"""Columns of a tube's rows (``tube_rows``): knot, t_b, last-row flag, then the power
coefficients of mean x, mean y, variance x, variance y (W each)."""
PATH_COLUMNS = 2 + 2 * W
"""Columns of a path's rows (``path_rows``): breakpoint, last-row flag, then the power
coefficients of x and y of the piece that starts there (zero on the last row)."""


def tube_rows(knots: np.ndarray, mean: np.ndarray, var: np.ndarray, as_of: float) -> np.ndarray:
    """One tube's rows (K, ``TUBE_COLUMNS``) from its K knots and ascending power
    coefficients ``mean`` and ``var`` (K, 2, W)."""
    k = len(knots)
    rows = np.zeros((k, TUBE_COLUMNS))
    rows[:, 0] = knots
    rows[:, 1] = as_of
    rows[k - 1, 2] = 1.0
    rows[:, 3 : 3 + 2 * W] = mean.reshape(k, 2 * W)
    rows[:, 3 + 2 * W :] = var.reshape(k, 2 * W)
    return rows


def path_rows(breakpoints: np.ndarray, ascending: np.ndarray) -> np.ndarray:
    """One path's rows (m + 1, ``PATH_COLUMNS``) from its breakpoints and the ascending
    power coefficients (m, 2, W) of its pieces."""
    m = len(breakpoints) - 1
    rows = np.zeros((m + 1, PATH_COLUMNS))
    rows[:, 0] = breakpoints
    rows[m, 1] = 1.0
    rows[:m, 2:] = ascending.reshape(m, 2 * W)
    return rows


def scratch_size(room: int) -> int:
    """Floats of the scratch ``check`` needs when a piece's lists hold ``room`` intervals."""
    return 16 * room + (4 * CAP + 18) * W + 2 * (CAP + 1)


def int_size(n_pairs: int) -> int:
    """Integers ``check`` needs in ``ints`` for ``n_pairs`` pairs (of at most as many tubes)."""
    return 6 * n_pairs + 10


def float_size(n_pairs: int, n_ends: int, room: int) -> int:
    """Floats ``check`` needs in ``floats``."""
    return 4 * n_pairs + 2 * n_ends + scratch_size(room)


Buffers = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]
"""``check``'s ``ints`` and ``floats``, and the views of what it writes there: ``res``
(4, n), ``bounds`` (n_ends, 2), ``cuts`` (4n + 1,) and the touched pairs (n,)."""


def buffers(n_pairs: int, n_ends: int, room: int) -> Buffers:
    """New buffers for ``check`` of ``n_pairs`` pairs, ``n_ends`` intervals in all and
    ``room`` a piece, with the views of its outputs (the layout ``_check`` writes)."""
    n = n_pairs
    ints = np.empty(int_size(n), np.int64)
    floats = np.empty(float_size(n, n_ends, room))
    res = floats[: 4 * n].reshape(4, n)
    bounds = floats[4 * n : 4 * n + 2 * n_ends].reshape(n_ends, 2)
    return ints, floats, res, bounds, ints[: 4 * n + 1], ints[4 * n + 1 : 5 * n + 1]
