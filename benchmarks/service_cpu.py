"""The service's CPU per check against an empty queryable's CPU per query, same run.

    python benchmarks/service_cpu.py [--queries 3000] [--rounds 3] [--publish-checks N]

Starts `tubecast serve` and an empty queryable (replies of a CheckResult's size at
once) pinned to core 0, feeds 10 obstacles, and from core 1 sends sequential bare
``get``s of one pre-encoded 10-obstacle × 2-candidate check (msgpack) to the
replica, then the same payload to the empty queryable, alternating, for
``--rounds``. Each process's CPU comes from ``/proc/PID/stat`` (user + system),
before and after, so the client's own work does not count. The same check in
process (``Predictor.check_bytes``, warm, ``time.process_time``) is the engine's
share. What is read: the service's CPU per check beyond the engine's, over the
empty queryable's CPU per query (target ≤ 1.5). With ``--publish-checks N`` a second
replica, in a namespace of its own, publishes up to N checks a second for
``tubecast view``; its rounds alternate with the first's, and the ratio of their CPU
per check is what publishing costs (target ≤ 1.05).
"""

from __future__ import annotations

import argparse
import contextlib
import time
from typing import Any

import numpy as np
from service_latency import (
    STOP_S,
    bench_config,
    cpu_seconds,
    exit_on_sigterm,
    feed,
    replica_and_empty,
    request,
    wait_answer,
)

from tubecast.service.loadtest import free_endpoint, start_service, stop_service

TAPPED = "tapped"
"""The namespace of the replica that publishes its checks (``--publish-checks``)."""


def in_process(n: int) -> float:
    """CPU seconds per warm ``check_bytes`` of the benchmark's check, in this process."""
    from tubecast.schemas import IngestRequest, Observation
    from tubecast.service import Predictor

    p = Predictor(calibration="off")
    p.ingest(
        IngestRequest(
            observations=[
                Observation(
                    obstacle=f"o{i}",
                    t=t,
                    position=(3 * i + 10 * t, 2.0 * i - 9),
                    velocity=(10 / 3, 0.0),
                )
                for i in range(10)
                for t in np.linspace(0, 1, 10)
            ]
        )
    )
    req = request()
    for _ in range(200):
        p.check_bytes(req)
    t0 = time.process_time()
    for _ in range(n):
        p.check_bytes(req)
    return (time.process_time() - t0) / n


def timed(session, key: str, payload: bytes, encoding, n: int, pid: int) -> float:
    """CPU seconds of process ``pid`` per ``get`` of ``payload`` on ``key``, ``n`` of them."""
    before = cpu_seconds(pid)
    for _ in range(n):
        replies = list(session.get(key, payload=payload, encoding=encoding))
        if not replies or replies[0].ok is None:
            raise SystemExit(f"{key}: no reply, or an error")
    return (cpu_seconds(pid) - before) / n


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--queries", type=int, default=3000)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--publish-checks", type=float, default=None, metavar="N")
    args = ap.parse_args()
    exit_on_sigterm()
    import zenoh

    from tubecast.client import Client
    from tubecast.schemas import Keys

    with contextlib.ExitStack() as stack:
        tap: list[Any] = []  # the publishing replica and its endpoint, when asked for

        def tapped_replica() -> None:
            tap_ep = free_endpoint()
            proc = start_service(
                tap_ep, "--namespace", TAPPED, "--publish-checks", str(args.publish_checks)
            )
            stack.callback(stop_service, proc, STOP_S)
            feed(tap_ep, TAPPED)
            tap.extend((proc, tap_ep))

        bench = replica_and_empty(stack, tapped_replica if args.publish_checks else None)
        serve, empty, size, cores = bench.serve, bench.empty, bench.size, bench.cores
        ep, empty_ep, key = bench.ep, bench.empty_ep, bench.key
        payload, enc = bench.payload, bench.encoding
        tapped, tap_ep = tap if tap else (None, None)
        tap_key = None
        if tap_ep is not None:
            with Client(connect=[tap_ep], namespace=TAPPED) as c:
                tap_key = Keys(TAPPED).replica_check(c.replicas[0])
        service, floor, tapping = [], [], []
        links = (ep, empty_ep) if tap_ep is None else (ep, empty_ep, tap_ep)
        with zenoh.open(bench_config(*links)) as s:
            wait_answer(s, key, f"answer of {key}", payload=payload, encoding=enc)
            wait_answer(s, "bench/empty", "answer of the empty queryable")
            if tap_key is not None:
                wait_answer(s, tap_key, f"answer of {tap_key}", payload=payload, encoding=enc)
            for _ in range(300):  # warm them, and zenoh's buffers
                list(s.get(key, payload=payload, encoding=enc))
                list(s.get("bench/empty", payload=payload, encoding=enc))
                if tap_key is not None:
                    list(s.get(tap_key, payload=payload, encoding=enc))
            for r in range(args.rounds):
                service.append(timed(s, key, payload, enc, args.queries, serve.pid))
                floor.append(timed(s, "bench/empty", payload, enc, args.queries, empty.pid))
                if tapped is not None and tap_key is not None:
                    tapping.append(timed(s, tap_key, payload, enc, args.queries, tapped.pid))
                    print(f"  round {r + 1}: publishing {tapping[-1] * 1e6:6.1f} µs/check")
                print(
                    f"  round {r + 1}: service {service[-1] * 1e6:6.1f} µs/check, "
                    f"empty queryable {floor[-1] * 1e6:6.1f} µs/query",
                    flush=True,
                )
        engine = in_process(args.queries)
    svc, empty_q = float(np.median(service)), float(np.median(floor))
    print(
        f"10 obstacles × 2 candidates, reply {size} B, {args.queries} sequential gets a "
        f"round, median of {args.rounds} rounds (service and empty queryable on core "
        f"{cores[0]}, client on core {cores[1]}):"
    )
    print(f"  service CPU per check       {svc * 1e6:7.1f} µs")
    print(f"  the check in process        {engine * 1e6:7.1f} µs  (Predictor.check_bytes, warm)")
    print(f"  empty queryable per query   {empty_q * 1e6:7.1f} µs")
    ratio = (svc - engine) / empty_q
    print(f"  (service − in process) / empty = {ratio:.2f}  (target ≤ 1.5)")
    if tapping:
        on = float(np.median(tapping))
        print(
            f"  publishing up to {args.publish_checks:g} checks/s: {on * 1e6:7.1f} µs per check, "
            f"× {on / svc:.3f} of the replica that does not (target ≤ 1.05)"
        )


if __name__ == "__main__":
    main()
