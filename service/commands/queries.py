"""``tubecast check``, ``ingest`` and ``status``: thin commands over ``tubecast.client``."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from typing import Any, TypeVar

from pydantic import BaseModel

from tubecast.schemas import CheckRequest, IngestRequest, TubecastError, codec
from tubecast.schemas.errors import TransportError

from ..settings import default, env

M = TypeVar("M", bound=BaseModel)
R = TypeVar("R")


def client_from(args: argparse.Namespace) -> Any:
    """A ``Client`` from a command's network options and ``--timeout``."""
    from tubecast.client import Client

    return Client(
        connect=args.connect,
        listen=args.listen,
        mode=args.mode or default("mode"),
        namespace=args.namespace or default("namespace"),
        timeout=args.timeout,
        config=args.config,
    )


def _failure(e: TubecastError) -> str:
    """An error reply as its wire code; a client-side failure (no reply) as its kind."""
    return f"{type(e).__name__ if isinstance(e, TransportError) else e.code}: {e.message}"


def _request(command: str, path: str, model: type[M]) -> M | None:
    """The JSON file (or ``-``, stdin) at ``path`` as ``model``; None, said, when it is not."""
    try:
        if path == "-":
            raw = sys.stdin.read()
        else:
            with open(path, encoding="utf-8") as f:
                raw = f.read()
    except (OSError, UnicodeDecodeError) as e:
        print(f"tubecast {command}: cannot read {path}: {e}", file=sys.stderr)
        return None
    name = "stdin" if path == "-" else path
    try:
        data = json.loads(raw)
    except ValueError as e:
        print(f"tubecast {command}: {name} is not JSON: {e}", file=sys.stderr)
        return None
    except RecursionError:  # the json module parses nesting by recursion
        print(f"tubecast {command}: {name} is nested too deeply to be a request", file=sys.stderr)
        return None
    try:
        request = codec.validate(model, data)
        codec.encode(request)  # a field it does not define may be too deep to send
        return request
    except TubecastError as e:
        print(f"tubecast {command}: {name}: {e.message}", file=sys.stderr)
        return None


def _send(
    command: str, args: argparse.Namespace, model: type[M], call: Callable[[Any, M], R]
) -> R | int:
    """``call(client, request)`` for the request in ``args.file``, or the exit code of its
    failure: 2 for a file that is not a ``model``, 1 for an error reply or no service."""
    request = _request(command, args.file, model)
    if request is None:
        return 2
    try:
        with client_from(args) as client:
            return call(client, request)
    except TubecastError as e:
        print(f"tubecast {command}: {_failure(e)}", file=sys.stderr)
        return 1


def check(args: argparse.Namespace) -> int:
    """Exit 0 with a result (read its ``safe``), 1 when the service answered an error or
    none answered, 2 when the request file is unreadable or not a ``CheckRequest``."""
    result = _send("check", args, CheckRequest, lambda c, r: c.check(r))
    if isinstance(result, int):
        return result
    print(result.model_dump_json(indent=2, exclude_none=True))
    return 0


def ingest(args: argparse.Namespace) -> int:
    """Exit 0 when every item was stored, 1 when some were rejected (listed) or the
    service failed, 2 when the file is unreadable or not an ``IngestRequest``."""
    reply = _send("ingest", args, IngestRequest, lambda c, r: c.ingest(r))
    if isinstance(reply, int):
        return reply
    print(reply.model_dump_json(indent=2, exclude_none=True))
    return 1 if reply.rejected else 0


def _self_network(args: argparse.Namespace) -> str | None:
    """For ``--self``: the replica id, and network options taken from the serve environment."""
    import os

    path = os.environ.get(env("zid_file"))
    if not path or not os.path.exists(path):
        return None
    if not args.connect and not args.config:
        import zenoh

        from tubecast.client.config import file_endpoints

        config = os.environ.get(env("config")) or None
        sets = file_endpoints(config)

        def endpoints(name: str) -> list[str]:
            return [e for e in os.environ.get(env(name), "").split(",") if e]

        # the endpoints serve chose: a config file's own win over the environment's
        connect = sets["connect"] if sets["connect"] is not None else endpoints("connect")
        listen = sets["listen"] if sets["listen"] is not None else endpoints("listen")
        args.connect = connect or [_loopback(e) for e in listen] or ["tcp/127.0.0.1:7447"]
        if config:  # the replica's own credentials (TLS certificate, login), without its listener
            conf = zenoh.Config.from_file(config)
            conf.insert_json5("listen/endpoints", "[]")
            args.config = conf
        args.mode = args.mode or "client"
    args.namespace = args.namespace or os.environ.get(env("namespace")) or None
    args.wait = True
    return open(path, encoding="utf-8").read().strip()


def _loopback(endpoint: str) -> str:
    """Where to reach a replica listening on ``endpoint`` from its own host: a wildcard
    address becomes localhost (the name a TLS certificate carries) or 127.0.0.1."""
    here = "localhost" if endpoint.startswith(("tls/", "quic/")) else "127.0.0.1"
    for anywhere in ("0.0.0.0", "[::]"):
        endpoint = endpoint.replace(f"/{anywhere}:", f"/{here}:")
    return endpoint


def pools_table(st: Any) -> str:
    """A ``Status``'s calibration pools as a text table (docs/calibration.md): per pool,
    whether calibrated, samples, per-axis coverage of μ ± 2σ at 0.5/1/2/3 s (nominal
    95.45 %), θ_f and τ, and the noise scale."""

    def pair(x: float, y: float, spec: str = ".3g") -> str:
        return f"{x:{spec}}/{y:{spec}}"

    horizons = ("0.5", "1", "2", "3")
    head = (
        f"{'pool':<16} {'calibrated':<10} {'samples':>7}  "
        + "  ".join(f"{'cover ' + h + ' s':>13}" for h in horizons)
        + f"  {'θ_f x/y':>13} {'τ x/y':>13} {'noise x/y':>15}"
    )
    lines = [f"calibration pools of replica {st.replica} ({st.calibration}):", head]
    for p in st.pools:
        cover = "  ".join(
            f"{pair(100 * p.coverage[h][0], 100 * p.coverage[h][1], '.1f') + ' %':>13}"
            if h in p.coverage
            else f"{'-':>13}"
            for h in horizons
        )
        tx, ty = p.theta.get("x", {}), p.theta.get("y", {})
        lines.append(
            f"{p.pool:<16} {'yes' if p.calibrated else 'no (cold)':<10} {p.samples:>7}  {cover}"
            f"  {pair(tx.get('theta_f', 0), ty.get('theta_f', 0)):>13}"
            f" {pair(tx.get('tau', 0), ty.get('tau', 0)):>13}"
            f" {pair(*p.noise_scale):>15}"
        )
    return "\n".join(lines)


def status(args: argparse.Namespace) -> int:
    me = _self_network(args) if args.self_check else None
    if args.self_check and me is None:
        print(f"tubecast status --self: no replica id file ({env('zid_file')})", file=sys.stderr)
        return 1
    try:
        with client_from(args) as client:
            if args.wait:
                import time

                deadline = time.monotonic() + args.timeout
                if not client.replicas:  # a line to say why nothing shows yet
                    print(
                        f"tubecast status: waiting up to {args.timeout:g} s for a replica",
                        file=sys.stderr,
                        flush=True,
                    )
                while not client.replicas and time.monotonic() < deadline:
                    time.sleep(0.05)
            found = client.status()
            live = client.replicas
    except TubecastError as e:
        print(f"tubecast status: {_failure(e)}", file=sys.stderr)
        return 1
    if me is not None:
        found = [s for s in found if s.replica == me]
        live = [z for z in live if z == me]
    print(json.dumps([s.model_dump(mode="json") for s in found], indent=2))
    if not found:
        print("tubecast status: no service answered", file=sys.stderr)
    # a hung replica keeps its token (until its lease ends) and answers nothing: name it
    # rather than leave it out of the list silently (also when it is the only one)
    silent = sorted(set(live) - {s.replica for s in found})
    for zid in silent:
        print(
            f"tubecast status: replica {zid} is alive (its token) but did not answer "
            f"within {args.timeout:g} s",
            file=sys.stderr,
        )
    for st in found:
        if st.pools:
            print(pools_table(st), file=sys.stderr)
    for st in found:  # serving, so healthy; but an operator should see it at a glance
        if not st.synced:
            print(
                f"tubecast status: replica {st.replica} has not synced its peers' state "
                "(synced: false): it refuses every check",
                file=sys.stderr,
            )
    return 1 if silent or not found else 0
