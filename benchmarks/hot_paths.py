"""Every hot-path figure of docs/performance.md#hot-paths from one run, each beside its floor.

    python benchmarks/hot_paths.py [--queries 1500] [--rounds 3] [--memory 1000,10000,100000]

One `tubecast serve` (fed 10 obstacles) and an empty queryable replying the same
bytes are pinned to core 0; this process works from core 1. Each line is a ratio
against a floor measured in the same run, or an absolute figure with the floor it
should be read against printed beside it:

- service CPU per check (``/proc/PID/stat``) beyond the same check in process, over the
  empty queryable's CPU per query;
- client CPU per ``Client.check`` (``time.process_time``) over a bare ``get`` + unpack;
- one agent's check latency p50 over an empty round trip's, queries interleaved;
- the 10 × 2 check in process (``Predictor.check_bytes``, warm);
- the exact engine at 100 obstacles × 8 candidates (``collision.solve``), pairs/s;
- service CPU per observation: puts one at a time (beside an empty subscriber's CPU per
  put), and ``ingest`` of 1,000 a request (``calibration_cost.feed``, a fresh replica
  each, calibration on as by default);
- traced memory per obstacle with its cached tube, in process (``tracemalloc``).

The ways take turns in blocks of 50 calls (``client_cpu.interleaved``), so the
machine's drift (tens of percent within a minute here) falls on all alike.
"""

from __future__ import annotations

import argparse
import contextlib
import gc
import time
import tracemalloc

import msgpack
import numpy as np
from calibration_cost import feed as ingest_feed
from calibration_cost import fleet
from client_cpu import BLOCK, interleaved
from collision import rate, world
from service_cpu import in_process
from service_latency import (
    bench_config,
    cpu_seconds,
    exit_on_sigterm,
    replica_and_empty,
    request,
    wait_answer,
)

from tubecast.service.core.collision import solve


def service_side(s, key: str, payload: bytes, enc, pids: tuple[int, int], n: int) -> list[float]:
    """CPU seconds per query of the replica and of the empty queryable (``pids``), their
    queries taking turns in blocks."""
    spent = [0.0, 0.0]
    for _ in range(max(1, n // BLOCK)):
        for i, (k, pid) in enumerate(((key, pids[0]), ("bench/empty", pids[1]))):
            before = cpu_seconds(pid)
            for _ in range(BLOCK):
                (reply,) = list(s.get(k, payload=payload, encoding=enc))
                if reply.ok is None:
                    raise SystemExit(f"{k}: an error reply")
            spent[i] += cpu_seconds(pid) - before
    calls = max(1, n // BLOCK) * BLOCK
    return [x / calls for x in spent]


def put_floor(s, pid: int, payload: bytes, n: int) -> float:
    from zenoh import ext as zext

    """CPU seconds of the empty process ``pid`` per put it received on ``bench/put/*`` (an
    empty advanced subscriber, as a replica's), of ``n`` sent one at a time by 100
    advanced publishers in turn, one key each (as a client's for 100 obstacles): the
    floor of a replica's put."""

    def received() -> int:
        (reply,) = list(s.get("bench/count"))
        return int(reply.ok.payload.to_bytes())

    start, before = received(), cpu_seconds(pid)
    pubs = [
        zext.declare_advanced_publisher(
            s,
            f"bench/put/o{i}",
            cache=zext.CacheConfig(10),
            sample_miss_detection=zext.MissDetectionConfig(heartbeat=0.5, sporadic_heartbeat=None),
            publisher_detection=True,
        )
        for i in range(100)
    ]
    try:
        for k in range(n):
            pubs[k % 100].put(payload)
    finally:
        for pub in pubs:
            pub.undeclare()
    got, still = received() - start, 0
    while still < 5:  # until the count stops rising
        time.sleep(0.2)
        now = received() - start
        still, got = (still + 1 if now == got else 0), now
    return (cpu_seconds(pid) - before) / max(1, got)


def latency(c, s, req, payload: bytes, enc, n: int) -> tuple[float, float]:
    """p50 wall seconds of ``Client.check`` and of an empty round trip, one after the other."""
    a, b = [], []
    for _ in range(n):
        t0 = time.perf_counter()
        c.check(req)
        t1 = time.perf_counter()
        list(s.get("bench/empty", payload=payload, encoding=enc))
        a.append(t1 - t0)
        b.append(time.perf_counter() - t1)
    return float(np.median(a)), float(np.median(b))


def bytes_per_obstacle(n: int) -> tuple[float, float]:
    """Traced bytes per obstacle of a ``Predictor`` holding ``n`` obstacles of 10
    observations each: with every tube built and cached, and with each tube's rows for the
    search (``TubeModel.packed``, made and kept by its first check) too. The import and
    compile costs are paid by a warm-up fleet before tracing starts."""
    from tubecast.schemas import IngestRequest, Observation
    from tubecast.service import Predictor
    from tubecast.service.predictor import PredictorConfig
    from tubecast.service.store import StoreConfig

    def obstacles(names: range, prefix: str) -> list[Observation]:
        return [
            Observation(
                obstacle=f"{prefix}{i}",
                t=t,
                position=(3.0 * i + 10 * t, 2.0 * (i % 1000) - 9),
                velocity=(10 / 3, 0.0),
            )
            for i in names
            for t in np.linspace(0, 1, 10)
        ]

    store = StoreConfig(max_obstacles=n + 50, ttl=None)  # every one held, however long it takes
    p = Predictor(PredictorConfig(store=store), calibration="off")
    p.ingest(IngestRequest(observations=obstacles(range(50), "w")))
    for i in range(50):
        p.tube(f"w{i}")
    gc.collect()
    tracemalloc.start()
    base = tracemalloc.get_traced_memory()[0]
    for start in range(0, n, 5000):
        names = range(start, min(n, start + 5000))
        p.ingest(IngestRequest.model_construct(observations=obstacles(names, "o"), intentions=[]))
        for i in names:
            p.tube(f"o{i}")
    gc.collect()
    held = tracemalloc.get_traced_memory()[0] - base
    for i in range(n):
        p.model(f"o{i}").packed  # noqa: B018  (made and cached: what a check leaves)
    gc.collect()
    checked = tracemalloc.get_traced_memory()[0] - base
    tracemalloc.stop()
    return held / n, checked / n


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--queries", type=int, default=1500)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--memory", default="1000,10000,100000", help="obstacle counts")
    ap.add_argument("--ingest", type=int, default=100, help="obstacles of the ingest fleet")
    args = ap.parse_args()
    exit_on_sigterm()
    import zenoh

    from tubecast.client import Client
    from tubecast.schemas import codec

    rows: list[tuple[str, str, str, str]] = []
    with contextlib.ExitStack() as stack:
        bench = replica_and_empty(stack)
        serve, empty, size = bench.serve, bench.empty, bench.size
        key, payload, enc = bench.key, bench.payload, bench.encoding
        req = request()
        with (
            Client(connect=[bench.ep]) as c,
            zenoh.open(bench_config(bench.ep, bench.empty_ep)) as s,
        ):
            wait_answer(s, key, f"answer of {key}", payload=payload, encoding=enc)
            wait_answer(s, "bench/empty", "answer of the empty queryable")
            for _ in range(300):
                c.check(req)
                list(s.get(key, payload=payload, encoding=enc))
                list(s.get("bench/empty", payload=payload, encoding=enc))
            one_obs = codec.encode(fleet(1, 1.0)[0])
            floor_put = put_floor(s, empty.pid, one_obs, 20_000)
            svc, empty_q, client, bare, lat, rtt = [], [], [], [], [], []
            for r in range(args.rounds):
                a, b = service_side(s, key, payload, enc, (serve.pid, empty.pid), args.queries)
                svc.append(a)
                empty_q.append(b)

                def check() -> None:
                    c.check(req)

                def get_unpack() -> None:
                    (reply,) = list(s.get(key, payload=payload, encoding=enc))
                    msgpack.unpackb(reply.ok.payload.to_bytes())

                a, b = interleaved((check, get_unpack), args.queries)
                client.append(a)
                bare.append(b)
                a, b = latency(c, s, req, payload, enc, args.queries // 3)
                lat.append(a)
                rtt.append(b)
                print(
                    f"  round {r + 1}: service {svc[-1] * 1e6:.0f} µs, "
                    f"empty {empty_q[-1] * 1e6:.0f} µs; client {client[-1] * 1e6:.0f} µs, "
                    f"bare {bare[-1] * 1e6:.0f} µs; "
                    f"p50 {lat[-1] * 1e3:.3f} ms, empty {rtt[-1] * 1e3:.3f} ms",
                    flush=True,
                )
    engine = in_process(args.queries)
    med = {k: float(np.median(v)) for k, v in dict(
        svc=svc, empty=empty_q, client=client, bare=bare, lat=lat, rtt=rtt
    ).items()}  # fmt: skip
    over = (med["svc"] - engine) / med["empty"]
    rows.append((
        "service CPU per check",
        f"{med['svc'] * 1e6:.0f} µs = in process {engine * 1e6:.0f} + {over:.2f} × empty",
        f"empty queryable {med['empty'] * 1e6:.0f} µs/query",
        "≤ 1.5 ×",
    ))  # fmt: skip
    rows.append((
        "client CPU per Client.check",
        f"{med['client'] * 1e6:.0f} µs = {med['client'] / med['bare']:.2f} × bare",
        f"bare get + unpackb {med['bare'] * 1e6:.0f} µs",
        "≤ 1.25 ×",
    ))  # fmt: skip
    rows.append((
        "one agent's check latency, p50",
        f"{med['lat'] * 1e3:.3f} ms = {med['lat'] / med['rtt']:.2f} × empty",
        f"empty round trip {med['rtt'] * 1e3:.3f} ms",
        "≤ 2.0 ×",
    ))  # fmt: skip
    rows.append((
        "in-process check, 10 × 2, warm",
        f"{engine * 1e6:.0f} µs",
        f"empty queryable {med['empty'] * 1e6:.0f} µs/query",
        "≤ 50 µs",
    ))  # fmt: skip
    tubes, paths = world(100, 8)
    pairs = rate(lambda: solve(tubes, paths, 2.0), 800)
    rows.append(("engine pairs/s, 100 × 8", f"{pairs:,.0f}", "", "≥ 1,000,000"))
    print("  ingest: puts, then batches of 1,000 (fresh replicas) ...", flush=True)
    observations = fleet(args.ingest, 30.0)
    warm, timed = observations[: len(observations) // 3], observations[len(observations) // 3 :]
    put = ingest_feed("online", warm, timed, None)
    batch = ingest_feed("online", warm, timed, 1000)
    rows.append((
        "service CPU per observation, one put",
        f"{put['us']:.1f} µs = {put['us'] / (floor_put * 1e6):.2f} × empty "
        f"({put['taken']:.0%} taken)",
        f"empty subscriber {floor_put * 1e6:.1f} µs/put",
        "≤ 10 µs",
    ))  # fmt: skip
    rows.append((
        "service CPU per observation, batches of 1,000",
        f"{batch['us']:.1f} µs",
        "",
        "≤ 3 µs",
    ))  # fmt: skip
    for n in (int(x) for x in args.memory.split(",") if x):
        print(f"  memory at {n:,} obstacles ...", flush=True)
        built, checked = bytes_per_obstacle(n)
        rows.append((
            f"memory per obstacle with its tube, {n:,}",
            f"{built / 1e3:.2f} kB ({checked / 1e3:.2f} kB with its search rows)",
            "",
            "≤ 3 kB",
        ))  # fmt: skip
    print(f"\nhot paths (10 obstacles × 2 candidates, reply {size} B, median of {args.rounds}):")
    widths = [max(len(r[i]) for r in rows) for i in range(4)]
    for r in rows:
        print("  " + "  ".join(x.ljust(w) for x, w in zip(r, widths, strict=True)))


if __name__ == "__main__":
    main()
