"""``rnrdp-serve --precision``: a real server in bf16 reports it on /models and serves the
in-process bf16 policy's actions, batched or alone, over HTTP and Zenoh."""

from __future__ import annotations


import numpy as np
import pytest

from rnrdp.checkpoint import load_policy
from rnrdp.precision import TOLERANCE, apply_precision
from rnrdp_client import PolicyClient
from rnrdp_server.testing import ServerProcess, free_port

from .conftest import SERVER_THREADS, act_concurrently, action_span, in_process_actions



@pytest.fixture(scope="module")
def bf16_server(ckpts):
    zport = free_port()
    srv = ServerProcess(
        ["--ckpt", ckpts["rnrdp"], "--ckpt", f"dp={ckpts['dp']}:ddim8", "--precision", "bf16", "--http", "127.0.0.1:0",
         "--zenoh", "--zenoh-no-multicast", "--zenoh-listen", f"tcp/127.0.0.1:{zport}", *SERVER_THREADS]
    ).start()
    srv.zenoh = f"zenoh:tcp/127.0.0.1:{zport}"
    yield srv
    assert srv.stop() == 0, srv.log_tail()


def _bf16_policy(path, **kw):
    p = load_policy(path, **kw)
    assert apply_precision(p, "bf16", 32).precision == "bf16"
    return p


def test_models_report_bf16_and_its_check(bf16_server, raw_for):
    raw = raw_for(bf16_server.http)
    try:
        status, body, _ = raw.json("GET", "/models")
    finally:
        raw.close()
    assert status == 200
    for m in body["models"]:
        assert m["precision"] == "bf16" and m["bf16_from_batch"] == 1, m
        d = m["precision_detail"]
        assert d["requested"] == "bf16" and 0 < d["bf16_check"]["max_rel"] <= TOLERANCE
    assert "--precision bf16: bf16, bf16 from batch 1" in bf16_server.log_tail()


@pytest.fixture(scope="module")
def default_server(ckpts):
    """``rnrdp-serve`` with no --precision flag: auto."""
    srv = ServerProcess(["--ckpt", ckpts["rnrdp"], "--ckpt", f"dp={ckpts['dp']}:ddim8", "--http", "127.0.0.1:0",
                         *SERVER_THREADS], defaults=False).start()
    yield srv
    assert srv.stop() == 0, srv.log_tail()


def test_default_server_reports_auto_and_what_it_chose(default_server):
    import json
    import urllib.request

    with urllib.request.urlopen(default_server.http + "/models", timeout=30) as r:
        body = json.loads(r.read())
    assert body["models"]
    for m in body["models"]:
        d = m["precision_detail"]
        assert d["requested"] == "auto" and [r["batch"] for r in d["bf16_check"]["sweep"]][0] == 1
        if m["bf16_from_batch"] is None:  # tiny networks: bf16 never pays on a CPU
            assert m["precision"] == "fp32" and "not faster" in d["note"]
        else:
            assert m["precision"] in ("bf16", "mixed")


def test_fp32_server_reports_fp32(server, raw):
    status, body, _ = raw.json("GET", "/models")
    assert status == 200
    for m in body["models"]:
        assert m["precision"] == "fp32" and m["bf16_from_batch"] is None
        assert m["precision_detail"]["requested"] == "fp32"


@pytest.mark.parametrize("transport", ["http", "zenoh"])
def test_bf16_sessions_batched_equal_each_alone_within_the_tolerance(bf16_server, ckpts, obs_seq, transport):
    pol = _bf16_policy(ckpts["rnrdp"])
    span = action_span(pol)
    url = bf16_server.http if transport == "http" else bf16_server.zenoh
    n, acts = 6, 10
    got, batches = act_concurrently(url, "tiny-rnrdp", [40 + i for i in range(n)], obs_seq, acts)
    for i in range(n):
        want = in_process_actions(pol, 40 + i, obs_seq(acts, seed=i))
        assert (np.abs(got[i] - want) / span).max() <= TOLERANCE, i
    assert max(batches) > 1, "the sessions never shared a forward"


def test_bf16_dp_chunk_matches_the_in_process_bf16_policy(bf16_server, ckpts, obs_seq):
    pol = _bf16_policy(ckpts["dp"], sampler="ddim", num_inference_steps=8)
    obs = obs_seq(9, seed=3)
    with PolicyClient(bf16_server.http, model="dp", seed=8) as pc:
        got = np.stack([pc.act(o) for o in obs])
    assert (np.abs(got - in_process_actions(pol, 8, obs)) / action_span(pol)).max() <= TOLERANCE


def test_bad_precision_is_one_line(ckpts):
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-m", "rnrdp_server.cli", "--ckpt", ckpts["rnrdp"], "--precision", "fp16", "--no-http",
                        "--zenoh"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "--precision" in r.stderr and "fp16" in r.stderr and "Traceback" not in r.stderr


def test_load_models_checks_each_network_once_and_shares_the_choice(ckpts):
    from rnrdp.precision import MixedNet
    from rnrdp_server.cli import load_models
    from rnrdp_server.config import parse_ckpt_spec
    from rnrdp_server.engine import ServedModel

    ms = load_models([parse_ckpt_spec(ckpts["dp"]), parse_ckpt_spec(ckpts["rnrdp"])], "ddim4,ddim8", "cpu", "ladder", precision="bf16")
    dp4, dp8, relay = ms
    assert isinstance(dp4.policy.net, MixedNet) and dp8.policy.net is dp4.policy.net and dp8.precision is dp4.precision
    assert relay.policy.net is not dp4.policy.net and relay.precision.precision == "bf16"
    for m in ms:
        meta = m.metadata()
        assert meta["precision"] == "bf16" and meta["bf16_from_batch"] == 1 and meta["cuda_graphs"] is False
    fp32 = load_models([parse_ckpt_spec(ckpts["rnrdp"])], "ddim8", "cpu", "ladder")[0]  # the function's default: fp32, unchecked
    assert not isinstance(fp32.policy.net, MixedNet) and fp32.metadata()["precision"] == "fp32"
    assert ServedModel("x", fp32.policy).metadata()["precision"] == "fp32"  # built without load_models: fp32
