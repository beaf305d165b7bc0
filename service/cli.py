"""``tubecast`` command line (docs/cli.md). Heavy imports happen inside each command."""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Callable, Sequence
from importlib import util
from typing import Any

from .settings import BY_NAME, SERVE, SETTINGS, Setting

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


def _help(s: Setting) -> str:
    """A setting's help line, with its default and environment variable."""
    if s.default is None and s.shown is None:
        return f"{s.help} (${s.variable})"
    return f"{s.help} (default {s.default_text.strip('`')}; ${s.variable})"


def _serve_arguments(p: argparse.ArgumentParser) -> None:
    """``serve``'s own options, from the settings table."""
    for s in SETTINGS:
        if s.group != SERVE or not s.flag:
            continue
        kw: dict[str, Any] = {"default": None, "help": _help(s)}
        if s.choices is not None:
            kw["choices"] = s.choices
        elif s.kind is not str:
            kw["type"] = s.kind
        if s.metavar is not None:
            kw["metavar"] = s.metavar
        p.add_argument(s.option, **kw)


def _add_network(p: argparse.ArgumentParser, *, listens: bool = True) -> None:
    """The zenoh options; ``listens=False``: ``--listen`` is kept off the help (a command
    that only connects out refuses it, saying why)."""
    for name in ("connect", "listen"):
        s = BY_NAME[name]
        shown = listens or name != "listen"
        p.add_argument(
            s.option,
            action="append",
            default=[],
            metavar=s.metavar,
            help=s.help if shown else argparse.SUPPRESS,
        )
    mode, config, namespace = BY_NAME["mode"], BY_NAME["config"], BY_NAME["namespace"]
    p.add_argument(mode.option, choices=mode.choices, default=None, help=mode.help)
    p.add_argument(config.option, default=None, metavar=config.metavar, help=config.help)
    p.add_argument(
        namespace.option, default=None, help=f"{namespace.help} (default {namespace.default})"
    )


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
    p.add_argument(
        "--view",
        action="store_true",
        help="also serve tubecast view on the scenarios, until Ctrl-C",
    )
    p.add_argument(
        "--view-port", type=_at_least(int, 0, 65535), default=8040, help="the view's port (8040)"
    )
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

    p = sub.add_parser("view", help="a live web view of the replicas' tubes and pools")
    _add_network(p)
    p.add_argument("--port", type=_at_least(int, 0, 65535), default=8040, help="HTTP port (8040)")
    p.add_argument(
        "--host", default="127.0.0.1", help="HTTP address to listen on (default 127.0.0.1)"
    )
    p.add_argument(
        "--horizon", type=_at_least(float, 0.1, 600.0), default=3.0, help="seconds drawn (3)"
    )
    p.add_argument(
        "--interval", type=_at_least(float, 0.05, 60.0), default=0.5, help="seconds between looks"
    )
    p.add_argument(
        "--timeout", type=_at_least(float, 0.01, 3600.0), default=2.0, help="query timeout (2)"
    )
    p.set_defaults(run=_command("view.run"), needs_service=False)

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
