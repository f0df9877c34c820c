"""The replica vocabulary shared by server and client: ids, pinned session ids, picking a
replica, merging every replica's model list."""

from __future__ import annotations

import random

from rnrdp_client.protocol import valid_id
from rnrdp_client.replicas import merge_models, pick_replica, pinned_session_id, replica_of, valid_replica_id
from rnrdp_server.replica import default_replica_id


def test_pinned_ids_name_their_replica_and_nothing_else_does():
    sid = pinned_session_id("gpu-1")
    assert valid_id(sid) and replica_of(sid) == "gpu-1"
    for other in ("robot1", "my-run.1", "a.b.c", "gpu1." + "0" * 31, "gpu1." + "G" * 32, ".".join(["x" * 65, "0" * 32])):
        assert replica_of(other) is None, other  # ids of one's own keep meaning nothing to a proxy
    rid = default_replica_id()
    assert valid_replica_id(rid) and "." not in rid and rid != default_replica_id()


def test_pick_replica_least_sessions_then_busy_ties_random():
    offers = [{"replica_id": "a", "sessions": 3, "max_sessions": 10}, {"replica_id": "b", "sessions": 1, "max_sessions": 10},
              {"replica_id": "c", "sessions": 1, "busy_sessions": 1, "max_sessions": 10}]
    assert pick_replica(offers)["replica_id"] == "b"
    tied = [{"replica_id": r, "sessions": 0, "max_sessions": 5} for r in "xyz"]
    assert {pick_replica(tied, random.Random(i))["replica_id"] for i in range(40)} == {"x", "y", "z"}
    full = [{"replica_id": "f", "sessions": 5, "max_sessions": 5}, {"replica_id": "g", "sessions": 9, "max_sessions": 9}]
    assert pick_replica(full + [{"replica_id": "h", "sessions": 7, "max_sessions": 8}])["replica_id"] == "h"
    assert pick_replica(full)["replica_id"] == "f"  # all full: the least loaded, whose 429 then says so
    assert pick_replica([]) is None and pick_replica([{"replica_id": "bad.id", "sessions": 0}]) is None


def test_merge_models_lists_each_model_once_with_its_replicas():
    a = {"replica_id": "a", "models": [{"name": "m1", "replica_id": "a"}, {"name": "m2", "replica_id": "a"}]}
    b = {"replica_id": "b", "models": [{"name": "m1", "replica_id": "b"}]}
    old = {"models": [{"name": "m3"}]}  # a server from before replicas
    got = merge_models([a, b, old])
    assert [(m["name"], m["replicas"]) for m in got] == [("m1", ["a", "b"]), ("m2", ["a"]), ("m3", [])]
