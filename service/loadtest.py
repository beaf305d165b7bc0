"""``tubecast loadtest``: N agent processes × M obstacles against a running or embedded service.

Every loop is bounded in count and time; traffic goes only to the endpoints
given (or to an embedded service on 127.0.0.1). Agents are separate
processes started with ``spawn`` (never ``fork`` after zenoh is open), each
with its own zenoh session.
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing as mp
import os
import queue
import re
import socket
import subprocess
import sys
import time
from collections import Counter
from typing import Any

import numpy as np

MAX_DURATION = 600.0
"""Upper bound on --duration, s."""
MAX_CHECKS_PER_AGENT = 1_000_000
"""Upper bound on the checks one agent sends."""


def free_endpoint() -> str:
    """A ``tcp/127.0.0.1:PORT`` endpoint that was free a moment ago."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def _names(m: int) -> list[str]:
    return [f"load-{i:05d}" for i in range(m)]


def _observation(name: str, i: int, t: float) -> Any:
    from tubecast.schemas import Observation

    phase = 0.37 * i
    speed = 5.0 + (i % 7)
    x0, y0 = 30.0 * math.cos(phase), 30.0 * math.sin(phase)
    vx, vy = -speed * math.cos(phase), -speed * math.sin(phase)
    tt = t % 600.0
    return Observation(
        obstacle=name,
        t=t,
        position=(x0 + vx * (tt % 6.0), y0 + vy * (tt % 6.0)),
        velocity=(vx, vy),
        position_variance=(0.25, 0.25),
        velocity_variance=(0.25, 0.25),
    )


def feeder(
    net: dict[str, Any],
    m: int,
    rate: float,
    duration: float,
    ready: Any,
    stop: Any,
    sent: Any,
) -> None:
    """Publish M obstacles' observations at ``rate`` Hz each (a sensor fleet)."""
    from tubecast.client import Client

    names = _names(m)
    with Client(**net) as client:
        start = time.time()
        for k in range(10):  # a full window before the agents start
            t = start - (10 - k) / max(rate, 1.0)
            client.observe([_observation(n, i, t) for i, n in enumerate(names)])
        sent.value += 10 * m
        ready.set()
        period = 1.0 / rate if rate > 0 else None
        deadline = time.monotonic() + duration + 5.0
        while period and not stop.is_set() and time.monotonic() < deadline:
            t = time.time()
            client.observe([_observation(n, i, t) for i, n in enumerate(names)])
            sent.value += m
            time.sleep(max(0.0, period - (time.time() - t)))


def agent(
    index: int,
    net: dict[str, Any],
    m: int,
    candidates: int,
    rate: float,
    duration: float,
    joined: Any,
    go: Any,
    done: Any,
    results: Any,
) -> None:
    """Check ``candidates`` trajectories against all M obstacles, as fast as ``rate`` allows."""
    from tubecast.client import Client
    from tubecast.schemas import (
        CheckRequest,
        NoReplica,
        Timeout,
        TubecastError,
        WaypointsTrajectory,
    )

    rng = np.random.default_rng(index)
    names = _names(m)
    latencies: list[float] = []
    errors: Counter[str] = Counter()
    examples: dict[str, str] = {}
    with Client(**net, timeout=5.0) as client:
        deadline = time.monotonic() + 10.0
        while not client.replicas and time.monotonic() < deadline:
            time.sleep(0.02)
        with joined.get_lock():
            joined.value += 1
        go.wait(90.0)
        period = 1.0 / rate if rate > 0 else 0.0
        end = time.monotonic() + duration
        n = 0
        while time.monotonic() < end and n < MAX_CHECKS_PER_AGENT:
            now = time.time()
            trajs: list[Any] = []
            for _ in range(candidates):
                a, b = rng.uniform(-30, 30, 2), rng.uniform(-30, 30, 2)
                trajs.append(
                    WaypointsTrajectory(
                        t=[now, now + 3.0],
                        position=[(float(a[0]), float(a[1])), (float(b[0]), float(b[1]))],
                    )
                )
            req = CheckRequest(trajectories=trajs, safety_distance=1.0, obstacles=names)
            start = time.perf_counter()
            try:
                client.check(req)
                latencies.append(time.perf_counter() - start)
            except TubecastError as e:
                code = e.code if not isinstance(e, (Timeout, NoReplica)) else type(e).__name__
                errors[code] += 1
                examples.setdefault(code, f"{e.message} (after {time.time() - now:.2f} s)")
            n += 1
            with done.get_lock():
                done.value += 1
            if period:
                time.sleep(max(0.0, period - (time.perf_counter() - start)))
    results.put(
        {"agent": index, "latencies": latencies, "errors": dict(errors), "examples": examples}
    )


def wait_joined(joined: Any, agents: list[Any], timeout: float = 60.0) -> None:
    """Until every ``agent`` process has counted itself into ``joined`` (or one has died).

    The clock starts when every agent has imported, connected and found a
    replica: spawned interpreters take seconds to start on a small machine.
    """
    deadline = time.monotonic() + timeout
    while joined.value < len(agents) and time.monotonic() < deadline:
        if any(p.exitcode is not None for p in agents):
            return
        time.sleep(0.05)


def start_service(listen: str, *args: str, timeout: float = 120.0) -> subprocess.Popen[str]:
    """``tubecast serve --listen LISTEN ARGS`` as a subprocess, returned once it is ready."""
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "tubecast.service.cli",
            "serve",
            "--listen",
            listen,
            "--log-level",
            "WARNING",
            *args,
        ],
        stdout=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    assert proc.stdout is not None
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if re.search(r"ready replica=", line or ""):
            return proc
        if proc.poll() is not None:
            break
    proc.kill()
    raise SystemExit(f"tubecast: the service on {listen} did not start")


def _status(net: dict[str, Any]) -> list[Any]:
    from tubecast.client import Client

    with Client(**net, timeout=2.0) as c:
        deadline = time.monotonic() + 5.0
        while not c.replicas and time.monotonic() < deadline:
            time.sleep(0.02)
        return c.status()


def run(args: argparse.Namespace) -> int:
    duration = min(float(args.duration), MAX_DURATION)
    if args.listen:
        raise SystemExit("tubecast loadtest: --listen: agents and feeder only connect out")
    service = None
    connect = list(args.connect)
    if not connect:
        # `tubecast serve` warms its kernels before it says ready; start_service waits for that
        print(
            "starting an embedded service (its first run compiles the kernels, ≈ 25–60 s) ...",
            file=sys.stderr,
        )
        endpoint = free_endpoint()
        service = start_service(endpoint)
        connect = [endpoint]
    # every session of the run: agents, feeder and the status probes (TLS, ACL, client mode)
    net = {
        "connect": connect,
        "namespace": args.namespace or "tubecast",
        "mode": args.mode or "peer",
        "config": args.config,
    }
    ctx = mp.get_context("spawn")
    ready, stop, go = ctx.Event(), ctx.Event(), ctx.Event()
    sent, done, joined = ctx.Value("q", 0), ctx.Value("q", 0), ctx.Value("q", 0)
    results: Any = ctx.Queue()
    try:
        feed = ctx.Process(
            target=feeder,
            args=(net, args.obstacles, args.feed_rate, duration, ready, stop, sent),
            daemon=True,
        )
        feed.start()
        if not ready.wait(60.0):
            raise SystemExit("tubecast loadtest: the feeder did not start")
        deadline = time.monotonic() + 30.0
        while time.monotonic() < deadline:  # until the service holds every obstacle
            st = _status(net)
            if st and min(s.obstacles for s in st) >= args.obstacles:
                break
            time.sleep(0.2)
        agents = [
            ctx.Process(
                target=agent,
                args=(
                    i,
                    net,
                    args.obstacles,
                    args.candidates,
                    args.rate,
                    duration,
                    joined,
                    go,
                    done,
                    results,
                ),
                daemon=True,
            )
            for i in range(args.agents)
        ]
        for p in agents:
            p.start()
        wait_joined(joined, agents)
        before = _status(net)  # counted from here, as ``sent`` is
        sent0 = sent.value
        start = time.monotonic()
        go.set()
        _progress(start, duration, done, quiet=args.json)
        collected = []
        for _ in agents:
            try:
                collected.append(results.get(timeout=duration + 60.0))
            except queue.Empty:
                break
        elapsed = time.monotonic() - start
        stop.set()
        for p in agents:
            p.join(10.0)
        feed.join(10.0)
        after = _status(net)
    finally:
        if service is not None:
            service.terminate()
            service.wait(10.0)
    report = _report(args, collected, elapsed, sent.value - sent0, before, after)
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        _print(report)
    if args.plot:
        _plot(collected, args.plot)
    return 0 if not report["errors"] and report["agents_reported"] == args.agents else 1


def _progress(start: float, duration: float, done: Any, quiet: bool) -> None:
    while True:
        elapsed = time.monotonic() - start
        if not quiet:
            frac = min(elapsed / duration, 1.0)
            bar = "#" * int(30 * frac)
            sys.stderr.write(
                f"\r[{bar:<30}] {elapsed:5.1f}/{duration:.0f} s  "
                f"{done.value:>8} checks  {done.value / max(elapsed, 1e-9):8.0f}/s"
            )
            sys.stderr.flush()
        if elapsed >= duration:
            break
        time.sleep(min(0.5, max(0.0, duration - elapsed)))
    if not quiet:
        sys.stderr.write("\n")


def _report(
    args: argparse.Namespace,
    collected: list[dict[str, Any]],
    elapsed: float,
    observations: int,
    before: list[Any],
    after: list[Any],
) -> dict[str, Any]:
    lat = np.array([x for r in collected for x in r["latencies"]], dtype=float)
    errors: Counter[str] = Counter()
    examples: dict[str, str] = {}
    for r in collected:
        errors.update(r["errors"])
        for code, text in r.get("examples", {}).items():
            examples.setdefault(code, text)
    ok = int(lat.size)
    pct = (lambda q: float(np.percentile(lat, q) * 1e3)) if ok else (lambda q: float("nan"))
    accepted = sum(s.counters.get("observations.accepted", 0) for s in after) - sum(
        s.counters.get("observations.accepted", 0) for s in before
    )
    return {
        "agents": args.agents,
        "obstacles": args.obstacles,
        "candidates": args.candidates,
        "duration_s": round(elapsed, 3),
        "agents_reported": len(collected),
        "checks": ok,
        "checks_per_s": ok / elapsed if elapsed > 0 else 0.0,
        "pairs_per_s": ok * args.obstacles * args.candidates / elapsed if elapsed > 0 else 0.0,
        "latency_ms": {
            "p50": pct(50),
            "p95": pct(95),
            "p99": pct(99),
            "max": float(lat.max() * 1e3) if ok else float("nan"),
        },
        "errors": dict(errors),
        "error_examples": examples,
        "observations_sent_per_s": observations / elapsed if elapsed > 0 else 0.0,
        "observations_accepted_per_s": accepted / elapsed if elapsed > 0 else 0.0,
        "replicas": [s.replica for s in after],
        # each replica's own timing of its last checks (Status keeps the last 4,096)
        "service": [
            {"replica": s.replica, "latency_ms": s.latency_ms, "stages_ms": s.stages_ms}
            for s in after
        ],
    }


def _print(r: dict[str, Any]) -> None:
    lm = r["latency_ms"]
    print(
        f"agents {r['agents']} × obstacles {r['obstacles']} × candidates {r['candidates']}"
        f" for {r['duration_s']:.1f} s on {len(r['replicas'])} replica(s)"
    )
    print(
        f"  checks        {r['checks']:>10}   {r['checks_per_s']:10.1f}/s "
        f"({r['pairs_per_s']:,.0f} obstacle×candidate pairs/s)"
    )
    print(
        f"  latency ms    p50 {lm['p50']:.2f}   p95 {lm['p95']:.2f}   p99 {lm['p99']:.2f}"
        f"   max {lm['max']:.2f}"
    )
    print(
        f"  observations  sent {r['observations_sent_per_s']:.0f}/s   accepted "
        f"{r['observations_accepted_per_s']:.0f}/s"
    )
    for svc in r["service"]:
        stages = svc["stages_ms"]
        if not stages:
            continue
        parts = "  ".join(f"{name} {v['p50']:.2f}" for name, v in stages.items())
        n = max(int(v["n"]) for v in stages.values())  # failed checks have no later stages
        print(f"  in the service p50 ms: {parts}  (replica {svc['replica'][:8]}, last {n} checks)")
    print(f"  errors        {r['errors'] or 'none'}")
    for code, text in r["error_examples"].items():
        print(f"    {code}: {text}")


def _plot(collected: list[dict[str, Any]], path: str) -> None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print(
            "tubecast loadtest: --plot needs matplotlib: pip install 'tubecast[plot]'",
            file=sys.stderr,
        )
        return
    lat = np.array([x for r in collected for x in r["latencies"]]) * 1e3
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.hist(lat, bins=60, color="tab:blue")
    ax.set(xlabel="check latency (ms)", ylabel="checks", title="tubecast loadtest")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
