"""Prometheus metrics of one service instance (its own registry, so apps never collide)."""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram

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
        self.bus_dropped = Gauge(
            "eamp_strategy_bus_dropped",
            "Bus messages dropped as malformed or of another schema, over every key this "
            "service subscribes to (0 without the bus)",
            registry=self.registry,
        )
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
