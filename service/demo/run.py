"""Run the scenarios through a real zenoh service: sensor → service → agent."""

from __future__ import annotations

import argparse
import contextlib
import json
import socket
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import zenoh

from tubecast.client import Client, zenoh_config
from tubecast.schemas import CheckRequest, CheckResult

from ..predictor import Predictor
from ..server import Server, ServerConfig
from .scenarios import SCENARIOS, T_B, T_I, Scenario


def _free_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def run_scenario(scenario: Scenario, endpoint: str) -> CheckResult:
    """Publish the obstacle as a sensor would, then check both candidates as an agent."""
    with Client(connect=[endpoint]) as sensor, Client(connect=[endpoint]) as agent:
        deadline = time.monotonic() + 10.0
        while not agent.replicas and time.monotonic() < deadline:
            time.sleep(0.02)
        for obs in scenario.observations():
            sensor.observe(obs)
        sensor.set_intention(scenario.intention)
        while time.monotonic() < deadline:  # puts are fire-and-forget: wait until they landed
            try:
                tube = agent.tube(scenario.name)
                if tube.window == 10 and tube.intention_time == T_I:
                    break
            except Exception:
                pass
            time.sleep(0.02)
        request = CheckRequest(
            trajectories=list(scenario.candidates),
            safety_distance=scenario.delta,
            obstacles=[scenario.name],
            include_tubes=True,
        )
        return agent.check(request)


def _fmt(intervals: list) -> str:
    return ", ".join(f"[{a:.3f}, {b:.3f}]" for a, b in intervals) or "—"


def table(scenario: Scenario, result: CheckResult) -> str:
    lines = [
        f"{scenario.title}  (Δ = {scenario.delta:g} m, κ = 2, t_b = {T_B:g} s, t_I = {T_I:g} s)"
    ]
    head = (
        f"  {'candidate':<16} {'verdict':<9} {'collision (exact)':<24} {'box rule':<24} "
        f"{'min d (m)':>9} {'at t (s)':>9}"
    )
    lines += [head, "  " + "-" * (len(head) - 2)]
    for tr in result.results:
        ob = tr.obstacles[0]
        verdict = "safe" if tr.safe else "COLLIDES"
        lines.append(
            f"  {tr.trajectory!s:<16} {verdict:<9} {_fmt(ob.intervals):<24} "
            f"{_fmt(ob.box_intervals):<24} {ob.min_distance:>9.3f} "
            f"{ob.min_distance_time:>9.3f}"
        )
    return "\n".join(lines)


def report(results: dict[str, CheckResult], args: argparse.Namespace) -> bool:
    """Print the verdicts (a table, or JSON) and draw the figures; whether every scenario
    came out as the paper says."""
    ok = True
    for name, result in results.items():
        got = tuple(tr.safe for tr in result.results)
        if got != SCENARIOS[name].expected_safe:
            ok = False
            print(
                f"tubecast demo: {name}: expected safe={SCENARIOS[name].expected_safe}, got {got}",
                file=sys.stderr,
            )
    if args.json:
        print(
            json.dumps(
                {n: r.model_dump(mode="json", exclude_none=True) for n, r in results.items()},
                indent=2,
            )
        )
    else:
        for name, result in results.items():
            print()
            print(table(SCENARIOS[name], result))
    if not args.no_plot:
        try:
            from .figures import draw
        except ImportError:
            print("\nfigures need matplotlib: pip install 'tubecast[plot]'", file=sys.stderr)
        else:
            out = Path(args.out)
            paths = [p for name, r in results.items() for p in draw(SCENARIOS[name], r, out)]
            if not args.json:
                print(f"\nfigures in {out}/:", *(p.name for p in paths), file=sys.stderr)
    return ok


def main(args: argparse.Namespace) -> int:
    from ..predictor import warm_up

    names = list(SCENARIOS) if args.scenario == "all" else [args.scenario]
    http = None
    if args.view:  # bound first: a taken port fails before anything runs
        from ..view.web import bind

        try:
            http = bind("127.0.0.1", args.view_port)
        except OSError as e:
            raise SystemExit(f"tubecast demo: --view-port {args.view_port}: {e}") from None
    if not args.json:
        print("loading the compiled kernels (a first run compiles, ≈ 25–60 s) ...", file=sys.stderr)
    warm_up()
    endpoint = _free_endpoint()
    results: dict[str, CheckResult] = {}
    # the paper's model; with the view, every check is published for it to draw
    config = ServerConfig(publish_checks=100.0) if http is not None else None
    with (
        zenoh.open(zenoh_config(mode="peer", listen=[endpoint])) as session,
        Server(Predictor(calibration="off", prior_mean="zero"), session, config),
        contextlib.ExitStack() as stack,
    ):
        if http is not None:
            stack.enter_context(_view(http, endpoint))
        for name in names:
            if not args.json:
                print(f"running {name} over zenoh at {endpoint} ...", file=sys.stderr)
            results[name] = run_scenario(SCENARIOS[name], endpoint)
        ok = report(results, args)
        if http is not None:
            from ..commands import signals

            done = threading.Event()
            signals.on_stop_signals(done.set)
            print("tubecast demo: the scenarios stay in the view until Ctrl-C", file=sys.stderr)
            signals.wait(done)
    return 0 if ok else 1


@contextlib.contextmanager
def _view(http: Any, endpoint: str) -> Iterator[None]:
    """``tubecast view`` on the demo's service, on ``http``, until the block ends."""
    from ..view.web import serving

    with Client(connect=[endpoint]) as client, serving(http, client, 2.5, 0.2):
        yield
