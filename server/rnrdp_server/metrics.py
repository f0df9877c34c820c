"""Prometheus metrics of one server (its own registry, so several servers can share a process)."""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest
from prometheus_client.exposition import CONTENT_TYPE_LATEST

_LATENCY_BUCKETS = (0.0005, 0.001, 0.002, 0.004, 0.008, 0.016, 0.032, 0.064, 0.128, 0.256, 0.512, 1.0, 2.0, 5.0, 10.0)
_BATCH_BUCKETS = (1, 2, 4, 8, 16, 32, 64, 128, 256)


class Metrics:
    content_type = CONTENT_TYPE_LATEST

    def __init__(self) -> None:
        r = self.registry = CollectorRegistry(auto_describe=True)
        self.requests = Counter(
            "rnrdp_requests", "Requests answered, by transport, operation and status", ["transport", "op", "status"], registry=r
        )
        self.latency = Histogram(
            "rnrdp_request_latency_seconds",
            "Server-side latency of a request (body received to reply ready)",
            ["transport", "op"],
            buckets=_LATENCY_BUCKETS,
            registry=r,
        )
        self.queue = Histogram(
            "rnrdp_queue_seconds", "Time an act waited before its first forward", ["model"], buckets=_LATENCY_BUCKETS, registry=r
        )
        self.compute = Histogram(
            "rnrdp_compute_seconds", "First forward start to action ready, per act", ["model"], buckets=_LATENCY_BUCKETS, registry=r
        )
        self.forward = Histogram(
            "rnrdp_forward_seconds", "Wall time of one batched forward (one NFE)", ["model"], buckets=_LATENCY_BUCKETS, registry=r
        )
        self.batch = Histogram("rnrdp_batch_size", "Sessions stacked into one forward", ["model"], buckets=_BATCH_BUCKETS, registry=r)
        self.nfe = Counter("rnrdp_nfe", "Network evaluations, counted per session", ["model"], registry=r)
        self.inline = Counter(
            "rnrdp_inline_acts", "Acts run on the transport thread that received them (no hand-off to the worker)", ["model"], registry=r
        )
        self.sessions = Gauge("rnrdp_active_sessions", "Sessions held", ["model"], registry=r)
        self.evicted = Counter("rnrdp_evicted_sessions", "Sessions evicted after the idle TTL", ["model"], registry=r)
        self._children: dict[tuple, object] = {}

    def child(self, metric, *labels):
        """Cached labelled child (``.labels()`` is slow on the hot path)."""
        key = (id(metric), labels)
        c = self._children.get(key)
        if c is None:
            c = self._children[key] = metric.labels(*labels)
        return c

    def observe_request(self, transport: str, op: str, status: int, seconds: float) -> None:
        self.child(self.requests, transport, op, str(status)).inc()
        self.child(self.latency, transport, op).observe(seconds)

    def render(self) -> bytes:
        return generate_latest(self.registry)
