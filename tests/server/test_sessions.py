"""The session table on its own: quotas, per-owner ids, tombstones, idle eviction, janitor."""

from __future__ import annotations

import time
from types import SimpleNamespace

import pytest

from rnrdp_client.replicas import pinned_session_id
from rnrdp_server.config import ServeConfig
from rnrdp_server.errors import ApiError
from rnrdp_server.metrics import Metrics
from rnrdp_server.sessions import SessionTable, table_key

# the table reads only a runner's name (its metrics label); the runner itself needs a model
RUNNER = SimpleNamespace(name="m")


def _table(**cfg) -> tuple[SessionTable, Metrics]:
    metrics = Metrics()
    return SessionTable(ServeConfig(**cfg), metrics, ["m"]), metrics


def _gauge(metrics: Metrics) -> float:
    return metrics.registry.get_sample_value("rnrdp_active_sessions", {"model": "m"})


def _code(excinfo) -> str:
    return excinfo.value.code


def test_ids_are_per_owner_and_unknown_across_owners():
    t, metrics = _table()
    with t.lock:
        a = t.add("robot1", RUNNER, 0, "alice")
        b = t.add("robot1", RUNNER, 1, "bob")
        assert a is not b and a.key == table_key("robot1", "alice") == "alice/robot1"
        assert t.lookup("robot1", "alice", "r0") is a and t.lookup("robot1", "bob", "r0") is b
        with pytest.raises(ApiError) as e:
            t.lookup("robot1", None, "r0")  # the open namespace is another owner
        assert _code(e) == "unknown_session"
    assert len(t) == 2 and _gauge(metrics) == 2


def test_server_and_per_owner_quotas():
    t, metrics = _table(max_sessions=3, max_sessions_per_key=2)
    with t.lock:
        t.add("a1", RUNNER, 0, "alice")
        t.add("a2", RUNNER, 0, "alice")
        with pytest.raises(ApiError) as e:
            t.add("a3", RUNNER, 0, "alice")
        assert _code(e) == "too_many_sessions" and "--max-sessions-per-key 2" in e.value.message
        b1 = t.add("b1", RUNNER, 0, "bob")
        with pytest.raises(ApiError) as e:
            t.add("b2", RUNNER, 0, "bob")  # bob is under his quota, the server is full
        assert _code(e) == "too_many_sessions" and "--max-sessions 3" in e.value.message
        t.drop(b1)
        t.drop(b1)  # dropping twice changes nothing
        t.add("b2", RUNNER, 0, "bob")
    assert len(t) == 3 and _gauge(metrics) == 3 and t.churn == 5  # four adds, one drop


def test_eviction_leaves_a_tombstone_and_spares_busy_sessions():
    t, metrics = _table(session_ttl_s=0.05, max_tombstones=2)
    with t.lock:
        idle = t.add("idle", RUNNER, 0, None)
        busy = t.add("busy", RUNNER, 0, None)
        busy.busy = True
    time.sleep(0.1)
    assert t.evict_idle() == 1
    assert "busy" in t and "idle" not in t and t.evicted("idle")
    with t.lock, pytest.raises(ApiError) as e:
        t.lookup("idle", None, "r0")
    assert _code(e) == "session_evicted" and "0.05 s" in e.value.message
    assert metrics.registry.get_sample_value("rnrdp_evicted_sessions_total", {"model": "m"}) == 1
    # a new session under the id removes its tombstone; the oldest tombstones go first
    with t.lock:
        again = t.add("idle", RUNNER, 0, None)
    assert not t.evicted("idle") and t.lookup("idle", None, "r0") is again
    busy.busy = False
    with t.lock:
        for sid in ("x", "y"):
            t.add(sid, RUNNER, 0, None)
    time.sleep(0.1)
    assert t.evict_idle() == 4
    assert sum(t.evicted(k) for k in ("idle", "busy", "x", "y")) == 2 and t.evicted("y")
    assert len(t) == 0 and _gauge(metrics) == 0 and idle is not again


def test_an_id_pinned_to_another_replica_says_where_it_lives():
    t, _ = _table()
    sid = pinned_session_id("east")
    with t.lock, pytest.raises(ApiError) as e:
        t.lookup(sid, None, "west")
    assert _code(e) == "unknown_session" and "names replica 'east', this is 'west'" in e.value.message
    with t.lock, pytest.raises(ApiError) as e:
        t.lookup(sid, None, "east")
    assert "names replica" not in e.value.message


def test_the_janitor_evicts_on_its_own():
    t, _ = _table(session_ttl_s=0.05)
    with t.lock:
        t.add("s", RUNNER, 0, None)
    t.start_janitor()
    try:
        deadline = time.monotonic() + 5.0
        while "s" in t and time.monotonic() < deadline:
            time.sleep(0.02)
        assert "s" not in t and t.evicted("s")
    finally:
        t.stop_janitor()
