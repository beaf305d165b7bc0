"""Four shards against one in-process predictor holding everything, same data.

    python benchmarks/shards.py [--obstacles 20000] [--checks 1000] [--batch 5000]

Starts four ``tubecast serve --tiling 0,0,E,6 --shards q`` replicas (q = 0..3,
calibration off, so each tube depends on its own window only) and a client. The
fleet is ``--obstacles`` obstacles at ≤ 30 m/s with 10 observations each at 10 Hz,
spread over a square whose side grows with the fleet (10 km for 100k); a tenth of
them cross a shard boundary while observed. It is ingested through the client
(acknowledged, ``--batch`` observations a request) and into an in-process
``Predictor``. Then ``--checks`` checks, 40 % of them straddling a boundary, each
naming the 20 obstacles nearest its candidate, are asked of both and compared field
by field; the figures printed are the differences (target 0), the aggregate ingest
rate (wall clock: the client and four replicas share the two cores), the p50 of a
check whose obstacles one shard owns against one whose obstacles two own, and each
replica's RSS.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
from service_latency import cpu_seconds

from tubecast.client import Client
from tubecast.schemas import CheckRequest, CheckResult, IngestRequest, Observation
from tubecast.schemas import WaypointsTrajectory as Waypoints
from tubecast.schemas.tiling import Tiling
from tubecast.service import Predictor
from tubecast.service.loadtest import free_endpoint, start_service, stop_service


def fleet(rng: np.random.Generator, n: int, side: float) -> tuple[list[Observation], np.ndarray]:
    """The observations (time-ordered per obstacle) and each obstacle's newest position."""
    obs, newest = [], np.empty((n, 2))
    for k in range(n):
        v = rng.uniform(-30, 30, 2)
        p0 = rng.uniform(0, side, 2)
        if k % 10 == 0:  # across the middle while observed
            axis = k % 2
            p0[axis] = side / 2 - 15 * np.sign(v[axis])
        for i in range(10):
            t = 0.1 * i
            obs.append(
                Observation(
                    obstacle=f"o{k:06d}", t=t, position=tuple(p0 + v * t), velocity=tuple(v),
                    position_variance=(0.25, 0.25), velocity_variance=(0.25, 0.25),
                )
            )  # fmt: skip
        newest[k] = p0 + v * 0.9
    return obs, newest


def rss_mb(pid: int) -> float:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return float("nan")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--obstacles", type=int, default=20000)
    ap.add_argument("--checks", type=int, default=1000)
    ap.add_argument("--batch", type=int, default=5000)
    args = ap.parse_args()
    side = 10000.0 * (args.obstacles / 1e5) ** 0.5
    tiling = Tiling(0.0, 0.0, side, 6)
    rng = np.random.default_rng(1)
    obs, newest = fleet(rng, args.obstacles, side)
    names = [f"o{k:06d}" for k in range(args.obstacles)]
    owner = np.array([tiling.tile(*p)[0] for p in newest])
    procs, endpoints = [], []
    try:
        for q in "0123":
            ep = free_endpoint()
            connect = ["--connect", endpoints[0]] if endpoints else []
            procs.append(
                start_service(
                    ep, "--tiling", str(tiling), "--shards", q, "--calibration", "off",
                    "--max-obstacles", str(2 * args.obstacles), *connect,
                )
            )  # fmt: skip
            endpoints.append(ep)
        local = Predictor(calibration="off")
        local.config.store.max_obstacles = 2 * args.obstacles
        with Client(connect=endpoints, timeout=30.0) as c:
            while len(c.replicas) < 4:
                time.sleep(0.05)
            cpu0 = [cpu_seconds(p.pid) for p in procs]
            start = time.perf_counter()
            for i in range(0, len(obs), args.batch):
                reply = c.ingest(IngestRequest(observations=obs[i : i + args.batch]))
                assert not reply.rejected, reply.rejected[:3]
                print(f"\ringested {i + args.batch:,} / {len(obs):,}", end="", flush=True)
            wall = time.perf_counter() - start
            cpu = sum(cpu_seconds(p.pid) - c0 for p, c0 in zip(procs, cpu0, strict=True))
            print()
            for i in range(0, len(obs), 10000):
                local.ingest(IngestRequest(observations=obs[i : i + 10000]))
            diffs = missed = 0
            one, two = [], []
            for j in range(args.checks):
                if j % 5 < 2:  # straddle a boundary
                    mid = np.array([side / 2, rng.uniform(0, side)])[:: 1 if j % 2 else -1]
                else:
                    mid = rng.uniform(0, side, 2)
                a, b = mid - rng.uniform(-60, 60, 2), mid + rng.uniform(-60, 60, 2)
                near = np.argsort(np.hypot(*(newest - mid).T))[:20]
                req = CheckRequest(
                    trajectories=[Waypoints(t=[0.9, 3.0], position=[a.tolist(), b.tolist()])],
                    safety_distance=5.0,
                    obstacles=[names[k] for k in near],
                )
                t0 = time.perf_counter()
                remote = c.check(req)
                took = time.perf_counter() - t0
                (one if len(set(owner[near])) == 1 else two).append(took)
                want = CheckResult.model_validate(local.check(req).model_dump())
                got = {o.obstacle: o for o in remote.results[0].obstacles}
                missed += sum(n not in got for n in req.obstacles or [])
                diffs += remote != want
                if j % 50 == 49:
                    print(f"\rchecked {j + 1:,} / {args.checks:,}", end="", flush=True)
            print()
            held = [s.obstacles for s in sorted(c.status(), key=lambda s: s.replica)]
            rss = [rss_mb(p.pid) for p in procs]
            # a second replica of shard 1: from its start to its ready line (loading the
            # compiled kernels, then syncing the shard's part from its peers)
            t0 = time.perf_counter()
            procs.append(
                start_service(
                    free_endpoint(), "--tiling", str(tiling), "--shards", "1",
                    "--calibration", "off", "--max-obstacles", str(2 * args.obstacles),
                    "--connect", endpoints[0],
                )
            )  # fmt: skip
            ready = time.perf_counter() - t0
            twin = min(c.status(), key=lambda s: s.uptime_s)  # the newest replica
            synced = (twin.obstacles, twin.counters.get("sync.observations", 0))
    finally:
        for p in procs:
            stop_service(p)
    p50 = statistics.median
    print(f"| obstacles | {args.obstacles:,} over a {side / 1000:.1f} km square |")
    print("|---|---|")
    print(f"| held per replica (owned + halo) | {', '.join(f'{h:,}' for h in held)} |")
    print(f"| checks compared | {args.checks:,}: {diffs} differ, {missed} obstacles missed |")
    print(f"| aggregate ingest | {len(obs) / wall:,.0f} observations/s (wall) |")
    print(f"| replicas' CPU per observation | {cpu / len(obs) * 1e6:.1f} µs (all four) |")
    if one and two:
        print(
            f"| check p50, one shard owns its obstacles / two or more | "
            f"{p50(one) * 1e3:.2f} / {p50(two) * 1e3:.2f} ms ({p50(two) / p50(one):.2f}×) |"
        )
    print(f"| RSS per replica | {', '.join(f'{r:.0f}' for r in rss)} MB |")
    print(
        f"| a second replica of shard 1, start to ready | {ready:.1f} s, holding "
        f"{synced[0]:,} obstacles ({synced[1]:,} observations synced) |"
    )


if __name__ == "__main__":
    main()
