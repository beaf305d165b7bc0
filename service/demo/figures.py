"""The paper's figures for one scenario (needs the ``plot`` extra: matplotlib)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.patches import Circle, Rectangle
from scipy.interpolate import PPoly

from tubecast.schemas import CheckResult, Tube

from ..core.trajectory import from_model
from .scenarios import T_B, T_I, Scenario

SNAPSHOTS = (1.25, 1.75, 2.25, 2.75)
COLORS = ("tab:red", "tab:green")
STYLES = ("-", "--")
"""Line styles of the two candidates: dashed shows where they share a stretch."""


class _TubeView:
    """Tube evaluated from its wire form, exactly as a non-Python client would."""

    def __init__(self, tube: Tube) -> None:
        bp = tube.breakpoints
        self.mean = [PPoly(np.array(tube.mean_x), bp), PPoly(np.array(tube.mean_y), bp)]
        self.var = [PPoly(np.array(tube.var_x), bp), PPoly(np.array(tube.var_y), bp)]
        self.kappa = tube.kappa

    def mu(self, t: np.ndarray) -> np.ndarray:
        return np.stack([m(t) for m in self.mean], axis=-1)

    def sd(self, t: np.ndarray) -> np.ndarray:
        return np.sqrt(np.maximum(np.stack([v(t) for v in self.var], axis=-1), 0.0))


def draw(scenario: Scenario, result: CheckResult, out: Path) -> list[Path]:
    """Write the four figures of ``scenario``; returns their paths."""
    out.mkdir(parents=True, exist_ok=True)
    assert result.tubes, "the demo asks for include_tubes"
    tube = _TubeView(result.tubes[0])
    paths = [from_model(t, i) for i, t in enumerate(scenario.candidates)]
    obs = scenario.observations()
    op = np.array([o.position for o in obs])
    t = np.linspace(T_B, T_I, 801)
    mu, sd = tube.mu(t), tube.sd(t)
    k = tube.kappa
    truth, _ = scenario.truth(t)
    written = []

    # 1. x–y plane: the tube as the union of its boxes, and both candidates
    fig, ax = plt.subplots(figsize=(8, 5))
    for ti in np.linspace(T_B, T_I, 41):
        m, s = tube.mu(np.array([ti]))[0], tube.sd(np.array([ti]))[0]
        ax.add_patch(Rectangle(m - k * s, *(2 * k * s), color="tab:blue", alpha=0.06, lw=0))
    ax.plot(mu[:, 0], mu[:, 1], color="tab:blue", label="obstacle tube: mean, ±κσ boxes")
    ax.plot(truth[:, 0], truth[:, 1], ":", color="k", lw=1, label="obstacle (true)")
    ax.plot(op[:, 0], op[:, 1], "o", ms=3, color="tab:blue", label="observations")
    ip = scenario.intention.position
    ax.plot(*ip, "*", ms=12, color="tab:purple", label="intention at t_I")
    marks = np.arange(T_B, T_I + 1e-9, 0.5)
    for n, (path, r, c, ls) in enumerate(zip(paths, result.results, COLORS, STYLES, strict=True)):
        xy = path.at(t)
        tag = "collides" if not r.safe else "safe"
        ax.plot(xy[:, 0], xy[:, 1], ls, color=c, lw=2, label=f"{path.name} ({tag})")
        # where each candidate is when (they may share a stretch of road): above, below
        at = path.at(marks)
        ax.plot(at[:, 0], at[:, 1], "|", color=c, ms=10, mew=2)
        for ti, xy_i in zip(marks, at, strict=True):
            ax.annotate(
                f"{ti:g} s",
                tuple(xy_i),
                textcoords="offset points",
                xytext=(0, 7 if n == 0 else -13),
                ha="center",
                fontsize=7,
                color=c,
            )
    ax.set(xlabel="x (m)", ylabel="y (m)", title=f"{scenario.title}: x–y plane, t ∈ [1, 3] s")
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(fontsize=8, loc="best")
    written.append(_save(fig, out / f"{scenario.name}-xy.png"))

    # 2. x(t) and y(t) with the κσ bands
    fig, axes = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    tt = np.linspace(0.0, T_I, 601)
    mt, st = tube.mu(tt), tube.sd(tt)
    true_t, _ = scenario.truth(tt)
    for a, ax in enumerate(axes):
        ax.fill_between(
            tt,
            mt[:, a] - k * st[:, a],
            mt[:, a] + k * st[:, a],
            color="tab:blue",
            alpha=0.2,
            label="μ ± κσ",
        )
        ax.plot(tt, mt[:, a], color="tab:blue", label="μ")
        ax.plot(tt, true_t[:, a], ":", color="k", lw=1, label="obstacle (true)")
        ax.plot([o.t for o in obs], op[:, a], "o", ms=3, color="tab:blue", label="observations")
        for path, r, c, ls in zip(paths, result.results, COLORS, STYLES, strict=True):
            tag = "collides: shaded" if not r.safe else "safe"
            ax.plot(t, path.at(t)[:, a], ls, color=c, label=f"{path.name} ({tag})")
            for a0, b0 in r.obstacles[0].intervals:
                ax.axvspan(a0, b0, color=c, alpha=0.12)
        ax.axvline(T_B, color="gray", lw=0.8, ls="--", label="t_b: newest observation")
        ax.set_ylabel(f"{'xy'[a]} (m)")
    axes[0].legend(fontsize=8, loc="best")
    axes[0].set_title(f"{scenario.title}: positions against time")
    axes[1].set_xlabel("t (s)")
    fig.text(
        0.01,
        0.004,
        "paper's θ_f = 10, θ_v = 30: the kernel reads a velocity v as a slope "
        "v·θ_f/θ_v, so the mean lags the true obstacle (dotted),\nand a verdict may rest "
        "on that lag (docs/model.md: the paper's hyperparameters)",
        fontsize=7,
        color="gray",
    )
    written.append(_save(fig, out / f"{scenario.name}-xt-yt.png", bottom=0.04))

    # 3. d(t) against Δ, exact collision intervals shaded
    fig, ax = plt.subplots(figsize=(8, 4))
    for path, r, c, ls in zip(paths, result.results, COLORS, STYLES, strict=True):
        e = np.abs(path.at(t) - mu)
        d = np.hypot(*np.maximum(0.0, e - k * sd).T)
        ax.plot(t, d, ls, color=c, label=f"{path.name}: min {r.min_distance:.2f} m")
        for a0, b0 in r.obstacles[0].intervals:
            ax.axvspan(a0, b0, color=c, alpha=0.15)
    ax.axhline(scenario.delta, color="k", ls="--", label=f"Δ = {scenario.delta:g} m")
    ax.set(
        xlabel="t (s)",
        ylabel="d(t) (m)",
        ylim=(0, None),
        title=f"{scenario.title}: d(t); shaded: exact collisions",
    )
    ax.legend(fontsize=8)
    written.append(_save(fig, out / f"{scenario.name}-distance.png"))

    # 4. snapshots
    fig, axes = plt.subplots(1, 4, figsize=(14, 4))
    for ax, ts in zip(axes, SNAPSHOTS, strict=True):
        m, s = tube.mu(np.array([ts]))[0], tube.sd(np.array([ts]))[0]
        ax.add_patch(Rectangle(m - k * s, *(2 * k * s), color="tab:blue", alpha=0.3))
        ax.plot(*m, "+", color="tab:blue")
        ax.plot(*scenario.truth(np.array([ts]))[0][0], "x", color="k", label="obstacle (true)")
        for path, c in zip(paths, COLORS, strict=True):
            p = path.at(np.array([ts]))[0]
            ax.plot(*p, "o", color=c)
            ax.add_patch(Circle(p, scenario.delta, fill=False, color=c, ls="--"))
        span = max(2 * k * s.max(), 2 * scenario.delta) + 12
        centre = m
        ax.set(
            xlim=(centre[0] - span, centre[0] + span),
            ylim=(centre[1] - span, centre[1] + span),
            title=f"t = {ts} s",
            xlabel="x (m)",
        )
        ax.set_aspect("equal")
    axes[0].set_ylabel("y (m)")
    axes[0].legend(fontsize=7, loc="upper left")
    fig.suptitle(f"{scenario.title}: tube box, the true obstacle (×) and agents (circles: Δ)")
    written.append(_save(fig, out / f"{scenario.name}-snapshots.png"))
    return written


def _save(fig: plt.Figure, path: Path, bottom: float = 0.0) -> Path:
    """Write ``fig``; ``bottom`` is the figure's share kept free for a caption."""
    fig.tight_layout(rect=(0.0, bottom, 1.0, 1.0))
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
