"""The HTTP API of a real ``rnrdp-serve``: episodes, exactness, batching, DP chunking."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from rnrdp_client import PolicyClient, list_models
from rnrdp_server import schemas
from rnrdp_server.testing import ServerProcess, metric

from .conftest import run_concurrent_sessions

TOL = dict(rtol=1e-5, atol=1e-5)
META_KEYS = {
    "name", "kind", "env_id", "control_mode", "obs_dim", "action_dim", "obs_horizon", "buffer_size",
    "action_horizon", "nfe_per_action", "sampler", "max_episode_steps", "control_hz",
}


def test_models_metadata_first(server, raw):
    st, body, ctype = raw.request("GET", "/models", headers={"Accept": None, "Content-Type": None})
    assert st == 200 and "json" in ctype  # bodiless GETs default to JSON (curl)
    schemas.ModelList.model_validate(body)
    by = {m["name"]: m for m in body["models"]}
    assert set(by) == {"tiny-rnrdp", "tinydp-dp-ddpm", "tinydp-dp-ddim8"}
    assert body["default"] is None
    for m in by.values():
        assert META_KEYS <= set(m)
    r = by["tiny-rnrdp"]
    assert (r["kind"], r["buffer_size"], r["obs_horizon"], r["action_horizon"], r["first_act_nfe"]) == ("rnrdp", 8, 2, 1, 8)
    assert (r["obs_dim"], r["action_dim"], r["nfe_per_action"], r["sampler"]) == (5, 3, 1.0, None)
    d8, dd = by["tinydp-dp-ddim8"], by["tinydp-dp-ddpm"]
    assert (d8["sampler"], d8["num_inference_steps"], d8["action_horizon"], d8["nfe_per_action"]) == ("ddim", 8, 8, 1.0)
    assert (dd["sampler"], dd["num_inference_steps"], dd["nfe_per_action"]) == ("ddpm", 100, 12.5)
    assert d8["checkpoint"] == dd["checkpoint"]
    st, one, _ = raw.request("GET", "/models/tiny-rnrdp")
    assert st == 200 and one == r
    assert {m["name"] for m in list_models(server.http)} == set(by)


def test_healthz(raw):
    st, body, _ = raw.request("GET", "/healthz")
    assert st == 200 and body["status"] == "ok"
    schemas.Health.model_validate(body)


def test_full_episode_shapes_and_steps(server, obs_seq, reference):
    obs = obs_seq(40, seed=1)
    inline0 = metric(server.http, "rnrdp_inline_acts_total", model="tiny-rnrdp")
    with PolicyClient(server.http, model="tiny-rnrdp", seed=11) as pc:
        assert pc.metadata["name"] == "tiny-rnrdp" and pc.metadata["buffer_size"] == 8
        got, nfes = [], []
        for i, o in enumerate(obs):
            a = pc.act(o)
            assert a.shape == (3,) and a.dtype == np.float32
            t = pc.last_timing
            assert t["step"] == i
            assert {"rtt_ms", "queue_ms", "compute_ms", "nfe", "step"} <= set(t)
            assert t["rtt_ms"] >= t["compute_ms"] >= 0 and t["queue_ms"] >= 0
            got.append(a)
            nfes.append(t["nfe"])
        info = pc.info()
        assert info["step"] == 40 and info["nfe_total"] == 8 + 39 and info["phase"] == "relaying"
    assert nfes == [8] + [1] * 39
    want, want_nfe = reference("tiny-rnrdp", 11, obs)
    assert want_nfe == nfes
    np.testing.assert_allclose(np.stack(got), want, **TOL)
    # HTTP acts always go to the worker: the event loop is never held for a forward
    assert metric(server.http, "rnrdp_inline_acts_total", model="tiny-rnrdp") == inline0


def test_create_with_first_obs_ladders_before_the_loop(server, obs_seq, reference):
    obs = obs_seq(6, seed=2)
    with PolicyClient(server.http, model="tiny-rnrdp", seed=5) as pc:
        info = pc.create(first_obs=obs[0])
        assert info["nfe"] == 7 and info["step"] == 0 and info["phase"] == "relaying"  # f-1 laddering steps
        got = []
        for o in obs:
            got.append(pc.act(o))
            assert pc.last_timing["nfe"] == 1
    np.testing.assert_allclose(np.stack(got), reference("tiny-rnrdp", 5, obs)[0], **TOL)


def test_reset_restarts_the_episode(server, obs_seq):
    obs = obs_seq(5, seed=3)
    with PolicyClient(server.http, model="tiny-rnrdp", seed=9) as pc:
        first = [pc.act(o) for o in obs]
        pc.reset()
        assert pc.info()["step"] == 0
        again = [pc.act(o) for o in obs]
        assert pc.last_timing["step"] == 4
        np.testing.assert_allclose(np.stack(first), np.stack(again), **TOL)
        pc.reset(seed=10)
        other = pc.act(obs[0])
        assert pc.last_timing["nfe"] == 8
        assert not np.allclose(other, first[0])


def test_sixteen_concurrent_sessions_equal_each_alone(server, obs_seq, reference):
    n_sessions, n_acts = 16, 12
    batches: list[int] = []

    def session(i: int, start):
        obs = obs_seq(n_acts, seed=100 + i)
        with PolicyClient(server.http, model="tiny-rnrdp", seed=1000 + i) as pc:
            start()
            out = []
            for o in obs:
                out.append(pc.act(o))
                batches.append(pc.last_timing["batch"])
            return out

    results = run_concurrent_sessions(n_sessions, session)
    for i in range(n_sessions):
        want, _ = reference("tiny-rnrdp", 1000 + i, obs_seq(n_acts, seed=100 + i))
        np.testing.assert_allclose(np.stack(results[i]), want, **TOL)
    assert max(batches) > 1, "16 concurrent sessions never shared a forward"


@pytest.mark.parametrize("model,K", [("tinydp-dp-ddim8", 8), ("tinydp-dp-ddpm", 100)])
def test_dp_chunking_costs_one_denoise_per_chunk(server, obs_seq, reference, model, K):
    obs = obs_seq(9, seed=4)
    with PolicyClient(server.http, model=model, seed=3) as pc:
        assert pc.metadata["action_horizon"] == 8
        got, nfes = [], []
        for o in obs:
            got.append(pc.act(o))
            nfes.append(pc.last_timing["nfe"])
    assert nfes == [K] + [0] * 7 + [K]
    want, want_nfe = reference(model, 3, obs)
    assert want_nfe == nfes
    np.testing.assert_allclose(np.stack(got), want, **TOL)


def test_dp_action_horizon_served_side_by_side(ckpts, obs_seq):
    """``--dp-action-horizon 8,3``: one network, served as T_a = 8 (the checkpoint's own,
    name unchanged) and T_a = 3 (``-ta3``), each re-planning on its own cadence with the
    actions of an in-process policy at that T_a."""
    import dataclasses

    import torch

    from rnrdp.checkpoint import build_policy, load_checkpoint

    srv = ServerProcess(["--ckpt", ckpts["dp"], "--dp-samplers", "ddim8", "--dp-action-horizon", "8,3",
                         "--http", "127.0.0.1:0", "--torch-threads", "1"]).start()
    try:
        by = {m["name"]: m for m in list_models(srv.http)}
        assert set(by) == {"tinydp-dp-ddim8", "tinydp-dp-ddim8-ta3"}
        assert (by["tinydp-dp-ddim8"]["action_horizon"], by["tinydp-dp-ddim8-ta3"]["action_horizon"]) == (8, 3)
        assert by["tinydp-dp-ddim8-ta3"]["nfe_per_action"] == pytest.approx(8 / 3)
        obs = obs_seq(7, seed=8)
        with PolicyClient(srv.http, model="tinydp-dp-ddim8-ta3", seed=2) as pc:
            got, nfes = [], []
            for o in obs:
                got.append(pc.act(o))
                nfes.append(pc.last_timing["nfe"])
        assert nfes == [8, 0, 0, 8, 0, 0, 8]
        ck = load_checkpoint(ckpts["dp"])
        ref = build_policy(dataclasses.replace(ck, config=dataclasses.replace(ck.config, action_horizon=3)),
                           sampler="ddim", num_inference_steps=8)
        st = ref.new_state(2)
        with torch.no_grad():
            want = [ref.act(st, torch.as_tensor(o)[None])[0][0].numpy() for o in obs]
        np.testing.assert_allclose(np.stack(got), np.stack(want), **TOL)
    finally:
        assert srv.stop() == 0, srv.log_tail()


def test_ddpm_and_ddim8_side_by_side_from_one_checkpoint(server, obs_seq):
    obs = obs_seq(8, seed=5)
    out: dict[str, list] = {}

    def run(model):
        with PolicyClient(server.http, model=model, seed=1) as pc:
            out[model] = [pc.act(o) for o in obs]

    ts = [threading.Thread(target=run, args=(m,)) for m in ("tinydp-dp-ddpm", "tinydp-dp-ddim8")]
    for t in ts:
        t.start()
    for t in ts:
        t.join(60)
    assert set(out) == {"tinydp-dp-ddpm", "tinydp-dp-ddim8"}
    assert not np.allclose(np.stack(out["tinydp-dp-ddpm"]), np.stack(out["tinydp-dp-ddim8"]))


def test_json_bodies_for_curl(raw, obs_seq, reference, code_of):
    obs = obs_seq(3, seed=6)
    st, body, ctype = raw.json("POST", "/session/json-1/act", {"obs": obs[0].tolist(), "model": "tiny-rnrdp", "seed": 4})
    assert st == 200 and "json" in ctype, body
    schemas.ActReply.model_validate(body)
    assert isinstance(body["action"], list) and len(body["action"]) == 3 and body["nfe"] == 8 and body["step"] == 0
    st, body2, _ = raw.json("POST", "/session/json-1/act", {"obs": {"state": obs[1].tolist(), "wrist_rgb": [[0, 1], [2, 3]]}})
    assert st == 200 and body2["step"] == 1
    # the ndarray map works in JSON too, with base64 data
    import base64

    nd = {"__ndarray__": True, "dtype": "<f4", "shape": [5], "data": base64.b64encode(obs[2].tobytes()).decode()}
    st, body3, _ = raw.json("POST", "/session/json-1/act", {"obs": nd})
    assert st == 200 and body3["step"] == 2
    want, _ = reference("tiny-rnrdp", 4, obs)
    np.testing.assert_allclose(np.array([body["action"], body2["action"], body3["action"]]), want, **TOL)
    # Accept wins over the request's type
    st, b, ctype = raw.request("GET", "/session/json-1", headers={"Accept": "application/msgpack"})
    assert st == 200 and "msgpack" in ctype and b["step"] == 3
    st, b, _ = raw.json("POST", "/session/json-1/reset", {})
    assert st == 200 and b["step"] == 0
    st, b, _ = raw.json("DELETE", "/session/json-1")
    assert st == 200 and b["deleted"] is True
    st, b, _ = raw.json("GET", "/session/json-1")
    assert st == 404 and code_of(b) == "unknown_session"


def test_session_routes(raw, obs_seq, code_of):
    obs = obs_seq(2, seed=7)
    st, info, _ = raw.msg("POST", "/session", {"model": "tiny-rnrdp", "seed": 2})
    assert st == 201 and info["phase"] == "fresh" and info["nfe"] == 0
    schemas.SessionSummary.model_validate(info)
    sid = info["session_id"]
    st, info, _ = raw.msg("POST", f"/session/{sid}/reset", {"obs": obs[0]})
    assert st == 200 and info["nfe"] == 7 and info["phase"] == "relaying"
    st, rep, _ = raw.msg("POST", f"/session/{sid}/act", {"obs": obs[1], "create": False})
    assert st == 200 and rep["nfe"] == 1 and rep["step"] == 0
    assert isinstance(rep["action"], np.ndarray) and rep["action"].dtype == np.float32
    st, info, _ = raw.request("GET", f"/session/{sid}")
    assert st == 200 and info["step"] == 1 and info["nfe_total"] == 8 and info["busy"] is False
    assert 0 < info["state_bytes"] < 64 * 1024
    st, body, _ = raw.msg("POST", "/session", {"session_id": sid, "model": "tiny-rnrdp"})
    assert st == 409 and code_of(body) == "session_conflict"
    st, body, _ = raw.request("DELETE", f"/session/{sid}")
    rid = rep["replica_id"]  # every reply names the replica; a server-named id starts with it
    assert sid.startswith(rid + ".") and info["replica_id"] == rid
    assert st == 200 and body == {"session_id": sid, "model": "tiny-rnrdp", "deleted": True, "step": 1, "replica_id": rid}
    st, body, _ = raw.msg("POST", f"/session/{sid}/act", {"obs": obs[1], "create": False})
    assert st == 404 and code_of(body) == "unknown_session"
    for method, path in (("POST", f"/session/{sid}/reset"), ("DELETE", f"/session/{sid}"), ("GET", f"/session/{sid}")):
        st, body, _ = raw.request(method, path)
        assert st == 404 and code_of(body) == "unknown_session", (method, path)


def test_metrics_exposition(server, raw):
    with PolicyClient(server.http, model="tiny-rnrdp") as pc:
        pc.act(np.zeros(5, np.float32))
    st, text, ctype = raw.request("GET", "/metrics", headers={"Accept": None, "Content-Type": None})
    assert st == 200 and ctype.startswith("text/plain")
    text = text.decode()
    for name in (
        'rnrdp_requests_total{op="act",status="200",transport="http"}',
        "rnrdp_request_latency_seconds_bucket",
        'rnrdp_batch_size_bucket{le="1.0",model="tiny-rnrdp"}',
        'rnrdp_active_sessions{model="tiny-rnrdp"}',
        "rnrdp_queue_seconds_bucket",
        "rnrdp_compute_seconds_bucket",
        "rnrdp_forward_seconds_bucket",
        "rnrdp_evicted_sessions_total",
    ):
        assert name in text, name


def test_openapi_declares_both_media_types_and_errors(raw):
    st, doc, _ = raw.request("GET", "/openapi.json", headers={"Accept": None, "Content-Type": None})
    assert st == 200
    comps = doc["components"]["schemas"]

    def refs(node):
        if isinstance(node, dict):
            for k, v in node.items():
                if k == "$ref":
                    yield v
                else:
                    yield from refs(v)
        elif isinstance(node, list):
            for v in node:
                yield from refs(v)

    for r in refs(doc):
        assert r.startswith("#/components/schemas/") and r.rsplit("/", 1)[1] in comps, r
    paths = doc["paths"]
    act = paths["/session/{session_id}/act"]["post"]
    assert set(act["requestBody"]["content"]) == {"application/msgpack", "application/json"}
    assert act["requestBody"]["required"] is True
    for code in ("200", "400", "404", "409", "410", "413", "415", "422", "429", "500", "503"):
        assert code in act["responses"], code
        assert set(act["responses"][code]["content"]) >= {"application/msgpack", "application/json"}
    assert act["responses"]["422"]["content"]["application/json"]["schema"]["$ref"].endswith("/ErrorResponse")
    for path, method in (("/session", "post"), ("/session/{session_id}/reset", "post"), ("/session/{session_id}", "get"),
                         ("/session/{session_id}", "delete"), ("/models", "get"), ("/models/{name}", "get"),
                         ("/healthz", "get"), ("/metrics", "get")):
        assert method in paths[path], (path, method)
    assert "HTTPValidationError" not in comps
    # this server serves three models: a create must name one of them, an act may leave it
    # out (for a session that exists) (fit_to_server)
    names = ["tiny-rnrdp", "tinydp-dp-ddpm", "tinydp-dp-ddim8"]
    assert comps["ActRequest"]["required"] == ["obs"]
    assert comps["ActRequest"]["properties"]["model"]["anyOf"] == [{"type": "string", "enum": names}, {"type": "null"}]
    assert comps["CreateRequest"]["required"] == ["model"]
    assert comps["CreateRequest"]["properties"]["model"]["enum"] == names and "anyOf" not in comps["CreateRequest"]["properties"]["model"]
