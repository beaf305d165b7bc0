"""Class-level hyperparameters fitted offline to a recording, and their file.

A recording is JSON Lines, one ``Observation`` message per line (what sensors
publish). Each obstacle's track is cut into windows of ``window`` observations
(as the service sees them) and one set of θ per axis maximises the summed log
marginal likelihood of all windows. ``tubecast fit`` writes the result; ``tubecast
serve --hyper FILE`` loads it as the service's default.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from tubecast.schemas import InvalidRequest, Observation, codec

from .core.fit import Bounds, Window, fit_axis_windows, fit_noise, log_likelihood
from .core.hyper import AxisHyper, Hyper
from .core.tube import PriorMean, prior_origin
from .predictor import Predictor, PredictorConfig


def read_recording(
    path: str | Path, config: PredictorConfig | None = None
) -> dict[str, np.ndarray]:
    """Rows per obstacle, (n, 9) sorted by time, exact duplicates dropped.

    Raises ``ValueError`` naming the line of the first bad record.
    """
    rows = Predictor(config).row
    tracks: dict[str, list[tuple[float, ...]]] = {}
    with open(path, encoding="utf-8") as f:
        for number, line in enumerate(f, 1):
            if not line.strip():
                continue
            try:
                obs = codec.decode(Observation, line.encode(), codec.JSON)
            except InvalidRequest as e:
                raise ValueError(f"{path}:{number}: {e.message}") from None
            if obs.obstacle is None:
                raise ValueError(f"{path}:{number}: expected the observation to name its obstacle")
            tracks.setdefault(obs.obstacle, []).append(rows(obs))
    out = {}
    for name, items in tracks.items():
        a = np.unique(np.array(items, dtype=float), axis=0)
        a = a[np.argsort(a[:, 0], kind="stable")]
        keep = np.r_[True, np.diff(a[:, 0]) > 0]  # one observation per time
        out[name] = a[keep]
    return out


def windows(
    track: np.ndarray, window: int, step: int | None = None, prior_mean: PriorMean = "zero"
) -> list[tuple[Window, Window]]:
    """(x, y) windows of ``window`` consecutive rows every ``step`` rows (default: disjoint);
    under the ``window`` prior mean, positions relative to each window's first (as the
    service's tubes and fits see them)."""
    step = step or window
    out = []
    for start in range(0, len(track) - window + 1, step):
        w = track[start : start + window]
        s = w[:, 0] - w[0, 0]
        p = w[:, 1:3] - prior_origin(w[0, 1:3], prior_mean)
        out.append(tuple((s, p[:, k], w[:, 3 + k], w[:, 5 + k], w[:, 7 + k]) for k in (0, 1)))
    return out  # type: ignore[return-value]


def fit_recording(
    path: str | Path,
    *,
    window: int = 10,
    step: int | None = None,
    bounds: Bounds | None = None,
    progress: Callable[[str], None] | None = None,
    prior_mean: PriorMean = "zero",
) -> tuple[Hyper, dict[str, Any]]:
    """Fit one θ set per axis to every window of the recording (under the service's prior
    mean: ``tube.PRIOR_MEANS``); returns it and a summary."""
    tracks = read_recording(path)
    cut = [w for track in tracks.values() for w in windows(track, window, step, prior_mean)]
    if not cut:
        raise ValueError(f"{path}: no track has {window} observations; nothing to fit")
    if progress:
        progress(f"{len(tracks)} tracks, {len(cut)} windows of {window} observations")
    axes = []
    for k, name in enumerate("xy"):
        tick = _every_fifth(progress, name) if progress is not None else None
        axis = fit_axis_windows([w[k] for w in cut], bounds=bounds, progress=tick)
        if progress:
            progress(
                f"axis {name}: θ_f = {axis.theta_f:.4g}, θ_v = {axis.theta_v:.4g}, "
                f"τ = {axis.tau:.4g}"
            )
        axes.append(axis)
    hyper = Hyper(axes[0], axes[1])
    noise = [fit_noise([w[k] for w in cut], axes[k]) for k in (0, 1)]
    if progress:
        progress(f"noise scale on the declared variances: x {noise[0]:.4g}, y {noise[1]:.4g}")
    summary = {
        "noise_scale": noise,
        "tracks": len(tracks),
        "windows": len(cut),
        "window": window,
        "prior_mean": prior_mean,
        "log_likelihood": {
            name: sum(log_likelihood(*w[k], axes[k]) for w in cut) for k, name in enumerate("xy")
        },
    }
    return hyper, summary


def _every_fifth(progress: Callable[[str], None], axis: str) -> Callable[[int, float], None]:
    def tick(iteration: int, log_likelihood: float) -> None:
        if iteration % 5 == 0:
            progress(f"axis {axis}: iteration {iteration}, log likelihood {log_likelihood:.6g}")

    return tick


def hyper_json(hyper: Hyper, summary: dict[str, Any] | None = None) -> str:
    """The θ file's text: ``{"x": {theta_f, theta_v, tau}, "y": {...}, "fit": summary}``."""
    data: dict[str, Any] = {name: vars(axis) for name, axis in (("x", hyper.x), ("y", hyper.y))}
    if summary and "noise_scale" in summary:
        data["noise_scale"] = summary["noise_scale"]
    if summary:
        data["fit"] = summary
    return json.dumps(data, indent=2) + "\n"


def save_hyper(hyper: Hyper, path: str | Path, summary: dict[str, Any] | None = None) -> None:
    Path(path).write_text(hyper_json(hyper, summary), encoding="utf-8")


def load_hyper(path: str | Path) -> Hyper:
    """Read a file written by ``save_hyper``; ``ValueError`` says what is wrong with it."""
    return load_seed(path)[0]


def load_seed(path: str | Path) -> tuple[Hyper, tuple[float, float] | None]:
    """θ and, when the file has one, the noise scale (``noise_scale``: two positive
    factors): the starting state of online calibration. ``ValueError`` says what is wrong
    with the file."""
    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
        axes = [
            AxisHyper(**{k: float(data[a][k]) for k in ("theta_f", "theta_v", "tau")})
            for a in ("x", "y")
        ]
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise ValueError(
            f"{path}: expected {{'x': {{theta_f, theta_v, tau}}, 'y': {{...}}}}, got {e}"
        ) from None
    raw = data.get("noise_scale")
    if raw is None:
        return Hyper(axes[0], axes[1]), None
    try:
        cx, cy = (float(c) for c in raw)
    except (TypeError, ValueError):
        cx = cy = math.nan
    if not (0 < cx < math.inf and 0 < cy < math.inf):
        raise ValueError(f"{path}: noise_scale: expected two positive factors, got {raw!r}")
    return Hyper(axes[0], axes[1]), (cx, cy)
