"""``rnrdp-serve --runtime``: a real server running its forwards on OpenVINO (or ONNX Runtime)
reports it and its check on /models, serves the in-process runtime policy's actions to
concurrent sessions over HTTP and Zenoh, and a restart reads the exports from the cache."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from rnrdp import runtime
from rnrdp.checkpoint import load_policy
from rnrdp.runtime import apply_runtime
from rnrdp_client import PolicyClient
from rnrdp_server.testing import ServerProcess, free_port

from .conftest import SERVER_THREADS, act_concurrently, action_span, in_process_actions

pytestmark = pytest.mark.integration


@pytest.fixture(scope="module")
def ov_server(ckpts):
    zport = free_port()
    srv = ServerProcess(
        ["--ckpt", ckpts["rnrdp"], "--ckpt", f"dp={ckpts['dp']}:ddim8", "--runtime", "openvino", "--precision", "fp32",
         "--http", "127.0.0.1:0", "--zenoh", "--zenoh-no-multicast", "--zenoh-listen", f"tcp/127.0.0.1:{zport}",
         *SERVER_THREADS]
    ).start()
    srv.zenoh = f"zenoh:tcp/127.0.0.1:{zport}"
    yield srv
    assert srv.stop() == 0, srv.log_tail()


def _policies(path, **kw):
    """(torch policy, the same on OpenVINO) in process."""
    ref, ov = load_policy(path, **kw), load_policy(path, **kw)
    assert apply_runtime(ov, "openvino", checkpoint=path).runtime == "openvino"
    return ref, ov


def test_models_report_the_runtime_and_its_check(ov_server, ckpts, raw_for):
    raw = raw_for(ov_server.http)
    try:
        status, body, _ = raw.json("GET", "/models")
    finally:
        raw.close()
    assert status == 200 and len(body["models"]) == 2
    for m in body["models"]:
        d = m["runtime_detail"]
        assert m["runtime"] == "openvino" and d["requested"] == "openvino", m
        assert 0 <= d["check"]["max_rel"] <= runtime.TOLERANCE
        assert d["exports"] and all(Path(f).is_file() for f in d["exports"])
        assert all(Path(f).parent.name == Path(m["checkpoint"]).name + ".runtime" for f in d["exports"])  # next to it
    assert "--runtime openvino (" in ov_server.log_tail()


@pytest.mark.parametrize("transport", ["http", "zenoh"])
def test_batched_sessions_act_like_the_in_process_runtime_policy(ov_server, ckpts, obs_seq, transport):
    ref, ov = _policies(ckpts["rnrdp"])
    span = action_span(ov)
    url = ov_server.http if transport == "http" else ov_server.zenoh
    n, acts = 5, 10
    got, batches = act_concurrently(url, "tiny-rnrdp", [70 + i for i in range(n)], obs_seq, acts)
    for i in range(n):
        obs = obs_seq(acts, seed=i)
        assert (np.abs(got[i] - in_process_actions(ov, 70 + i, obs)) / span).max() <= 1e-5, i
        assert (np.abs(got[i] - in_process_actions(ref, 70 + i, obs)) / span).max() <= runtime.TOLERANCE, i
    assert max(batches) > 1, "the sessions never shared a forward"


def test_dp_chunks_match_torch_within_the_tolerance(ov_server, ckpts, obs_seq):
    ref, ov = _policies(ckpts["dp"], sampler="ddim", num_inference_steps=8)
    obs = obs_seq(12, seed=3)
    with PolicyClient(ov_server.http, model="dp", seed=9) as pc:
        got = np.stack([pc.act(o) for o in obs])
    assert (np.abs(got - in_process_actions(ref, 9, obs)) / action_span(ref)).max() <= runtime.TOLERANCE
    assert (np.abs(got - in_process_actions(ov, 9, obs)) / action_span(ov)).max() <= 1e-5


def test_a_restart_reads_the_exports_from_the_cache(ov_server, ckpts):
    ov_server.log_tail()  # the first server exported them (or an earlier test's policy did)
    srv = ServerProcess(["--ckpt", ckpts["rnrdp"], "--runtime", "onnxruntime", "--precision", "fp32",
                         "--http", "127.0.0.1:0", *SERVER_THREADS]).start()
    try:
        import json
        import urllib.request

        with urllib.request.urlopen(srv.http + "/models", timeout=30) as r:
            (m,) = json.loads(r.read())["models"]
        assert m["runtime"] == "onnxruntime" and m["runtime_detail"]["exported"] is False
        assert "--runtime onnxruntime (read from the cache" in srv.log_tail()
    finally:
        assert srv.stop() == 0, srv.log_tail()
