"""The view's HTTP server: the page, the snapshot as JSON, and a stream of snapshots.

The standard library's threading HTTP server, on purpose: a view has a handful
of viewers, each stream is one thread that sleeps until the next snapshot, and
the service's image gains no web framework for it. Server-sent events carry
the snapshots one way, which is all the page needs, and reconnect by
themselves.
"""

from __future__ import annotations

import contextlib
import json
import logging
import threading
from collections.abc import Iterator
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any

from .page import LIMIT, render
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
        path, _, query = self.path.partition("?")
        bbox = parse_bbox(query)
        if path == "/":
            page = render(visible(watcher.current(), None))
            self._send(200, "text/html; charset=utf-8", page)
        elif path == "/state.json":
            snap = visible(watcher.current(), bbox)
            self._send(200, "application/json", json.dumps(snap).encode())
        elif path == "/events":
            self._stream(bbox)
        else:
            self._send(404, "text/plain; charset=utf-8", b"not found\n")

    def _send(self, code: int, kind: str, body: bytes) -> None:
        self.send_response(code)
        self.send_header("Content-Type", kind)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        self.end_headers()
        self.wfile.write(body)

    def _stream(self, bbox: tuple[float, float, float, float] | None) -> None:
        self.send_response(200)
        self.send_header("Content-Type", "text/event-stream")
        self.send_header("Cache-Control", "no-store")
        self.end_headers()
        watcher = self.server.watcher
        seen = -1
        try:
            while not watcher.stopped:
                snap = watcher.wait_newer(seen, KEEPALIVE_S)
                if snap["version"] == seen:
                    self.wfile.write(b": keepalive\n\n")
                else:
                    seen = snap["version"]
                    shown = visible(snap, bbox)
                    data = json.dumps(shown, separators=(",", ":"))
                    self.wfile.write(f"data: {data}\n\n".encode())
                self.wfile.flush()
        except (BrokenPipeError, ConnectionResetError):  # the viewer went away
            return


def visible(
    snapshot: dict[str, Any], bbox: tuple[float, float, float, float] | None, limit: int = LIMIT
) -> dict[str, Any]:
    """``snapshot`` with only the obstacles whose tube, over the horizon, reaches into
    ``bbox`` (x0, y0, x1, y1; None: anywhere), at most ``limit`` of them; ``hidden``
    counts the others. A viewer at 1,000 obstacles receives what it can see."""
    shown: list[dict[str, Any]] = []
    hidden = 0
    for o in snapshot.get("obstacles", []):
        if bbox is not None and not _reaches(o["samples"], bbox):
            hidden += 1
        elif len(shown) < limit:
            shown.append(o)
        else:
            hidden += 1
    return {**snapshot, "obstacles": shown, "hidden": hidden}


def _reaches(samples: list[list[float]], bbox: tuple[float, float, float, float]) -> bool:
    x0, y0, x1, y1 = bbox
    return any(
        x - 2 * sx <= x1 and x + 2 * sx >= x0 and y - 2 * sy <= y1 and y + 2 * sy >= y0
        for _, x, y, sx, sy in samples
    )


def parse_bbox(query: str) -> tuple[float, float, float, float] | None:
    """``bbox=x0,y0,x1,y1`` of a request's query string; None when absent or malformed."""
    for part in query.split("&"):
        name, _, value = part.partition("=")
        if name == "bbox":
            try:
                x0, y0, x1, y1 = (float(v) for v in value.split(","))
            except ValueError:
                return None
            if all(v == v and abs(v) != float("inf") for v in (x0, y0, x1, y1)):
                return (min(x0, x1), min(y0, y1), max(x0, x1), max(y0, y1))
    return None


def bind(host: str, port: int) -> ViewServer:
    """The view's server bound on ``host:port``; set its ``watcher``, then
    ``serve_forever``."""
    return ViewServer((host, port), Handler)


@contextlib.contextmanager
def serving(http: ViewServer, client: Any, horizon: float, interval: float) -> Iterator[str]:
    """Watch the replicas through ``client`` and serve the page on ``http`` until the block
    ends; yields the page's URL, which it also prints (what scripts wait for)."""
    watcher = Watcher(client, horizon=horizon, interval=interval)
    http.watcher = watcher
    watcher.start()
    threading.Thread(target=http.serve_forever, name="tubecast-view-http", daemon=True).start()
    host, port = str(http.server_address[0]), int(http.server_address[1])
    url = f"http://{host}:{port}/"
    print(f"tubecast view: {url}", flush=True)
    try:
        yield url
    finally:
        http.shutdown()
        http.server_close()
        watcher.stop()
