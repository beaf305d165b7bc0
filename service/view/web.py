"""The view's HTTP server: the page, the snapshot as JSON, and a stream of snapshots.

The standard library's threading HTTP server, on purpose: a view has a handful
of viewers, each stream is one thread that sleeps until the next snapshot, and
the service's image gains no web framework for it. Server-sent events carry
the snapshots one way, which is all the page needs, and reconnect by
themselves.
"""

from __future__ import annotations

import json
import logging
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any

from .page import render
from .watch import Watcher

log = logging.getLogger("tubecast.view")

KEEPALIVE_S = 15.0
"""A stream with no new snapshot for this long gets a comment line (proxies close idle ones)."""


class ViewServer(ThreadingHTTPServer):
    """Bound at construction; serves ``watcher``'s snapshots once ``serve_forever`` runs."""

    daemon_threads = True  # open streams do not hold the process at exit
    watcher: Watcher


class Handler(BaseHTTPRequestHandler):
    server_version = "tubecast-view"
    server: ViewServer

    def log_message(self, format: str, *args: Any) -> None:
        log.debug("%s " + format, self.address_string(), *args)

    def do_GET(self) -> None:
        watcher = self.server.watcher
        path = self.path.split("?", 1)[0]
        if path == "/":
            page = render({"version": watcher.version, **watcher.snapshot})
            self._send(200, "text/html; charset=utf-8", page)
        elif path == "/state.json":
            body = json.dumps({"version": watcher.version, **watcher.snapshot}).encode()
            self._send(200, "application/json", body)
        elif path == "/events":
            self._stream()
        else:
            self._send(404, "text/plain; charset=utf-8", b"not found\n")

    def _send(self, code: int, kind: str, body: bytes) -> None:
        self.send_response(code)
        self.send_header("Content-Type", kind)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        self.end_headers()
        self.wfile.write(body)

    def _stream(self) -> None:
        self.send_response(200)
        self.send_header("Content-Type", "text/event-stream")
        self.send_header("Cache-Control", "no-store")
        self.end_headers()
        watcher = self.server.watcher
        seen = -1
        try:
            while not watcher.stopped:
                version, snap = watcher.wait_newer(seen, KEEPALIVE_S)
                if version == seen:
                    self.wfile.write(b": keepalive\n\n")
                else:
                    seen = version
                    data = json.dumps({"version": version, **snap}, separators=(",", ":"))
                    self.wfile.write(f"data: {data}\n\n".encode())
                self.wfile.flush()
        except (BrokenPipeError, ConnectionResetError):  # the viewer went away
            return


def bind(host: str, port: int) -> ViewServer:
    """The view's server bound on ``host:port``; set its ``watcher``, then
    ``serve_forever``."""
    return ViewServer((host, port), Handler)
