"""Thread-safe counters and bounded latency reservoirs for ``Status``."""

from __future__ import annotations

import bisect
import threading
import time
from collections import Counter, deque

import numpy as np

CHECK_STAGES = ("wait", "decode", "check", "encode", "reply")
"""Where a check's time goes in the service, in order: waiting in the lane (for a
worker to wake up or finish earlier checks), decoding the request, the check
itself, encoding the result, handing the reply to zenoh."""


BUCKETS = (1e-4, 2.5e-4, 5e-4, 1e-3, 2.5e-3, 5e-3, 1e-2, 2.5e-2, 5e-2, 0.1, 0.25, 0.5, 1.0, 5.0)
"""Upper bounds (s) of the duration histograms' buckets; one more bucket takes the rest."""


class Metrics:
    """Monotonic counters, the last ``window`` samples of each named duration, and a
    histogram of every sample since the start (for Prometheus)."""

    def __init__(self, window: int = 4096) -> None:
        self._lock = threading.Lock()
        self._counters: Counter[str] = Counter()
        self._window = window
        self._samples: dict[str, deque[float]] = {}
        self._buckets: dict[str, list[int]] = {}
        self._sums: dict[str, float] = {}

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
                    self._buckets[name] = [0] * (len(BUCKETS) + 1)
                samples.append(value)
                self._buckets[name][bisect.bisect_left(BUCKETS, value)] += 1
                self._sums[name] = self._sums.get(name, 0.0) + value

    def histograms(self) -> dict[str, tuple[list[tuple[str, int]], float]]:
        """Per duration: cumulative ``(upper bound, count)`` buckets ending with ``+Inf``,
        and the sum of every sample, s (Prometheus's histogram)."""
        with self._lock:
            held = {name: (list(b), self._sums[name]) for name, b in self._buckets.items()}
        out: dict[str, tuple[list[tuple[str, int]], float]] = {}
        for name, (counts, total) in held.items():
            bounds = [repr(b) for b in BUCKETS] + ["+Inf"]
            running, cumulative = 0, []
            for bound, n in zip(bounds, counts, strict=True):
                running += n
                cumulative.append((bound, running))
            out[name] = (cumulative, total)
        return out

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
