"""Prometheus metrics of one service instance (its own registry, so apps never collide)."""

from __future__ import annotations

from collections.abc import Callable, Iterator

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram
from prometheus_client.core import GaugeMetricFamily
from prometheus_client.registry import Collector

LATENCY_BUCKETS_S = (
    0.001,
    0.0025,
    0.005,
    0.01,
    0.025,
    0.05,
    0.1,
    0.25,
    0.5,
    1.0,
    2.5,
    5.0,
    10.0,
    30.0,
    60.0,
)


class BusDrops(Collector):
    """``eamp_strategy_bus_dropped{topic}``: read from the bus's drop counter at each scrape
    (every key the service reads is there from 0; none without the bus)."""

    def __init__(self) -> None:
        self.source: Callable[[], dict[str, int]] = dict

    def collect(self) -> Iterator[GaugeMetricFamily]:
        family = GaugeMetricFamily(
            "eamp_strategy_bus_dropped",
            "Bus messages dropped as malformed or of another schema, per key this service "
            "subscribes to or answers queries on",
            labels=["topic"],
        )
        for topic, n in self.source().items():
            family.add_metric([topic], float(n))
        yield family


class StrategyMetrics:
    def __init__(self) -> None:
        self.registry = CollectorRegistry(auto_describe=True)
        self.requests = Counter(
            "eamp_strategy_requests",
            "Strategy requests by backend asked, source (rest|bus|query) and outcome",
            ["backend", "source", "outcome"],
            registry=self.registry,
        )
        self.latency = Histogram(
            "eamp_strategy_backend_latency_seconds",
            "Wall time of one backend answer",
            ["backend"],
            buckets=LATENCY_BUCKETS_S,
            registry=self.registry,
        )
        self.errors = Counter(
            "eamp_strategy_errors",
            "Backend failures by backend and kind",
            ["backend", "kind"],
            registry=self.registry,
        )
        self.fallbacks = Counter(
            "eamp_strategy_fallbacks",
            "Answers given by the fallback policy",
            ["from_backend", "to"],
            registry=self.registry,
        )
        self.rejected = Counter(
            "eamp_strategy_rejected",
            "Requests refused for their input, by source (rest|query|bus) and reason "
            "(request: fields; image: the picture; backend: an unknown or unloaded one)",
            ["source", "reason"],
            registry=self.registry,
        )
        self.bus_dropped = BusDrops()
        self.registry.register(self.bus_dropped)
        self.decisions = Counter(
            "eamp_strategy_bus_decisions",
            "StrategyDecision messages published on the bus",
            registry=self.registry,
        )
        self.loaded = Gauge(
            "eamp_strategy_backend_loaded",
            "1 when the backend is loaded",
            ["backend"],
            registry=self.registry,
        )
