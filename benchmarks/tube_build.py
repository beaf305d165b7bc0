"""Tube build time against window length, with a dense equation-(1) build as the baseline.

    python benchmarks/tube_build.py

The baseline is what the engine replaces: a dense Cholesky solve of the joint
position/velocity system followed by the same polynomial pieces (here only the
solve, so the ratio flatters the baseline).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from tubecast.service.core.tube import build_tube


def best_of(fn, repeat: int) -> float:
    best = float("inf")
    for _ in range(5):
        start = time.perf_counter()
        for _ in range(repeat):
            fn()
        best = min(best, (time.perf_counter() - start) / repeat)
    return best


def dense_solve(t: np.ndarray, p: np.ndarray, v: np.ndarray, r: np.ndarray) -> None:
    u = t - t[0] + 11.0
    uu, ww = np.meshgrid(u, u, indexing="ij")
    m = np.minimum(uu, ww)
    kff = 100 * (m**3 / 3 + np.abs(uu - ww) * m**2 / 2)
    kfg = 300 * np.where(uu < ww, uu**2 / 2, uu * ww - ww**2 / 2)
    k = np.block([[kff, kfg], [kfg.T, 900 * m]]) + np.diag(np.concatenate([r, r]))
    for _axis in range(2):
        c = np.linalg.cholesky(k)
        np.linalg.solve(c, np.concatenate([p, v]))


def main() -> None:
    rng = np.random.default_rng(0)
    print(f"{'N':>6} {'tube µs':>10} {'µs/obs':>8} {'dense solve µs':>15} {'ratio':>7}")
    for n in (10, 50, 200, 1000):
        t = np.cumsum(rng.uniform(0.05, 0.15, n))
        pos, vel = rng.normal(size=(n, 2)), rng.normal(size=(n, 2))
        var = np.full((n, 2), 0.25)
        repeat = max(3, 20000 // n)
        ours = best_of(lambda: build_tube(t, pos, vel, var, var), repeat)  # noqa: B023
        base = best_of(
            lambda: dense_solve(t, pos[:, 0], vel[:, 0], var[:, 0]),  # noqa: B023
            max(1, repeat // 10),
        )
        print(
            f"{n:>6} {ours * 1e6:>10.1f} {ours * 1e6 / n:>8.2f} {base * 1e6:>15.1f} "
            f"{base / ours:>7.2f}"
        )


if __name__ == "__main__":
    # no options: --help says what it measures instead of running it
    argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    ).parse_args()
    main()
