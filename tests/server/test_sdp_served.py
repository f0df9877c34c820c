"""Streaming Diffusion Policy served beside the others: its samplers from one file, its
description in ``/models``, its plan cadence and actions over real HTTP, and the specs it
refuses."""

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


def test_served_over_http_it_plans_once_a_chunk_like_the_checkpoint(sdp_ckpt, ckpts, obs_seq):
    srv = ServerProcess(["--ckpt", sdp_ckpt, "--ckpt", ckpts["rnrdp"], "--dp-samplers", "ddim8",
                         "--http", "127.0.0.1:0", *SERVER_THREADS]).start()
    try:
        by = {m["name"]: m for m in list_models(srv.http)}
        assert set(by) == {"tinysdp-sdp-ddim8", "tiny-rnrdp"}
        assert by["tinysdp-sdp-ddim8"]["description"].startswith("Streaming Diffusion Policy, DDIM-8")
        assert by["tiny-rnrdp"]["description"].startswith("RNR-DP: a noise-relaying buffer of f = ")
        obs = obs_seq(17, seed=6)
        with PolicyClient(srv.http, model="tinysdp-sdp-ddim8", seed=4) as pc:
            got, nfes = [], []
            for o in obs:
                got.append(pc.act(o))
                nfes.append(pc.last_timing["nfe"])
        assert nfes == [16] + [0] * 7 + [8] + [0] * 7 + [8]
        ref = load_policy(sdp_ckpt, sampler="ddim", num_inference_steps=8)
        st = ref.new_state(4)
        want = [ref.act(st, torch.as_tensor(o)[None])[0][0].numpy() for o in obs]
        np.testing.assert_allclose(np.stack(got), np.stack(want), **TOL)
    finally:
        assert srv.stop() == 0, srv.log_tail()
