"""``rnrdp_server.loading``: a ``ServerConfig``'s model specs -> served models, on real tiny
checkpoints (``rnrdp_server.testing.make_checkpoint``)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from rnrdp.checkpoint import load_policy
from rnrdp_server.config import HttpConfig, ModelsConfig, ServerConfig, SpecError
from rnrdp_server.loading import load_served, resolve_device
from rnrdp_server.testing import make_checkpoint


def _cfg(*ckpts: str, **models) -> ServerConfig:
    return ServerConfig(ModelsConfig(list(ckpts), **models), http=HttpConfig("127.0.0.1:0"), device="cpu", precision="fp32")


def test_one_file_one_network_however_many_models(ckpts):
    ms = load_served(_cfg(ckpts["dp"], ckpts["rnrdp"], dp_samplers="ddpm,ddim8", dp_action_horizons="8,1"))
    assert [m.name for m in ms] == [
        "tinydp-dp-ddpm", "tinydp-dp-ddim8", "tinydp-dp-ddpm-ta1", "tinydp-dp-ddim8-ta1", "tiny-rnrdp",
    ]
    dp = ms[:4]
    assert all(m.policy.model is dp[0].policy.model and m.policy.net is dp[0].policy.net for m in dp)
    assert [m.policy.cfg.action_horizon for m in dp] == [8, 8, 1, 1]
    assert ms[4].policy.model is not dp[0].policy.model and ms[4].init == "ladder"
    for m in ms:
        meta = m.metadata()
        assert meta["checkpoint"] in (ckpts["dp"], ckpts["rnrdp"]) and meta["precision"] == "fp32" and meta["compiled"]
        assert meta["device"] == "cpu" and meta["cuda_graphs"] is False


def _actions(pol, obs, seed: int = 5) -> np.ndarray:
    st = pol.new_state(seed)
    return np.stack([pol.act(st, o)[0].numpy() for o in obs])


def test_served_models_act_like_the_checkpoint_loaded_directly(ckpts):
    relay, dp8, dp2 = load_served(_cfg(ckpts["rnrdp"], ckpts["dp"], init="noise", compile=False, dp_samplers="ddim8,ddim2"))
    assert relay.metadata()["first_act_nfe"] == 1 and not relay.metadata()["compiled"]
    assert dp2.policy.model is dp8.policy.model  # the twin borrows the first sampler's network
    rng = np.random.default_rng(0)
    obs = [torch.tensor(rng.normal(size=(1, 5)), dtype=torch.float32) for _ in range(12)]
    refs = (
        (relay, load_policy(ckpts["rnrdp"], init="noise")),
        (dp8, load_policy(ckpts["dp"], sampler="ddim", num_inference_steps=8)),
        (dp2, load_policy(ckpts["dp"], sampler="ddim", num_inference_steps=2)),
    )
    for served, ref in refs:
        np.testing.assert_allclose(_actions(served.policy, obs), _actions(ref, obs), rtol=1e-5, atol=1e-5, err_msg=served.name)
    assert not np.allclose(_actions(dp8.policy, obs), _actions(dp2.policy, obs))  # the samplers do differ


def test_a_name_is_the_stem_of_a_file_served_as_several_models(ckpts, tmp_path):
    """Two DP files of one task, each at two T_a (the multimodal study's servers), side by side."""
    mm = make_checkpoint(tmp_path / "mm.pt", "dp", obs_dim=5, action_dim=3, seed=3, task="tinydp")
    ms = load_served(_cfg(ckpts["dp"], f"mm={mm}", f"mm8={mm}:ddim8", dp_action_horizons="8,1"))
    assert [m.name for m in ms] == [
        "tinydp-dp-ddim8", "tinydp-dp-ddim8-ta1", "mm-ddim8", "mm-ddim8-ta1", "mm8-ddim8", "mm8-ddim8-ta1",
    ]
    assert ms[2].policy.model is not ms[0].policy.model and ms[3].policy.cfg.action_horizon == 1
    assert ms[2].checkpoint == str(mm)
    relays = load_served(_cfg(ckpts["rnrdp"], f"r={ckpts['rnrdp']}", rnrdp_modes="relay,lookahead"))
    assert [m.name for m in relays] == ["tiny-rnrdp", "tiny-rnrdp-lookahead", "r", "r-lookahead"]


def test_a_spec_that_cannot_be_served_is_one_spec_error(ckpts, tmp_path):
    with pytest.raises(SpecError, match="no such checkpoint"):
        load_served(_cfg(str(tmp_path / "missing.pt")))
    with pytest.raises(SpecError, match="takes no sampler"):
        load_served(_cfg(f"{ckpts['rnrdp']}:ddim8"))
    with pytest.raises(SpecError, match=r"several models would be named \['tiny-rnrdp'\]"):
        load_served(_cfg(ckpts["rnrdp"], ckpts["rnrdp"]))
    with pytest.raises(SpecError, match=r"several models would be named \['x-ddim8', 'x-ddpm'\]"):
        load_served(_cfg(f"x={ckpts['dp']}", f"x={ckpts['dp']}", dp_samplers="ddpm,ddim8"))
    # a second file of the same task gets its own name, so both can be served
    other = make_checkpoint(tmp_path / "other.pt", "rnrdp", obs_dim=5, action_dim=3, seed=7)
    assert [m.name for m in load_served(_cfg(ckpts["rnrdp"], f"other={other}"))] == ["tiny-rnrdp", "other"]


def test_device_is_resolved_like_the_flag(monkeypatch):
    assert resolve_device("CPU") == "cpu"
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert resolve_device("auto") == "cpu"
    with pytest.raises(SpecError, match="--device cuda: CUDA is not available"):
        resolve_device("cuda")
    with pytest.raises(SpecError, match="got 'mps'"):
        resolve_device("mps")
