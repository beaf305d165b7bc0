"""Standalone fuzzer: hammer a running (or embedded) service with hostile queries and puts.

    python benchmarks/fuzz.py --minutes 5 [--connect tcp/127.0.0.1:7447]

Uses the strategies of tests/integration/test_hostile.py for longer than CI
can afford. Every query must get a coded reply; at the end a good check must
still succeed. Prints totals by error code; exits 1 on any silence or crash.
"""

from __future__ import annotations

import argparse
import json
import random
import sys
import time
from collections import Counter
from pathlib import Path

import msgpack
import zenoh

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from tests.integration.test_hostile import KEYS, junk, near_miss
from tubecast.client import Client, zenoh_config
from tubecast.schemas import ERROR_CODES, CheckRequest, Error, UnknownObstacle, codec
from tubecast.service.loadtest import free_endpoint, start_service, stop_service


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--minutes", type=float, default=1.0)
    ap.add_argument("--connect", default=None)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    proc = None
    ep = args.connect
    if ep is None:
        ep = free_endpoint()
        proc = start_service(ep)
    rng = random.Random(args.seed)
    codes: Counter[str] = Counter()
    silent = ok = 0
    end = time.monotonic() + args.minutes * 60
    try:
        with zenoh.open(zenoh_config(mode="peer", connect=[ep])) as s:
            time.sleep(1.0)
            n = 0
            while time.monotonic() < end:
                kind = rng.random()
                if kind < 0.3:
                    payload = rng.randbytes(rng.randrange(0, 300))
                else:
                    value = (junk if kind < 0.6 else near_miss).example()
                    payload = (
                        json.dumps(value, default=repr).encode()
                        if rng.random() < 0.5
                        else msgpack.packb(value, use_bin_type=True, default=repr)
                    )
                key = rng.choice(KEYS)
                if rng.random() < 0.1:
                    s.put(
                        key.replace("/tube", "/observation").replace("**", "x/observation")
                        if "obstacles" in key
                        else "tubecast/@v1/obstacles/f/observation",
                        payload,
                    )
                    continue
                replies = list(s.get(key, payload=payload, timeout=5.0))
                n += 1
                if not replies:
                    silent += 1
                for r in replies:
                    if r.err is not None:
                        e = codec.decode(
                            Error, r.err.payload.to_bytes(), codec.media_type(r.err.encoding)
                        )
                        assert e.code in ERROR_CODES
                        codes[e.code] += 1
                    else:
                        ok += 1
                if n % 500 == 0:
                    print(f"{n} queries, {silent} silent, codes {dict(codes)}", flush=True)
        with Client(connect=[ep], timeout=5.0) as c:
            from tubecast.client import trajectories as tr

            while not c.replicas:
                time.sleep(0.05)
            try:  # still answering checks: an unknown obstacle is its coded answer
                c.check(
                    CheckRequest(
                        trajectories=[tr.straight(0, 1, (0, 0), (1, 1))],
                        safety_distance=1.0,
                        obstacles=["never-seen"],
                    )
                )
            except UnknownObstacle:
                pass
    finally:
        if proc is not None:
            stop_service(proc)
    print(
        f"done: {n} fuzzed queries, {ok} ok replies, {silent} silent, by code {dict(codes)}; "
        f"service still answers checks"
    )
    return 1 if silent else 0


if __name__ == "__main__":
    sys.exit(main())
