"""The view's snapshot of the replicas: tubes sampled over a horizon, and the pools."""

from __future__ import annotations

import logging
import threading
import time
from typing import Any

import numpy as np

from tubecast.schemas import Keys, Tube, TubecastError, codec

log = logging.getLogger("tubecast.view")

SAMPLES = 9
"""Times a tube is sampled at over the horizon (its newest observation first)."""


def sample(tube: Tube, horizon: float, n: int = SAMPLES) -> list[list[float]]:
    """``[t, μx, μy, σx, σy]`` at ``n`` times from the tube's ``as_of`` to ``as_of +
    horizon`` (clipped to its last breakpoint), from its exact pieces."""
    b = np.asarray(tube.breakpoints, dtype=float)
    ts = np.linspace(tube.as_of, min(tube.as_of + horizon, b[-1]), n)
    piece = np.clip(np.searchsorted(b, ts, side="right") - 1, 0, len(b) - 2)
    local = ts - b[piece]
    out = [ts]
    for name in ("mean_x", "mean_y", "var_x", "var_y"):
        c = np.asarray(getattr(tube, name), dtype=float)  # (k + 1, pieces), highest first
        values = np.zeros_like(ts)
        for row in c:
            values = values * local + row[piece]
        out.append(np.sqrt(np.maximum(values, 0.0)) if name.startswith("var") else values)
    return [[round(float(v), 4) for v in col] for col in np.array(out).T]


class Watcher:
    """Polls the replicas every ``interval`` s on a thread of its own until ``stop``.

    ``snapshot`` is the latest view as plain data; ``version`` grows with each new one.
    """

    def __init__(self, client: Any, horizon: float = 3.0, interval: float = 0.5) -> None:
        self.client = client
        self.keys = Keys(client.keys.namespace)
        self.horizon = horizon
        self.interval = interval
        self.version = 0
        self.snapshot: dict[str, Any] = {"obstacles": [], "pools": [], "replicas": 0}
        self.changed = threading.Condition()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="tubecast-view", daemon=True)

    def start(self) -> None:
        self._thread.start()

    @property
    def stopped(self) -> bool:
        return self._stop.is_set()

    def stop(self) -> None:
        self._stop.set()
        with self.changed:
            self.changed.notify_all()
        self._thread.join(5.0)

    def poll(self) -> dict[str, Any]:
        """One look at the replicas: every tracked obstacle's tube and each pool."""
        tubes: dict[str, Tube] = {}
        key = f"{self.keys.all_tubes}?kappa=2"
        for reply in self.client.session.get(key, timeout=self.client.timeout):
            if reply.ok is None:
                continue  # an obstacle with an intention only, say: nothing to draw
            try:
                tube = codec.decode_reply(Tube, reply.ok.payload.to_bytes())
            except TubecastError as e:
                log.warning("a tube reply did not decode: %s", e)
                continue
            held = tubes.get(tube.obstacle)
            if held is None or tube.version > held.version:  # several replicas answer
                tubes[tube.obstacle] = tube
        statuses = self.client.status()
        pools: dict[str, Any] = {}
        for st in statuses:
            for p in st.pools:
                pools.setdefault(p.pool, p.model_dump(mode="json"))
        obstacles = [
            {
                "id": t.obstacle,
                "version": t.version,
                "as_of": t.as_of,
                "category": (t.calibration.pool if t.calibration is not None else None),
                "samples": sample(t, self.horizon),
            }
            for t in sorted(tubes.values(), key=lambda t: t.obstacle)
        ]
        return {
            "obstacles": obstacles,
            "pools": list(pools.values()),
            "replicas": len(statuses),
            "horizon": self.horizon,
            "at": time.time(),
        }

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                snap = self.poll()
            except Exception as e:  # a replica gone meanwhile: the next poll tries again
                log.warning("view poll failed: %s", e)
                snap = None
            if snap is not None:
                with self.changed:
                    self.snapshot = snap
                    self.version += 1
                    self.changed.notify_all()
            self._stop.wait(self.interval)

    def wait_newer(self, version: int, timeout: float) -> tuple[int, dict[str, Any]]:
        """The snapshot once its version passes ``version`` (or after ``timeout``)."""
        with self.changed:
            self.changed.wait_for(
                lambda: self.version > version or self._stop.is_set(), timeout=timeout
            )
            return self.version, self.snapshot
