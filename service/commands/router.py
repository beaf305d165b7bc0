"""``tubecast router``: a zenoh router in a Python session, for places without ``zenohd``."""

from __future__ import annotations

import argparse
import json
import threading

import zenoh

from tubecast.client.config import DEFAULT_ENDPOINT, file_endpoints, zenoh_config

from . import signals


def run(args: argparse.Namespace) -> int:
    if args.mode not in (None, "router"):
        raise SystemExit(f"tubecast router: --mode {args.mode}: a router runs in router mode")
    # flags, then the config file's own endpoints, then loopback (other hosts on purpose only)
    own = file_endpoints(args.config)["listen"] is not None
    listen = args.listen or ([] if own else [DEFAULT_ENDPOINT])
    conf = zenoh_config(mode="router", listen=listen, connect=args.connect, config=args.config)
    done = threading.Event()
    signals.on_stop_signals(done.set)
    with zenoh.open(conf) as session:
        where = listen or json.loads(conf.get_json("listen/endpoints"))
        print(f"tubecast router: ready zid={session.info.zid()} listen={where}", flush=True)
        signals.wait(done)
    return 0
