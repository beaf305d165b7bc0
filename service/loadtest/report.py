"""What ``tubecast loadtest`` reports: figures from the children's results and the
replicas' status before and after, as text, JSON or a latency plot."""

from __future__ import annotations

import argparse
import sys
from collections import Counter
from typing import Any

import numpy as np

from .fleet import Child


def _percentiles(values: list[float]) -> dict[str, float | None]:
    """p50, p95, p99 and max in ms, and the count ``n``; None where there is no value."""
    lat = np.asarray(values, dtype=float) * 1e3
    if lat.size == 0:
        return {"p50": None, "p95": None, "p99": None, "max": None, "n": 0}
    p50, p95, p99 = np.percentile(lat, [50, 95, 99])
    return {
        "p50": float(p50),
        "p95": float(p95),
        "p99": float(p99),
        "max": float(lat.max()),
        "n": int(lat.size),
    }


def _accepted(before: list[Any], after: list[Any], window: float) -> dict[str, float]:
    """``observations.accepted`` per s of each replica that answered both before and after
    the load (each replica takes every observation, so a sum over them would be a multiple
    of the feed, and a replica gone by the end would make it negative)."""
    counted = {s.replica: s.counters.get("observations.accepted", 0) for s in before}
    out = {}
    for s in after:
        if s.replica in counted and window > 0:
            delta = s.counters.get("observations.accepted", 0) - counted[s.replica]
            if delta >= 0:
                out[s.replica] = delta / window
    return out


def _cpu_per_check(before: list[Any], after: list[Any], agents: list[dict[str, Any]]) -> dict:
    """CPU ms per check answered during the run: the replicas' (``process.cpu_ms`` and
    ``checks`` of each that answered both before and after; the feed's writes included),
    and the agents' own (all their threads). None where it is unknown."""
    earlier = {s.replica: s.counters for s in before}
    cpu = checks = 0
    for s in after:
        b = earlier.get(s.replica)
        if b is not None and "process.cpu_ms" in b and "process.cpu_ms" in s.counters:
            cpu += s.counters["process.cpu_ms"] - b["process.cpu_ms"]
            checks += s.counters.get("checks", 0) - b.get("checks", 0)
    ok = sum(len(r["latencies"]) for r in agents)
    spent = [r["cpu_s"] for r in agents if "cpu_s" in r]
    return {
        "service": cpu / checks if checks > 0 else None,
        "agents": sum(spent) * 1e3 / ok if ok and len(spent) == len(agents) else None,
    }


def _served(status: Any) -> int:
    c = status.counters
    return int(c.get("checks", 0)) + sum(int(v) for k, v in c.items() if k.startswith("errors."))


def _window(before: dict[str, Any], s: Any) -> tuple[int, bool]:
    """How many checks ``s.stages_ms`` covers (the service keeps the last 4,096), and
    whether all of them were served during the load (then it may still count other
    clients' checks of the same time, not earlier runs')."""
    stages = s.stages_ms or {}
    n = max((int(v.get("n", 0)) for v in stages.values()), default=0)
    b = before.get(s.replica)
    return n, b is not None and _served(s) - _served(b) >= n


def summary(
    args: argparse.Namespace,
    duration: float,
    agents: list[Child],
    feed: Child,
    window: tuple[float, float],
    attempted: int,
    fed: tuple[int, float],
    before: list[Any],
    after: list[Any],
) -> dict[str, Any]:
    collected = [c.result for c in agents if c.result is not None]
    ok = sum(len(r["latencies"]) for r in collected)
    errors: Counter[str] = Counter()
    examples: dict[str, str] = {}
    for r in collected:
        errors.update(r["errors"])
        for code, text in r.get("examples", {}).items():
            examples.setdefault(code, text)
    # the real window: from the go signal until the last reported check came back
    go, watched = window
    elapsed = max((r["finished"] for r in collected), default=watched) - go
    per_s = (lambda x: x / elapsed) if elapsed > 0 else (lambda x: 0.0)
    observations, fed_s = fed
    accepted = _accepted(before, after, fed_s)
    paced = args.rate > 0
    earlier = {s.replica: s for s in before}
    service = []
    for s in after:
        n, this_run = _window(earlier, s)
        service.append(
            {
                "replica": s.replica,
                "latency_ms": s.latency_ms,
                "stages_ms": s.stages_ms,
                "window_checks": n,
                "window_this_run": this_run,
            }
        )
    latency = _percentiles([x for r in collected for x in r["latencies"]])
    latency.pop("n")
    return {
        "agents": args.agents,
        "obstacles": args.obstacles,
        "candidates": args.candidates,
        "duration_s": round(elapsed, 3),
        "requested": {
            "duration_s": duration,
            "rate_per_agent": args.rate,  # 0: as fast as replies come
            "checks_per_s": args.rate * args.agents if paced else None,
            "feed_rate": args.feed_rate,
            "observations_per_s": args.feed_rate * args.obstacles,
        },
        # paced: each check due on a fixed schedule, one in flight per agent, latency
        # from the due time; closed loop: the next check when the last one came back
        "pacing": "paced" if paced else "closed loop",
        "latency_from": "scheduled" if paced else "sent",
        "agents_reported": len(collected),
        "agents_lost": [
            {"agent": i, "why": c.why(), "exitcode": c.process.exitcode}
            for i, c in enumerate(agents)
            if c.result is None
        ],
        "feeder_died": None if feed.result is not None else feed.why(),
        "feeder_stopped_by": (feed.result or {}).get("stopped_by"),
        "checks": ok,
        "checks_failed": sum(errors.values()),
        "checks_attempted": attempted,
        "checks_missed": sum(r.get("missed", 0) for r in collected),
        "checks_per_s": per_s(ok),
        "pairs_per_s": per_s(ok * args.obstacles * args.candidates),
        "latency_ms": latency,
        "latency_sent_ms": _percentiles([x for r in collected for x in r["sent_latencies"]]),
        "failed_latency_ms": _percentiles([x for r in collected for x in r["failed_latencies"]]),
        "errors": dict(errors),
        "error_examples": examples,
        "observations_sent_per_s": observations / fed_s if fed_s > 0 else 0.0,
        # per replica (each takes every observation); the mean of those, None when unknown
        "observations_accepted_per_s": (
            sum(accepted.values()) / len(accepted) if accepted else None
        ),
        "observations_accepted_per_s_by_replica": accepted,
        "replicas": [s.replica for s in after],
        "cpu_per_check_ms": _cpu_per_check(before, after, collected),
        # each replica's own timing of its last checks (Status keeps the last 4,096):
        # window_this_run says whether every one of them was served during this load
        "service": service,
    }


def _ms(v: float | None) -> str:
    return "–" if v is None else f"{v:.2f}"


def _rate(v: float | None) -> str:
    return "unknown" if v is None else f"{v:.0f}/s"


def print_report(r: dict[str, Any]) -> None:
    req = r["requested"]
    print(
        f"agents {r['agents']} × obstacles {r['obstacles']} × candidates {r['candidates']}"
        f" for {r['duration_s']:.1f} s (of {req['duration_s']:g}) on {len(r['replicas'])}"
        " replica(s)"
    )
    asked = (
        f"requested {req['checks_per_s']:g}/s, paced; {r['checks_missed']} due but not sent"
        if req["checks_per_s"]
        else "as fast as replies come"
    )
    print(
        f"  checks        {r['checks']:>10}   {r['checks_per_s']:10.1f}/s "
        f"({r['pairs_per_s']:,.0f} obstacle×candidate pairs/s; {asked})"
    )
    paced = r["latency_from"] == "scheduled"
    basis = "each check's scheduled time" if paced else "sending"
    print(f"  latency ms    {_line(r['latency_ms'])}   (from {basis})")
    if paced:
        print(f"    from sending  {_line(r['latency_sent_ms'])}")
    failed = r["failed_latency_ms"]
    if failed["n"]:
        print(f"    failed        {_line(failed)}   ({failed['n']} checks, from sending)")
    accepted = r["observations_accepted_per_s_by_replica"]
    print(
        f"  observations  sent {r['observations_sent_per_s']:.0f}/s of "
        f"{req['observations_per_s']:g}/s requested   accepted "
        f"{_rate(r['observations_accepted_per_s'])}"
        + (f" per replica ({len(accepted)})" if accepted else "")
    )
    for svc in r["service"]:
        stages = svc["stages_ms"]
        if not stages:
            continue
        parts = "  ".join(f"{name} {v['p50']:.2f}" for name, v in stages.items())
        n = svc["window_checks"]
        which = (
            f"its last {n} checks, all during this run"
            if svc["window_this_run"]
            else f"the service's last {n} checks, which may include earlier runs"
        )
        print(f"  in the service p50 ms: {parts}  (replica {svc['replica'][:8]}, {which})")
    cpu = r["cpu_per_check_ms"]
    print(
        f"  CPU per check service {_ms(cpu['service'])} ms (all replicas, the feed's writes "
        f"included), agents {_ms(cpu['agents'])} ms"
    )
    print(f"  errors        {r['errors'] or 'none'}")
    for code, text in r["error_examples"].items():
        print(f"    {code}: {text}")
    for lost in r["agents_lost"]:
        print(f"  lost          agent {lost['agent']}: {lost['why']} (its checks are not counted)")
    if r["feeder_died"]:
        print(f"  feeder        {r['feeder_died']} (observations stopped)")


def _line(lm: dict[str, Any]) -> str:
    return (
        f"p50 {_ms(lm['p50'])}   p95 {_ms(lm['p95'])}   p99 {_ms(lm['p99'])}   max {_ms(lm['max'])}"
    )


def plot(agents: list[Child], path: str) -> bool:
    """The latency histogram in ``path``; False, said, when it cannot be written."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    lat = np.array([x for c in agents if c.result for x in c.result["latencies"]]) * 1e3
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.hist(lat, bins=60, color="tab:blue")
    ax.set(xlabel="check latency (ms)", ylabel="checks", title="tubecast loadtest")
    fig.tight_layout()
    try:
        fig.savefig(path, dpi=110)
    except OSError as e:
        print(f"tubecast loadtest: --plot: cannot write {path}: {e}", file=sys.stderr)
        return False
    finally:
        plt.close(fig)
    return True
