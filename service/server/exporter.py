"""Prometheus metrics of one replica, served over HTTP (``serve --metrics-port``).

Every scrape reads the replica's ``Status`` and its lanes, so the figures are
those the ``status`` key answers with, named the Prometheus way
(docs/configuration.md, docs/reliability.md#metrics). Nothing is computed on the
query path beyond the histogram buckets ``Metrics.observe`` already counts.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import TYPE_CHECKING, Any

from prometheus_client import CollectorRegistry, start_http_server
from prometheus_client.core import (
    CounterMetricFamily,
    GaugeMetricFamily,
    HistogramMetricFamily,
    Metric,
)

if TYPE_CHECKING:
    from .lifecycle import Server

PREFIX = "tubecast"

OUTCOMES = {
    "observations": ("accepted", "duplicate", "rejected", "ignored_fields"),
    "intentions": ("accepted", "superseded", "rejected", "clock_ahead", "ignored_fields"),
}
"""Counters of ``Status`` that become one family with an ``outcome`` label."""


class StatusCollector:
    """A Prometheus collector over one ``Server``, read at every scrape; before a server
    is attached it reports ``tubecast_up 0`` only."""

    def __init__(self, server: Server | None = None) -> None:
        self.server = server

    def describe(self) -> list[Metric]:
        return []  # the families depend on the counters present; collected each scrape

    def collect(self) -> Iterator[Metric]:
        server = self.server
        up = GaugeMetricFamily(f"{PREFIX}_up", "1 once the replica serves, else 0.")
        up.add_metric([], float(server is not None))
        yield up
        if server is None:
            return
        status = server.status()
        counters = dict(status.counters)
        labels = ["replica"]
        me = [status.replica]

        def counter(name: str, doc: str, value: float) -> CounterMetricFamily:
            family = CounterMetricFamily(f"{PREFIX}_{name}", doc, labels=labels)
            family.add_metric(me, value)
            return family

        def gauge(name: str, doc: str, value: float) -> GaugeMetricFamily:
            family = GaugeMetricFamily(f"{PREFIX}_{name}", doc, labels=labels)
            family.add_metric(me, value)
            return family

        yield counter("checks", "Checks answered.", counters.pop("checks", 0))
        yield counter(
            "check_pairs", "Candidate × obstacle pairs checked.", counters.pop("checks.pairs", 0)
        )
        yield counter("tubes", "Tubes answered.", counters.pop("tubes", 0))
        for kind, outcomes in OUTCOMES.items():
            family = CounterMetricFamily(
                f"{PREFIX}_{kind}", f"{kind.capitalize()} by outcome.", labels=[*labels, "outcome"]
            )
            for outcome in outcomes:
                family.add_metric([*me, outcome], counters.pop(f"{kind}.{outcome}", 0))
            yield family
        errors = CounterMetricFamily(
            f"{PREFIX}_errors", "Error replies by code.", labels=[*labels, "code"]
        )
        for key in sorted(k for k in counters if k.startswith("errors.")):
            errors.add_metric([*me, key.split(".", 1)[1]], counters.pop(key))
        yield errors
        yield counter("evictions", "Obstacles evicted by the TTL.", counters.pop("evictions", 0))
        counters.pop("evictions.ttl", None)  # the same count, under its older name
        yield counter(
            "obstacles_refused",
            "Writes of new obstacles the obstacle cap refused.",
            counters.pop("obstacles.refused", 0),
        )
        yield gauge("obstacles", "Obstacles tracked.", status.obstacles)
        yield gauge("synced", "1 once a state sync completed, else 0.", float(status.synced))
        yield gauge("uptime_seconds", "Seconds since the replica started.", status.uptime_s)
        depth = GaugeMetricFamily(
            f"{PREFIX}_lane_depth", "Queries waiting in each lane.", labels=[*labels, "lane"]
        )
        for lane, size in server.lanes.depths().items():
            depth.add_metric([*me, lane], size)
        yield depth
        yield from self._stages(server, me)
        yield from self._pools(status, me)
        rest = CounterMetricFamily(
            f"{PREFIX}_events", "Every other Status counter, by name.", labels=[*labels, "name"]
        )
        for key in sorted(counters):
            rest.add_metric([*me, key], counters[key])
        yield rest

    def _stages(self, server: Server, me: list[str]) -> Iterator[Metric]:
        family = HistogramMetricFamily(
            f"{PREFIX}_check_stage_seconds",
            "Where a check's time goes in the service, by stage (seconds).",
            labels=["replica", "stage"],
        )
        for stage, (buckets, total) in server.metrics.histograms().items():
            family.add_metric([*me, stage], buckets, total)
        yield family

    def _pools(self, status: Any, me: list[str]) -> Iterator[Metric]:
        labels = ["replica", "pool"]
        calibrated = GaugeMetricFamily(
            f"{PREFIX}_pool_calibrated",
            "1 when a calibration pool's own parameters are in use.",
            labels=labels,
        )
        samples = GaugeMetricFamily(
            f"{PREFIX}_pool_samples", "Scored prediction windows a pool holds.", labels=labels
        )
        coverage = GaugeMetricFamily(
            f"{PREFIX}_pool_coverage",
            "Per-axis coverage of mu ± 2 sigma (nominal 0.9545), by horizon in seconds.",
            labels=[*labels, "horizon", "axis"],
        )
        noise = GaugeMetricFamily(
            f"{PREFIX}_pool_noise_scale",
            "Factor on the declared measurement variances.",
            labels=[*labels, "axis"],
        )
        for pool in status.pools:
            who = [*me, pool.pool]
            calibrated.add_metric(who, float(pool.calibrated))
            samples.add_metric(who, pool.samples)
            for horizon, pair in sorted(pool.coverage.items(), key=lambda kv: float(kv[0])):
                for axis, value in zip(("x", "y"), pair, strict=True):
                    coverage.add_metric([*who, horizon, axis], value)
            for axis, value in zip(("x", "y"), pool.noise_scale, strict=True):
                noise.add_metric([*who, axis], value)
        yield from (calibrated, samples, coverage, noise)


class Exporter:
    """The HTTP endpoint of one replica's metrics, bound at once (a taken port fails
    before anything else starts), serving a server once ``attach`` names it."""

    def __init__(self, port: int, host: str = "127.0.0.1") -> None:
        self.collector = StatusCollector()
        self.registry = CollectorRegistry(auto_describe=False)
        self.registry.register(self.collector)
        self._http, self._thread = start_http_server(port, host, registry=self.registry)
        self.port = int(self._http.server_address[1])
        """The port bound (the one asked for, or the system's pick for 0)."""
        self.host = host

    def attach(self, server: Server) -> None:
        """Report ``server`` from the next scrape on."""
        self.collector.server = server

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}/metrics"

    def stop(self) -> None:
        self._http.shutdown()
        self._http.server_close()
        self._thread.join(5.0)


__all__ = ["Exporter", "StatusCollector"]
