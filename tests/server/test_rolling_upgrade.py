"""Rolling upgrades: two replicas behind a real Zenoh router, 16 sessions acting under
load, each replica restarted in turn with SIGTERM.  A draining replica hands its sessions
to the other over Zenoh; the clients follow them there.  Expected: 0 failed acts, 0
re-ladders (every act after the first costs one NFE, no session is created twice), and
every session's actions equal those of a twin never interrupted."""

from __future__ import annotations

import re
import time

import numpy as np

from rnrdp_server.testing import ActingClient, ServerProcess, ZenohRouter

from .test_replicas import SERVER_THREADS, wait_for_replicas

N_SESSIONS = 16
PERIOD_S = 0.03  # each session's control period


def _replica(ckpt: str, router: ZenohRouter, rid: str, state_dir) -> ServerProcess:
    srv = ServerProcess(
        ["--ckpt", ckpt, "--http", "127.0.0.1:0", "--zenoh", "--zenoh-mode", "client", "--zenoh-connect", router.endpoint,
         "--replica-id", rid, "--state-dir", str(state_dir), "--precision", "fp32", "--max-batch", "1", *SERVER_THREADS]
    ).start()
    assert srv.replica == rid
    return srv


def test_restarting_each_replica_in_turn_loses_no_session(ckpts, obs_seq, reference, tmp_path):
    with ZenohRouter() as router:
        url = f"zenoh:{router.endpoint}"
        dirs = {rid: tmp_path / rid for rid in ("ua", "ub")}
        reps = {rid: _replica(ckpts["rnrdp"], router, rid, dirs[rid]) for rid in dirs}
        loops: list[ActingClient] = []
        try:
            wait_for_replicas(url, {"ua", "ub"})
            loops = [ActingClient(url, 300 + i, obs_seq(4000, seed=300 + i), PERIOD_S, zenoh_mode="client", retry_s=60)
                     for i in range(N_SESSIONS)]
            for lp in loops:
                lp.start()
            time.sleep(0.7)
            drains = {}
            for rid in ("ua", "ub"):
                srv = reps[rid]
                t0 = time.monotonic()
                assert srv.stop(timeout=30) == 0, srv.log_tail()
                drains[rid] = (time.monotonic() - t0, srv.log_tail(20000))
                reps[rid] = _replica(ckpts["rnrdp"], router, rid, dirs[rid])
                wait_for_replicas(url, {"ua", "ub"})
                time.sleep(0.7)
            ActingClient.stop_all(loops, close=False)
        finally:
            ActingClient.stop_all(loops)
            for srv in reps.values():
                srv.stop()
        for rid, (secs, log) in drains.items():  # every session went to the other replica: none waits in a file
            (line,) = [ln for ln in log.splitlines() if "drained:" in ln]
            assert re.search(r"drained: [1-9]\d* session\(s\) handed off, 0 saved, 0 lost in", line), log[-5000:]
        assert f"{N_SESSIONS} session(s) handed off" in drains["ub"][1]  # the second drain moved them all
        moved = 0
        for lp in loops:
            assert lp.errors == [], lp.errors[:1]
            n = len(lp.actions)
            assert n > 20
            bad = next((i for i, st in enumerate(lp.steps) if st != i), None)
            assert bad is None, (  # no act lost, none twice
                bad, lp.steps[max(0, bad - 2):bad + 3], lp.nfes[max(0, bad - 2):bad + 3],
                lp.replicas[max(0, bad - 2):bad + 3], lp.pc.recoveries, "\n".join(map(str, lp.pc.outages)),
                {r: d[1][-1500:] for r, d in drains.items()})
            assert lp.nfes[1:] == [1] * (n - 1)  # no re-laddering after the first act
            assert lp.pc.recoveries == 0
            assert not any(o.get("session_recreated") for o in lp.pc.outages)
            want, _ = reference("tiny-rnrdp", lp.seed, lp.obs[:n])
            np.testing.assert_array_equal(np.stack(lp.actions), want)  # --max-batch 1: every forward is the in-process one
            moved += len(set(lp.replicas)) > 1
        assert moved == N_SESSIONS  # every session lived on both replicas: each was drained once at least


def test_with_api_keys_a_hand_off_needs_the_replica_key(ckpts, obs_seq, reference, tmp_path):
    """Sessions of two owners survive a restart with --api-keys: the draining replica hands
    them over with the key named 'replica' (RNRDP_REPLICA_KEY), and each stays its owner's.
    An ordinary key cannot hand a session in, and a garbage record is refused, not loaded."""
    import os

    import zenoh

    from rnrdp_client import PolicyClient, list_models, wire
    from rnrdp_client.protocol import ATTACHMENT_KEY
    from rnrdp_client.replicas import key_adopt, key_replica_session

    from .test_replicas import zsession

    keys = tmp_path / "keys"
    keys.write_text("alice:alice-key-1\nbob:bob-key-2\nreplica:replica-key-3\n")
    keys.chmod(0o600)
    env = {**os.environ, "RNRDP_REPLICA_KEY": "replica-key-3"}
    owners = ["alice-key-1", "bob-key-2", "alice-key-1", "bob-key-2"]

    def one_reply(zs, key: str, api_key: str, payload: bytes | None = None):
        (r,) = list(zs.get(key, payload=payload, attachment=wire.encode({ATTACHMENT_KEY: api_key}), timeout=10,
                           consolidation=zenoh.ConsolidationMode.NONE))
        return (True, wire.decode(r.ok.payload.to_bytes())) if r.ok is not None else (False, wire.decode(r.err.payload.to_bytes()))

    with ZenohRouter() as router:
        url = f"zenoh:{router.endpoint}"

        def rep(rid):
            return ServerProcess(
                ["--ckpt", ckpts["rnrdp"], "--http", "127.0.0.1:0", "--zenoh", "--zenoh-mode", "client", "--zenoh-connect",
                 router.endpoint, "--replica-id", rid, "--state-dir", str(tmp_path / rid), "--precision", "fp32",
                 "--max-batch", "1", "--api-keys", str(keys), *SERVER_THREADS], env=env).start()

        a, b = rep("ka"), rep("kb")
        obs = obs_seq(20, seed=41)
        clients = []
        zs = zsession(router)
        try:
            deadline = time.monotonic() + 30
            while sorted(list_models(url, zenoh_mode="client", api_key=owners[0])[0]["replicas"]) != ["ka", "kb"]:
                assert time.monotonic() < deadline
                time.sleep(0.2)
            clients = [PolicyClient(url, seed=60 + i, zenoh_mode="client", retry_s=30, api_key=k)
                       for i, k in enumerate(owners)]
            got = [[pc.act(obs[t]) for t in range(10)] for pc in clients]
            junk = wire.encode({"format": "rnrdp-session-state", "version": 1})
            for key, want in (("alice-key-1", "unauthorized"), ("replica-key-3", "invalid_request")):
                ok, body = one_reply(zs, key_adopt("tiny-rnrdp", "ka"), key, junk)
                assert not ok and body["error"]["code"] == want, body
            assert a.stop(timeout=30) == 0, a.log_tail()
            log = a.log_tail(20000)
            assert "handed off" in log and " 0 lost" in log, log
            for i, pc in enumerate(clients):
                got[i] += [pc.act(obs[t]) for t in range(10, 20)]
                assert pc.recoveries == 0 and pc.last_timing["step"] == 19 and pc.replica_id == "kb"
                want, _ = reference("tiny-rnrdp", 60 + i, obs)
                np.testing.assert_array_equal(np.stack(got[i]), want)
            for pc, key in zip(clients, owners):  # still its owner's alone
                other = "bob-key-2" if key == "alice-key-1" else "alice-key-1"
                ok, body = one_reply(zs, key_replica_session("tiny-rnrdp", "kb", pc.session_id, "get"), key)
                assert ok and body["step"] == 20
                ok, body = one_reply(zs, key_replica_session("tiny-rnrdp", "kb", pc.session_id, "get"), other)
                assert not ok and body["error"]["code"] == "unknown_session"
        finally:
            zs.close()
            for pc in clients:
                pc.close()
            a.stop()
            b.stop()
