"""A per-horizon variance factor on a tube's forecast, applied exactly.

After the newest observation ``t_b`` (and with no intention) a tube's mean is linear and
its variance cubic in ``x = t − t_b``. Calibration (docs/calibration.md#the-tube-stays-exact)
multiplies the variance by ``g(x)``: linear between the nodes ``NODES`` through the
factors given there, constant before the first node and after the last. On each piece
between nodes the product is a quartic, so the tube stays a piecewise polynomial in
scipy's PPoly layout (``k = 6``) with ``len(NODES)`` more breakpoints, and the collision
engine checks it as exactly as any other.
"""

from __future__ import annotations

from math import comb

import numpy as np

NODES: tuple[float, ...] = (0.5, 1.0, 2.0, 3.0)
"""Seconds after the newest observation where the factors are given."""


def _shift(c: np.ndarray, x0: float) -> np.ndarray:
    """Ascending coefficients (k,) of ``p(x0 + y)`` in ``y``, from those of ``p(x)``."""
    k = len(c)
    out = np.zeros(k)
    for j in range(k):
        for i in range(j + 1):
            out[i] += comb(j, i) * c[j] * x0 ** (j - i)
    return out


def correct_forecast(
    knots: np.ndarray, mean: np.ndarray, var: np.ndarray, factors: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The tube with its last piece (the forecast from ``knots[-1]``) split at ``NODES``
    and its variance multiplied by ``g``.

    Args:
        knots: (m,) absolute piece starts; the last piece extends to infinity.
        mean: (2, 4, m) and var: (2, 7, m), PPoly rows (highest power first) per axis;
            the last piece's mean must be linear and its variance cubic.
        factors: (2, len(NODES)) positive variance factors per axis and node.

    Returns:
        ``(knots, mean, var)`` with ``len(NODES)`` more pieces.
    """
    factors = np.asarray(factors, dtype=float)
    if factors.shape != (2, len(NODES)) or not (np.isfinite(factors).all() and (factors > 0).all()):
        raise ValueError(
            f"expected (2, {len(NODES)}) finite positive factors, got {factors.tolist()!r}"
        )
    t_b = float(knots[-1])
    starts = [t_b] + [t_b + h for h in NODES]
    offsets = [s - t_b for s in starts]  # the rounded knots' own offsets: continuity is exact
    n_new = len(starts)
    m = len(knots)
    out_knots = np.concatenate([knots[:-1], starts])
    out_mean = np.zeros((2, 4, m - 1 + n_new))
    out_var = np.zeros((2, 7, m - 1 + n_new))
    out_mean[:, :, : m - 1] = mean[:, :, : m - 1]
    out_var[:, :, : m - 1] = var[:, :, : m - 1]
    for a in (0, 1):
        mu = mean[a, ::-1, m - 1]  # ascending
        v = var[a, ::-1, m - 1][:4]  # ascending cubic (higher rows are zero)
        g_at = np.concatenate([[1.0], factors[a]])  # g at each piece start: 1 at t_b
        for i, x0 in enumerate(offsets):
            lo = g_at[i]
            if i + 1 < n_new:
                slope = (g_at[i + 1] - lo) / (offsets[i + 1] - x0)
            else:
                slope = 0.0
            shifted = _shift(v, x0)
            product = np.zeros(5)
            product[:4] += lo * shifted
            product[1:] += slope * shifted
            out_var[a, 2:, m - 1 + i] = product[::-1]  # 7 rows: powers 6, 5 are zero
            moved = _shift(mu, x0)
            out_mean[a, :, m - 1 + i] = moved[::-1]
    return out_knots, out_mean, out_var
