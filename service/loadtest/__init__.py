"""``tubecast loadtest``: N agent processes × M obstacles against a running or embedded service.

Every loop is bounded in count and time; traffic goes only to the endpoints
given (or to an embedded service on 127.0.0.1). The processes are in ``fleet``,
the report in ``report``.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import re
import signal
import sys
import threading
import time
from contextlib import suppress
from typing import Any

from .fleet import (
    GO,
    MAX_DURATION,
    REPLICA_GRACE_S,
    STOP,
    Child,
    agent,
    fail,
    fail_if_dead,
    feeder,
    free_endpoint,
    start,
    start_service,
    stop_service,
    wait_joined,
    wait_ready,
    watch,
)
from .report import plot, print_report, summary

__all__ = ["MAX_DURATION", "free_endpoint", "run", "start_service", "stop_service"]


def _network(args: argparse.Namespace) -> dict[str, Any]:
    """The sessions' options, checked here (zenoh's parse of the endpoints and config file,
    the namespace): a bad one ends the run now, not after children fail one by one."""
    import zenoh

    from tubecast.client.config import zenoh_config, zenoh_message
    from tubecast.schemas.keys import Keys

    def text(e: Exception) -> str:  # zenoh's JSON5 errors wrap the message in Rust debug output
        found = re.search(r'msg: "(.*?)"', zenoh_message(e))
        return found.group(1) if found else zenoh_message(e)

    namespace = args.namespace or "tubecast"
    try:
        Keys(namespace)
    except ValueError as e:
        fail(f"--namespace: {e}", 2)
    try:
        zenoh_config(config=args.config)
    except zenoh.ZError as e:
        fail(f"--config {args.config}: {text(e)}", 2)
    for endpoint in args.connect:
        try:
            zenoh_config(connect=[endpoint])
        except zenoh.ZError as e:
            fail(f"--connect {endpoint}: {text(e)}", 2)
    # every session of the run: agents, feeder and the status probes (TLS, ACL, client mode)
    return {
        "connect": list(args.connect),
        "namespace": namespace,
        "mode": args.mode or "peer",
        "config": args.config,
    }


def _probe(net: dict[str, Any]) -> Any:
    """The parent's own client, for the replica wait and the status probes; opening it
    checks what ``_network`` cannot without a session (host and port, the handshake)."""
    from tubecast.client import Client
    from tubecast.schemas import TubecastError

    try:
        return Client(**net, timeout=2.0)
    except ValueError as e:
        fail(str(e), 2)
    except TubecastError as e:
        fail(e.message)


def _wait_replica(probe: Any, net: dict[str, Any], grace: float = REPLICA_GRACE_S) -> None:
    """Until a replica's token is seen; after ``grace`` s of none the run ends, said."""
    start = time.monotonic()
    said = 0.0
    where = f"{', '.join(net['connect'])} (namespace {net['namespace']!r})"
    while not probe.replicas:
        waited = time.monotonic() - start
        if waited >= grace:
            fail(
                f"no tubecast replica seen at {where} within {grace:g} s: is `tubecast serve` "
                "running there, with the same --namespace (and --mode, --config)?"
            )
        if waited >= said + 2.0:
            said = waited
            print(f"waiting for a replica at {where} ... {waited:.0f} s", file=sys.stderr)
        time.sleep(0.05)


def _status(probe: Any) -> list[Any]:
    from tubecast.schemas import TubecastError

    try:
        return list(probe.status())
    except TubecastError:  # the service went away: no figures from it, not a crash
        return []


def _wait_obstacles(probe: Any, m: int, feed: Child, timeout: float = 30.0) -> None:
    """Until every replica that answers holds the M obstacles (the feeder's first window)."""
    deadline = time.monotonic() + timeout
    held: list[int] = []
    while time.monotonic() < deadline:
        fail_if_dead([feed], "before the load started")
        held = [s.obstacles for s in _status(probe)]
        if held and min(held) >= m:
            return
        time.sleep(0.2)
    print(
        f"tubecast loadtest: after {timeout:g} s the replicas hold {held or 'no'} obstacles "
        f"of {m}; going on",
        file=sys.stderr,
    )


def _check_plot(path: str | None) -> None:
    """--plot needs matplotlib and a writable file: both checked before the load."""
    if path is None:
        return
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        fail("--plot needs matplotlib: pip install 'tubecast[plot]'", 2)
    existed = os.path.exists(path)
    try:
        with open(path, "ab"):
            pass
    except OSError as e:
        fail(f"--plot: cannot write {path}: {e.strerror or e}", 2)
    if not existed:
        os.remove(path)


def _on_sigterm(signum: int, frame: Any) -> None:
    """SIGTERM runs the same cleanup as Ctrl-C: the ``finally`` blocks end the children."""
    signal.signal(signal.SIGTERM, signal.SIG_IGN)  # one cleanup, not a second on top of it
    print("\ntubecast loadtest: terminated; stopping the agents and feeder", file=sys.stderr)
    raise SystemExit(128 + signum)


def run(args: argparse.Namespace) -> int:
    duration = min(float(args.duration), MAX_DURATION)
    if args.listen:
        raise SystemExit("tubecast loadtest: --listen: agents and feeder only connect out")
    net = _network(args)
    _check_plot(args.plot)
    main = threading.current_thread() is threading.main_thread()  # where handlers can be set
    previous = signal.getsignal(signal.SIGTERM) if main else None
    if main:
        signal.signal(signal.SIGTERM, _on_sigterm)
    try:
        return _run(args, duration, net)
    finally:
        if main:
            signal.signal(signal.SIGTERM, signal.SIG_DFL if previous is None else previous)


def _run(args: argparse.Namespace, duration: float, net: dict[str, Any]) -> int:
    service = None
    probe = _probe(net) if net["connect"] else None  # a bad endpoint fails before anything
    ctx = mp.get_context("spawn")
    ctl = ctx.RawArray("d", 3)
    sent = ctx.RawValue("q", 0)
    joined, done = ctx.RawArray("b", args.agents), ctx.RawArray("q", args.agents)
    children: list[Child] = []
    agents: list[Child] = []
    try:
        if probe is None:
            # `tubecast serve` warms its kernels before it says ready; start_service waits
            print(
                "starting an embedded service (its first run compiles the kernels, ≈ 25–60 s) ...",
                file=sys.stderr,
            )
            endpoint = free_endpoint()
            service = start_service(endpoint, "--namespace", net["namespace"])
            net["connect"] = [endpoint]
            probe = _probe(net)
        _wait_replica(probe, net)
        feed = start(
            ctx, "the feeder", feeder, net, args.obstacles, args.feed_rate, duration, ctl, sent
        )
        children.append(feed)
        wait_ready(feed, ctl)
        _wait_obstacles(probe, args.obstacles, feed)
        for i in range(args.agents):
            job = (i, net, args.obstacles, args.candidates, args.rate, duration, ctl, joined, done)
            agents.append(start(ctx, f"agent {i}", agent, *job))
            children.append(agents[-1])
        wait_joined(joined, agents, feed)
        before = _status(probe)  # counted from here, as ``sent`` is
        sent0 = sent.value
        go = time.time()
        ctl[GO] = go
        print(
            f"tubecast loadtest: {args.agents} agent(s) started for {duration:g} s",
            file=sys.stderr,
        )
        watch(agents, feed, go, duration, done, quiet=args.json)
        ctl[STOP] = 1.0
        ended = time.time()
        feeding = (sent.value - sent0, ended - go)  # observations, over s
        feed.process.join(10.0)
        feed.poll()
        time.sleep(0.2)  # the last observations reach the replicas before they are counted
        after = _status(probe)
    finally:  # whatever ended the run (Ctrl-C, SIGTERM, a failure): no child left behind
        # a second SIGTERM must not cut this cleanup short (``run`` puts the handler back;
        # off the main thread none is delivered, and setting one raises)
        with suppress(ValueError):
            signal.signal(signal.SIGTERM, signal.SIG_IGN)
        ctl[STOP] = 1.0
        try:
            for c in children:
                c.end()
            if probe is not None:
                with suppress(Exception):  # an error closing it must not hide the run's own
                    probe.close()
        finally:
            if service is not None:
                stop_service(service)
    window = (go, ended)
    report = summary(args, duration, agents, feed, window, sum(done), feeding, before, after)
    if args.json:
        print(json.dumps(report, indent=2, allow_nan=False))
    else:
        print_report(report)
    plotted = plot(agents, args.plot) if args.plot else True
    ok = not report["errors"] and not report["agents_lost"] and not report["feeder_died"]
    return 0 if ok and plotted and report["agents_reported"] == args.agents else 1
