"""Replicas through a real Zenoh router: every session on exactly one replica, every act
answered once, replicas joining and leaving mid-episode without disturbing the others."""

from __future__ import annotations

import time

import numpy as np
import pytest

from rnrdp_client import PolicyClient, list_models, wire
from rnrdp_client.replicas import key_offer, key_replica_session, replica_of
from rnrdp_server.testing import ServerProcess, ZenohRouter, metric

SERVER_THREADS = ["--torch-threads", "1"]  # as in conftest: tiny models want one thread

TOL = dict(rtol=1e-5, atol=1e-5)


@pytest.fixture(scope="module")
def router():
    with ZenohRouter() as r:
        yield r


def start_replica(ckpt: str, router: ZenohRouter, rid: str) -> ServerProcess:
    srv = ServerProcess(
        ["--ckpt", ckpt, "--http", "127.0.0.1:0", "--zenoh", "--zenoh-mode", "client", "--zenoh-connect", router.endpoint,
         "--replica-id", rid, *SERVER_THREADS]
    ).start()
    assert srv.replica == rid
    return srv


def wait_for_replicas(url: str, want: set[str], timeout: float = 30.0) -> list[dict]:
    """list_models until exactly ``want`` replicas serve the model (routes settle)."""
    deadline = time.monotonic() + timeout
    while True:
        models = list_models(url, zenoh_mode="client")
        got = set(models[0]["replicas"]) if models else set()
        if got == want:
            return models
        assert time.monotonic() < deadline, f"replicas {got}, expected {want}"
        time.sleep(0.2)


def zsession(router: ZenohRouter):
    import zenoh

    from rnrdp_server.zenoh_transport import make_config

    return zenoh.open(make_config(mode="client", connect=[router.endpoint], multicast_scouting=False))


def all_replies(zs, key: str, msg=None) -> list[tuple[bool, dict]]:
    """Every reply to one query, until the query is finalised (consolidation off)."""
    import zenoh

    out = []
    payload = wire.encode(msg) if msg is not None else None
    for r in zs.get(key, payload=payload, timeout=10, consolidation=zenoh.ConsolidationMode.NONE):
        ok = r.ok is not None
        out.append((ok, wire.decode((r.ok if ok else r.err).payload.to_bytes())))
    return out


def acts_answered(srv: ServerProcess) -> float:
    return metric(srv.http, "rnrdp_requests_total", op="act", status="200", transport="zenoh")


def test_two_replicas_spread_sessions_and_answer_every_act_once(ckpts, router, obs_seq, reference):
    a = start_replica(ckpts["rnrdp"], router, "ra")
    b = start_replica(ckpts["rnrdp"], router, "rb")
    url = f"zenoh:{router.endpoint}"
    zs = zsession(router)
    try:
        models = wait_for_replicas(url, {"ra", "rb"})
        assert [m["name"] for m in models] == ["tiny-rnrdp"] and sorted(models[0]["replicas"]) == ["ra", "rb"]
        # 8 sessions created one after another: each goes to the replica with fewer sessions
        obs = obs_seq(10, seed=90)
        clients = []
        for i in range(8):
            pc = PolicyClient(url, seed=100 + i, zenoh_mode="client")
            info = pc.create(first_obs=obs[0])
            assert info["replica_id"] == pc.replica_id == replica_of(pc.session_id)
            clients.append(pc)
        owners = [pc.replica_id for pc in clients]
        assert sorted(owners) == ["ra"] * 4 + ["rb"] * 4, owners
        base = {s.replica: acts_answered(s) for s in (a, b)}
        got = [[] for _ in clients]
        for t in range(10):
            for pc, out in zip(clients, got):
                out.append(pc.act(obs[t]))
                assert pc.last_timing["replica_id"] == pc.replica_id and pc.last_timing["step"] == t
        for i, out in enumerate(got):  # create(obs0) then act(obs0), ... is the in-process episode
            np.testing.assert_allclose(np.stack(out), reference("tiny-rnrdp", 100 + i, obs)[0], **TOL)
        # every act was answered by its owner alone: 4 sessions x 10 acts on each replica, none twice
        assert {s.replica: acts_answered(s) - base[s.replica] for s in (a, b)} == {"ra": 40.0, "rb": 40.0}
        # and on the wire: a session's key gets exactly one reply, its owner's; the other replica
        # sends nothing, not even a 404
        for pc in clients:
            replies = all_replies(zs, key_replica_session("tiny-rnrdp", pc.replica_id, pc.session_id, "act"),
                                  {"obs": obs[1], "create": False})
            assert [(ok, r["replica_id"], r["step"]) for ok, r in replies] == [(True, pc.replica_id, 10)]
        offers = all_replies(zs, key_offer("tiny-rnrdp"))
        assert sorted((o["replica_id"], o["sessions"]) for _, o in offers) == [("ra", 4), ("rb", 4)]
        # GET /session over HTTP names the replica; close() deletes the session on its owner
        pc = clients[0]
        owner = a if pc.replica_id == "ra" else b
        sid = pc.session_id
        assert pc.info()["replica_id"] == pc.replica_id
        pc.close()
        ((ok, body),) = all_replies(zs, key_replica_session("tiny-rnrdp", owner.replica, sid, "get"))
        assert not ok and body["error"]["code"] == "unknown_session" and body["replica_id"] == owner.replica
        for pc in clients[1:]:
            pc.close()
        offers = all_replies(zs, key_offer("tiny-rnrdp"))
        assert sorted((o["replica_id"], o["sessions"]) for _, o in offers) == [("ra", 0), ("rb", 0)]
    finally:
        zs.close()
        assert a.stop() == 0, a.log_tail()
        assert b.stop() == 0, b.log_tail()


def test_replicas_joining_and_leaving_mid_episode(ckpts, router, obs_seq, reference):
    a = start_replica(ckpts["rnrdp"], router, "ja")
    b = start_replica(ckpts["rnrdp"], router, "jb")
    c = None
    url = f"zenoh:{router.endpoint}"
    clients = []
    try:
        wait_for_replicas(url, {"ja", "jb"})
        obs = obs_seq(15, seed=91)
        for i in range(4):
            pc = PolicyClient(url, seed=200 + i, zenoh_mode="client", auto_recover=True, retry_s=20)
            pc.create(first_obs=obs[0])
            clients.append(pc)
        assert sorted(pc.replica_id for pc in clients) == ["ja", "ja", "jb", "jb"]
        got = {id(pc): [] for pc in clients}

        def steps(ts):
            for t in ts:
                for pc in clients:
                    got[id(pc)].append(pc.act(obs[t]))

        steps(range(0, 5))
        c = start_replica(ckpts["rnrdp"], router, "jc")  # joins mid-episode
        wait_for_replicas(url, {"ja", "jb", "jc"})
        steps(range(5, 10))
        assert all(pc.recoveries == 0 and pc.outages == [] for pc in clients)  # nobody noticed
        on_b = [pc for pc in clients if pc.replica_id == "jb"]
        assert b.stop() == 0, b.log_tail()  # leaves mid-episode
        steps(range(10, 15))
        for i, pc in enumerate(clients):
            want, _ = reference("tiny-rnrdp", 200 + i, obs)
            if pc not in on_b:  # undisturbed: the whole episode is the in-process one
                assert pc.recoveries == 0 and pc.outages == [] and pc.replica_id == "ja"
                np.testing.assert_allclose(np.stack(got[id(pc)]), want, **TOL)
            else:  # re-created on a replica still there, re-laddered on obs[10], and told about it
                assert pc.recoveries == 1 and pc.replica_id in ("ja", "jc")
                (o,) = pc.outages
                assert o["session_recreated"] and o["op"] == "act" and o["seconds"] > 0
                np.testing.assert_allclose(np.stack(got[id(pc)][:10]), want[:10], **TOL)
                again, _ = reference("tiny-rnrdp", 200 + i, obs[10:])
                np.testing.assert_allclose(np.stack(got[id(pc)][10:]), again, **TOL)
        assert len(on_b) == 2
    finally:
        for pc in clients:
            pc.close()
        for s in (a, b, c):
            if s is not None:
                assert s.stop() == 0, s.log_tail()
