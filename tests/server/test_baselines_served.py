"""Streaming Diffusion Policy and Consistency Policy served beside the others: their samplers
from one file, their descriptions in ``/models``, their plan cadence and actions over real
HTTP, and the specs they refuse."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from rnrdp.checkpoint import load_policy
from rnrdp_client import PolicyClient, list_models
from rnrdp_server.config import HttpConfig, ModelsConfig, ServerConfig, SpecError
from rnrdp_server.loading import load_served
from rnrdp_server.testing import ServerProcess, make_checkpoint

from .conftest import ACT_DIM, OBS_DIM, SERVER_THREADS

TOL = dict(rtol=1e-4, atol=1e-5)


@pytest.fixture(scope="module")
def sdp_ckpt(tmp_path_factory):
    d = tmp_path_factory.mktemp("sdp")
    return make_checkpoint(d / "tinysdp.pt", "sdp", obs_dim=OBS_DIM, action_dim=ACT_DIM, seed=2, task="tinysdp")


@pytest.fixture(scope="module")
def cp_ckpt(tmp_path_factory):
    d = tmp_path_factory.mktemp("cp")
    return make_checkpoint(d / "tinycp.pt", "cp", obs_dim=OBS_DIM, action_dim=ACT_DIM, seed=3, task="tinycp")


def _cfg(*ckpts: str, **models) -> ServerConfig:
    return ServerConfig(ModelsConfig(list(ckpts), **models), http=HttpConfig("127.0.0.1:0"), device="cpu", precision="fp32")


def test_samplers_of_one_file_share_its_network(sdp_ckpt):
    ms = load_served(_cfg(sdp_ckpt, dp_samplers="ddpm,ddim8,ddim2", dp_action_horizons="8,1"))
    assert [m.name for m in ms] == ["tinysdp-sdp-ddpm", "tinysdp-sdp-ddim8", "tinysdp-sdp-ddim2"]  # T_a is its chunk
    assert all(m.policy.net is ms[0].policy.net for m in ms)
    meta = [m.metadata() for m in ms]
    assert [m["nfe_per_action"] for m in meta] == [50 / 8, 1.0, 0.25]
    assert [m["first_act_nfe"] for m in meta] == [100, 16, 4]
    assert all(m["kind"] == "sdp" and m["action_horizon"] == 8 and m["pred_horizon"] == 16 for m in meta)


def test_what_sdp_cannot_be_served_as_is_one_spec_error(sdp_ckpt):
    with pytest.raises(SpecError, match="async and rtc are Diffusion Policy executions"):
        load_served(_cfg(f"{sdp_ckpt}:ddim8-rtc"))
    with pytest.raises(SpecError, match=r"ddim51: .*num_inference_steps must be in \[1, 50\]"):
        load_served(_cfg(f"{sdp_ckpt}:ddim51"))
    with pytest.raises(SpecError, match="RNR-DP execution"):
        load_served(_cfg(f"{sdp_ckpt}:pipelined"))


def test_a_consistency_policy_is_served_one_step_and_as_the_8_step_chain(cp_ckpt, ckpts):
    ms = load_served(_cfg(cp_ckpt, ckpts["dp"], dp_samplers="ddim8"))
    assert [m.name for m in ms] == ["tinycp-cp-cm1", "tinycp-cp-cm8", "tinydp-dp-ddim8"]  # --dp-samplers are DP's
    assert ms[1].policy.net is ms[0].policy.net
    assert [m.metadata()["nfe_per_action"] for m in ms[:2]] == [1 / 8, 1.0]
    # like DP, any T_a of its plan: one step per action at T_a = 1
    ms = load_served(_cfg(cp_ckpt, dp_action_horizons="8,1"))
    assert [m.name for m in ms] == ["tinycp-cp-cm1", "tinycp-cp-cm8", "tinycp-cp-cm1-ta1", "tinycp-cp-cm8-ta1"]
    assert all(m.policy.net is ms[0].policy.net for m in ms)
    assert [(m.metadata()["action_horizon"], m.metadata()["nfe_per_action"]) for m in ms] == [
        (8, 1 / 8), (8, 1.0), (1, 1.0), (1, 8.0)]
    with pytest.raises(SpecError, match="does not apply to a cp checkpoint; it takes cmN"):
        load_served(_cfg(f"{cp_ckpt}:ddim8"))
    with pytest.raises(SpecError, match="cmN is a Consistency Policy's chain; a DP checkpoint takes ddpm or ddimN"):
        load_served(_cfg(f"{ckpts['dp']}:cm8"))
    with pytest.raises(SpecError, match="served synchronously"):
        load_served(_cfg(f"{cp_ckpt}:cm8-rtc"))


@pytest.mark.parametrize("kind,model,sampler,nfes", [
    ("sdp", "tinysdp-sdp-ddim8", dict(sampler="ddim", num_inference_steps=8), [16] + [0] * 7 + [8] + [0] * 7 + [8]),
    ("cp", "tinycp-cp-cm8", dict(sampler="cm", num_inference_steps=8), [8] + [0] * 7 + [8] + [0] * 7 + [8]),
])
def test_served_over_http_it_plans_once_a_chunk_like_the_checkpoint(kind, model, sampler, nfes, sdp_ckpt, cp_ckpt, ckpts,
                                                                     obs_seq):
    path = sdp_ckpt if kind == "sdp" else cp_ckpt
    srv = ServerProcess(["--ckpt", path, "--ckpt", ckpts["rnrdp"], "--dp-samplers", "ddim8",
                         "--http", "127.0.0.1:0", *SERVER_THREADS]).start()
    try:
        by = {m["name"]: m for m in list_models(srv.http)}
        assert model in by and "tiny-rnrdp" in by
        assert by[model]["kind"] == kind
        assert by[model]["description"].startswith(
            "Streaming Diffusion Policy, DDIM-8" if kind == "sdp" else "Consistency Policy, a 8-step chain")
        assert by["tiny-rnrdp"]["description"].startswith("RNR-DP: a noise-relaying buffer of f = ")
        obs = obs_seq(17, seed=6)
        with PolicyClient(srv.http, model=model, seed=4) as pc:
            got, got_nfe = [], []
            for o in obs:
                got.append(pc.act(o))
                got_nfe.append(pc.last_timing["nfe"])
        assert got_nfe == nfes
        ref = load_policy(path, **sampler)
        st = ref.new_state(4)
        want = [ref.act(st, torch.as_tensor(o)[None])[0][0].numpy() for o in obs]
        np.testing.assert_allclose(np.stack(got), np.stack(want), **TOL)
    finally:
        assert srv.stop() == 0, srv.log_tail()
