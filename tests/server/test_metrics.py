"""The per-act metric families expose exactly what prometheus_client's would."""

from __future__ import annotations

import re
import threading

import pytest
from prometheus_client import CollectorRegistry, Counter, Histogram, generate_latest

from rnrdp_server.metrics import _BATCH_BUCKETS, _LATENCY_BUCKETS, Family, Metrics


def _text(registry) -> str:
    # the _created series carry each child's creation time, which differs between the two
    return re.sub(r"(_created\{[^}]*\}) \S+", r"\1 T", generate_latest(registry).decode())


@pytest.mark.parametrize("buckets", [_LATENCY_BUCKETS, _BATCH_BUCKETS])
def test_families_render_as_prometheus_client_does(buckets):
    ours, theirs = CollectorRegistry(), CollectorRegistry()
    h_ours = Family("x_seconds", "an x", ["transport", "op"], ours, buckets)
    h_theirs = Histogram("x_seconds", "an x", ["transport", "op"], registry=theirs, buckets=buckets)
    c_ours = Family("y", "a y", ["model"], ours)
    c_theirs = Counter("y", "a y", ["model"], registry=theirs)
    values = [0.0, 1e-4, 0.0005, 0.00051, 1.0, 3.0, 64.0, 255.9, 256.0, 1e6, float("inf"), float("nan"), -1.0]
    for i, v in enumerate(values):  # bounds exactly, between them, beyond the last, NaN
        labels = ("zenoh", "act") if i % 3 else ("http", "reset")
        h_ours.labels(*labels).observe(v)
        h_theirs.labels(*labels).observe(v)
    for model, n in (("a", 1), ("b", 2.5), ("a", 4)):
        c_ours.labels(model).inc(n)
        c_theirs.labels(model).inc(n)
    assert _text(ours) == _text(theirs)
    assert 'x_seconds_bucket{le="+Inf",op="act",transport="zenoh"}' in _text(ours)


def _in_threads(n: int, work) -> None:
    """``work(i)`` on ``n`` threads at once, joined."""
    ts = [threading.Thread(target=work, args=(i,)) for i in range(n)]
    for t in ts:
        t.start()
    for t in ts:
        t.join()


def test_samples_from_many_threads_are_all_counted():
    m = Metrics()
    n, per = 8, 2000

    def work(i):
        for k in range(per):
            m.observe_request("zenoh", "act", 200, 0.001 * (k % 7))
            m.child(m.batch, "r").observe(1 + i % 3)

    _in_threads(n, work)
    text = m.render().decode()
    assert f'rnrdp_requests_total{{op="act",status="200",transport="zenoh"}} {float(n * per)}' in text
    assert f'rnrdp_request_latency_seconds_count{{op="act",transport="zenoh"}} {float(n * per)}' in text
    assert f'rnrdp_batch_size_bucket{{le="1.0",model="r"}} {float(3 * per)}' in text  # i = 0, 3, 6
    assert f'rnrdp_batch_size_count{{model="r"}} {float(n * per)}' in text


def test_a_counter_refuses_to_go_down_and_labels_must_fit():
    f = Family("z", "a z", ["model"], CollectorRegistry())
    with pytest.raises(ValueError, match="non-negative"):
        f.labels("a").inc(-1)
    with pytest.raises(ValueError, match="takes labels"):
        f.labels("a", "b")
    assert f.labels("a") is f.labels("a")


def test_a_tally_records_what_the_separate_samples_would():
    """An act's samples under one lock (:class:`ActTally`) render exactly as the same
    samples taken child by child."""
    one, many = Metrics(), Metrics()
    t = one.tally("r")
    assert one.tally("r") is t  # one per model: its children share its lock
    acts = [(0.0001, 0.004), (0.002, 0.0081), (float("nan"), 9.0)]
    t.acts(acts)
    t.forwarded(3, 0.01)
    t.inline_act(0.0002, 0.003, 0.0029)
    t.inline_act(0.0003, 0.0001, None)  # an act that needed no forward
    c = {name: many.child(getattr(many, name), "r") for name in ("queue", "compute", "batch", "forward", "nfe", "inline")}
    for q, s in acts + [(0.0002, 0.003), (0.0003, 0.0001)]:
        c["queue"].observe(q)
        c["compute"].observe(s)
    for n, s in ((3, 0.01), (1, 0.0029)):
        c["batch"].observe(n)
        c["forward"].observe(s)
        c["nfe"].inc(n)
    c["inline"].inc()
    c["inline"].inc()
    assert _text(one.registry) == _text(many.registry)
    assert 'rnrdp_nfe_total{model="r"} 4.0' in _text(one.registry)


def test_a_tally_counts_every_act_from_many_threads():
    m = Metrics()
    t = m.tally("r")
    n, per = 6, 1500

    def work(i):
        for k in range(per):
            t.inline_act(0.001, 0.002, 0.003 if k % 2 else None)
            m.observe_request("zenoh", "act", 200, 0.001)

    _in_threads(n, work)
    text = m.render().decode()
    assert f'rnrdp_inline_acts_total{{model="r"}} {float(n * per)}' in text
    assert f'rnrdp_queue_seconds_count{{model="r"}} {float(n * per)}' in text
    assert f'rnrdp_nfe_total{{model="r"}} {float(n * per // 2)}' in text
    assert f'rnrdp_requests_total{{op="act",status="200",transport="zenoh"}} {float(n * per)}' in text
