"""Thread-safe counters and bounded latency reservoirs for ``Status``."""

from __future__ import annotations

import threading
import time
from collections import Counter, deque

import numpy as np

CHECK_STAGES = ("wait", "decode", "check", "encode", "reply")
"""Where a check's time goes in the service, in order: waiting in the lane (for a
worker to wake up or finish earlier checks), decoding the request, the check
itself, encoding the result, handing the reply to zenoh."""


class Metrics:
    """Monotonic counters plus the last ``window`` samples of each named duration."""

    def __init__(self, window: int = 4096) -> None:
        self._lock = threading.Lock()
        self._counters: Counter[str] = Counter()
        self._window = window
        self._samples: dict[str, deque[float]] = {}

    def inc(self, name: str, by: int = 1) -> None:
        with self._lock:
            self._counters[name] += by

    def observe(self, **seconds: float) -> None:
        """One sample per named duration, in seconds (one lock for all of them)."""
        with self._lock:
            for name, value in seconds.items():
                samples = self._samples.get(name)
                if samples is None:
                    samples = self._samples[name] = deque(maxlen=self._window)
                samples.append(value)

    def counters(self) -> dict[str, int]:
        with self._lock:
            return dict(self._counters)

    def summary_ms(self, name: str) -> dict[str, float]:
        """p50, p95, p99, max and the sample count of duration ``name``, ms ({} before any)."""
        with self._lock:
            values = np.array(self._samples.get(name, ()), dtype=float)
        if values.size == 0:
            return {}
        p50, p95, p99 = np.percentile(values, [50, 95, 99]) * 1e3
        return {
            "p50": float(p50),
            "p95": float(p95),
            "p99": float(p99),
            "max": float(values.max() * 1e3),
            "n": float(values.size),
        }


class Throttle:
    """At most one log line per ``every`` seconds per topic (a broken sensor at 100 Hz
    would write 100 a second); says how many it held back."""

    def __init__(self, every: float) -> None:
        self.every = every
        self._lock = threading.Lock()
        self._last: dict[str, float] = {}
        self._held: Counter[str] = Counter()

    def __call__(self, topic: str) -> str | None:
        """None to stay quiet; else a suffix for the line ("" or " (+N like it …)")."""
        now = time.monotonic()
        with self._lock:
            last = self._last.get(topic)
            if last is not None and now - last < self.every:
                self._held[topic] += 1
                return None
            self._last[topic] = now
            held = self._held.pop(topic, 0)
        return f" (+{held} like it in the last {now - last:.0f} s)" if held and last else ""
