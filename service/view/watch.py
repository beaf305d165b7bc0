"""The view's snapshot of the replicas: tubes sampled over a horizon, and the pools."""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from typing import Any

import msgpack
import numpy as np

from tubecast.schemas import CheckRequest, CheckResult, Keys, Tube, TubecastError, codec

log = logging.getLogger("tubecast.view")

SAMPLES = 9
"""Times a tube is sampled at over the horizon (its newest observation first)."""
PATH_SAMPLES = 48
"""Times a checked candidate is sampled at over its domain."""
RECENT_CHECKS = 12
"""Checks the view keeps (the newest)."""


def horner(coef: np.ndarray, breakpoints: np.ndarray, ts: np.ndarray) -> np.ndarray:
    """PPoly-layout ``coef`` (k + 1, pieces), highest power first, at times ``ts``."""
    piece = np.clip(np.searchsorted(breakpoints, ts, side="right") - 1, 0, len(breakpoints) - 2)
    local = ts - breakpoints[piece]
    values = np.zeros_like(ts)
    for row in coef:
        values = values * local + row[piece]
    return values


def checked(request: CheckRequest, result: CheckResult, at: float) -> list[dict[str, Any]]:
    """Each candidate of a published check: sampled ``[t, x, y]``, safe or not, and where
    it collides (the union of its obstacles' intervals)."""
    from ..core.trajectory import from_model

    out = []
    for j, (traj, res) in enumerate(zip(request.trajectories, result.results, strict=True)):
        path = from_model(traj, j)
        ts = np.linspace(path.t0, path.t1, PATH_SAMPLES)
        x = horner(path.coef[0], path.breakpoints, ts)
        y = horner(path.coef[1], path.breakpoints, ts)
        intervals = sorted(tuple(i) for o in res.obstacles for i in o.intervals)
        out.append(
            {
                "trajectory": res.trajectory,
                "safe": res.safe,
                "first_collision": res.first_collision,
                "min_distance": res.min_distance,
                "intervals": [list(i) for i in intervals],
                "points": [[round(float(v), 4) for v in p] for p in zip(ts, x, y, strict=True)],
                "at": at,
            }
        )
    return out


def sample(tube: Tube, horizon: float, n: int = SAMPLES) -> list[list[float]]:
    """``[t, μx, μy, σx, σy]`` at ``n`` times from the tube's ``as_of`` to ``as_of +
    horizon`` (clipped to its last breakpoint), from its exact pieces."""
    b = np.asarray(tube.breakpoints, dtype=float)
    ts = np.linspace(tube.as_of, min(tube.as_of + horizon, b[-1]), n)
    out = [ts]
    for name in ("mean_x", "mean_y", "var_x", "var_y"):
        values = horner(np.asarray(getattr(tube, name), dtype=float), b, ts)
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
        self.snapshot: dict[str, Any] = {"obstacles": [], "pools": [], "replicas": 0, "checks": []}
        self.checks: deque[dict[str, Any]] = deque(maxlen=RECENT_CHECKS)
        self._checks_lock = threading.Lock()  # zenoh's thread appends, the poll copies
        self._subscriber: Any = None
        self.changed = threading.Condition()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="tubecast-view", daemon=True)

    def start(self) -> None:
        self._subscriber = self.client.session.declare_subscriber(self.keys.checks, self._on_check)
        self._thread.start()

    def _on_check(self, sample: Any) -> None:
        """A check a replica published (``serve --publish-checks``)."""
        try:
            data = msgpack.unpackb(sample.payload.to_bytes(), raw=False)
            request = codec.decode(CheckRequest, data["request"], data["request_encoding"])
            result = codec.decode_reply(CheckResult, data["result"], data["result_encoding"])
            entries = checked(request, result, float(data.get("at", time.time())))
        except Exception as e:  # a malformed or foreign sample: the view goes on
            log.warning("ignored a published check: %s", e)
            return
        with self._checks_lock:
            self.checks.append({"replica": str(data.get("replica")), "candidates": entries})

    @property
    def stopped(self) -> bool:
        return self._stop.is_set()

    def stop(self) -> None:
        self._stop.set()
        if self._subscriber is not None:
            self._subscriber.undeclare()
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
            "checks": self._recent(),
            "horizon": self.horizon,
            "at": time.time(),
        }

    def _recent(self) -> list[dict[str, Any]]:
        with self._checks_lock:
            return list(self.checks)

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

    def current(self) -> dict[str, Any]:
        """The latest snapshot with its ``version``, taken together."""
        with self.changed:
            return {"version": self.version, **self.snapshot}

    def wait_newer(self, version: int, timeout: float) -> dict[str, Any]:
        """``current()`` once its version passes ``version`` (or after ``timeout``)."""
        with self.changed:
            self.changed.wait_for(
                lambda: self.version > version or self._stop.is_set(), timeout=timeout
            )
            return self.current()  # the condition's lock is an RLock
