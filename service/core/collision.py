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

from . import poly
from .intervals import Intervals, intersect, merge
from .trajectory import Path
from .tube import TubeModel

EPS_T = 2e-8
"""Width (s) below which a branch-and-bound leaf is no longer split."""
TOUCH = 1e-12
"""Relative slack in ``d ≤ Δ`` so exact tangencies (``d = Δ``) count as contact."""
MIN_TOL = 1e-7
"""Absolute tolerance (m, plus the same relative) of the reported minimum distance."""
FANOUT = 8
"""Children per split: fewer, wider numpy passes beat many narrow ones."""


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


def _axis_value(e: np.ndarray, s: np.ndarray, kappa: float, y: float | np.ndarray) -> np.ndarray:
    ev = poly.horner(e, y)
    sv = np.maximum(poly.horner(s, y), 0.0)
    return np.maximum(0.0, np.abs(ev) - kappa * np.sqrt(sv))


def _imul(alo, ahi, blo, bhi):
    c = np.stack([alo * blo, alo * bhi, ahi * blo, ahi * bhi])
    c = np.where(np.isnan(c), np.inf, c)
    return c.min(axis=0), c.max(axis=0)


def distance_bounds(
    e: np.ndarray, s: np.ndarray, kappa: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Certified bounds of d on y ∈ [0, 1] and its value at y = ½.

    ``e`` and ``s`` are (F, 2, 8) ascending blocks on the sub-interval. Ranges
    come from Bernstein coefficients (derivative ranges from their scaled
    differences); the natural bound is intersected with the mean-value form
    ``d(½) ± ½ max|d'|``, which is what stays tight at grazes.
    """
    blocks = np.concatenate([e, s], axis=1)  # (F, 4, 8): e_x, e_y, S_x, S_y
    b = poly.bernstein(blocks)
    lo4, hi4 = b.min(axis=-1), b.max(axis=-1)
    db = np.diff(b, axis=-1) * (b.shape[-1] - 1)
    d1lo, d1hi = db.min(axis=-1), db.max(axis=-1)
    half = poly.horner(blocks.reshape(-1, 8), 0.5).reshape(-1, 4)
    elo, ehi, e1lo, e1hi = lo4[:, :2], hi4[:, :2], d1lo[:, :2], d1hi[:, :2]
    slo, shi = np.maximum(lo4[:, 2:], 0.0), np.maximum(hi4[:, 2:], 0.0)
    s1lo, s1hi = d1lo[:, 2:], d1hi[:, 2:]
    sig_lo, sig_hi = np.sqrt(slo), np.sqrt(shi)
    pos, neg = elo > 0, ehi < 0
    abs_lo = np.where(pos | neg, np.minimum(np.abs(elo), np.abs(ehi)), 0.0)
    abs_hi = np.maximum(np.abs(elo), np.abs(ehi))
    dlo = np.maximum(0.0, abs_lo - kappa * sig_hi)  # (F, 2) natural ranges of d_x, d_y
    dhi = np.maximum(0.0, abs_hi - kappa * sig_lo)
    dmid = np.hypot(
        *np.maximum(0.0, np.abs(half[:, :2]) - kappa * np.sqrt(np.maximum(half[:, 2:], 0.0))).T
    )
    lo, hi = np.hypot(*dlo.T), np.hypot(*dhi.T)
    # slope of d_x where it is positive: ±e' − κ S'/(2σ); Clarke hull with 0 where d_x may vanish
    with np.errstate(divide="ignore", invalid="ignore"):
        cand = np.stack(
            [s1lo / (2 * sig_lo), s1lo / (2 * sig_hi), s1hi / (2 * sig_lo), s1hi / (2 * sig_hi)]
        )
    ok = sig_lo > 0
    r_lo = np.where(ok, np.where(np.isnan(cand), np.inf, cand).min(axis=0), -np.inf)
    r_hi = np.where(ok, np.where(np.isnan(cand), -np.inf, cand).max(axis=0), np.inf)
    emax = np.maximum(np.abs(e1lo), np.abs(e1hi))
    a_lo = np.where(pos, e1lo, np.where(neg, -e1hi, -emax))
    a_hi = np.where(pos, e1hi, np.where(neg, -e1lo, emax))
    h_lo, h_hi = a_lo - kappa * r_hi, a_hi - kappa * r_lo
    zero = dhi <= 0
    touch = (dlo <= 0) & ~zero
    sl = np.where(zero, 0.0, np.where(touch, np.minimum(h_lo, 0.0), h_lo))
    sh = np.where(zero, 0.0, np.where(touch, np.maximum(h_hi, 0.0), h_hi))
    plo, phi = _imul(dlo, dhi, sl, sh)  # d d' = Σ d_x d_x'
    num_lo, num_hi = plo.sum(axis=1), phi.sum(axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        m = np.maximum(np.abs(num_lo), np.abs(num_hi)) / np.where(lo > 0, lo, np.nan)
    m = np.where(np.isfinite(m), m, np.inf)
    lo = np.maximum(lo, dmid - 0.5 * m)
    hi = np.minimum(hi, dmid + 0.5 * m)
    return lo, np.maximum(hi, lo), dmid


# --- per-axis sets ------------------------------------------------------------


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


def _sub(
    pc: Pieces, p: np.ndarray, zl: np.ndarray, zr: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    n = len(p)
    o, h = np.repeat(zl, 2), np.repeat(zr - zl, 2)
    e = poly.reparam(pc.e[p].reshape(n * 2, 8), o, h).reshape(n, 2, 8)
    s = poly.reparam(pc.s[p].reshape(n * 2, 8), o, h).reshape(n, 2, 8)
    return e, s


def _split(
    p: np.ndarray, zl: np.ndarray, zr: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Cut every interval into ``FANOUT`` equal children."""
    f = np.arange(FANOUT + 1) / FANOUT
    edges = zl[:, None] + (zr - zl)[:, None] * f
    edges[:, -1] = zr
    return np.repeat(p, FANOUT), edges[:, :-1].ravel(), edges[:, 1:].ravel()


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
    found: dict[int, list[tuple[float, float]]] = {}
    p_, zl_, zr_ = np.array(ps, int), np.array(zls), np.array(zrs)
    while len(p_):
        e, s = _sub(pc, p_, zl_, zr_)
        dlo, dhi, _ = distance_bounds(e, s, kappa)
        tiny = (zr_ - zl_) * pc.width[p_] < EPS_T
        hit = (dhi <= lim) | ((dlo <= lim) & tiny)
        ta, tb = pc.at(p_, zl_), pc.at(p_, zr_)
        for i in np.flatnonzero(hit):
            found.setdefault(int(pc.pair[p_[i]]), []).append((float(ta[i]), float(tb[i])))
        split = (dlo <= lim) & ~hit
        p_, zl_, zr_ = _split(p_[split], zl_[split], zr_[split])
    n = len(boxes)
    return [intersect(merge(found.get(k, [])), boxes[k]) for k in range(n)]


def _min_distance(pc: Pieces, n_pairs: int, kappa: float) -> tuple[np.ndarray, np.ndarray]:
    """Certified minimum of d and where it is reached, per pair (inf/nan without pieces)."""
    best = np.full(n_pairs, np.inf)
    where = np.full(n_pairs, np.nan)

    def offer(p: np.ndarray, z: np.ndarray, d: np.ndarray) -> None:
        pair = pc.pair[p]
        before = best[pair]
        np.minimum.at(best, pair, d)
        hit = (d == best[pair]) & (d < before)
        where[pair[hit]] = pc.at(p[hit], z[hit])

    # a dense first look makes the incumbent nearly optimal, so pruning starts at once
    n = len(pc.left)
    grid = np.broadcast_to(np.linspace(0.0, 1.0, 17), (n, 17))
    dx = [_grid_value(pc.e[:, a], pc.s[:, a], kappa, grid) for a in (0, 1)]
    dg = np.hypot(*dx)
    k = np.argmin(dg, axis=1)
    rows = np.arange(n)
    offer(rows, grid[rows, k], dg[rows, k])
    p_, zl_, zr_ = _split(rows, np.zeros(n), np.ones(n))
    while len(p_):
        e, s = _sub(pc, p_, zl_, zr_)
        lo, _, dmid = distance_bounds(e, s, kappa)
        offer(p_, 0.5 * (zl_ + zr_), dmid)
        b = best[pc.pair[p_]]
        keep = (lo < b - (MIN_TOL + MIN_TOL * b)) & ((zr_ - zl_) * pc.width[p_] >= EPS_T)
        p_, zl_, zr_ = _split(p_[keep], zl_[keep], zr_[keep])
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
