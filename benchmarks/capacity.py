"""A replica's capacity in checks per second of one core, against an empty queryable's.

    python benchmarks/capacity.py [--seconds 5] [--in-flight 16] [--rounds 3]

`tubecast serve` (fed 10 obstacles) and an empty queryable replying the same bytes
are pinned to core 0; this process, on core 1, is a light load generator: one
pre-encoded 10 × 2 check, ``--in-flight`` gets outstanding at once through
callbacks, a new one sent as each reply comes. Each round loads the replica, then
the empty queryable, for ``--seconds`` each. A process's capacity is the replies it
sent per second of its own CPU (``/proc/PID/stat``): what one core would answer if
the process had it to itself, whoever shares the machine. What is read: the
replica's capacity over the empty queryable's (target ≥ 0.5).
"""

from __future__ import annotations

import argparse
import contextlib
import threading
import time

import numpy as np
from service_latency import (
    bench_config,
    cpu_seconds,
    exit_on_sigterm,
    replica_and_empty,
    wait_answer,
)


def load(s, key: str, payload: bytes, enc, pid: int, seconds: float, in_flight: int):
    """(replies per CPU second of ``pid``, replies per wall second, errors) of ``key`` kept
    ``in_flight`` deep for ``seconds``."""
    import zenoh

    lock = threading.Lock()
    done = threading.Event()
    count = [0, 0, 0]  # replies, errors, chains ended (each in-flight slot sends until the end)
    end = [0.0]

    def send() -> None:
        s.get(key, zenoh.handlers.Callback(on_reply, on_done), payload=payload, encoding=enc)

    def on_reply(reply) -> None:
        with lock:
            count[0 if reply.ok is not None else 1] += 1

    def on_done() -> None:
        if time.monotonic() < end[0]:
            send()
        else:
            with lock:
                count[2] += 1
                if count[2] == in_flight:
                    done.set()

    before_cpu, t0 = cpu_seconds(pid), time.monotonic()
    end[0] = t0 + seconds
    for _ in range(in_flight):
        send()
    if not done.wait(seconds + 30):
        raise SystemExit(f"{key}: queries still out 30 s after the load")
    wall = time.monotonic() - t0
    spent = cpu_seconds(pid) - before_cpu
    return count[0] / spent, count[0] / wall, count[1]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--in-flight", type=int, default=16)
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args()
    exit_on_sigterm()
    import zenoh

    with contextlib.ExitStack() as stack:
        bench = replica_and_empty(stack)
        serve, empty, size = bench.serve, bench.empty, bench.size
        key, payload, enc = bench.key, bench.payload, bench.encoding
        service, floor = [], []
        with zenoh.open(bench_config(bench.ep, bench.empty_ep)) as s:
            wait_answer(s, key, f"answer of {key}", payload=payload, encoding=enc)
            wait_answer(s, "bench/empty", "answer of the empty queryable")
            for r in range(args.rounds):
                a = load(s, key, payload, enc, serve.pid, args.seconds, args.in_flight)
                b = load(s, "bench/empty", payload, enc, empty.pid, args.seconds, args.in_flight)
                if a[2] or b[2]:
                    raise SystemExit(f"error replies: replica {a[2]}, empty queryable {b[2]}")
                service.append(a[0])
                floor.append(b[0])
                print(
                    f"  round {r + 1}: replica {a[0]:,.0f} checks per CPU s ({a[1]:,.0f}/s wall), "
                    f"empty queryable {b[0]:,.0f} per CPU s ({b[1]:,.0f}/s wall)",
                    flush=True,
                )
    svc, empty_q = float(np.median(service)), float(np.median(floor))
    print(
        f"capacity per core, {args.in_flight} in flight, reply {size} B, median of "
        f"{args.rounds} rounds of {args.seconds:g} s:"
    )
    print(f"  replica          {svc:9,.0f} checks/s ({1e6 / svc:.0f} µs of CPU a check)")
    print(f"  empty queryable  {empty_q:9,.0f} queries/s ({1e6 / empty_q:.0f} µs a query)")
    print(f"  ratio {svc / empty_q:.2f}  (target ≥ 0.5)")


if __name__ == "__main__":
    main()
