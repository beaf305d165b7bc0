"""Exact checks per second against the check a user would write instead (sampling at 1 ms).

    python benchmarks/collision.py

Both run on the same tubes and candidates, in the same process, interleaved.
"exact" is ``solve``: every pair's span, minimum distance and time and all
four interval sets, as Python lists (what ``Predictor.check`` assembles; the
service's msgpack reply is written from the same search's arrays); "as objects"
is ``check_pairs``, which wraps each pair in a ``PairResult`` as well.
The sampled baseline evaluates tube and path every millisecond and can miss
grazes shorter than that; the exact engine cannot.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from tubecast.service.core.collision import check_pairs, solve
from tubecast.service.core.trajectory import from_bernstein
from tubecast.service.core.tube import build_tube


def world(n_obstacles: int, n_candidates: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    tubes = []
    t = np.linspace(0.0, 1.0, 10)
    for _ in range(n_obstacles):
        v, p0 = rng.normal(0, 5, 2), rng.uniform(-60, 60, 2)
        tubes.append(
            build_tube(
                t,
                p0 + t[:, None] * v,
                np.tile(v / 3, (10, 1)),
                np.full((10, 2), 0.25),
                np.full((10, 2), 0.25),
                intention=(3.0, p0 + 3 * v, v, np.ones(2), np.ones(2)),
            )
        )
    paths = [from_bernstein(1.0, 4.0, rng.uniform(-40, 40, (4, 2))) for _ in range(n_candidates)]
    return tubes, paths


def sampled(tubes, paths, delta: float, kappa: float = 2.0, step: float = 1e-3):
    """What a user would write: evaluate d(t) on a 1 ms grid (vectorised numpy)."""
    t = np.arange(1.0, 4.0 + step / 2, step)
    psi = np.stack([p.at(t) for p in paths])  # (C, T, 2)
    out = []
    for tube in tubes:
        mu, sd = tube.mean_at(t), tube.sigma_at(t)  # (T, 2)
        d = np.hypot(*np.maximum(0.0, np.abs(psi - mu) - kappa * sd).transpose(2, 0, 1))
        out.append((d <= delta).any(axis=1))
    return out


def rate(fn, pairs: int, budget: float = 0.4, repeats: int = 3) -> float:
    """Pairs per second, the best of ``repeats`` runs (the machine is shared: noise only slows)."""
    fn()
    best = 0.0
    for _ in range(repeats):
        n, start = 0, time.perf_counter()
        while time.perf_counter() - start < budget:
            fn()
            n += 1
        best = max(best, pairs * n / (time.perf_counter() - start))
    return best


def main() -> None:
    print(
        f"{'obstacles':>9} {'cands':>5} {'exact pairs/s':>14} {'as objects':>11} "
        f"{'sampled pairs/s':>16} {'exact/sampled':>13}"
    )
    for n_obs in (1, 10, 100):
        for n_c in (1, 2, 8):
            tubes, paths = world(n_obs, n_c)
            pairs = [(i, j) for j in range(n_c) for i in range(n_obs)]
            exact = rate(lambda: solve(tubes, paths, 2.0), len(pairs))  # noqa: B023
            objects = rate(lambda: check_pairs(tubes, paths, pairs, 2.0), len(pairs))  # noqa: B023
            samp = rate(lambda: sampled(tubes, paths, 2.0), len(pairs))  # noqa: B023
            print(
                f"{n_obs:>9} {n_c:>5} {exact:>14,.0f} {objects:>11,.0f} {samp:>16,.0f} "
                f"{exact / samp:>13.2f}"
            )


if __name__ == "__main__":
    # no options: --help says what it measures instead of running it
    argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    ).parse_args()
    main()
