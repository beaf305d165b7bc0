"""Thread-safe counters and a bounded latency reservoir for ``Status``."""

from __future__ import annotations

import threading
from collections import Counter, deque

import numpy as np


class Metrics:
    """Monotonic counters plus the last ``window`` check latencies (bounded memory)."""

    def __init__(self, window: int = 4096) -> None:
        self._lock = threading.Lock()
        self._counters: Counter[str] = Counter()
        self._latency: deque[float] = deque(maxlen=window)

    def inc(self, name: str, by: int = 1) -> None:
        with self._lock:
            self._counters[name] += by

    def observe_latency(self, seconds: float) -> None:
        with self._lock:
            self._latency.append(seconds)

    def counters(self) -> dict[str, int]:
        with self._lock:
            return dict(self._counters)

    def latency_ms(self) -> dict[str, float]:
        with self._lock:
            values = np.array(self._latency, dtype=float)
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
