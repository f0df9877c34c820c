"""The Zenoh transport of a real ``rnrdp-serve``: peer mode on loopback, and client mode
through a router."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from rnrdp_client import BadRequest, ModelNotFound, PolicyClient, SessionLost, list_models, wire
from rnrdp_client.protocol import key_create, key_healthz, key_models, key_session
from rnrdp_server.testing import ServerProcess, ZenohRouter, free_port, metric

TOL = dict(rtol=1e-5, atol=1e-5)


@pytest.fixture(scope="module")
def zs(server):
    """A raw Zenoh session connected to the server (multicast scouting off)."""
    import zenoh

    from rnrdp_server.zenoh_transport import make_config

    s = zenoh.open(make_config(connect=[server.zenoh[len("zenoh:") :]], multicast_scouting=False))
    list_models(server.zenoh)  # routes are up
    yield s
    s.close()


def zget(zs, key: str, msg=None, raw: bytes | None = None):
    """(ok: bool, decoded body) of the first reply."""
    payload = raw if raw is not None else (wire.encode(msg) if msg is not None else None)
    for r in zs.get(key, payload=payload, timeout=10):
        if r.ok is not None:
            return True, wire.decode(r.ok.payload.to_bytes())
        return False, wire.decode(r.err.payload.to_bytes())
    raise AssertionError(f"no reply on {key}")


def test_zenoh_models_and_health(server, zs):
    names = {m["name"] for m in list_models(server.zenoh)}
    assert names == {"tiny-rnrdp", "tinydp-dp-ddpm", "tinydp-dp-ddim8"}
    ok, body = zget(zs, key_models())
    assert ok and {m["name"] for m in body["models"]} == names
    ok, body = zget(zs, key_healthz())
    assert ok and body["status"] == "ok"
    ok, body = zget(zs, "rnrdp/tiny-rnrdp/metadata")
    assert ok and body["buffer_size"] == 8


def test_zenoh_episode_matches_inprocess(server, obs_seq, reference):
    """A lone session: its one-NFE acts run inline on Zenoh's thread, with the same results."""
    obs = obs_seq(20, seed=50)
    inline0 = metric(server.http, "rnrdp_inline_acts_total", model="tiny-rnrdp")
    with PolicyClient(server.zenoh, model="tiny-rnrdp", seed=51) as pc:
        got, nfes = [], []
        for i, o in enumerate(obs):
            a = pc.act(o)
            assert a.shape == (3,) and a.dtype == np.float32 and pc.last_timing["step"] == i
            got.append(a)
            nfes.append(pc.last_timing["nfe"])
        assert pc.info()["step"] == 20
    want, want_nfe = reference("tiny-rnrdp", 51, obs)
    assert nfes == want_nfe == [8] + [1] * 19
    np.testing.assert_allclose(np.stack(got), want, **TOL)
    # the laddering first act goes to the worker; of the 19 relaying ones nearly all run inline
    inline = metric(server.http, "rnrdp_inline_acts_total", model="tiny-rnrdp") - inline0
    assert 15 <= inline <= 19, inline


def test_zenoh_dp_lone_session_pops_queued_actions_inline(server, obs_seq, reference):
    """DP over Zenoh, one session: the re-planning act (8 NFEs) goes to the worker, the
    7 acts that pop a queued action run inline; results equal the in-process policy."""
    obs = obs_seq(16, seed=54)
    inline0 = metric(server.http, "rnrdp_inline_acts_total", model="tinydp-dp-ddim8")
    with PolicyClient(server.zenoh, model="tinydp-dp-ddim8", seed=55) as pc:
        got, nfes = [], []
        for o in obs:
            got.append(pc.act(o))
            nfes.append(pc.last_timing["nfe"])
    want, want_nfe = reference("tinydp-dp-ddim8", 55, obs)
    assert nfes == want_nfe
    np.testing.assert_allclose(np.stack(got), want, **TOL)
    inline = metric(server.http, "rnrdp_inline_acts_total", model="tinydp-dp-ddim8") - inline0
    assert 10 <= inline <= nfes.count(0), (inline, nfes)


def test_zenoh_no_inline_hands_every_act_to_the_worker(ckpts, obs_seq, reference):
    zport = free_port()
    srv = ServerProcess(
        ["--ckpt", ckpts["rnrdp"], "--http", "127.0.0.1:0", "--zenoh", "--zenoh-no-multicast",
         "--zenoh-listen", f"tcp/127.0.0.1:{zport}", "--torch-threads", "1", "--no-inline"]
    ).start()
    try:
        obs = obs_seq(10, seed=52)
        with PolicyClient(f"zenoh:tcp/127.0.0.1:{zport}", seed=53) as pc:
            got = [pc.act(o) for o in obs]
        np.testing.assert_allclose(np.stack(got), reference("tiny-rnrdp", 53, obs)[0], **TOL)
        assert metric(srv.http, "rnrdp_inline_acts_total", model="tiny-rnrdp") == 0
        assert metric(srv.http, "rnrdp_batch_size_count", model="tiny-rnrdp") >= 17  # 8 ladder + 9 relay forwards
    finally:
        assert srv.stop() == 0, srv.log_tail()


def test_zenoh_dp_and_concurrent_sessions(server, obs_seq, reference):
    res, errs = {}, []

    def run(i, model):
        try:
            obs = obs_seq(9, seed=60 + i)
            with PolicyClient(server.zenoh, model=model, seed=600 + i) as pc:
                res[i] = ([pc.act(o) for o in obs], model, obs)
        except BaseException as e:  # noqa: BLE001
            errs.append(e)

    ts = [threading.Thread(target=run, args=(i, "tiny-rnrdp" if i % 2 else "tinydp-dp-ddim8")) for i in range(8)]
    for t in ts:
        t.start()
    for t in ts:
        t.join(60)
    assert not errs, errs
    for i, (acts, model, obs) in res.items():
        np.testing.assert_allclose(np.stack(acts), reference(model, 600 + i, obs)[0], **TOL)


def test_zenoh_session_ops_and_key_scheme(server, zs, obs_seq, reference):
    obs = obs_seq(3, seed=70)
    ok, info = zget(zs, key_create("tiny-rnrdp"), {"session_id": "zk-1", "seed": 71, "obs": obs[0]})
    assert ok and info["session_id"] == "zk-1" and info["nfe"] == 7
    ok, rep = zget(zs, key_session("tiny-rnrdp", "zk-1", "act"), {"obs": obs[0], "create": False})
    assert ok and rep["nfe"] == 1 and rep["step"] == 0 and rep["action"].dtype == np.float32
    np.testing.assert_allclose(rep["action"], reference("tiny-rnrdp", 71, obs[:1])[0][0], **TOL)
    ok, info = zget(zs, key_session("tiny-rnrdp", "zk-1", "get"))
    assert ok and info["step"] == 1
    ok, info = zget(zs, key_session("tiny-rnrdp", "zk-1", "reset"))
    assert ok and info["step"] == 0
    # the same session is reachable over HTTP: one engine behind both transports
    with PolicyClient(server.http, model="tiny-rnrdp", session_id="zk-1", seed=71) as pc:
        pc._live = True
        np.testing.assert_allclose(pc.act(obs[0]), reference("tiny-rnrdp", 71, obs[:1])[0][0], **TOL)
    ok, err = zget(zs, key_session("tiny-rnrdp", "zk-1", "get"))
    assert not ok and err["error"]["code"] == "unknown_session"  # the HTTP client deleted it on close


def test_zenoh_errors(server, zs, obs_seq):
    ok, err = zget(zs, key_session("tiny-rnrdp", "zbad", "act"), raw=b"\xc1 not msgpack")
    assert not ok and err["error"]["code"] == "malformed_body" and err["error"]["status"] == 400
    ok, err = zget(zs, key_session("tiny-rnrdp", "zbad", "act"), {"obs": np.zeros(2, np.float32)})
    assert not ok and err["error"]["code"] == "invalid_obs"
    ok, err = zget(zs, key_session("tiny-rnrdp", "zbad", "act"), {"obs": np.zeros(5, np.float32), "model": "tinydp-dp-ddim8"})
    assert not ok and err["error"]["code"] == "invalid_request"
    ok, err = zget(zs, key_session("tiny-rnrdp", "zbad", "frobnicate"))
    assert not ok and err["error"]["code"] == "not_found"
    ok, err = zget(zs, key_session("tiny-rnrdp", "ghost", "delete"))
    assert not ok and err["error"]["code"] == "unknown_session"
    ok, err = zget(zs, key_session("tiny-rnrdp", "ghost", "act"), {"obs": np.zeros(5, np.float32), "create": False})
    assert not ok and err["error"]["code"] == "unknown_session"
    # a session of one model is not reachable under another model's key
    ok, _ = zget(zs, key_session("tiny-rnrdp", "zown", "act"), {"obs": np.zeros(5, np.float32)})
    assert ok
    ok, err = zget(zs, key_session("tinydp-dp-ddim8", "zown", "get"))
    assert not ok and err["error"]["code"] == "session_conflict"
    ok, err = zget(zs, key_session("tinydp-dp-ddim8", "zown", "act"), {"obs": np.zeros(5, np.float32)})
    assert not ok and err["error"]["code"] == "session_conflict"
    # client-side mapping
    with pytest.raises(ModelNotFound):
        PolicyClient(server.zenoh, model="nope", timeout_s=5)
    with PolicyClient(server.zenoh, model="tiny-rnrdp") as pc:
        with pytest.raises(BadRequest, match="shape"):
            pc.act(np.zeros(9))
        pc.act(np.zeros(5))
        zget(zs, key_session("tiny-rnrdp", pc.session_id, "delete"))
        with pytest.raises(SessionLost):
            pc.act(np.zeros(5))
    # the server still answers
    with PolicyClient(server.zenoh, model="tiny-rnrdp") as pc:
        pc.act(np.zeros(5))


def test_zenoh_client_mode_through_a_router(ckpts, obs_seq, reference):
    """Server and client both in client mode, connected only to a Zenoh router."""
    with ZenohRouter() as router:
        ep = router.endpoint
        srv = ServerProcess(
            ["--ckpt", ckpts["rnrdp"], "--no-http", "--zenoh", "--zenoh-mode", "client", "--zenoh-connect", ep,
             "--zenoh-no-multicast", "--torch-threads", "1"]
        ).start()
        try:
            assert "http=off" in srv.ready_line
            obs = obs_seq(4, seed=80)
            with PolicyClient(f"zenoh:{ep}", zenoh_mode="client", seed=81) as pc:
                assert pc.metadata["name"] == "tiny-rnrdp"
                got = [pc.act(o) for o in obs]
            np.testing.assert_allclose(np.stack(got), reference("tiny-rnrdp", 81, obs)[0], **TOL)
        finally:
            assert srv.stop() == 0, srv.log_tail()


def test_zenoh_unreachable_server_is_reported(obs_seq):
    from rnrdp_client import ServerUnavailable

    t0 = time.monotonic()
    with pytest.raises(ServerUnavailable, match="no rnrdp server answered"):
        PolicyClient(f"zenoh:tcp/127.0.0.1:{free_port()}", timeout_s=1.0)
    assert time.monotonic() - t0 < 5
