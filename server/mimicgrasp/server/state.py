"""What the app holds while it runs (``app.state.mimicgrasp``): settings, policies, the one
response cache, the single flight, admission control and the Prometheus figures."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import anyio
from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram
from prometheus_client.core import CounterMetricFamily
from prometheus_client.registry import Collector

from mimicgrasp.core.rollout import RolloutResult

from . import protocol
from .cache import ResponseCache, SingleFlight
from .meshstore import MeshStore
from .service import PolicyRegistry
from .settings import Settings

STATIC = Path(__file__).parent / "static"


class Gate:
    """Admission control: ``limit`` rollouts at once, ``queue`` more waiting, the rest refused."""

    def __init__(self, limit: int, queue: int) -> None:
        self.limiter = anyio.CapacityLimiter(limit)
        self.capacity = limit + queue
        self.admitted = 0
        self.running = 0
        self.peak_running = 0

    def try_enter(self) -> bool:
        if self.admitted >= self.capacity:
            return False
        self.admitted += 1
        return True

    def leave(self) -> None:
        self.admitted -= 1


class _ProtocolRefusals(Collector):
    """The connection-level refusals of server/protocol.py (never seen by the app)."""

    def collect(self) -> Iterator[CounterMetricFamily]:
        family = CounterMetricFamily(
            "mimicgrasp_protocol_refusals",
            "connections closed or requests refused below the app (timeouts, limits, bad framing)",
            labels=["reason"],
        )
        for reason, n in sorted(protocol.REFUSALS.items()):
            family.add_metric([reason], n)
        yield family


class Metrics:
    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        self.requests = Counter(
            "mimicgrasp_requests_total",
            "HTTP requests by outcome (499: the client left before the answer)",
            ["route", "status"],
            registry=self.registry,
        )
        self.latency = Histogram(
            "mimicgrasp_request_seconds", "request latency", ["route"], registry=self.registry
        )
        self.rollouts = Counter("mimicgrasp_rollouts_total", "rollouts simulated", registry=self.registry)
        self.cache_hits = Counter(
            "mimicgrasp_cache_hits_total", "responses served from cache", registry=self.registry
        )
        self.coalesced = Counter(
            "mimicgrasp_coalesced_total",
            "requests answered from the rollouts of the same grasp in flight "
            "(an identical request, or the same grasp in another format)",
            registry=self.registry,
        )
        self.rejections = Counter(
            "mimicgrasp_rejections_total", "requests refused for load", registry=self.registry
        )
        self.in_flight = Gauge(
            "mimicgrasp_rollouts_in_flight", "rollouts running now", registry=self.registry
        )
        self.peak = Gauge(
            "mimicgrasp_rollouts_in_flight_peak", "most rollouts at once", registry=self.registry
        )
        self.registry.register(_ProtocolRefusals())


class State:
    def __init__(self, settings: Settings) -> None:
        self.settings = settings
        self.registry: PolicyRegistry | None = None
        self.meshes: MeshStore | None = None  # opened in the lifespan (its folder)
        self.cache = ResponseCache(settings.cache_bytes)
        self.flight: SingleFlight[bytes] = SingleFlight()  # answers, by cache_key
        self.physics: SingleFlight[list[RolloutResult]] = SingleFlight()  # rollouts, by simulation_key
        self.gate = Gate(settings.max_concurrency, settings.max_queue)
        self.metrics = Metrics()
        self.draining = False
