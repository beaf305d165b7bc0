"""Service CPU per ingested observation with online calibration on against off, one run.

    python benchmarks/calibration_cost.py [--obstacles 500] [--seconds 60] [--rounds 3]

The same fleet (10 Hz, a random walk of velocity, observed with noise) is fed to
``tubecast serve`` replicas on loopback, ``--calibration off`` (the floor) and
``--calibration online`` (the default) in alternating rounds, each on a fresh
replica: acknowledged ``ingest`` requests of 1,000 observations, then single
observation puts (not acknowledged: the figure is per observation taken). Each
replica's threads are pinned to core 0 and the client to core 1; its CPU is read
from ``/proc/PID/stat`` (user + system, every thread: the write path and the
background calibration passes alike) from just before the first write until the
last one has been taken, after the fleet's first ``--warm`` seconds were ingested
untimed until an online replica's pool is calibrated (its first fits are a one-off
start-up cost, printed apart). The requests are built before the clock starts. The
first row is ``Predictor.ingest`` in this process (passes inline, paced by the
stream's clock): the write path and the passes without zenoh or decoding. A
replica's CPU per observation varies by tens of percent from one start to the
next, so each figure is the median of the rounds, with their range. Target: ratio
≤ 1.25 (docs/calibration.md#cost).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

import numpy as np

from tubecast.client import Client
from tubecast.schemas import IngestRequest, Observation, Status
from tubecast.service.loadtest.fleet import free_endpoint, start_service, stop_service

TICK = os.sysconf("SC_CLK_TCK")


def fleet(obstacles: int, seconds: float, seed: int = 3) -> list[Observation]:
    """Observations in time order, every obstacle once per 0.1 s step."""
    rng = np.random.default_rng(seed)
    v = rng.uniform(-10, 10, (obstacles, 2))
    p = rng.uniform(-1000, 1000, (obstacles, 2))
    out = []
    for k in range(int(seconds * 10)):
        v = v + rng.normal(0, 0.1, v.shape)
        p = p + 0.1 * v
        seen = p + rng.normal(0, 0.3, p.shape)
        heard = v + rng.normal(0, 0.3, v.shape)
        out += [
            Observation(
                obstacle=f"o{i}", t=0.1 * k, position=(seen[i, 0], seen[i, 1]),
                velocity=(heard[i, 0], heard[i, 1]),
                position_variance=(0.09, 0.09), velocity_variance=(0.09, 0.09),
            )
            for i in range(obstacles)
        ]  # fmt: skip
    return out


def cpu_s(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / TICK  # utime, stime


def status(client: Client) -> Status:
    """The replica's status; a busy replica may miss one query (no reply: retry)."""
    for _ in range(10):
        found = client.status()
        if found:
            return found[0]
        time.sleep(0.5)
    raise SystemExit("the replica did not answer status")


def taken(client: Client) -> int:
    return status(client).counters.get("observations.accepted", 0)


def pin(pid: int, core: int) -> None:
    """Every thread of ``pid`` onto one core (a capacity measured on a shared pair)."""
    for tid in os.listdir(f"/proc/{pid}/task"):
        try:
            os.sched_setaffinity(int(tid), {core})
        except OSError:
            pass  # a thread that ended


def warm_up(client: Client, mode: str, warm: list[Observation]) -> Status:
    """The fleet's first seconds, untimed, until an online replica's pool is calibrated:
    the one-off first fits are a start-up cost, not a per-observation one."""
    for i in range(0, len(warm), 1000):
        client.ingest(IngestRequest(observations=warm[i : i + 1000]))
    deadline = time.monotonic() + 120
    while mode == "online" and status(client).counters.get("calibrations", 0) < 1:
        if time.monotonic() > deadline:
            raise SystemExit("the online replica did not calibrate while warming up")
        time.sleep(0.2)
    return status(client)


def feed(
    mode: str, warm: list[Observation], observations: list[Observation], batch: int | None
) -> dict[str, float]:
    """The replica's CPU per observation taken (µs), and its calibration passes, after
    ``warm`` (untimed)."""
    endpoint = free_endpoint()
    proc = start_service(endpoint, "--calibration", mode)
    try:
        pin(proc.pid, 0)
        with Client(connect=[endpoint], timeout=30.0) as client:
            requests = (
                [
                    IngestRequest(observations=observations[i : i + batch])
                    for i in range(0, len(observations), batch)
                ]
                if batch
                else []
            )
            before = warm_up(client, mode, warm).counters
            start = cpu_s(proc.pid)
            if batch:
                for request in requests:
                    client.ingest(request)
            else:
                for o in observations:
                    client.observe(o)
            # puts are not acknowledged: wait until the count stops rising
            got, still = taken(client) - len(warm), 0
            while still < 10:
                time.sleep(0.2)
                now = taken(client) - len(warm)
                still = still + 1 if now == got else 0
                got = now
            spent = cpu_s(proc.pid) - start
            final = status(client)
    finally:
        stop_service(proc)
    c = final.counters
    return {
        "us": spent / got * 1e6,
        "taken": got / len(observations),
        "first_s": before.get("calibration.cpu_ms", 0) / 1e3,
        "passes": c.get("calibration.passes", 0) - before.get("calibration.passes", 0),
        "pass_s": (c.get("calibration.cpu_ms", 0) - before.get("calibration.cpu_ms", 0)) / 1e3,
    }


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--obstacles", type=int, default=500)
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--rounds", type=int, default=3, help="off/online pairs per path")
    ap.add_argument("--warm", type=float, default=20.0, help="untimed seconds first")
    args = ap.parse_args()
    os.sched_setaffinity(0, {1})  # the client on the other core
    everything = fleet(args.obstacles, args.warm + args.seconds)
    cut = round(args.warm * 10) * args.obstacles
    warm, observations = everything[:cut], everything[cut:]
    print(
        f"{args.obstacles} obstacles × {args.seconds:g} s at 10 Hz = "
        f"{len(observations):,} observations after {args.warm:g} s untimed (until the pool "
        "is calibrated); replica pinned to core 0, client to core 1; "
        f"median of {args.rounds} alternating rounds (range)\n"
    )
    print("| path | off (µs/obs) | online (µs/obs) | ratio | passes (CPU µs/obs) | taken |")
    print("|---|---|---|---|---|---|")
    local: dict[str, list[float]] = {"off": [], "online": []}
    for k in range(args.rounds):
        for mode in ("off", "online") if k % 2 == 0 else ("online", "off"):
            local[mode].append(in_process(mode, warm, observations))
    print(
        f"| in process, Predictor.ingest | {spread(local['off'])} | {spread(local['online'])} "
        f"| {statistics.median(local['online']) / statistics.median(local['off']):.2f} | | |",
        flush=True,
    )
    first: list[float] = []
    for label, batch in (("ingest, 1,000 a request", 1000), ("puts, one at a time", None)):
        runs: dict[str, list[dict[str, float]]] = {"off": [], "online": []}
        for k in range(args.rounds):
            for mode in ("off", "online") if k % 2 == 0 else ("online", "off"):
                runs[mode].append(feed(mode, warm, observations, batch))
                print(f"  {label}, {mode}: {runs[mode][-1]['us']:.2f} µs/obs", file=sys.stderr)
        off = [r["us"] for r in runs["off"]]
        on = [r["us"] for r in runs["online"]]
        passes = statistics.median(r["pass_s"] / len(observations) * 1e6 for r in runs["online"])
        taken = min(r["taken"] for r in runs["off"] + runs["online"])
        print(
            f"| {label} | {spread(off)} | {spread(on)} "
            f"| {statistics.median(on) / statistics.median(off):.2f} "
            f"| {passes:.2f} | ≥ {100 * taken:.0f} % |",
            flush=True,
        )
        first.append(statistics.median(r["first_s"] for r in runs["online"]))
    print(
        f"\none-off, before the clock: the passes up to the first calibration took "
        f"{statistics.median(first):.2f} CPU s (median)"
    )


def in_process(mode: str, warm: list[Observation], observations: list[Observation]) -> float:
    """µs of CPU per observation of ``Predictor.ingest`` in this process, passes inline and
    paced by the stream's own clock (as a live service's by the wall clock)."""
    from tubecast.service import Predictor

    pred = Predictor(calibration=mode)  # type: ignore[arg-type]
    now = [0.0]
    if pred.calibrator is not None:
        pred.calibrator.clock = lambda: now[0]
    first, timed = (
        [IngestRequest(observations=part[i : i + 1000]) for i in range(0, len(part), 1000)]
        for part in (warm, observations)
    )
    for request in first:
        now[0] = request.observations[-1].t
        pred.ingest(request)
    assert mode == "off" or pred.pools()[0]["calibrated"], "not calibrated while warming up"
    began = time.process_time()
    for request in timed:
        now[0] = request.observations[-1].t
        pred.ingest(request)
    return (time.process_time() - began) / len(observations) * 1e6


def spread(xs: list[float]) -> str:
    return f"{statistics.median(xs):.2f} ({min(xs):.1f}–{max(xs):.1f})"


if __name__ == "__main__":
    main()
