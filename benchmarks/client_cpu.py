"""The client's CPU per ``Client.check`` against a bare ``get`` plus the reply's decode.

    python benchmarks/client_cpu.py [--queries 2000] [--rounds 3]

Starts `tubecast serve` pinned to core 0 and feeds it 10 obstacles; on core 1, this
process takes turns, 50 calls at a time, between ``Client.check`` of one 10-obstacle
× 2-candidate request and what any client must do at least: a bare zenoh ``get`` of
the same pre-encoded request on the replica's key and ``codec.decode_reply`` of the
reply into a ``CheckResult``; and a bare ``get`` with ``msgpack.unpackb`` alone (no
types). CPU is this process's (``time.process_time``, all its threads), so the
service's does not count. What is read: the ratio to the bare ``get`` and unpack
(target ≤ 1.25).
"""

from __future__ import annotations

import argparse
import contextlib
import time

import msgpack
import numpy as np
from service_latency import (
    bench_config,
    exit_on_sigterm,
    replica_and_empty,
    request,
)

BLOCK = 50
"""Calls of one way in a row: the ways take turns in blocks this long, so a drift in the
machine's speed (tens of percent within a minute on shared cores) falls on all alike."""


def interleaved(ways, n: int) -> list[float]:
    """CPU seconds per call of each of ``ways`` (this process, all its threads), each
    called ``n`` times in turns of ``BLOCK`` calls."""
    spent = [0.0] * len(ways)
    for _ in range(max(1, n // BLOCK)):
        for i, way in enumerate(ways):
            t0 = time.process_time()
            for _ in range(BLOCK):
                way()
            spent[i] += time.process_time() - t0
    return [x / (max(1, n // BLOCK) * BLOCK) for x in spent]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--queries", type=int, default=2000)
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args()
    exit_on_sigterm()
    import zenoh

    from tubecast.client import Client
    from tubecast.schemas import CheckResult, codec

    with contextlib.ExitStack() as stack:
        bench = replica_and_empty(stack)
        ep, key, payload, enc = bench.ep, bench.key, bench.payload, bench.encoding
        req = request()
        client_s, bare_s, raw_s = [], [], []
        with Client(connect=[ep]) as c, zenoh.open(bench_config(ep)) as s:
            for _ in range(300):
                c.check(req)
                list(s.get(key, payload=payload, encoding=enc))

            def client_check() -> None:
                c.check(req)

            def bare_decode() -> None:
                (reply,) = list(s.get(key, payload=payload, encoding=enc))
                codec.decode_reply(CheckResult, reply.ok.payload.to_bytes())

            def bare_unpackb() -> None:
                (reply,) = list(s.get(key, payload=payload, encoding=enc))
                msgpack.unpackb(reply.ok.payload.to_bytes())

            ways = (client_check, bare_decode, bare_unpackb)
            for r in range(args.rounds):
                spent = interleaved(ways, args.queries)
                for out, x in zip((client_s, bare_s, raw_s), spent, strict=True):
                    out.append(x)
                print(
                    f"  round {r + 1}: Client.check {client_s[-1] * 1e6:6.1f} µs, "
                    f"bare get + decode {bare_s[-1] * 1e6:6.1f} µs, "
                    f"bare get + unpackb {raw_s[-1] * 1e6:6.1f} µs",
                    flush=True,
                )
    a, b, u = (float(np.median(x)) for x in (client_s, bare_s, raw_s))
    print(f"client CPU per check, median of {args.rounds} rounds of {args.queries}:")
    print(f"  Client.check                     {a * 1e6:7.1f} µs")
    print(f"  bare get + decode (CheckResult)  {b * 1e6:7.1f} µs   ratio {a / b:.2f}")
    print(
        f"  bare get + msgpack.unpackb       {u * 1e6:7.1f} µs   ratio {a / u:.2f}  (target ≤ 1.25)"
    )


if __name__ == "__main__":
    main()
