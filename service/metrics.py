"""Thread-safe counters and bounded latency reservoirs for ``Status``."""

from __future__ import annotations

import threading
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
