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
MIN_TOL = 1e-9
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


def build_pieces(
    tubes: list[TubeModel],
    paths: list[Path],
    spans: list[tuple[float, float]],
    pairs: list[tuple[int, int]],
) -> Pieces:
    """Cut every pair's span at both sets of breakpoints and express e and S on each piece."""
    tube_mean = [_ascending(t.mean) for t in tubes]
    tube_var = [_ascending(t.var) for t in tubes]
    path_coef = [_ascending(p.coef) for p in paths]
    rows: list[tuple[np.ndarray, ...]] = []
    for k, ((ti, pj), (lo, hi)) in enumerate(zip(pairs, spans, strict=True)):
        tube, path = tubes[ti], paths[pj]
        if hi <= lo:
            continue
        inner = np.concatenate([tube.knots, path.breakpoints])
        inner = inner[(inner > lo) & (inner < hi)]
        bp = np.unique(np.concatenate([[lo, hi], inner]))
        left, width = bp[:-1], np.diff(bp)
        mid = left + 0.5 * width
        it = np.clip(np.searchsorted(tube.knots, mid, side="right") - 1, 0, len(tube.knots) - 1)
        jp = np.clip(
            np.searchsorted(path.breakpoints, mid, side="right") - 1, 0, len(path.breakpoints) - 2
        )
        ot = left - tube.knots[it]
        op = left - path.breakpoints[jp]
        rows.append(
            (
                np.full(len(left), k),
                left,
                bp[1:],
                width,
                tube_mean[ti][it],
                tube_var[ti][it],
                path_coef[pj][jp],
                ot,
                op,
            )
        )
    if not rows:
        empty = np.empty((0, 2, 8))
        return Pieces(np.empty(0, int), np.empty(0), np.empty(0), np.empty(0), empty, empty)
    pair, left, right, width, mu, var, psi, ot, op = (
        np.concatenate(c) for c in zip(*rows, strict=True)
    )
    n = len(left)

    def flat(c, o):
        return poly.reparam(
            c.reshape(n * 2, 8),
            np.repeat(o, 2),
            np.repeat(width, 2),
        ).reshape(n, 2, 8)

    e = flat(psi, op) - flat(mu, ot)
    s = flat(var, ot)
    return Pieces(pair, left, right, width, e, s)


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


def _axis_slope(
    e: np.ndarray,
    s: np.ndarray,
    kappa: float,
    elo: np.ndarray,
    ehi: np.ndarray,
    dlo: np.ndarray,
    dhi: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Bounds of d_x' on [0, 1] (Clarke hull where d_x may touch 0); ±inf when unbounded."""
    e1lo, e1hi = poly.bounds(poly.derivative(e))
    s1lo, s1hi = poly.bounds(poly.derivative(s))
    slo, shi = poly.bounds(s)
    sig_lo = np.sqrt(np.maximum(slo, 0.0))
    sig_hi = np.sqrt(np.maximum(shi, 0.0))
    with np.errstate(divide="ignore", invalid="ignore"):
        cand = np.stack(
            [s1lo / (2 * sig_lo), s1lo / (2 * sig_hi), s1hi / (2 * sig_lo), s1hi / (2 * sig_hi)]
        )
    ok = sig_lo > 0
    r_lo = np.where(ok, cand.min(axis=0), -np.inf)
    r_hi = np.where(ok, cand.max(axis=0), np.inf)
    emax = np.maximum(np.abs(e1lo), np.abs(e1hi))
    pos, neg = elo > 0, ehi < 0
    a_lo = np.where(pos, e1lo, np.where(neg, -e1hi, -emax))
    a_hi = np.where(pos, e1hi, np.where(neg, -e1lo, emax))
    h_lo = a_lo - kappa * r_hi
    h_hi = a_hi - kappa * r_lo
    zero = dhi <= 0
    touch = (dlo <= 0) & ~zero
    lo = np.where(zero, 0.0, np.where(touch, np.minimum(h_lo, 0.0), h_lo))
    hi = np.where(zero, 0.0, np.where(touch, np.maximum(h_hi, 0.0), h_hi))
    return lo, hi


def _imul(alo, ahi, blo, bhi):
    c = np.stack([alo * blo, alo * bhi, ahi * blo, ahi * bhi])
    c = np.where(np.isnan(c), np.inf, c)
    return c.min(axis=0), c.max(axis=0)


def distance_bounds(
    e: np.ndarray, s: np.ndarray, kappa: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Certified bounds of d on y ∈ [0, 1] and its value at y = ½.

    ``e`` and ``s`` are (F, 2, 8) ascending blocks on the sub-interval.
    """
    xs = [_axis_range(e[:, a], s[:, a], kappa) for a in (0, 1)]
    mids = [_axis_value(e[:, a], s[:, a], kappa, 0.5) for a in (0, 1)]
    dmid = np.hypot(*mids)
    lo = np.hypot(xs[0][0], xs[1][0])
    hi = np.hypot(xs[0][1], xs[1][1])
    # mean-value form: d(y) − d(½) = d'(ξ)(y − ½), d' = (dx dx' + dy dy') / d
    num_lo = np.zeros_like(lo)
    num_hi = np.zeros_like(lo)
    for a in (0, 1):
        dlo, dhi, elo, ehi = xs[a]
        slo, shi = _axis_slope(e[:, a], s[:, a], kappa, elo, ehi, dlo, dhi)
        plo, phi = _imul(dlo, dhi, slo, shi)
        num_lo, num_hi = num_lo + plo, num_hi + phi
    with np.errstate(divide="ignore", invalid="ignore"):
        m = np.maximum(np.abs(num_lo), np.abs(num_hi)) / np.where(lo > 0, lo, np.nan)
    m = np.where(np.isfinite(m), m, np.inf)
    lo = np.maximum(lo, dmid - 0.5 * m)
    hi = np.minimum(hi, dmid + 0.5 * m)
    return lo, np.maximum(hi, lo), dmid


# --- per-axis sets ------------------------------------------------------------


def _axis_sets(pc: Pieces, axis: int, delta: float, kappa: float) -> list[Intervals]:
    """T_axis^C per pair, from polynomial roots on the pieces bounds cannot decide."""
    e, s = pc.e[:, axis], pc.s[:, axis]
    lim = delta * (1.0 + TOUCH)
    dlo, dhi, _, _ = _axis_range(e, s, kappa)
    out: dict[int, list[tuple[float, float]]] = {}
    for p in np.flatnonzero(dlo <= lim):
        k = int(pc.pair[p])
        if dhi[p] <= lim:
            out.setdefault(k, []).append((float(pc.left[p]), float(pc.right[p])))
            continue
        ep, sp = e[p], s[p]
        roots = [
            poly.roots_in_unit(poly.multiply(ep - sh, ep - sh)[:15] - kappa**2 * np.pad(sp, (0, 7)))
            for sh in (np.r_[delta, np.zeros(7)], np.r_[-delta, np.zeros(7)])
        ]
        z = np.unique(np.concatenate([[0.0, 1.0], *roots]))
        mids = 0.5 * (z[:-1] + z[1:])
        pts = np.concatenate([z, mids])
        inside = (
            _axis_value(
                np.broadcast_to(ep, (len(pts), 8)), np.broadcast_to(sp, (len(pts), 8)), kappa, pts
            )
            <= lim
        )
        at_z, at_mid = inside[: len(z)], inside[len(z) :]
        pieces = [(z[i], z[i + 1]) for i in range(len(mids)) if at_mid[i]]
        pieces += [(zz, zz) for zz, hit in zip(z, at_z, strict=True) if hit]
        for lo_, hi_ in pieces:
            out.setdefault(k, []).append((float(pc.at(p, lo_)), float(pc.at(p, hi_))))
    return [merge(out.get(k, [])) for k in range(int(pc.pair.max(initial=-1)) + 1)]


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
        order = np.argsort(d)[::-1]  # last write wins: keep the smallest per pair
        pair, d, t = pc.pair[p][order], d[order], pc.at(p, z)[order]
        better = d < best[pair]
        best[pair[better]] = d[better]
        where[pair[better]] = t[better]
        # a second pass settles pairs written twice in the same batch
        again = d < best[pair]
        best[pair[again]] = d[again]
        where[pair[again]] = t[again]

    p_ = np.arange(len(pc.left))
    for z in (0.0, 1.0):
        d = np.hypot(*(_axis_value(pc.e[:, a], pc.s[:, a], kappa, z) for a in (0, 1)))
        offer(p_, np.full(len(p_), z), d)
    zl_, zr_ = np.zeros(len(p_)), np.ones(len(p_))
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
    xs = _axis_sets(pc, 0, delta, kappa) if len(pc.left) else [[] for _ in range(n)]
    ys = _axis_sets(pc, 1, delta, kappa) if len(pc.left) else [[] for _ in range(n)]
    xs += [[] for _ in range(n - len(xs))]
    ys += [[] for _ in range(n - len(ys))]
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
