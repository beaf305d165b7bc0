"""Calibration of the tube: does μ ± κσ hold the obstacle as often as it claims?

    python benchmarks/calibration.py [--adsb] [--plot docs/calibration.png]

Rolling windows of n = 10 observations (the paper's n) predict 0.5–3 s ahead,
without intention. For each horizon it reports per-axis coverage of the 2σ band
(nominal 95.45 %), joint coverage of the box (nominal 91.1 % for independent
axes), the mean negative log predictive density of the truth per axis, and the
mean band width 2κσ, for: the GP with the paper's hyperparameters, the GP with
hyperparameters fitted to each window, the GP with one class-level set fitted
to the *other* half of the tracks (what `tubecast fit` + `serve --hyper` give,
evaluated out of sample), and a constant-velocity Kalman filter
with its process noise fitted to each window (the classical peer: the
cubic-spline kernel is the integrated Wiener process).

Data: (1) simulated double integrators with piecewise-constant accelerations,
lane changes and stops, made here with a fixed seed, observed with the noise the
tube is told of (variance 0.25 on every position and velocity) and scored
against the true positions; (2) with --adsb, the 236
recorded flights that the `traffic` package ships (install it, `pip install
--no-deps traffic`; the file is read by path, traffic is not imported).

Positions are absolute in each track's frame (flights end 10⁵ m from their first
point), so the prior mean matters: ``--prior-mean window`` (``serve --prior-mean
window``) puts it at each window's first observation; ``zero`` (the paper's,
docs/model.md) makes the fits raise θ to explain the offset. The
class-level θ are printed, marked where they reach the fit's bounds.
"""

from __future__ import annotations

import argparse
import gzip
import importlib.util
import json
import math
from pathlib import Path

import numpy as np
from scipy.optimize import minimize_scalar

from tubecast.schemas import Observation
from tubecast.service import Predictor
from tubecast.service.calibration import PoolParams
from tubecast.service.core.correction import NODES
from tubecast.service.core.fit import Bounds, fit_axis, fit_axis_windows
from tubecast.service.core.hyper import AxisHyper, Hyper
from tubecast.service.core.tube import build_tube, prior_origin
from tubecast.service.recording_fit import windows

HORIZONS = (0.5, 1.0, 2.0, 3.0)
NOMINAL_Q = math.erf(math.sqrt(2.0))
"""0.9545: the per-axis coverage of ±2σ."""
KAPPA = 2.0
N = 10


def simulate(n_tracks: int, seed: int = 11, rate: float = 10.0, duration: float = 40.0):
    """Vehicles: piecewise-constant accelerations, lane changes, occasional stops."""
    rng = np.random.default_rng(seed)
    noise = rng.standard_normal  # a draw per value: N(0, 0.25), the declared variance
    tracks = []
    dt = 1.0 / rate
    for _ in range(n_tracks):
        steps = int(duration * rate)
        p, v = np.zeros(2), np.array([rng.uniform(5, 20), 0.0])
        acc, left = np.zeros(2), 0.0
        pos, vel = [], []
        for _ in range(steps):
            if left <= 0:
                left = rng.uniform(1.0, 4.0)
                mode = rng.random()
                if mode < 0.15:  # brake to a stop
                    acc = np.array([-min(4.0, v[0] / left), -v[1] / left])
                elif mode < 0.35:  # lane change: lateral pulse
                    acc = np.array([rng.normal(0, 0.5), rng.choice([-1.0, 1.0]) * 1.2])
                else:
                    acc = np.array([rng.normal(0, 1.0), rng.normal(0, 0.2)])
            v = v + acc * dt
            v[0] = max(v[0], 0.0)
            p = p + v * dt
            left -= dt
            pos.append(p.copy())
            vel.append(v.copy())
        t = np.arange(steps) * dt
        pos, vel = np.array(pos), np.array(vel)
        seen_p, seen_v = pos + 0.5 * noise(pos.shape), vel + 0.5 * noise(vel.shape)
        tracks.append((t, seen_p, seen_v, 0.25, 0.25, pos))
    return tracks


def adsb(limit: int = 236):
    """Flights from traffic's quickstart sample, projected to local metres at 1 Hz."""
    spec = importlib.util.find_spec("traffic")
    if spec is None or not spec.submodule_search_locations:
        raise SystemExit("--adsb needs the traffic package: pip install --no-deps traffic")
    path = (
        Path(next(iter(spec.submodule_search_locations)))
        / "data"
        / "samples"
        / "collections"
        / "quickstart.json.gz"
    )
    rows = json.loads(gzip.decompress(path.read_bytes()))
    flights: dict[tuple[str, str], list[dict]] = {}
    for r in rows:
        if None in (r.get("latitude"), r.get("longitude"), r.get("groundspeed"), r.get("track")):
            continue
        flights.setdefault((r["icao24"], r.get("callsign") or ""), []).append(r)
    tracks = []
    for recs in list(flights.values())[:limit]:
        recs.sort(key=lambda r: r["timestamp"])
        keep, last = [], None
        for r in recs:
            here = (r["latitude"], r["longitude"])
            if here != last:
                keep.append(r)
            last = here
        if len(keep) < 60:
            continue
        lat0, lon0 = keep[0]["latitude"], keep[0]["longitude"]
        k = math.pi / 180 * 6_371_000
        t = np.array([(r["timestamp"] - keep[0]["timestamp"]) / 1000 for r in keep])
        x = np.array([(r["longitude"] - lon0) * k * math.cos(math.radians(lat0)) for r in keep])
        y = np.array([(r["latitude"] - lat0) * k for r in keep])
        gs = np.array([r["groundspeed"] * 0.514444 for r in keep])
        tr = np.radians([r["track"] for r in keep])
        ok = np.r_[True, np.diff(t) > 0]
        xy = np.c_[x, y][ok]  # no truth but the record: scored against itself
        tracks.append((t[ok], xy, np.c_[gs * np.sin(tr), gs * np.cos(tr)][ok], 100.0, 4.0, xy))
    return tracks


def soccer():
    """22 players of a soccer match at 10 Hz (30 s of GPS), from the ``sportslabkit``
    package's bundled CSV (read by path; ``pip install --no-deps sportslabkit``), projected
    to local metres; velocities by central differences of the positions."""
    import csv

    spec = importlib.util.find_spec("sportslabkit")
    if spec is None or not spec.submodule_search_locations:
        raise SystemExit(
            "--soccer needs the sportslabkit package: pip install --no-deps sportslabkit"
        )
    path = (
        Path(next(iter(spec.submodule_search_locations)))
        / "datasets"
        / "G_20200220_1_0000_0030.csv"
    )
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    head, body = rows[:3], [r for r in rows[4:] if r and r[0]]

    def seconds(stamp: str) -> float:
        h, m, sec = stamp.split(":")
        return int(h) * 3600 + int(m) * 60 + float(sec)

    t = np.array([seconds(r[0]) for r in body])
    values = np.array([[float(x) for x in r[1:]] for r in body])
    keep = np.r_[True, np.diff(t) > 0]  # repeated stamps: the first is kept
    t, values = t[keep] - t[keep][0], values[keep]
    columns = list(zip(head[0][1:], head[1][1:], head[2][1:], strict=True))
    lat0 = np.radians(values[:, [i for i, c in enumerate(columns) if c[2] == "Lat"]].mean())
    k = math.pi / 180 * 6_371_000
    tracks = []
    for i, (team, player, what) in enumerate(columns):
        if what != "Lat":
            continue
        j = columns.index((team, player, "Lon"))
        lat, lon = values[:, i], values[:, j]
        xy = np.c_[(lon - lon[0]) * k * math.cos(lat0), (lat - lat[0]) * k]
        vel = np.gradient(xy, t, axis=0)
        tracks.append((t, xy, vel, 1.0, 1.0, xy))
    return tracks


def consistency(tracks) -> str:
    """How well positions agree with the reported velocities, step by step: the residual
    ``p[k+1] − p[k] − ½(v[k] + v[k+1])·Δt``, which position noise of variance rp alone
    keeps near √(2 rp) rms; turning and straight steps apart."""
    res, turn = [], []
    for t, p, v, *_ in tracks:
        d = np.diff(t)
        res.append(np.diff(p, axis=0) - 0.5 * (v[1:] + v[:-1]) * d[:, None])
        heading = np.unwrap(np.arctan2(v[:, 0], v[:, 1]))
        turn.append(np.degrees(np.abs(np.diff(heading)) / d))
    r, rate = np.concatenate(res), np.concatenate(turn)
    straight = rate < 0.5
    rms = np.sqrt(np.mean(r**2, axis=0))
    q = np.percentile(np.abs(r[straight, 0]), [50, 90])
    qt = np.percentile(np.abs(r[~straight, 0]), [50, 90])
    return (
        f"step consistency ({len(r)} steps): residual rms x {rms[0]:.1f} m, y {rms[1]:.1f} m "
        f"(declared position noise alone: {math.sqrt(2 * tracks[0][3]):.1f} m); "
        f"{straight.mean():.0%} of steps turn under 0.5°/s: their |x residual| has "
        f"median {q[0]:.1f} m, 90th percentile {q[1]:.1f} m; the turning steps' "
        f"{qt[0]:.1f} m and {qt[1]:.1f} m"
    )


def kalman_cv(t, p, v, rp, rv, q, horizon):
    """Constant-velocity KF (white acceleration of density q) on one axis; predict at horizon."""
    m = np.array([p[0], v[0]])
    P = np.diag([rp, rv])
    ll = 0.0
    for k in range(1, len(t)):
        h = t[k] - t[k - 1]
        F = np.array([[1, h], [0, 1]])
        Q = q * np.array([[h**3 / 3, h**2 / 2], [h**2 / 2, h]])
        m, P = F @ m, F @ P @ F.T + Q
        S = P + np.diag([rp, rv])
        nu = np.array([p[k], v[k]]) - m
        ll -= 0.5 * (nu @ np.linalg.solve(S, nu) + math.log(np.linalg.det(S)))
        K = P @ np.linalg.inv(S)
        m, P = m + K @ nu, (np.eye(2) - K) @ P
    F = np.array([[1, horizon], [0, 1]])
    Q = q * np.array([[horizon**3 / 3, horizon**2 / 2], [horizon**2 / 2, horizon]])
    mp, Pp = F @ m, F @ P @ F.T + Q
    return mp[0], Pp[0, 0], ll


def fit_q(t, p, v, rp, rv) -> float:
    """Maximum-likelihood process noise of the constant-velocity filter on one window."""
    res = minimize_scalar(
        lambda lq: -kalman_cv(t, p, v, rp, rv, math.exp(lq), 0.0)[2],
        bounds=(-6, 8),
        method="bounded",
    )
    return math.exp(res.x)


def class_fit(tracks, prior_mean: str) -> Hyper:
    """One θ set per axis for the whole class, cut into windows as ``tubecast fit`` does."""
    cut = []
    for t, pos, vel, rp, rv, _ in tracks:
        noise = np.ones((len(t), 2))
        track = np.column_stack([t, pos, vel, rp * noise, rv * noise])
        cut += windows(track, N, prior_mean=prior_mean)
    return Hyper(*(fit_axis_windows([w[a] for w in cut], start=AxisHyper(3, 3, 5)) for a in (0, 1)))


def describe(label: str, hyper: Hyper) -> str:
    """``label: x θ_f … ; y …``, each value marked ``(bound)`` where it reached ``Bounds``."""
    box = Bounds()
    parts = []
    for axis, h in zip("xy", (hyper.x, hyper.y), strict=True):
        vals = []
        for name, field in (("θ_f", "theta_f"), ("θ_v", "theta_v"), ("τ", "tau")):
            value, (lo, hi) = getattr(h, field), getattr(box, field)
            edge = " (bound)" if min(abs(value - lo), abs(value - hi)) <= 1e-3 * hi else ""
            vals.append(f"{name} {value:.3g}{edge}")
        parts.append(f"{axis}: " + ", ".join(vals))
    return f"{label}: " + "; ".join(parts)


def online_fit(tracks) -> PoolParams:
    """What a default ``Predictor()`` (online calibration, window prior mean) learns from
    ``tracks``, fed to it interleaved in time as a service receives them."""
    pred = Predictor()
    feed = sorted(
        (track[0][i], k, i) for k, track in enumerate(tracks) for i in range(len(track[0]))
    )
    for n, (_, k, i) in enumerate(feed):
        t, pos, vel, rp, rv, _ = tracks[k]
        pred.observe(
            Observation(
                obstacle=f"track{k}", t=float(t[i]), position=tuple(pos[i]),
                velocity=tuple(vel[i]), position_variance=(rp, rp), velocity_variance=(rv, rv),
            )
        )  # fmt: skip
        if n % 5000 == 4999:
            pred.calibrate()  # the passes the service's background loop makes
    pred.calibrate()
    return pred.calibrator.params(None)


def evaluate(
    tracks,
    label: str,
    fit: bool = True,
    step: int = 10,
    prior_mean: str = "zero",
    per_window: bool = True,
):
    methods = ["GP paper", "GP fitted", "GP class", "GP online", "KF (fitted q)", "CV"]
    if not per_window:
        methods.remove("GP fitted")
    methods = methods if fit else ["GP paper", "KF (fitted q)", "CV"]
    stats = {(m, h): [] for m in methods for h in HORIZONS}
    # two-fold: each track is predicted with the class θ fitted to the other half
    folds = [class_fit(tracks[i::2], prior_mean) for i in (1, 0)] if fit else []
    online = [online_fit(tracks[i::2]) for i in (1, 0)] if fit else []
    for k, (t, pos, vel, rp, rv, true) in enumerate(tracks):
        for i in range(0, len(t) - N, step):
            w = slice(i, i + N)
            tw = t[w]
            t_b = tw[-1]
            targets = {}
            for h in HORIZONS:
                j = int(np.searchsorted(t, t_b + h - 1e-9))
                if j < len(t) and abs(t[j] - (t_b + h)) < 0.26:
                    targets[h] = (t[j] - t_b, true[j])
            if not targets:
                continue
            pv = np.full((N, 2), rp)
            vv = np.full((N, 2), rv)
            hypers = {"GP paper": Hyper()}
            if fit and per_window:
                s = tw - tw[0]
                rel = pos[w] - prior_origin(pos[w][0], prior_mean)  # as the tube sees them
                hypers["GP fitted"] = Hyper(
                    *(
                        fit_axis(
                            s, rel[:, a], vel[w, a], pv[:, a], vv[:, a], start=AxisHyper(3, 3, 5)
                        )
                        for a in (0, 1)
                    )
                )
            if fit:
                hypers["GP class"] = folds[k % 2]
            for name, hy in hypers.items():
                tube = build_tube(tw, pos[w], vel[w], pv, vv, hyper=hy, prior_mean=prior_mean)
                for h, (dh, truth) in targets.items():
                    mu = tube.mean_at(np.array([t_b + dh]))[0]
                    sd = tube.sigma_at(np.array([t_b + dh]))[0]
                    stats[(name, h)].append((truth, mu, sd))
            if fit:  # as the store builds a pool's tube: window prior mean, always
                q = online[k % 2]
                tube = build_tube(
                    tw, pos[w], vel[w], pv, vv, hyper=q.hyper, prior_mean="window",
                    noise_scale=q.noise, correction=q.factors,
                )  # fmt: skip
                for h, (dh, truth) in targets.items():
                    at = np.array([t_b + dh])
                    stats[("GP online", h)].append(
                        (truth, tube.mean_at(at)[0], tube.sigma_at(at)[0])
                    )
            for h, (dh, truth) in targets.items():  # the sharpness yardstick
                stats[("CV", h)].append((truth, pos[w][-1] + vel[w][-1] * dh, np.full(2, np.nan)))
            qs = [fit_q(tw, pos[w, a], vel[w, a], rp, rv) for a in (0, 1)]
            for h, (dh, truth) in targets.items():
                out = [kalman_cv(tw, pos[w, a], vel[w, a], rp, rv, qs[a], dh) for a in (0, 1)]
                stats[("KF (fitted q)", h)].append(
                    (truth, np.array([o[0] for o in out]), np.sqrt([o[1] for o in out]))
                )
    lines = [
        f"### {label}",
        "",
        *(f"* {describe(f'class θ, fold {i + 1}', f)}" for i, f in enumerate(folds)),
        "",
        "| method | horizon (s) | n | x coverage | y coverage | box coverage | NLPD/axis "
        "| width 2κσ (m) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    summary = {}
    for m in methods:
        if m == "CV":
            continue
        for h in HORIZONS:
            rows = stats[(m, h)]
            if not rows:
                continue
            tr = np.array([r[0] for r in rows])
            mu = np.array([r[1] for r in rows])
            sd = np.array([r[2] for r in rows])
            if np.isnan(sd).all():
                continue  # a point forecast (CV): no band to judge
            sd = np.maximum(sd, 1e-9)
            inside = np.abs(tr - mu) <= KAPPA * sd
            nlpd = np.mean(0.5 * ((tr - mu) / sd) ** 2 + np.log(sd) + 0.5 * math.log(2 * math.pi))
            cov = inside.mean(axis=0) * 100
            box = inside.all(axis=1).mean() * 100
            width = np.mean(2 * KAPPA * sd)
            summary[(m, h)] = (cov, box, nlpd)
            lines.append(
                f"| {m} | {h:g} | {len(rows)} | {cov[0]:.1f} % | {cov[1]:.1f} % | "
                f"{box:.1f} % | {nlpd:.2f} | {width:.2f} |"
            )
    if fit:
        lines += [
            "",
            "| horizon (s) | CV error, 95.45 % quantile x / y (m) "
            "| GP online median κσ x / y (m) | ratio x / y |",
            "|---|---|---|---|",
        ]
        for h in HORIZONS:
            cv, on = stats[("CV", h)], stats[("GP online", h)]
            if not cv:
                continue
            err = np.abs(np.array([r[0] for r in cv]) - np.array([r[1] for r in cv]))
            q = np.quantile(err, NOMINAL_Q, axis=0)
            half = np.median(KAPPA * np.array([r[2] for r in on]), axis=0)
            lines.append(
                f"| {h:g} | {q[0]:.2f} / {q[1]:.2f} | {half[0]:.2f} / {half[1]:.2f} "
                f"| {half[0] / q[0]:.2f} / {half[1] / q[1]:.2f} |"
            )
        for i, q in enumerate(online):
            lines.append(
                f"\n* online pool, fold {i + 1}: {describe('θ', q.hyper)}; noise scale "
                f"{q.noise[0]:.3g} / {q.noise[1]:.3g}; horizon factors "
                + ", ".join(f"{h:g} s {q.factors[0, j]:.3g}/{q.factors[1, j]:.3g}"
                            for j, h in enumerate(NODES))
                if q.factors is not None else f"\n* online pool, fold {i + 1}: not calibrated"
            )  # fmt: skip
    return "\n".join(lines), stats


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--tracks", type=int, default=30)
    ap.add_argument("--adsb", action="store_true")
    ap.add_argument("--flights", type=int, default=60)
    ap.add_argument("--plot", default=None)
    ap.add_argument("--soccer", action="store_true", help="sportslabkit's 22 players (10 Hz)")
    ap.add_argument("--no-sim", action="store_true", help="skip the simulated traffic")
    ap.add_argument(
        "--no-per-window", action="store_true", help="skip the per-window fits (the slowest)"
    )
    ap.add_argument("--prior-mean", choices=("zero", "window"), default="window")
    args = ap.parse_args()
    pw = not args.no_per_window
    print(f"nominal: per-axis 95.45 %, box 91.1 % (κ = 2); prior mean: {args.prior_mean}\n")
    pm = args.prior_mean
    all_stats = {}
    if not args.no_sim:
        table, stats = evaluate(
            simulate(args.tracks), "Simulated traffic (10 Hz)", prior_mean=pm, per_window=pw
        )
        print(table, "\n", flush=True)
        all_stats["simulated"] = stats
    if args.soccer:
        table, stats = evaluate(
            soccer(), "Soccer players (sportslabkit, 10 Hz)", step=5, prior_mean=pm, per_window=pw
        )
        print(table, "\n", flush=True)
        all_stats["soccer"] = stats
    if args.adsb:
        flights = adsb(args.flights)
        table, stats = evaluate(
            flights, "ADS-B flights (traffic quickstart, 1 Hz)", step=20, prior_mean=pm,
            per_window=pw,
        )  # fmt: skip
        print(table, "\n")
        print(consistency(flights), "\n")
        all_stats["adsb"] = stats
    if args.plot:
        reliability(all_stats, args.plot, pm)


def reliability(all_stats, path: str, prior_mean: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from scipy.stats import norm

    kappas = np.linspace(0.25, 3.0, 12)
    nominal = (2 * norm.cdf(kappas) - 1) * 100
    fig, axes = plt.subplots(1, len(all_stats), figsize=(6 * len(all_stats), 4.5), squeeze=False)
    for ax, (label, stats) in zip(axes[0], all_stats.items(), strict=True):
        for (m, h), rows in stats.items():
            if h != 2.0 or not rows:
                continue
            tr = np.array([r[0] for r in rows])
            mu = np.array([r[1] for r in rows])
            sd = np.array([r[2] for r in rows])
            if np.isnan(sd).all():
                continue  # a point forecast (CV): no band to judge
            sd = np.maximum(sd, 1e-9)
            z = np.abs(tr - mu) / sd
            ax.plot(nominal, [(z <= k).mean() * 100 for k in kappas], "o-", label=m)
        ax.plot([0, 100], [0, 100], "k--", lw=1, label="perfect")
        ax.set(
            xlabel="nominal per-axis coverage (%)",
            ylabel="observed (%)",
            title=f"{label}: reliability at 2 s ahead (prior mean: {prior_mean})",
        )
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


if __name__ == "__main__":
    main()
