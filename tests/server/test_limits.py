"""Limits of a server with a short TTL, few sessions, a small body limit and the
``--forward-delay-ms`` knob: eviction, 429, 409 on concurrent acts, a slow
forward stalling neither /healthz nor other models."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from rnrdp_client import PolicyClient, SessionBusy, SessionLost, wire
from rnrdp_server.testing import ServerProcess, free_port

TOL = dict(rtol=1e-5, atol=1e-5)
DELAY_MS = 30
TTL = 1.0
MAX_SESSIONS = 6


@pytest.fixture(scope="module")
def slow(ckpts):
    zport = free_port()
    srv = ServerProcess(
        [
            "--zenoh", "--zenoh-no-multicast", "--zenoh-listen", f"tcp/127.0.0.1:{zport}",
            "--ckpt", f"relay={ckpts['rnrdp']}",
            "--ckpt", f"chunk={ckpts['dp']}:ddim8",
            "--http", "127.0.0.1:0",
            "--session-ttl-s", str(TTL),
            "--max-sessions", str(MAX_SESSIONS),
            "--max-body-bytes", "4096",
            "--debug-forward-delay-ms", str(DELAY_MS),
            "--torch-threads", "1",
        ]
    ).start()
    srv.zenoh = f"zenoh:tcp/127.0.0.1:{zport}"
    yield srv
    assert srv.stop() == 0, srv.log_tail()
    assert "BENCHMARK KNOB ACTIVE" in srv.log_tail(100_000)


def test_debug_forward_delay_slows_every_forward(slow):
    with PolicyClient(slow.http, model="relay", seed=1) as pc:
        pc.act(np.zeros(5))
        assert pc.last_timing["nfe"] == 8 and pc.last_timing["compute_ms"] >= 8 * DELAY_MS
        pc.act(np.zeros(5))
        assert DELAY_MS <= pc.last_timing["compute_ms"] < 8 * DELAY_MS


def test_idle_session_is_evicted_and_can_be_recovered(slow, raw_for, obs_seq, reference, code_of):
    obs = obs_seq(4, seed=20)
    pc = PolicyClient(slow.http, model="relay", seed=21)
    pc.act(obs[0])
    time.sleep(TTL + 0.6)
    with pytest.raises(SessionLost) as ei:
        pc.act(obs[1])
    assert ei.value.reason == "session_evicted" and ei.value.status == 410
    assert "evicted" in str(ei.value)
    r = raw_for(slow.http)
    st, body, _ = r.request("GET", f"/session/{pc.session_id}")
    assert st == 410 and code_of(body) == "session_evicted"
    st, body, _ = r.msg("POST", f"/session/{pc.session_id}/act", {"obs": obs[1]})
    assert st == 410 and code_of(body) == "session_evicted"  # an evicted id is not silently re-created
    r.close()
    pc.close()

    # auto_recover: the session is created again and re-ladders on the current obs
    pc = PolicyClient(slow.http, model="relay", seed=22, auto_recover=True)
    pc.act(obs[0])
    time.sleep(TTL + 0.6)
    a = pc.act(obs[1])
    assert pc.recoveries == 1 and pc.last_timing["recovered"] is True
    assert pc.last_timing["nfe"] == 8 and pc.last_timing["step"] == 0
    b = pc.act(obs[2])
    assert pc.last_timing["step"] == 1 and pc.recoveries == 1
    want, _ = reference("tiny-rnrdp", 22, [obs[1], obs[2]])
    np.testing.assert_allclose(np.stack([a, b]), want, **TOL)
    pc.close()


def test_too_many_sessions(slow, raw_for, code_of):
    r = raw_for(slow.http)
    made = []
    try:
        for i in range(MAX_SESSIONS + 2):
            st, body, _ = r.msg("POST", "/session", {"model": "relay", "session_id": f"cap-{i}"})
            if st == 429:
                break
            assert st == 201, body
            made.append(body["session_id"])
        assert st == 429 and code_of(body) == "too_many_sessions", body
        assert "--max-sessions" in body["error"]["message"]
        st, body, _ = r.msg("POST", "/session/cap-extra/act", {"obs": np.zeros(5, np.float32), "model": "relay"})
        assert st == 429 and code_of(body) == "too_many_sessions"
        # existing sessions keep working
        st, body, _ = r.msg("POST", f"/session/{made[0]}/act", {"obs": np.zeros(5, np.float32)})
        assert st == 200 and body["nfe"] == 8
    finally:
        for sid in made:
            r.request("DELETE", f"/session/{sid}")
        r.close()


def test_body_limit_is_configurable(slow, raw_for, code_of):
    r = raw_for(slow.http)
    st, body, _ = r.request("POST", "/session/big/act", wire.encode({"obs": np.zeros(5000, np.uint8)}))
    assert st == 413 and code_of(body) == "body_too_large" and "4096" in body["error"]["message"]
    r.close()


def test_concurrent_acts_on_one_session_are_refused_not_interleaved(slow, raw_for, obs_seq, reference, code_of):
    obs = obs_seq(3, seed=30)
    pc = PolicyClient(slow.http, model="relay", seed=31)
    out = {}
    t = threading.Thread(target=lambda: out.setdefault("a0", pc.act(obs[0])))
    t.start()
    time.sleep(0.08)  # the first act ladders for 8 x 30 ms
    r = raw_for(slow.http)
    st, body, _ = r.msg("POST", f"/session/{pc.session_id}/act", {"obs": obs[1]})
    assert st == 409 and code_of(body) == "session_busy"
    st, body, _ = r.request("POST", f"/session/{pc.session_id}/reset")
    assert st == 409 and code_of(body) == "session_busy"
    st, body, _ = r.request("DELETE", f"/session/{pc.session_id}")
    assert st == 409 and code_of(body) == "session_busy"
    st, body, _ = r.request("GET", f"/session/{pc.session_id}")
    assert st == 200 and body["busy"] is True and body["phase"] in ("fresh", "laddering")
    # a second client of the same id gets SessionBusy
    other = PolicyClient(slow.http, model="relay", session_id=pc.session_id, seed=31, delete_on_close=False)
    with pytest.raises(SessionBusy):
        other.act(obs[1])
    other.close()
    t.join(10)
    a1 = pc.act(obs[1])
    a2 = pc.act(obs[2])
    want, nfes = reference("tiny-rnrdp", 31, obs)
    np.testing.assert_allclose(np.stack([out["a0"], a1, a2]), want, **TOL)
    pc.close()
    r.close()


def test_slow_forward_stalls_neither_healthz_nor_other_models(slow, raw_for):
    res = {}

    def ladder():
        with PolicyClient(slow.http, model="relay", seed=41) as pc:
            pc.act(np.zeros(5))  # 8 forwards x 30 ms on the relay worker
            res["relay"] = pc.last_timing

    def chunk():
        with PolicyClient(slow.http, model="chunk", seed=42) as pc:
            time.sleep(0.05)
            pc.act(np.zeros(5))
            res["chunk"] = pc.last_timing

    ts = [threading.Thread(target=ladder), threading.Thread(target=chunk)]
    for t in ts:
        t.start()
    time.sleep(0.1)
    r = raw_for(slow.http)
    t0 = time.perf_counter()
    st, body, _ = r.request("GET", "/healthz")
    dt = time.perf_counter() - t0
    assert st == 200 and body["busy_sessions"] >= 1
    assert dt < 0.15, f"/healthz took {dt * 1e3:.0f} ms during a slow forward"
    for t in ts:
        t.join(10)
    r.close()
    # the other model's worker did not wait for the relay model's forwards
    assert res["chunk"]["queue_ms"] < 100, res
    assert res["relay"]["nfe"] == 8 and res["chunk"]["nfe"] == 8


def test_slow_forward_stalls_no_zenoh_query(slow):
    """A slow forward stalls no Zenoh query either: /healthz sent over the same Zenoh
    session as a laddering act (8 forwards x 30 ms) answers meanwhile."""
    import zenoh

    from rnrdp_client import list_models
    from rnrdp_client.protocol import key_healthz, key_session
    from rnrdp_server.zenoh_transport import make_config

    list_models(slow.zenoh)  # routes up
    zs = zenoh.open(make_config(connect=[slow.zenoh[len("zenoh:"):]], multicast_scouting=False))
    res = {}

    def first(key, msg=None):
        for r in zs.get(key, payload=wire.encode(msg) if msg is not None else None, timeout=10):
            return wire.decode((r.ok or r.err).payload.to_bytes())
        raise AssertionError(f"no reply on {key}")

    def ladder():
        res["relay"] = first(key_session("relay", "zladder", "act"), {"obs": np.zeros(5, np.float32), "seed": 43})

    try:
        first(key_healthz())
        t = threading.Thread(target=ladder)
        t.start()
        time.sleep(0.1)
        t0 = time.perf_counter()
        h = first(key_healthz())
        dt = time.perf_counter() - t0
        t.join(10)
    finally:
        zs.close()
    assert h["status"] == "ok" and h["busy_sessions"] >= 1
    assert dt < 0.15, f"/healthz over Zenoh took {dt * 1e3:.0f} ms during laddering"
    assert res["relay"]["nfe"] == 8
