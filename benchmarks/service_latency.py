"""Check latency and throughput over zenoh against an empty queryable, measured side by side.

    python benchmarks/service_latency.py [--requests 400] [--agents 16] [--plot PNG]

Starts `tubecast serve` and an "empty" queryable (a subprocess that answers
every query at once with a reply of the same size as a CheckResult) on
loopback (each listens on its own tcp/127.0.0.1 port; the benchmark's sessions
listen nowhere and link only to those two), feeds 10 obstacles, then
interleaves: one sequential client doing a 10-obstacle × 2-candidate check vs.
the same payload to the empty queryable (p50, p99), and N agent processes
hammering each in turn (throughput). A
third client, a bare ``get`` of the check plus the decode of its reply into a
``CheckResult`` (the return type of docs/api.md), shows what is left for any client.
Ratios are what to read; absolute numbers depend on the machine.
"""

from __future__ import annotations

import argparse
import contextlib
import multiprocessing as mp
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from tubecast.service.loadtest import free_endpoint, start_service, stop_service
from tubecast.service.loadtest.fleet import await_line, end_process, exit_code

WAIT_S = 30.0
"""How long a session waits for a replica, or for a key to answer, s."""
START_S = 120.0
"""How long the empty queryable may take to say it is ready, s."""
READY_S = 300.0
"""How long the agents may take to import, connect and warm up, s."""
STOP_S = 10.0
"""How long a process has to exit after SIGTERM (then SIGKILL), s."""
LINKS_ONLY = {"listen/endpoints": [], "scouting/gossip/enabled": False}
"""A bare session links to the endpoints it names and nothing else: it listens nowhere
(zenoh's peer default is every interface) and neither learns peers by gossip nor tells
others of any (multicast scouting is off in ``zenoh_config``)."""

EMPTY = r"""
import os, sys, threading, zenoh
from zenoh import ext as zext
from tubecast.client import zenoh_config
from tubecast.service.commands import signals
size = int(sys.argv[2])
# listens on argv[1] (tcp/127.0.0.1) only, connects nowhere, no gossip
conf = zenoh_config(mode="peer", listen=[sys.argv[1]], extra={"scouting/gossip/enabled": False})
done = threading.Event()
signals.on_stop_signals(done.set)


def orphaned():  # stdin is the benchmark's pipe: EOF when it ends, however it ends
    while os.read(0, 4096):  # unbuffered: no lock held at interpreter shutdown
        pass
    done.set()


threading.Thread(target=orphaned, daemon=True).start()
reply = b"x" * size
puts = [0]  # an empty subscriber too, as a replica declares its own: a put's floor
# (bench/count says how many came)
with zenoh.open(conf) as s:
    def answer(q):
        with q:
            q.reply("bench/empty", reply)
    def put(sample):
        puts[0] += 1
    def count(q):
        with q:
            q.reply("bench/count", str(puts[0]).encode())
    history = zext.HistoryConfig(detect_late_publishers=True, max_samples=10)
    sub = zext.declare_advanced_subscriber(
        s, "bench/put/*", put, history=history, subscriber_detection=True,
        recovery=zext.RecoveryConfig(periodic_queries=None, heartbeat=True),
    )
    with s.declare_queryable("bench/empty", answer), s.declare_queryable("bench/count", count):
        print("ready", flush=True)
        signals.wait(done)
"""


def wait_for(what: str, ready: Callable[[], object], timeout: float = WAIT_S) -> None:
    """Poll ``ready`` until it is true; past ``timeout``, end the run naming ``what``."""
    deadline = time.monotonic() + timeout
    while not ready():
        if time.monotonic() > deadline:
            raise SystemExit(f"no {what} within {timeout:g} s")
        time.sleep(0.05)


def wait_replica(c, ep: str) -> None:
    wait_for(f"tubecast replica on {ep} (its liveliness token)", lambda: c.replicas)


def wait_answer(s, key: str, what: str, **get) -> None:
    """Until a ``get`` on ``key`` has an answer (the session's link and the queryable's
    declaration are in place)."""
    wait_for(what, lambda: any(r.ok is not None for r in s.get(key, timeout=2.0, **get)))


def bench_config(*endpoints: str):
    """A bare session's config: connected to ``endpoints`` (on 127.0.0.1), nothing else."""
    from tubecast.client import zenoh_config

    return zenoh_config(mode="peer", connect=endpoints, extra=LINKS_ONLY)


def request():
    from tubecast.client import trajectories as tr
    from tubecast.schemas import CheckRequest

    now = 1.0
    return CheckRequest(
        trajectories=[
            tr.straight(now, now + 3, (0, 0), (30, 0)),
            tr.straight(now, now + 3, (0, 5), (30, -5)),
        ],
        safety_distance=2.0,
        obstacles=[f"o{i}" for i in range(10)],
    )


def feed(ep: str, namespace: str = "tubecast") -> int:
    """Ten obstacles to the replica on ``ep``; the byte size of the check's reply."""
    from tubecast.client import Client
    from tubecast.schemas import CheckRequest, IngestRequest, Observation, codec

    obs = [
        Observation(
            obstacle=f"o{i}", t=t, position=(3 * i + 10 * t, 2.0 * i - 9), velocity=(10 / 3, 0.0)
        )
        for i in range(10)
        for t in np.linspace(0, 1, 10)
    ]
    with Client(connect=[ep], namespace=namespace) as c:
        wait_replica(c, ep)
        c.ingest(IngestRequest(observations=obs))
        result = c.check(request())
        assert isinstance(
            result, type(c.check(CheckRequest.model_validate(request().model_dump())))
        )
        return len(codec.encode(result))


def bare_get(session, key: str, payload: bytes, encoding) -> bytes:
    """The first reply's payload of a ``get`` (no client): what the service sent."""
    for reply in session.get(key, payload=payload, encoding=encoding):
        if reply.ok is None:
            raise RuntimeError(f"{key}: error reply {reply.err.payload.to_bytes()!r}")
        return reply.ok.payload.to_bytes()
    raise RuntimeError(f"{key}: no reply")


def one(ep: str, n: int, empty_ep: str) -> tuple[np.ndarray, ...]:
    """Interleaved, per round: ``Client.check``; a bare ``get`` of the same check on the
    replica's key (the service and zenoh, nothing of the client); the decode of that
    reply into a ``CheckResult`` (what any client must do: docs/api.md returns the models);
    the empty queryable (on ``empty_ep``)."""
    import zenoh

    from tubecast.client import Client
    from tubecast.schemas import CheckResult, Keys, codec

    req = request()
    payload = codec.encode(req)
    enc = zenoh.Encoding(codec.MSGPACK)
    a, g, d, b = [], [], [], []
    with Client(connect=[ep]) as c, zenoh.open(bench_config(ep, empty_ep)) as s:
        wait_replica(c, ep)
        key = Keys().replica_check(c.replicas[0])
        wait_answer(s, key, f"answer of the replica's {key}", payload=payload, encoding=enc)
        wait_answer(s, "bench/empty", f"answer of the empty queryable on {empty_ep}")
        for _ in range(20):
            c.check(req)
            list(s.get(key, payload=payload, encoding=enc))
            list(s.get("bench/empty", payload=payload))
        for _ in range(n):
            t0 = time.perf_counter()
            c.check(req)
            t1 = time.perf_counter()
            data = bare_get(s, key, payload, enc)
            t2 = time.perf_counter()
            codec.decode(CheckResult, data, codec.MSGPACK)
            t3 = time.perf_counter()
            list(s.get("bench/empty", payload=payload))
            t4 = time.perf_counter()
            a.append(t1 - t0)
            g.append(t2 - t1)
            d.append(t3 - t2)
            b.append(t4 - t3)
    return np.array(a), np.array(g), np.array(d), np.array(b)


def stages(ep: str) -> dict[str, dict[str, float]]:
    """The service's own timing of its last checks (``Status.stages_ms``)."""
    from tubecast.client import Client

    with Client(connect=[ep]) as c:
        wait_replica(c, ep)
        return c.status()[0].stages_ms


def breakdown(total_ms: float, st: dict[str, dict[str, float]]) -> str:
    inside = sum(v["p50"] for v in st.values())
    parts = ", ".join(f"{k} {v['p50']:.3f}" for k, v in st.items())
    return (
        f"  of the check's p50, in the service (p50 per stage, ms): {parts}; sum {inside:.3f}; "
        f"the rest, {total_ms - inside:.3f} ms, is zenoh both ways and the client"
    )


def plot(
    path: str,
    check_ms: float,
    bare_ms: float,
    decode_ms: float,
    empty_ms: float,
    st: dict[str, dict[str, float]],
) -> None:
    """One bar per round trip: the empty queryable's; a bare get of the check and the
    decode of its reply; the check split by stage; and the target, 2× the empty one."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("--plot needs matplotlib: pip install 'tubecast[plot]'", file=sys.stderr)
        return
    parts = [(f"service {k}", v["p50"]) for k, v in st.items() if v["p50"] > 0]
    parts.append(("zenoh both ways + client", check_ms - sum(v for _, v in parts)))
    fig, ax = plt.subplots(figsize=(8, 3.2))
    ax.barh([2], [empty_ms], color="0.6")
    ax.text(empty_ms, 2, f"  {empty_ms:.2f} ms", va="center")
    ax.barh([1], [bare_ms], color="0.75", label=f"bare get (service + zenoh) {bare_ms:.3f}")
    ax.barh(
        [1], [decode_ms], left=bare_ms, color="0.45", label=f"client: reply decode {decode_ms:.3f}"
    )
    ax.text(bare_ms + decode_ms, 1, f"  {bare_ms + decode_ms:.2f} ms", va="center")
    left = 0.0
    for (name, ms), color in zip(parts, plt.cm.tab10.colors, strict=False):
        ax.barh([0], [ms], left=left, color=color, label=f"{name} {ms:.3f}")
        left += ms
    ax.text(left, 0, f"  {check_ms:.2f} ms", va="center")
    ax.axvline(2 * empty_ms, color="k", ls="--", lw=1)
    ax.text(2 * empty_ms, 2.45, " target: 2 × empty", fontsize=7, va="bottom")
    ax.set_yticks(
        [0, 1, 2],
        [
            "Client.check\n(10 × 2)",
            "bare get + decode\n(no client)",
            "empty queryable\n(same reply size)",
        ],
    )
    ax.set_ylim(-0.6, 2.9)
    ax.set_xlabel("p50 of one agent's round trip, ms (service stages: its own p50s)")
    ax.set_xlim(0, max(left, bare_ms + decode_ms, 2 * empty_ms) * 1.25)
    ax.legend(fontsize=7, ncol=3, loc="upper center", bbox_to_anchor=(0.5, -0.3))
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    print(f"  figure: {path}")


def hammer(ep: str, empty_ep: str, target: str, n: int, ready, go, out) -> None:
    """``n`` sequential queries: ``check`` (``Client.check``), ``bare`` (a ``get`` of the
    check on the replica's key and the decode of its reply, all a client must do) or
    ``empty`` (the queryable on ``empty_ep``); reports (n, CPU seconds of the process, of
    its main thread)."""
    import zenoh

    from tubecast.client import Client
    from tubecast.schemas import CheckResult, Keys, codec

    req = request()
    payload = codec.encode(req)
    enc = zenoh.Encoding(codec.MSGPACK)
    with Client(connect=[ep]) as c, zenoh.open(bench_config(ep, empty_ep)) as s:
        wait_replica(c, ep)
        key = Keys().replica_check(c.replicas[0])
        if target == "empty":
            wait_answer(s, "bench/empty", f"answer of the empty queryable on {empty_ep}")
        elif target == "bare":
            wait_answer(s, key, f"answer of the replica's {key}", payload=payload, encoding=enc)

        def query() -> None:
            if target == "check":
                c.check(req)
            elif target == "bare":
                codec.decode(CheckResult, bare_get(s, key, payload, enc), codec.MSGPACK)
            else:
                list(s.get("bench/empty", payload=payload))

        for _ in range(3):  # connected and warm before the clock starts
            query()
        ready.put(1)
        if not go.wait(READY_S + 60):
            raise SystemExit(f"no start signal within {READY_S + 60:g} s")
        cpu, main = time.process_time(), time.thread_time()
        for _ in range(n):
            query()
        out.put((n, time.process_time() - cpu, time.thread_time() - main))


def collect(out, procs, timeout: float = 600.0, what: str = "agent report"):
    """The next agent's report; an agent that died (its traceback is on stderr) ends the
    run at once instead of after ``timeout``."""
    import queue

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            return out.get(timeout=1.0)
        except queue.Empty:
            if any(p.exitcode not in (None, 0) for p in procs):
                raise SystemExit("an agent process failed (see its traceback above)") from None
    raise SystemExit(f"no {what} within {timeout:g} s")


def cpu_seconds(pid: int) -> float:
    """User + system CPU of a process so far (Linux /proc; NaN elsewhere)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return float("nan")


def throughput(
    ep: str, empty_ep: str, target: str, agents: int, n: int, server: int
) -> tuple[float, ...]:
    """(queries/s, server CPU per query, agent CPU per query, of which its main thread),
    seconds. The agents are stopped on the way out, whatever happens."""
    ctx = mp.get_context("spawn")
    ready, go, out = ctx.Queue(), ctx.Event(), ctx.Queue()
    procs = [
        ctx.Process(target=hammer, args=(ep, empty_ep, target, n, ready, go, out), daemon=True)
        for _ in range(agents)
    ]
    try:
        for p in procs:
            p.start()
        for _ in procs:  # every agent imported, connected and warm: start-up is not measured
            collect(ready, procs, READY_S, "agent ready (imported, connected, warm)")
        start, cpu = time.perf_counter(), cpu_seconds(server)
        go.set()
        done = [collect(out, procs) for _ in procs]
        elapsed, cpu = time.perf_counter() - start, cpu_seconds(server) - cpu
        for p in procs:
            p.join(STOP_S)
            if p.exitcode is None:
                raise SystemExit(f"agent process {p.pid} did not exit within {STOP_S:g} s")
    finally:
        for p in procs:
            end_process(p, STOP_S)
    total = sum(k for k, _, _ in done)
    agent, main = (sum(x[i] for x in done) / total for i in (1, 2))
    return total / elapsed, cpu / total, agent, main


def endpoints() -> tuple[str, str]:
    """Two different free ``tcp/127.0.0.1`` endpoints: the service's, the empty queryable's."""
    ep = free_endpoint()
    while (other := free_endpoint()) == ep:
        pass
    return ep, other


def serve_in(stack: contextlib.ExitStack, ep: str) -> subprocess.Popen[str]:
    """``start_service(ep)`` (which stops the process it started if a signal comes while
    it waits), stopped when ``stack`` closes."""
    serve = start_service(ep)
    stack.callback(stop_service, serve, STOP_S)
    return serve


def start_empty(stack: contextlib.ExitStack, ep: str, size: int) -> subprocess.Popen[bytes]:
    """The empty queryable (replies of ``size`` bytes) listening on ``ep``, once it is
    ready; stopped when ``stack`` closes (and it stops by itself when this process ends:
    its stdin closes)."""
    empty = subprocess.Popen(
        [sys.executable, "-c", EMPTY, ep, str(size)], stdin=subprocess.PIPE, stdout=subprocess.PIPE
    )
    stack.callback(stop_service, empty, STOP_S)
    if not await_line(empty, rb"^ready$", START_S):
        code = exit_code(empty)
        why = f"exited ({code})" if code is not None else f"was not ready within {START_S:g} s"
        raise SystemExit(f"the empty queryable on {ep} {why}")
    time.sleep(0.5)
    return empty


def two_cores() -> list[int]:
    """This process's first two cores (the processes measured on the first, the benchmark
    on the second), pinned now to the first so the processes it starts inherit it."""
    cores = sorted(os.sched_getaffinity(0))
    if len(cores) < 2:
        raise SystemExit("needs two cores: the processes measured on one, the benchmark on another")
    os.sched_setaffinity(0, {cores[0]})
    return cores[:2]


@dataclass
class Bench:
    """A replica fed 10 obstacles and an empty queryable replying as many bytes as its
    check does, both pinned to the first core; the benchmark on the second."""

    serve: subprocess.Popen[str]
    empty: subprocess.Popen[bytes]
    ep: str
    empty_ep: str
    size: int
    """Bytes of the check's reply (the empty queryable replies as many)."""
    key: str
    """The replica's own check key."""
    payload: bytes
    """``request()``, encoded once."""
    encoding: Any
    cores: list[int]


def replica_and_empty(stack: contextlib.ExitStack, also: Callable[[], None] | None = None) -> Bench:
    """The benchmarks' set-up (stopped when ``stack`` closes); ``also`` starts what else
    runs on the first core, before this process moves to the second."""
    import zenoh

    from tubecast.client import Client
    from tubecast.schemas import Keys, codec

    cores = two_cores()  # the processes started now inherit the first
    ep, empty_ep = endpoints()
    serve = serve_in(stack, ep)
    size = feed(ep)
    empty = start_empty(stack, empty_ep, size)
    if also is not None:
        also()
    os.sched_setaffinity(0, {cores[1]})
    with Client(connect=[ep]) as c:
        key = Keys().replica_check(c.replicas[0])
    payload = codec.encode(request())
    return Bench(
        serve, empty, ep, empty_ep, size, key, payload, zenoh.Encoding(codec.MSGPACK), cores
    )


def exit_on_sigterm() -> None:
    """SIGTERM ends the run as Ctrl-C does, through every ``finally``: what it started stops."""

    def handler(signum: int, _frame: object) -> None:
        raise SystemExit(128 + signum)

    signal.signal(signal.SIGTERM, handler)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--requests", type=int, default=400)
    ap.add_argument("--agents", type=int, default=16)
    ap.add_argument("--per-agent", type=int, default=200)
    ap.add_argument("--plot", default=None, metavar="PNG", help="figure of the one-agent split")
    args = ap.parse_args()
    exit_on_sigterm()
    with contextlib.ExitStack() as stack:  # every process started is stopped, however it ends
        ep, empty_ep = endpoints()
        serve = serve_in(stack, ep)
        size = feed(ep)
        empty = start_empty(stack, empty_ep, size)
        a, g, d, b = one(ep, args.requests, empty_ep)
        print(f"one agent, 10 obstacles × 2 candidates, reply {size} bytes, {args.requests} each:")
        for name, x in (
            ("tubecast check", a),
            ("  bare get", g),
            ("  its decode", d),
            ("empty queryable", b),
        ):
            print(
                f"  {name:<16} p50 {np.median(x) * 1e3:7.3f} ms   p99 "
                f"{np.percentile(x, 99) * 1e3:7.3f} ms"
            )
        print(f"  ratio p50 check/empty = {np.median(a) / np.median(b):.1f}  (target ≤ 2)")
        print(
            f"  a client doing nothing but get and decode: ratio "
            f"{(np.median(g) + np.median(d)) / np.median(b):.1f}; the service and zenoh "
            f"alone (bare get): {np.median(g) / np.median(b):.1f}"
        )
        one_stages = stages(ep)
        print(breakdown(np.median(a) * 1e3, one_stages))
        if args.plot:
            plot(
                args.plot,
                *(np.median(x) * 1e3 for x in (a, g, d, b)),
                one_stages,
            )
        tc, sc, ac, am = throughput(ep, empty_ep, "check", args.agents, args.per_agent, serve.pid)
        loaded = stages(ep)
        tb, sb, ab, bm = throughput(ep, empty_ep, "bare", args.agents, args.per_agent, serve.pid)
        te, se, ae, em = throughput(
            ep, empty_ep, "empty", args.agents, args.per_agent * 10, empty.pid
        )
        print(
            f"{args.agents} agent processes: check {tc:,.0f}/s, empty {te:,.0f}/s, "
            f"ratio {tc / te:.3f}  (target ≥ 0.5); bare get + decode {tb:,.0f}/s, "
            f"ratio {tb / te:.3f}"
        )
        print("  CPU per query, ms: service + agent (of which the agent's main thread)")
        for name, srv, agent, main in (
            ("check", sc, ac, am),
            ("bare get + decode", sb, ab, bm),
            ("empty", se, ae, em),
        ):
            print(f"    {name:<18} {srv * 1e3:.3f} + {agent * 1e3:.3f} ({main * 1e3:.3f})")
        # both runs are CPU-bound on the same cores, so throughput goes as 1 / CPU per query
        print(
            f"  ceiling set by the agents alone (a service costing nothing): ratio ≈ "
            f"{(ae + se) / (ac + se):.2f}; with a client doing only get + decode: "
            f"{(ae + se) / (ab + se):.2f}; by both sides as measured: {(ae + se) / (ac + sc):.2f}"
        )
        parts = ", ".join(f"{k} {v['p50']:.3f}" for k, v in loaded.items())
        print(f"  in the service under load, p50 per stage (its last 4,096 checks), ms: {parts}")


if __name__ == "__main__":
    main()
