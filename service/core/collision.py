"""Exact collision sets between agent paths and tubes (SPEC §3).

Every (tube, path) pair is cut at the union of both breakpoints inside the
checked span, so on each piece the error ``e = ψ − μ`` and the variance ``S``
are single polynomials, re-expressed on ``z ∈ [0, 1]`` for conditioning.

* Per axis, ``d_x ≤ Δ`` changes truth only where ``|e| = Δ + κσ``, i.e. at
  roots of ``(e ∓ Δ)² − κ²S``; pieces the Bernstein bounds already decide
  skip the roots, the rest are classified between consecutive roots.
* The Euclidean set lies inside the box set, so a branch-and-bound on
  certified bounds of ``d`` (Bernstein ranges intersected with a mean-value
  form, which is tight at grazes) runs only there. Undecided leaves narrower
  than ``EPS_T`` count as collisions: endpoints err by at most ``EPS_T``, on
  the safe side, and no interval can be missed.
* ``min_distance`` is a branch-and-bound on the same bounds over the span.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from . import bnb, poly
from .intervals import Intervals, intersect, merge
from .trajectory import Path
from .tube import TubeModel

EPS_T = 2e-8
"""Width (s) below which a branch-and-bound leaf is no longer split."""
TOUCH = 1e-12
"""Relative slack in ``d ≤ Δ`` so exact tangencies (``d = Δ``) count as contact."""
MIN_TOL = 1e-7
"""Absolute tolerance (m, plus the same relative) of the reported minimum distance."""


@dataclass
class PairResult:
    """Everything SPEC §3 asks for, for one path against one tube (absolute times)."""

    span: tuple[float, float] | None
    axis_x: Intervals = field(default_factory=list)
    axis_y: Intervals = field(default_factory=list)
    box: Intervals = field(default_factory=list)
    intervals: Intervals = field(default_factory=list)
    min_distance: float = float("inf")
    min_distance_time: float = float("nan")

    @property
    def collision(self) -> bool:
        return bool(self.intervals)


@dataclass
class Pieces:
    """Flat batch of pieces: (P,) arrays plus (P, 2, 8) coefficient blocks in z ∈ [0, 1]."""

    pair: np.ndarray
    left: np.ndarray
    right: np.ndarray
    width: np.ndarray
    e: np.ndarray
    s: np.ndarray

    def at(self, p: Any, z: Any) -> np.ndarray:
        """Absolute time of ``z`` on piece ``p``; the ends map exactly onto the breakpoints."""
        z = np.asarray(z, dtype=float)
        t = self.left[p] + self.width[p] * z
        return np.where(z >= 1.0, self.right[p], np.where(z <= 0.0, self.left[p], t))


def checked_span(
    tube: TubeModel, path: Path, horizon: tuple[float, float] | None
) -> tuple[float, float] | None:
    """Trajectory domain ∩ [t_b, ∞) ∩ horizon, or None when empty."""
    lo, hi = max(path.t0, tube.as_of), path.t1
    if horizon is not None:
        lo, hi = max(lo, horizon[0]), min(hi, horizon[1])
    return (lo, hi) if hi >= lo else None


def _ascending(c: np.ndarray) -> np.ndarray:
    """(2, k + 1, m) PPoly blocks → (m, 2, 8) ascending, zero-padded."""
    return np.stack([poly.from_ppoly(c[a]) for a in (0, 1)], axis=1)


def _padded(rows: list[np.ndarray]) -> np.ndarray:
    """Ragged 1-D arrays → (n, max len) with +inf padding."""
    width = max(len(r) for r in rows)
    out = np.full((len(rows), width), np.inf)
    for i, r in enumerate(rows):
        out[i, : len(r)] = r
    return out


def build_pieces(
    tubes: list[TubeModel],
    paths: list[Path],
    spans: list[tuple[float, float]],
    pairs: list[tuple[int, int]],
) -> Pieces:
    """Cut every pair's span at both sets of breakpoints and express e and S on each piece.

    Vectorised over pairs: breakpoints are merged row-wise in padded arrays.
    """
    empty = np.empty((0, 2, 8))
    live = [k for k, (lo, hi) in enumerate(spans) if hi > lo]
    if not live:
        return Pieces(np.empty(0, int), np.empty(0), np.empty(0), np.empty(0), empty, empty)
    ti = np.array([pairs[k][0] for k in live])
    pj = np.array([pairs[k][1] for k in live])
    lo = np.array([spans[k][0] for k in live])
    hi = np.array([spans[k][1] for k in live])
    knots = _padded([t.knots for t in tubes])  # (T, K)
    bps = _padded([p.breakpoints for p in paths])  # (C, B)
    cand = np.hstack([lo[:, None], hi[:, None], knots[ti], bps[pj]])
    inside = (cand > lo[:, None]) & (cand < hi[:, None])
    inside[:, :2] = True
    cand = np.sort(np.where(inside, cand, np.inf), axis=1)
    left, right = cand[:, :-1], cand[:, 1:]
    valid = np.isfinite(right) & (right > left)
    row, _ = np.nonzero(valid)
    left, right = left[valid], right[valid]
    width = right - left
    mid = left + 0.5 * width
    it = np.clip((knots[ti[row]] <= mid[:, None]).sum(axis=1) - 1, 0, None)
    n_bp = np.array([len(p.breakpoints) for p in paths])
    jp = np.clip((bps[pj[row]] <= mid[:, None]).sum(axis=1) - 1, 0, n_bp[pj[row]] - 2)
    t_off = np.cumsum([0] + [len(t.knots) for t in tubes])[:-1]
    p_off = np.cumsum([0] + [len(p.breakpoints) - 1 for p in paths])[:-1]
    tube_mean = np.concatenate([_ascending(t.mean) for t in tubes])
    tube_var = np.concatenate([_ascending(t.var) for t in tubes])
    path_coef = np.concatenate([_ascending(p.coef) for p in paths])
    gt, gp = t_off[ti[row]] + it, p_off[pj[row]] + jp
    ot = left - knots[ti[row], it]
    op = left - bps[pj[row], jp]
    n = len(left)

    def flat(c: np.ndarray, o: np.ndarray) -> np.ndarray:
        return poly.reparam(c.reshape(n * 2, 8), np.repeat(o, 2), np.repeat(width, 2)).reshape(
            n, 2, 8
        )

    e = flat(path_coef[gp], op) - flat(tube_mean[gt], ot)
    s_ = flat(tube_var[gt], ot)
    pair = np.array(live)[row]
    return Pieces(pair, left, right, width, e, s_)


# --- bounds -------------------------------------------------------------------


def _axis_range(
    e: np.ndarray, s: np.ndarray, kappa: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Natural bounds of d_x on [0, 1] plus |e| and σ ranges (for the mean-value form)."""
    elo, ehi = poly.bounds(e)
    slo, shi = poly.bounds(s)
    slo = np.maximum(slo, 0.0)
    shi = np.maximum(shi, 0.0)
    abs_lo = np.where((elo > 0) | (ehi < 0), np.minimum(np.abs(elo), np.abs(ehi)), 0.0)
    abs_hi = np.maximum(np.abs(elo), np.abs(ehi))
    dlo = np.maximum(0.0, abs_lo - kappa * np.sqrt(shi))
    dhi = np.maximum(0.0, abs_hi - kappa * np.sqrt(slo))
    return dlo, dhi, elo, ehi


def _axis_sets(pc: Pieces, axis: int, delta: float, kappa: float, n_pairs: int) -> list[Intervals]:
    """T_axis^C per pair, from polynomial roots on the pieces bounds cannot decide."""
    e, s = pc.e[:, axis], pc.s[:, axis]
    lim = delta * (1.0 + TOUCH)
    dlo, dhi, _, _ = _axis_range(e, s, kappa)
    full = np.flatnonzero((dlo <= lim) & (dhi <= lim))
    amb = np.flatnonzero((dlo <= lim) & (dhi > lim))
    pairs = [pc.pair[full]]
    starts, ends = [pc.left[full]], [pc.right[full]]
    if len(amb):
        ea, sa = e[amb], s[amb]
        shift = np.zeros(8)
        shift[0] = delta
        var = np.zeros((len(amb), 15))
        var[:, :8] = kappa**2 * sa
        polys = np.vstack([poly.square_rows(ea - shift) - var, poly.square_rows(ea + shift) - var])
        roots = poly.real_roots_unit_batch(polys)
        a = len(amb)
        cand = np.sort(np.hstack([np.zeros((a, 1)), np.ones((a, 1)), roots[:a], roots[a:]]), axis=1)
        mids = 0.5 * (cand[:, :-1] + cand[:, 1:])
        inside_c = _grid_value(ea, sa, kappa, cand) <= lim
        inside_m = _grid_value(ea, sa, kappa, mids) <= lim
        ri, ki = np.nonzero(inside_m)
        pi, kc = np.nonzero(inside_c)
        rows = np.concatenate([ri, pi])
        zl = np.concatenate([cand[ri, ki], cand[pi, kc]])
        zr = np.concatenate([cand[ri, ki + 1], cand[pi, kc]])
        p = amb[rows]
        pairs.append(pc.pair[p])
        starts.append(pc.at(p, zl))
        ends.append(pc.at(p, zr))
    return _group(np.concatenate(pairs), np.concatenate(starts), np.concatenate(ends), n_pairs)


def _grid_value(e: np.ndarray, s: np.ndarray, kappa: float, z: np.ndarray) -> np.ndarray:
    """d_x at every ``z[i, :]`` on piece row ``i``; NaN points give NaN (never inside)."""
    ev = poly.horner_grid(e, z)
    sv = np.maximum(poly.horner_grid(s, z), 0.0)
    return np.maximum(0.0, np.abs(ev) - kappa * np.sqrt(sv))


def _group(pair: np.ndarray, start: np.ndarray, end: np.ndarray, n_pairs: int) -> list[Intervals]:
    """Merged interval lists per pair from flat (pair, start, end) arrays."""
    out: list[Intervals] = [[] for _ in range(n_pairs)]
    order = np.lexsort((start, pair))
    for k, a, b in zip(
        pair[order].tolist(), start[order].tolist(), end[order].tolist(), strict=True
    ):
        cur = out[k]
        if cur and a <= cur[-1][1]:
            if b > cur[-1][1]:
                cur[-1] = (cur[-1][0], b)
        else:
            cur.append((a, b))
    return out


# --- branch and bound ------------------------------------------------------------


def _euclidean(pc: Pieces, boxes: list[Intervals], delta: float, kappa: float) -> list[Intervals]:
    """{t : d(t) ≤ Δ} per pair, searched inside the box sets only."""
    lim = delta * (1.0 + TOUCH)
    ps, zls, zrs = [], [], []
    for p in range(len(pc.left)):
        a, w = pc.left[p], pc.width[p]
        for lo, hi in boxes[int(pc.pair[p])]:
            zl, zr = max(float((lo - a) / w), 0.0), min(float((hi - a) / w), 1.0)
            if zr > zl or (zr == zl and lo == hi and 0.0 <= zl <= 1.0):
                ps.append(p)
                zls.append(zl)
                zrs.append(zr)
    n = len(boxes)
    if not ps:
        return [[] for _ in range(n)]
    hp, hl, hr, count = bnb.euclidean(
        pc.e,
        pc.s,
        pc.width,
        np.array(ps, np.int64),
        np.array(zls),
        np.array(zrs),
        kappa,
        lim,
        EPS_T,
    )
    hp, hl, hr = hp[:count], hl[:count], hr[:count]
    found = _group(pc.pair[hp], pc.at(hp, hl), pc.at(hp, hr), n)
    return [intersect(found[k], boxes[k]) for k in range(n)]


def _min_distance(pc: Pieces, n_pairs: int, kappa: float) -> tuple[np.ndarray, np.ndarray]:
    """Certified minimum of d and where it is reached, per pair (inf/nan without pieces)."""
    if not len(pc.left):
        return np.full(n_pairs, np.inf), np.full(n_pairs, np.nan)
    best, piece, z = bnb.min_distance(pc.e, pc.s, pc.pair, pc.width, n_pairs, kappa, EPS_T, MIN_TOL)
    where = np.full(n_pairs, np.nan)
    ok = piece >= 0
    where[ok] = pc.at(piece[ok], z[ok])
    return best, where


def _point(tube: TubeModel, path: Path, t: float, kappa: float) -> float:
    e = path.at(np.array([t]))[0] - tube.mean_at(np.array([t]))[0]
    sd = tube.sigma_at(np.array([t]))[0]
    return float(np.hypot(*np.maximum(0.0, np.abs(e) - kappa * sd)))


def check_pairs(
    tubes: list[TubeModel],
    paths: list[Path],
    pairs: list[tuple[int, int]],
    delta: float,
    kappa: float = 2.0,
    horizon: tuple[float, float] | None = None,
) -> list[PairResult]:
    """SPEC §3 for every ``(tube index, path index)`` in ``pairs``."""
    if not delta > 0:
        raise ValueError(f"expected a safety distance > 0, got {delta!r}")
    if not kappa >= 0:
        raise ValueError(f"expected kappa ≥ 0, got {kappa!r}")
    spans = [checked_span(tubes[i], paths[j], horizon) for i, j in pairs]
    live = [k for k, sp in enumerate(spans) if sp is not None]
    results = [PairResult(span=sp) for sp in spans]
    sub_pairs = [pairs[k] for k in live]
    sub_spans = [sp for sp in spans if sp is not None]
    pc = build_pieces(tubes, paths, sub_spans, sub_pairs)
    n = len(live)
    xs = _axis_sets(pc, 0, delta, kappa, n)
    ys = _axis_sets(pc, 1, delta, kappa, n)
    boxes = [intersect(x, y) for x, y in zip(xs, ys, strict=True)]
    eucl = _euclidean(pc, boxes, delta, kappa)
    best, where = _min_distance(pc, n, kappa)
    lim = delta * (1.0 + TOUCH)
    for k, idx in enumerate(live):
        r = results[idx]
        r.axis_x, r.axis_y, r.box, r.intervals = xs[k], ys[k], boxes[k], eucl[k]
        r.min_distance, r.min_distance_time = float(best[k]), float(where[k])
        lo, hi = sub_spans[k]
        if hi == lo:  # a single instant: evaluate it
            ti, pj = sub_pairs[k]
            d = _point(tubes[ti], paths[pj], lo, kappa)
            r.min_distance, r.min_distance_time = d, lo
            if d <= lim:
                r.axis_x = r.axis_y = r.box = r.intervals = [(lo, lo)]
        elif r.min_distance <= lim and not r.intervals:
            # the minimum search touched Δ where interval search found nothing: report it
            t = r.min_distance_time
            r.intervals = [(t, t)]
            r.box = merge([*r.box, (t, t)])
    return results


def warm_up() -> None:
    """Compile (or load from the on-disk cache) the numba kernels before the first check."""
    from .trajectory import from_waypoints
    from .tube import build_tube

    one = np.ones((1, 2))
    tube = build_tube(np.zeros(1), one, one, one, one)
    check_pairs([tube], [from_waypoints([0.0, 1.0], [[0.0, 0.0], [1.0, 1.0]])], [(0, 0)], 1.0)
