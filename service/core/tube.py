"""The exact tube: posterior mean (cubic) and variance (sextic) as piecewise polynomials.

Between consecutive data times ``u_k < u_{k+1}`` (``h = u_{k+1} − u_k``,
local ``x = u − u_k``) the integrated Wiener process bridged by the smoothed
states ``z_k, z_{k+1}`` gives, exactly (Lemmas 1–3 and Theorem 1 of the paper):

    μ(x)  = θ_f · g(x)ᵀ m₄
    σ²(x) = θ_f² · ( x³(h − x)³ / (3h³) + g(x)ᵀ S₄ g(x) )

with ``g = (h00, h10, h01, h11)`` the cubic Hermite basis, ``m₄`` and ``S₄`` the
joint posterior mean and covariance of ``(z_k, z_{k+1})``. After the last data
time the state is extrapolated: ``μ`` linear and ``σ²`` cubic. Both terms of
``σ²`` are non-negative, so variances cannot go negative beyond rounding.
Coefficients come straight from this algebra; nothing is fitted.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from . import poly, search_layout, statespace
from .correction import correct_forecast
from .hyper import AxisHyper, Hyper

USE_COMPILED = True
"""Use the numba kernel when numba is installed (tests switch it off to compare)."""

if TYPE_CHECKING:
    from tubecast.schemas import Tube


PriorMean = Literal["zero", "window"]
PRIOR_MEANS: tuple[PriorMean, ...] = ("zero", "window")
"""The GP's prior mean of position. ``zero`` is docs/model.md's (the paper's): positions far from
the origin are pulled towards it, by ≈ 10⁻⁶ of their distance with one observation (5 m at a
UTM northing of 5·10⁶ m, 1 mm with ten). ``window``: the oldest observation's position in the
window, so a tube does not depend on where the frame's origin is."""


def prior_origin(first: np.ndarray, prior_mean: PriorMean) -> np.ndarray:
    """(2,) the prior mean of position of a window whose oldest observation is at ``first``
    (2,): the tube, the service's fits and ``tubecast fit`` take positions relative to it."""
    if prior_mean == "window":
        return np.array(first, dtype=float)
    if prior_mean == "zero":
        return np.zeros(2)
    raise ValueError(f"expected prior_mean in {PRIOR_MEANS}, got {prior_mean!r}")


@dataclass(frozen=True)
class AxisData:
    """Data of one axis: (n,) local times, positions, velocities and noise variances."""

    s: np.ndarray
    p: np.ndarray
    v: np.ndarray
    rp: np.ndarray
    rv: np.ndarray


def axis_pieces(data: AxisData, hyper: AxisHyper) -> tuple[np.ndarray, np.ndarray]:
    """Exact polynomial pieces of one axis.

    Returns:
        ``(mean, var)`` in PPoly layout on the knots ``data.s``: mean (4, n),
        var (7, n). Column ``i < n − 1`` is the bridge on ``[s_i, s_{i+1}]``;
        the last column extrapolates from ``s_{n−1}`` to infinity.
    """
    kernel = statespace.compiled_axis_pieces if USE_COMPILED else None
    kernel = kernel or statespace.python_axis_pieces
    return kernel(
        data.s + hyper.tau, data.p, data.v, data.rp, data.rv, hyper.theta_f, hyper.theta_v
    )


def _horner(c: np.ndarray, x: np.ndarray) -> np.ndarray:
    out = np.zeros_like(x)
    for row in c:
        out = out * x + row
    return out


@dataclass(frozen=True)
class TubeModel:
    """The tube of one obstacle, exact, on absolute knots ``knots`` (the data times).

    ``mean`` is (2, 4, n) and ``var`` (2, 7, n): axis, PPoly row, piece. Piece
    ``i`` starts at ``knots[i]``; the last extends to infinity. Times are
    evaluated as local offsets from the knots, so epochs of 1.7e9 s lose
    nothing but the resolution of the times themselves.
    """

    knots: np.ndarray
    mean: np.ndarray
    var: np.ndarray
    as_of: float
    window: int
    intention_time: float | None = None
    obstacle: str = ""
    version: int = 0
    calibration: tuple[str, int, bool] | None = None
    """``(pool, version, calibrated)`` of the calibration state that made it, or None."""

    @property
    def t_a(self) -> float:
        return float(self.knots[0])

    @property
    def ascending(self) -> tuple[np.ndarray, np.ndarray]:
        """Mean and variance as ascending power coefficients, each (n, 2, 8), for the search
        (not kept: ``packed`` holds them)."""
        return poly.ascending_pieces(self.mean), poly.ascending_pieces(self.var)

    @cached_property
    def packed(self) -> np.ndarray:
        """This tube's rows in the collision search's layout (``search_layout.tube_rows``)."""
        return search_layout.tube_rows(self.knots, *self.ascending, self.as_of)

    def _locate(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        t = np.asarray(t, dtype=float)
        if np.any(t < self.knots[0]):
            raise ValueError(f"expected times ≥ t_a = {self.knots[0]!r}, the oldest observation")
        i = np.clip(np.searchsorted(self.knots, t, side="right") - 1, 0, len(self.knots) - 1)
        return i, t - self.knots[i]

    def mean_at(self, t: Any) -> np.ndarray:
        """Posterior mean, shape ``t.shape + (2,)``, m."""
        i, x = self._locate(t)
        return np.stack([_horner(self.mean[a][:, i], x) for a in (0, 1)], axis=-1)

    def var_at(self, t: Any) -> np.ndarray:
        """Posterior variance, shape ``t.shape + (2,)``, m² (clipped at 0 against rounding)."""
        i, x = self._locate(t)
        v = np.stack([_horner(self.var[a][:, i], x) for a in (0, 1)], axis=-1)
        return np.maximum(v, 0.0)

    def sigma_at(self, t: Any) -> np.ndarray:
        """Posterior standard deviation, shape ``t.shape + (2,)``, m."""
        return np.sqrt(self.var_at(t))

    def band_at(self, t: Any, kappa: float = 2.0) -> tuple[np.ndarray, np.ndarray]:
        """Lower and upper edges ``μ ∓ κσ`` of the tube, each ``t.shape + (2,)``."""
        mu, sd = self.mean_at(t), self.sigma_at(t)
        return mu - kappa * sd, mu + kappa * sd

    def pieces_until(self, until: float) -> tuple[np.ndarray, int]:
        """Breakpoints (m + 1,) ending at ``until`` and the number of pieces m."""
        if not until > self.as_of:
            raise ValueError(f"expected until > as_of = {self.as_of!r}, got {until!r}")
        m = int(np.searchsorted(self.knots, until, side="left"))
        return np.append(self.knots[:m], until), m

    def to_ppoly(self, until: float) -> dict[str, Any]:
        """``scipy.interpolate.PPoly`` objects ``mean_x``, ``mean_y``, ``var_x``, ``var_y``."""
        from scipy.interpolate import PPoly

        bp, m = self.pieces_until(until)
        return {
            "mean_x": PPoly(self.mean[0][:, :m], bp),
            "mean_y": PPoly(self.mean[1][:, :m], bp),
            "var_x": PPoly(self.var[0][:, :m], bp),
            "var_y": PPoly(self.var[1][:, :m], bp),
        }

    def to_wire(self, until: float, kappa: float = 2.0) -> Tube:
        """The ``Tube`` message on ``[t_a, until]``."""
        from tubecast.schemas import Tube, TubeCalibration

        bp, m = self.pieces_until(until)
        return Tube(
            obstacle=self.obstacle,
            version=self.version,
            as_of=self.as_of,
            window=self.window,
            intention_time=self.intention_time,
            kappa=kappa,
            breakpoints=bp.tolist(),
            mean_x=self.mean[0][:, :m].tolist(),
            mean_y=self.mean[1][:, :m].tolist(),
            var_x=self.var[0][:, :m].tolist(),
            var_y=self.var[1][:, :m].tolist(),
            calibration=None
            if self.calibration is None
            else TubeCalibration(
                pool=self.calibration[0],
                version=self.calibration[1],
                calibrated=self.calibration[2],
            ),
        )


def build_tube(
    t: np.ndarray,
    position: np.ndarray,
    velocity: np.ndarray,
    position_variance: np.ndarray,
    velocity_variance: np.ndarray,
    hyper: Hyper | None = None,
    intention: tuple[float, np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None,
    *,
    obstacle: str = "",
    version: int = 0,
    prior_mean: PriorMean = "zero",
    noise_scale: tuple[float, float] | None = None,
    correction: np.ndarray | None = None,
    calibration: tuple[str, int, bool] | None = None,
) -> TubeModel:
    """Condition the GP on a window (and optional intention) and return its exact tube.

    Args:
        t: (n,) strictly increasing absolute times, n ≥ 1.
        position, velocity: (n, 2) observations.
        position_variance, velocity_variance: (n, 2) noise variances, ≥ 0.
        hyper: kernel hyperparameters per axis.
        intention: ``(t_I, position (2,), velocity (2,), pos var (2,), vel var (2,))``
            with ``t_I > t[-1]``, appended as one more observation.
        prior_mean: ``"zero"`` (docs/model.md, the paper's) or ``"window"``: the prior mean is
            the oldest observation's position, so the tube moves with the data
            (``PRIOR_MEANS``).
        noise_scale: per-axis factors on the observations' measurement variances (not on
            the intention's, a belief).
        correction: (2, len(correction.NODES)) variance factors on the forecast after
            ``t[-1]`` (``correct_forecast``); ignored with an intention, whose bridge
            already shapes the forecast.
        calibration: what ``TubeModel.calibration`` says made the tube.
    """
    hyper = hyper or Hyper()
    t = np.asarray(t, dtype=float)
    n = len(t)
    if n < 1:
        raise ValueError("expected at least one observation, got none")
    # one (n, 9) block: t, position, velocity, their variances — one pass of checks
    block = np.empty((n, 9))
    block[:, 0] = t
    for j, a in enumerate((position, velocity, position_variance, velocity_variance)):
        block[:, 1 + 2 * j : 3 + 2 * j] = np.asarray(a, dtype=float).reshape(n, 2)
    if not np.isfinite(block).all():
        raise ValueError("expected finite times, positions, velocities and variances")
    if n > 1 and not (t[1:] > t[:-1]).all():
        raise ValueError("expected strictly increasing observation times")
    if (block[:, 5:] < 0).any():
        raise ValueError("expected non-negative measurement variances")
    if noise_scale is not None:
        block[:, 5:7] *= noise_scale  # position variances x, y
        block[:, 7:9] *= noise_scale  # velocity variances x, y
    t_i = None
    if intention is not None:
        t_i = float(intention[0])
        if not (math.isfinite(t_i) and t_i > t[-1]):
            raise ValueError(f"expected an intention time after t_b = {t[-1]!r}, got {t_i!r}")
        row = np.empty(9)
        row[0] = t_i
        for j, a in enumerate(intention[1:]):
            row[1 + 2 * j : 3 + 2 * j] = np.asarray(a, dtype=float).reshape(2)
        if not np.isfinite(row).all() or (row[5:] <= 0).any():
            raise ValueError("expected finite intention values and positive intention variances")
        block = np.vstack([block, row])
    cols = np.ascontiguousarray(block.T)  # (9, m): contiguous rows for the kernel
    origin = prior_origin(cols[1:3, 0], prior_mean)
    cols[1:3] -= origin[:, None]
    knots = cols[0].copy()
    s = cols[0] - cols[0, 0]
    m = len(knots)
    mean = np.empty((2, 4, m))
    var = np.empty((2, 7, m))
    for axis, h in enumerate((hyper.x, hyper.y)):
        data = AxisData(s, cols[1 + axis], cols[3 + axis], cols[5 + axis], cols[7 + axis])
        mean[axis], var[axis] = axis_pieces(data, h)
        mean[axis, 3] += origin[axis]  # the constant term (PPoly rows: highest power first)
    if correction is not None and t_i is None:
        knots, mean, var = correct_forecast(knots, mean, var, correction)
    return TubeModel(
        knots=knots,
        mean=mean,
        var=var,
        as_of=float(t[-1]),
        window=n,
        intention_time=t_i,
        obstacle=obstacle,
        version=version,
        calibration=calibration,
    )


def warm_up() -> None:
    """Compile the numba kernel now (once, cached on disk) instead of on the first tube."""
    one = np.zeros((1, 2))
    build_tube(np.zeros(1), one, one, one, one)
