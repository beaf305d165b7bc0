"""``tubecast`` command line (SPEC §6). Heavy imports happen inside each command."""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Callable, Sequence
from importlib import util
from typing import Any

Handler = Callable[[argparse.Namespace], int]


def _at_least(kind: type[float] | type[int], least: float, most: float | None = None) -> Any:
    """An argparse type: ``kind`` in [least, most]; anything else is a usage error."""

    def parse(text: str) -> float:
        try:
            value = kind(text)
        except ValueError:
            what = "an integer" if kind is int else "a number"
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
        if not (value >= least and (most is None or value <= most)):
            bound = f"from {least} to {most}" if most is not None else f"at least {least}"
            raise argparse.ArgumentTypeError(f"expected {bound}, got {text!r}")
        return value

    parse.__name__ = kind.__name__  # argparse names the type in its messages
    return parse


def _need_service_extra(command: str) -> None:
    if util.find_spec("scipy") is None:
        sys.exit(
            f"tubecast {command}: needs the service extra; install it with "
            "pip install 'tubecast[service]'"
        )


def _command(name: str) -> Handler:
    def run(args: argparse.Namespace) -> int:
        from importlib import import_module

        module, _, function = name.rpartition(".")
        return int(getattr(import_module(f"tubecast.service.commands.{module}"), function)(args))

    return run


def _command_module(name: str) -> Handler:
    def run(args: argparse.Namespace) -> int:
        from importlib import import_module

        return int(import_module(f"tubecast.service.{name}").run(args))

    return run


def _schema(args: argparse.Namespace) -> int:
    from tubecast.schemas.jsonschema import write_schemas

    try:
        written = write_schemas(args.out)
    except OSError as e:  # --out an existing file, or somewhere unwritable
        if args.out is None:  # stdout closed by its reader: the pipe's own exit
            raise
        print(f"tubecast schema: cannot write to {args.out}: {e}", file=sys.stderr)
        return 2
    for path in written:
        print(path)
    return 0


def _demo(args: argparse.Namespace) -> int:
    from .demo.run import main as demo

    return demo(args)


def _serve(args: argparse.Namespace) -> int:
    from .commands.serve import run

    return run(args)


def _serve_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--workers",
        type=int,
        default=None,
        help="check worker threads (default 1; two more answer the other queries)",
    )
    p.add_argument("--window", type=int, default=None, help="observations per obstacle (10)")
    p.add_argument(
        "--max-age",
        type=float,
        default=None,
        metavar="S",
        help="also drop observations older than the newest one by more than S seconds",
    )
    p.add_argument("--max-obstacles", type=int, default=None, help="tracked obstacles cap")
    p.add_argument(
        "--max-check-work",
        type=int,
        default=None,
        metavar="N",
        help="largest check, candidate pieces × obstacles (4194304; 0: no limit), else too_large",
    )
    p.add_argument(
        "--ttl", type=float, default=None, help="evict obstacles idle this long, s (0: never)"
    )
    p.add_argument(
        "--sync-timeout",
        type=float,
        default=None,
        metavar="S",
        help="how long one state sync round waits for the peers' replies (2)",
    )
    p.add_argument(
        "--sync-wait",
        type=float,
        default=None,
        metavar="S",
        help="retry a state sync no live peer completed for up to S s before serving (15)",
    )
    p.add_argument(
        "--max-wait",
        type=float,
        default=None,
        metavar="S",
        help="answer a query queued longer than S s overloaded, without computing it (5; 0: never)",
    )
    p.add_argument(
        "--hyper", default=None, metavar="FILE", help="service θ from `tubecast fit` (paper's)"
    )
    p.add_argument(
        "--hyper-mode",
        choices=("fixed", "fitted"),
        default=None,
        help="fixed θ, or refit each obstacle's θ to its window in the background (fixed)",
    )
    p.add_argument(
        "--prior-mean",
        choices=("zero", "window"),
        default=None,
        help="the GP's prior mean of position: the oldest observation's position in each "
        "window, so tubes do not depend on the frame's origin, or zero, the paper's (window)",
    )
    p.add_argument(
        "--calibration",
        choices=("online", "off"),
        default=None,
        help="learn θ, a noise scale and a per-horizon correction per category from the "
        "service's own scored predictions, or use the configured θ as they are (online)",
    )
    p.add_argument(
        "--cpu-latency",
        type=int,
        default=None,
        metavar="US",
        help="hold the CPUs' wake-up latency at ≤ US µs while serving (Linux PM QoS, "
        "/dev/cpu_dma_latency; 0: idle cores poll instead of halting; needs the device)",
    )
    p.add_argument("--log-level", default=None, help="python log level (default INFO)")
    p.add_argument(
        "--zenoh-log",
        default=None,
        help="also enable zenoh's own log at this level (info, debug, ...)",
    )


def _add_network(p: argparse.ArgumentParser, *, listens: bool = True) -> None:
    """The zenoh options; ``listens=False``: ``--listen`` is kept off the help (a command
    that only connects out refuses it, saying why)."""
    p.add_argument(
        "--connect",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="zenoh endpoint to connect to (repeatable), e.g. tcp/127.0.0.1:7447",
    )
    p.add_argument(
        "--listen",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="zenoh endpoint to listen on (repeatable)" if listens else argparse.SUPPRESS,
    )
    p.add_argument(
        "--mode", choices=("peer", "client", "router"), default=None, help="zenoh session mode"
    )
    p.add_argument(
        "--config",
        default=None,
        metavar="FILE",
        help="zenoh JSON5 config file (TLS, ACL, ... pass through)",
    )
    p.add_argument("--namespace", default=None, help="key-expression namespace (default tubecast)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="tubecast",
        description="Intent-aware GP trajectory tubes and exact collision checks over zenoh.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    p = sub.add_parser("serve", help="run the prediction service")
    _add_network(p)
    _serve_arguments(p)
    p.set_defaults(run=_serve, needs_service=True)

    p = sub.add_parser("demo", help="the paper's two scenarios end to end, with figures")
    p.add_argument("scenario", nargs="?", default="all", choices=("merging", "crossing", "all"))
    p.add_argument("--out", default="tubecast-demo", help="folder for the figures")
    p.add_argument("--json", action="store_true", help="print CheckResults as JSON")
    p.add_argument("--no-plot", action="store_true", help="skip the figures")
    p.set_defaults(run=_demo, needs_service=True)

    for name, model, reply in (
        ("check", "a CheckRequest", "result"),
        ("ingest", "an IngestRequest", "reply"),
    ):
        p = sub.add_parser(name, help=f"send {model} (JSON file or -) and print the {reply}")
        p.add_argument("file", help=f"JSON file holding {model}, or - for stdin")
        _add_network(p)
        p.add_argument(
            "--timeout",
            type=_at_least(float, 0.01, 3600.0),
            default=5.0,
            help="seconds per attempt (5)",
        )
        p.set_defaults(run=_command(f"queries.{name}"), needs_service=False)

    p = sub.add_parser("status", help="ask running services for their Status")
    _add_network(p)
    p.add_argument(
        "--timeout", type=_at_least(float, 0.01, 3600.0), default=2.0, help="seconds to wait (2)"
    )
    p.add_argument(
        "--wait",
        action="store_true",
        help="first wait up to --timeout for a replica's liveliness token",
    )
    p.add_argument(
        "--self",
        dest="self_check",
        action="store_true",
        help="health check: succeed only if the replica whose id `tubecast serve` wrote to "
        "$TUBECAST_ZID_FILE answers (network options default to the serve environment)",
    )
    p.set_defaults(run=_command("queries.status"), needs_service=False)

    p = sub.add_parser("loadtest", help="N agents × M obstacles against a service")
    _add_network(p, listens=False)
    p.add_argument("--agents", type=_at_least(int, 1), default=8, help="agent processes (8)")
    p.add_argument(
        "--obstacles", type=_at_least(int, 1, 4096), default=20, help="obstacles fed (20, ≤ 4096)"
    )
    p.add_argument(
        "--candidates", type=_at_least(int, 1, 64), default=2, help="trajectories per check (2)"
    )
    p.add_argument(
        "--rate",
        type=_at_least(float, 0.0),
        default=0.0,
        help="checks/s per agent (0: as fast as replies come)",
    )
    p.add_argument(
        "--duration",
        type=_at_least(float, 0.1, 600.0),
        default=20.0,
        help="seconds of load (≤ 600)",
    )
    p.add_argument(
        "--feed-rate",
        type=_at_least(float, 0.0),
        default=10.0,
        help="observations/s per obstacle (0: only the first window)",
    )
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.add_argument("--plot", default=None, metavar="PNG", help="latency histogram ([plot])")
    p.set_defaults(run=_command_module("loadtest"), needs_service=True)

    p = sub.add_parser("fit", help="fit class-level θ offline to a recording (JSON Lines)")
    p.add_argument("recording", help="JSON Lines file, one Observation message per line")
    p.add_argument("--out", default=None, help="write the θ file here (for serve --hyper)")
    p.add_argument("--window", type=int, default=10, help="observations per window (10)")
    p.add_argument("--step", type=int, default=None, help="rows between windows (= window)")
    p.add_argument("--max-speed", type=float, default=None, help="physical bound, m/s")
    p.add_argument("--max-accel", type=float, default=None, help="physical bound, m/s²")
    p.add_argument(
        "--prior-mean",
        choices=("zero", "window"),
        default="window",
        help="fit under this prior mean of position: the one the service will use (window)",
    )
    p.set_defaults(run=_command("fit.fit"), needs_service=True)

    p = sub.add_parser("router", help="a zenoh router in Python (where no zenohd is at hand)")
    _add_network(p)
    p.set_defaults(run=_command_module("commands.router"), needs_service=False)

    p = sub.add_parser("schema", help="write the JSON Schema of every message")
    p.add_argument("--out", default=None, help="folder to write into (default: print to stdout)")
    p.set_defaults(run=_schema, needs_service=False)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.needs_service:
        _need_service_extra(args.command)
    try:
        code = int(args.run(args))
        sys.stdout.flush()  # here, where a closed pipe is caught, not at exit
        return code
    except KeyboardInterrupt:  # Ctrl-C: sessions are closed by their context managers
        print(f"tubecast {args.command}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # the reader went away (`| head`): stop quietly, as cat does
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141
    except Exception as e:
        zenoh = sys.modules.get("zenoh")  # imported by every command that opens a session
        if zenoh is not None and isinstance(e, zenoh.ZError):
            # a busy port, a malformed endpoint, a missing config file: say so, no traceback
            from tubecast.client.config import zenoh_message

            print(f"tubecast {args.command}: zenoh: {zenoh_message(e)}", file=sys.stderr)
            return 1
        raise


if __name__ == "__main__":
    sys.exit(main())
