"""``tubecast router``: a zenoh router in a Python session, for places without ``zenohd``."""

from __future__ import annotations

import argparse
import signal
import threading

import zenoh

from tubecast.client.config import DEFAULT_ENDPOINT, zenoh_config


def run(args: argparse.Namespace) -> int:
    listen = args.listen or [DEFAULT_ENDPOINT]  # loopback: other hosts are named on purpose
    conf = zenoh_config(mode="router", listen=listen, connect=args.connect, config=args.config)
    done = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: done.set())
    with zenoh.open(conf) as session:
        print(f"tubecast router: ready zid={session.info.zid()} listen={listen}", flush=True)
        done.wait()
    return 0
