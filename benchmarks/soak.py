"""Soak: load on two replicas with periodic restarts; RSS and errors over time (not in CI).

    python benchmarks/soak.py --minutes 10 --restart-every 60

Two `tubecast serve` replicas on loopback (the second connects to the first),
a sensor feeder and agent processes from `tubecast loadtest`, and every
``--restart-every`` seconds one replica (alternating) is stopped with SIGTERM
and started again. Prints a line every ``--report-every`` seconds.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import signal
import subprocess
import sys
import time
from collections import Counter

from tubecast.service import loadtest
from tubecast.service.loadtest import fleet


def serve(listen: str, connect: str | None = None) -> subprocess.Popen[str]:
    return loadtest.start_service(listen, *(["--connect", connect] if connect else []))


def rss_mb(pid: int) -> float:
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024
    except FileNotFoundError:
        pass
    return float("nan")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--restart-every", type=float, default=60.0)
    ap.add_argument("--report-every", type=float, default=30.0)
    ap.add_argument("--agents", type=int, default=4)
    ap.add_argument("--obstacles", type=int, default=20)
    args = ap.parse_args()
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))  # so the cleanup below runs
    duration = min(args.minutes * 60, loadtest.MAX_DURATION)
    eps = [loadtest.free_endpoint(), loadtest.free_endpoint()]
    reps: list[subprocess.Popen[str] | None] = [serve(eps[0]), None]
    try:
        reps[1] = serve(eps[1], eps[0])
        run(args, duration, eps, reps)
    finally:  # the replicas are processes of their own: never leave them behind
        for r in reps:
            if r is not None:
                loadtest.stop_service(r)


def run(args: argparse.Namespace, duration: float, eps: list[str], reps: list) -> None:
    ctx = mp.get_context("spawn")
    net = {"connect": eps}
    ctl, sent = ctx.RawArray("d", 3), ctx.RawValue("q", 0)
    joined, done = ctx.RawArray("b", args.agents), ctx.RawArray("q", args.agents)
    children: list[fleet.Child] = []
    try:
        feed = fleet.start(
            ctx, "the feeder", fleet.feeder, net, args.obstacles, 10.0, duration, ctl, sent
        )
        children.append(feed)
        fleet.wait_ready(feed, ctl)
        time.sleep(2.0)
        job = (net, args.obstacles, 2, 5.0, duration, ctl, joined, done)
        agents = [fleet.start(ctx, f"agent {i}", fleet.agent, i, *job) for i in range(args.agents)]
        children += agents
        fleet.wait_joined(joined, agents, feed)
        go = ctl[fleet.GO] = time.time()
        restarts = soak(args, duration, eps, reps, done)
        fleet.watch(agents, feed, go, duration, done, quiet=True)  # results, or the lost
    finally:  # no child left behind, whatever ended the run
        ctl[fleet.STOP] = 1.0
        for c in children:
            c.end()
    errors: Counter[str] = Counter()
    checks = 0
    for c in agents:
        if c.result is None:
            errors[f"agent lost: {c.why()}"] += 1
            continue
        errors.update(c.result["errors"])
        checks += len(c.result["latencies"])
    print(f"done: {checks} checks, {restarts} restarts, errors {dict(errors) or 'none'}")


def soak(args: argparse.Namespace, duration: float, eps: list[str], reps: list, done) -> int:
    """The load's span: a line every ``--report-every`` s, a replica restarted (in turn)
    every ``--restart-every`` s; returns the restarts."""
    start = time.monotonic()
    next_restart, next_report, which, restarts = args.restart_every, 0.0, 0, 0
    print(f"{'t (s)':>6} {'checks':>8} {'rss A MB':>9} {'rss B MB':>9} {'restarts':>8}", flush=True)
    while (elapsed := time.monotonic() - start) < duration:
        if elapsed >= next_report:
            pids = [r.pid for r in reps if r is not None]
            print(
                f"{elapsed:6.0f} {sum(done):8d} {rss_mb(pids[0]):9.1f} {rss_mb(pids[1]):9.1f} "
                f"{restarts:8d}",
                flush=True,
            )
            next_report += args.report_every
        if elapsed >= next_restart:
            old = reps[which]
            assert old is not None
            loadtest.stop_service(old)
            reps[which] = serve(eps[which], eps[1 - which])
            restarts += 1
            which = 1 - which
            next_restart += args.restart_every
        time.sleep(0.5)
    return restarts


if __name__ == "__main__":
    main()
