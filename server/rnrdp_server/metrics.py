"""Prometheus metrics of one server (its own registry, so several servers can share a process).

The counters and histograms that every act touches are :class:`Family` objects: a sample
costs a lock and an add (a histogram also one ``bisect``), where prometheus_client's
children cost a dozen Python calls (a locked value object per bucket, a scan of the
buckets in Python).  They expose exactly what prometheus_client's Counter and Histogram
would (the same names, labels, buckets and ``_created`` series; checked side by side in
``tests/server/test_metrics.py``).  The gauge and the cold counters stay prometheus_client's.
"""

from __future__ import annotations

import bisect
import math
import threading
import time

from prometheus_client import CollectorRegistry, Counter, Gauge, generate_latest
from prometheus_client import metrics as _pc_metrics
from prometheus_client.exposition import CONTENT_TYPE_LATEST
from prometheus_client.metrics_core import Metric
from prometheus_client.samples import Sample
from prometheus_client.utils import floatToGoString

_LATENCY_BUCKETS = (0.0005, 0.001, 0.002, 0.004, 0.008, 0.016, 0.032, 0.064, 0.128, 0.256, 0.512, 1.0, 2.0, 5.0, 10.0)
_BATCH_BUCKETS = (1, 2, 4, 8, 16, 32, 64, 128, 256)


class CounterChild:
    __slots__ = ("_lock", "value", "created")

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.value = 0.0
        self.created = time.time()

    def inc(self, amount: float = 1.0) -> None:
        if amount < 0:
            raise ValueError("counters can only be incremented by non-negative amounts")
        with self._lock:
            self.value += amount

    def samples(self, name: str, labels: dict) -> list[Sample]:
        return [Sample(name + "_total", labels, self.value)]


class HistogramChild:
    __slots__ = ("_lock", "_bounds", "counts", "sum", "created")

    def __init__(self, bounds: tuple[float, ...]) -> None:
        self._lock = threading.Lock()
        self._bounds = bounds  # ends with +Inf
        self.counts = [0] * len(bounds)  # per bucket, not cumulative
        self.sum = 0.0
        self.created = time.time()

    def observe(self, amount: float) -> None:
        with self._lock:
            self.add(amount)

    def add(self, amount: float) -> None:
        """``observe`` for a caller that holds this child's lock already (:class:`ActTally`)."""
        # the first bucket whose bound is >= amount (prometheus's "le"); NaN goes to +Inf, as there
        self.counts[bisect.bisect_left(self._bounds, amount) if amount == amount else -1] += 1
        self.sum += amount

    def samples(self, name: str, labels: dict) -> list[Sample]:
        with self._lock:
            counts, total = list(self.counts), self.sum
        out, acc = [], 0.0
        for b, n in zip(self._bounds, counts):
            acc += n
            out.append(Sample(name + "_bucket", {**labels, "le": floatToGoString(b)}, acc))
        return out + [Sample(name + "_count", labels, acc), Sample(name + "_sum", labels, total)]


class Family:
    """A labelled counter (``buckets=None``) or histogram, registered as a collector."""

    def __init__(self, name: str, doc: str, labelnames: list[str], registry: CollectorRegistry,
                 buckets: tuple[float, ...] | None = None):
        self.name, self.doc, self.labelnames = name, doc, tuple(labelnames)
        self.kind = "counter" if buckets is None else "histogram"
        self._bounds = None if buckets is None else tuple(float(b) for b in buckets) + (math.inf,)
        self._children: dict[tuple[str, ...], CounterChild | HistogramChild] = {}
        self._lock = threading.Lock()
        registry.register(self)

    def labels(self, *values: object) -> CounterChild | HistogramChild:
        key = tuple(str(v) for v in values)
        if len(key) != len(self.labelnames):
            raise ValueError(f"{self.name} takes labels {self.labelnames}, got {key}")
        with self._lock:
            c = self._children.get(key)
            if c is None:
                c = self._children[key] = CounterChild() if self._bounds is None else HistogramChild(self._bounds)
        return c

    def collect(self) -> list[Metric]:
        m = Metric(self.name, self.doc, self.kind)
        created = getattr(_pc_metrics, "_use_created", True)  # PROMETHEUS_DISABLE_CREATED_SERIES, as prometheus_client
        with self._lock:
            children = list(self._children.items())
        for key, c in children:
            labels = dict(zip(self.labelnames, key))
            m.samples += c.samples(self.name, labels)
            if created:
                m.samples.append(Sample(self.name + "_created", labels, c.created))
        return [m]


class Metrics:
    content_type = CONTENT_TYPE_LATEST

    def __init__(self) -> None:
        r = self.registry = CollectorRegistry(auto_describe=True)
        self.requests = Family(
            "rnrdp_requests", "Requests answered, by transport, operation and status", ["transport", "op", "status"], r
        )
        self.latency = Family(
            "rnrdp_request_latency_seconds", "Server-side latency of a request (body received to reply ready)",
            ["transport", "op"], r, _LATENCY_BUCKETS,
        )
        self.queue = Family("rnrdp_queue_seconds", "Time an act waited before its first forward", ["model"], r, _LATENCY_BUCKETS)
        self.compute = Family("rnrdp_compute_seconds", "First forward start to action ready, per act", ["model"], r,
                              _LATENCY_BUCKETS)
        self.forward = Family("rnrdp_forward_seconds", "Wall time of one batched forward (one NFE)", ["model"], r,
                              _LATENCY_BUCKETS)
        self.batch = Family("rnrdp_batch_size", "Sessions stacked into one forward", ["model"], r, _BATCH_BUCKETS)
        self.nfe = Family("rnrdp_nfe", "Network evaluations, counted per session", ["model"], r)
        self.inline = Family(
            "rnrdp_inline_acts", "Acts run on the transport thread that received them (no hand-off to the worker)", ["model"], r
        )
        self.sessions = Gauge("rnrdp_active_sessions", "Sessions held", ["model"], registry=r)
        self.evicted = Counter("rnrdp_evicted_sessions", "Sessions evicted after the idle TTL", ["model"], registry=r)
        self._children: dict[tuple, object] = {}
        self._requests: dict[tuple, tuple] = {}  # (transport, op, status) -> (count child, latency child)
        self._tallies: dict[str, ActTally] = {}
        self._request_lock = threading.Lock()  # every request child's: one lock per request counted

    def child(self, metric, *labels):
        """Cached labelled child (``.labels()`` is slow on the hot path)."""
        key = (id(metric), labels)
        c = self._children.get(key)
        if c is None:
            c = self._children[key] = metric.labels(*labels)
        return c

    def observe_request(self, transport: str, op: str, status: int, seconds: float) -> None:
        pair = self._requests.get((transport, op, status))
        if pair is None:
            pair = self._request_pair(transport, op, status)
        with self._request_lock:
            pair[0].value += 1.0
            pair[1].add(seconds)

    def _request_pair(self, transport: str, op: str, status: int) -> tuple:
        """The (count, latency) children of a request kind, sharing one lock, so that a
        request is counted under one lock taken once."""
        pair = (self.requests.labels(transport, op, status), self.latency.labels(transport, op))
        for c in pair:
            c._lock = self._request_lock
        self._requests[(transport, op, status)] = pair
        return pair

    def tally(self, model: str) -> "ActTally":
        """The per-act samples of ``model`` under one lock (:class:`ActTally`; one per model,
        since its children are shared)."""
        t = self._tallies.get(model)
        if t is None:
            t = self._tallies[model] = ActTally(self, model)
        return t

    def render(self) -> bytes:
        return generate_latest(self.registry)


class ActTally:
    """One model's per-act samples (queue, compute; per forward: batch, forward time, NFEs;
    inline acts), each act's or forward's taken under one lock held once.

    The samples land in the :class:`Metrics` families' children, which share this lock,
    so the exposition is exactly as before.  What an act records after its reply has gone
    out runs while the client's next request is on its way; eight locked updates there
    cost a single-session loop measurably on a small machine, one costs little."""

    def __init__(self, metrics: Metrics, model: str):
        self._lock = threading.Lock()
        self.queue = metrics.child(metrics.queue, model)
        self.compute = metrics.child(metrics.compute, model)
        self.batch = metrics.child(metrics.batch, model)
        self.forward = metrics.child(metrics.forward, model)
        self.nfe = metrics.child(metrics.nfe, model)
        self.inline = metrics.child(metrics.inline, model)
        for c in (self.queue, self.compute, self.batch, self.forward, self.nfe, self.inline):
            c._lock = self._lock

    def acts(self, timings: list[tuple[float, float]]) -> None:
        """Answered acts' ``(queue_s, compute_s)``."""
        with self._lock:
            for q, c in timings:
                self.queue.add(q)
                self.compute.add(c)

    def forwarded(self, n: int, seconds: float) -> None:
        """One forward over ``n`` sessions that took ``seconds``."""
        with self._lock:
            self.batch.add(n)
            self.forward.add(seconds)
            self.nfe.value += n

    def inline_act(self, queue_s: float, compute_s: float, forward_s: float | None) -> None:
        """An act run inline: its queue and compute, and its forward (``None``: it needed none)."""
        with self._lock:
            self.queue.add(queue_s)
            self.compute.add(compute_s)
            if forward_s is not None:
                self.batch.add(1)
                self.forward.add(forward_s)
                self.nfe.value += 1
            self.inline.value += 1.0
