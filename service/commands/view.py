"""``tubecast view``: serve the live web view until SIGTERM/SIGINT (docs/cli.md#view)."""

from __future__ import annotations

import argparse
import logging
import threading

from . import signals
from .queries import client_from

log = logging.getLogger("tubecast.view")


def run(args: argparse.Namespace) -> int:
    from ..view.web import bind, serving

    logging.basicConfig(level="INFO", format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        http = bind(args.host, args.port)  # before zenoh opens: a taken port fails at once
    except OSError as e:
        raise SystemExit(f"tubecast view: {args.host}:{args.port}: {e}") from None
    done = threading.Event()
    signals.on_stop_signals(done.set)
    with client_from(args) as client, serving(http, client, args.horizon, args.interval):
        signals.wait(done)
    return 0
