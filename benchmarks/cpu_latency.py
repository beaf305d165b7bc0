"""What holding the CPUs' wake-up latency (``tubecast serve --cpu-latency 0``) buys, side by side.

    python benchmarks/cpu_latency.py [--rounds 2] [--requests 400] [--agents 16]

Runs `service_latency.py`'s one-agent latency and N-agent throughput against one
service, alternating rounds with and without a PM QoS request of 0 µs on
``/dev/cpu_dma_latency`` (held by this process: the limit is system-wide, so it
covers the service and the agents alike). Needs the device and the right to
write it (root on Linux).
"""

from __future__ import annotations

import argparse
import contextlib
import os

import numpy as np
from service_latency import (  # this folder is on sys.path
    endpoints,
    exit_on_sigterm,
    feed,
    one,
    serve_in,
    start_empty,
    throughput,
)

from tubecast.service.commands.cpu_latency import CPU_LATENCY_DEVICE, hold_cpu_latency


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--requests", type=int, default=400)
    ap.add_argument("--agents", type=int, default=16)
    ap.add_argument("--per-agent", type=int, default=200)
    args = ap.parse_args()
    if not os.access(CPU_LATENCY_DEVICE, os.W_OK):
        raise SystemExit(f"cpu_latency.py: needs write access to {CPU_LATENCY_DEVICE}")
    exit_on_sigterm()
    rows: dict[bool, list[tuple[float, float, float]]] = {False: [], True: []}
    with contextlib.ExitStack() as stack:  # every process started is stopped, however it ends
        ep, empty_ep = endpoints()
        serve = serve_in(stack, ep)
        start_empty(stack, empty_ep, feed(ep))
        for r in range(args.rounds):
            for held in (False, True):
                with hold_cpu_latency(0) if held else contextlib.nullcontext():
                    a, _, _, b = one(ep, args.requests, empty_ep)
                    rate, _, _, _ = throughput(
                        ep, empty_ep, "check", args.agents, args.per_agent, serve.pid
                    )
                check, nothing = float(np.median(a)) * 1e3, float(np.median(b)) * 1e3
                rows[held].append((check, nothing, rate))
                label = "held at 0 µs" if held else "default     "
                print(
                    f"round {r + 1}, {label}: one agent's check p50 {check:.3f} ms (empty "
                    f"queryable {nothing:.3f} ms, ratio {check / nothing:.1f}), "
                    f"{args.agents} agents {rate:,.0f} checks/s",
                    flush=True,
                )
    off, on = np.array(rows[False]), np.array(rows[True])
    print(
        f"held / default (median over {args.rounds} rounds): one agent's check p50 × "
        f"{np.median(on[:, 0] / off[:, 0]):.2f}, the empty queryable's × "
        f"{np.median(on[:, 1] / off[:, 1]):.2f}, {args.agents} agents' throughput × "
        f"{np.median(on[:, 2] / off[:, 2]):.2f}"
    )


if __name__ == "__main__":
    main()
