"""Bracketing finders along one piece: where d crosses a level, and where d² is least.

Each starts from a bracket the bounds of ``separation`` have certified: one crossing
of a level by d_x, d_y or d, one root of the slope of d², or a leaf whose least value
no bound settles. Illinois (regula falsi that halves a stale end) places a crossing or
a slope root to the caller's tolerance; golden section gives the least value a leaf
attains, so never one below the true minimum.
"""

from __future__ import annotations

from typing import Any

from .separation import _slope, _value
from .statespace import njit


def _cross(
    pw: Any, ne: int, ns: int, mode: int, kappa: float, lim: float,
    a: float, b: float, fa: float, fb: float, tol: float,
) -> float:  # fmt: skip
    """The one crossing of ``lim`` in [a, b]; returns the bracket end outside the set."""
    a, b, fa = _illinois(pw, ne, ns, mode, 0.0, 0.0, kappa, lim, a, b, fa, fb, tol)
    return b if fa <= 0 else a


def _illinois(
    pw: Any, ne: int, ns: int, mode: int, gx: float, gy: float, kappa: float, lim: float,
    a: float, b: float, fa: float, fb: float, tol: float,
) -> tuple[float, float, float]:  # fmt: skip
    """Illinois (regula falsi that halves a stale end) on f(a) ≤ 0 < f(b) or the reverse.

    f is d_x, d_y or d minus ``lim`` (``mode`` 0, 1, 2) or the slope of d²/2
    (``mode`` 3, axes signed ``gx``, ``gy``). Returns the final bracket and f(a).
    """
    side = 0
    for _ in range(200):
        if b - a <= tol:
            break
        c = (a * fb - b * fa) / (fb - fa)
        if not (a < c < b):
            c = 0.5 * (a + b)
        if mode == 3:
            fc = _slope(pw, ne, ns, gx, gy, c, kappa)
        else:
            fc = _value(pw, ne, ns, mode, c, kappa) - lim
        if (fc <= 0) == (fa <= 0):
            a, fa = c, fc
            if side == -1:
                fb *= 0.5
            side = -1
        else:
            b, fb = c, fc
            if side == 1:
                fa *= 0.5
            side = 1
    return a, b, fa


def _valley(
    pw: Any, ne: int, ns: int, gx: float, gy: float, kappa: float, a: float, b: float, tol: float
) -> float:
    """Where convex d² is least on [a, b]: an end, or the root of its slope (Illinois)."""
    fa = _slope(pw, ne, ns, gx, gy, a, kappa)
    if fa >= 0:
        return a
    fb = _slope(pw, ne, ns, gx, gy, b, kappa)
    if fb <= 0:
        return b
    a, b, _ = _illinois(pw, ne, ns, 3, gx, gy, kappa, 0.0, a, b, fa, fb, tol)
    return 0.5 * (a + b)


def _golden(
    pw: Any, ne: int, ns: int, kappa: float, a: float, b: float, tol_z: float
) -> tuple[float, float]:
    """A local minimum of d on [a, b] by golden section, and its value (attained, so never
    below the true minimum; only leaves of ``_minimum`` ask, 25–40 steps)."""
    g = 0.3819660112501051
    c, e = a + g * (b - a), b - g * (b - a)
    fc, fe = _value(pw, ne, ns, 2, c, kappa), _value(pw, ne, ns, 2, e, kappa)
    for _ in range(64):
        if b - a <= tol_z:
            break
        if fc <= fe:
            b, e, fe = e, c, fc
            c = a + g * (b - a)
            fc = _value(pw, ne, ns, 2, c, kappa)
        else:
            a, c, fc = c, e, fe
            e = b - g * (b - a)
            fe = _value(pw, ne, ns, 2, e, kappa)
    return (c, fc) if fc <= fe else (e, fe)


if njit is not None:
    # called per node: inlined, so numba can drop the rows' reference counts
    _inline = njit(cache=True, error_model="numpy", inline="always")
    for _name in ("_cross", "_illinois", "_valley"):
        globals()[_name] = _inline(globals()[_name])
    globals()["_golden"] = njit(cache=True, error_model="numpy")(_golden)
