"""Coefficient layouts shared by tubes and trajectories.

PPoly's layout (highest power first, pieces in columns) is the wire and API
form; the compiled collision search (``pair_search``) wants ascending powers per piece.
"""

from __future__ import annotations

import numpy as np

DEG = 7
"""Working degree of trajectories and mean errors (variances use 6 ≤ DEG)."""


def ascending_pieces(c: np.ndarray, width: int = DEG + 1) -> np.ndarray:
    """Two-axis PPoly blocks (2, k + 1, m) → (m, 2, width) ascending, zero-padded."""
    c = np.asarray(c, dtype=float)
    _, k1, m = c.shape
    if k1 > width:
        raise ValueError(f"expected degree ≤ {width - 1}, got {k1 - 1}")
    out = np.zeros((m, 2, width))
    out[:, :, :k1] = c[:, ::-1, :].transpose(2, 0, 1)
    return out
