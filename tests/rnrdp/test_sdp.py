"""Streaming Diffusion Policy: the chunk ladder, NFE accounting, honest labels, batching,
snapshots, its fused level embedding and its config's checks."""

import pytest
import torch

from rnrdp.config import ConfigError, PolicyConfig
from rnrdp.normalizer import MinMaxNormalizer
from rnrdp.policy import build_model
from rnrdp.sdp import StreamingPolicy, plan_strides
from rnrdp.state import StreamState
from rnrdp.train.levels import sdp_levels

SMALL = dict(down_dims=(16, 32, 64), step_embed_dim=16)


def make_sdp(seed=0, obs_dim=5, action_dim=3, **kw):
    torch.manual_seed(seed)
    cfg = PolicyConfig(kind="sdp", obs_dim=obs_dim, action_dim=action_dim, **{**SMALL, **kw.pop("cfg", {})})
    on = MinMaxNormalizer(low=-torch.ones(obs_dim) * 2, high=torch.ones(obs_dim) * 2)
    an = MinMaxNormalizer(low=-torch.ones(action_dim) * 3, high=torch.ones(action_dim) * 3)
    return StreamingPolicy(cfg, build_model(cfg), on, an, **kw)


def test_plan_strides_sum_to_the_chunk_and_refuse_more_steps_than_levels():
    assert plan_strides(50, 8) == [6, 6, 7, 6, 6, 7, 6, 6]
    assert plan_strides(50, 50) == [1] * 50 and plan_strides(25, 1) == [25]
    with pytest.raises(ValueError, match=r"in \[1, 50\], got 51"):
        plan_strides(50, 51)


@pytest.mark.parametrize("sampler,steps,plan", [("ddim", 8, 8), ("ddim", 1, 1), ("ddpm", None, 50)])
def test_one_plan_per_chunk_and_a_warm_up_first(sampler, steps, plan):
    p = make_sdp(sampler=sampler, num_inference_steps=steps)  # T_p = 16 in 2 chunks of T_a = 8, K = 100
    st = p.new_state([0, 1])
    costs = [p.act(st, torch.randn(2, 5))[1].tolist() for _ in range(17)]
    assert costs == [[2 * plan] * 2] + ([[0, 0]] * 7 + [[plan, plan]]) * 2
    assert p.nfe_per_action() == plan / 8 and p.first_act_nfe == 2 * plan


@pytest.mark.parametrize("chunks,sampler,steps", [(2, "ddim", 4), (4, "ddim", 3), (2, "ddpm", None)])
def test_every_label_is_the_level_its_slot_holds(chunks, sampler, steps):
    """Follow each slot's true level from pure noise (K - 1), lowering exactly the slots the
    policy says it lowers, by its stride, and resetting a chunk that enters fresh: the labels
    the network sees must be those levels, through the warm-up and three plans."""
    p = make_sdp(cfg=dict(pred_horizon=4 * chunks, action_horizon=4), sampler=sampler, num_inference_steps=steps)
    K, L, ta = 100, 4 * chunks, 4
    st = p.new_state(3)
    true = torch.full((L,), K - 1)
    plans = 0
    while plans < 3:
        p.observe(st, torch.randn(1, 5))
        while bool(p.needs_forward(st)):
            labels, lowered, stride = p.labels(st)
            assert torch.equal(labels[0], true), (plans, labels[0].tolist(), true.tolist())
            true = torch.where(lowered[0], true - stride[0], true)
            p.forward(st)
            if int(st.queue_left[0]) == ta:  # a plan finished: its head chunk is clean, a fresh chunk enters
                assert bool((true[:ta] == -1).all())
                true = torch.cat([true[ta:], torch.full((ta,), K - 1)])
                plans += 1
        for _ in range(ta):
            p.pop_action(st)
    s = K // chunks
    assert true.tolist() == [(c + 1) * s - 1 for c in range(chunks) for _ in range(ta)]


def test_sessions_batched_in_different_phases_act_as_alone():
    p = make_sdp(sampler="ddim", num_inference_steps=4)
    obs = torch.randn(19, 5)
    alone_st = p.new_state(3)
    alone = torch.cat([p.act(alone_st, o[None])[0] for o in obs])
    a, b = p.new_state(3), p.new_state(4)
    out = [p.act(a, obs[i : i + 1])[0] for i in range(5)]  # a mid-chunk, b still fresh
    both = StreamState.stack([a, b])
    for o in obs[5:]:
        out.append(p.act(both, torch.cat([o[None], torch.randn(1, 5)]))[0][:1])
    torch.testing.assert_close(torch.cat(out), alone)


def test_a_snapshot_restored_acts_on_identically():
    p = make_sdp(sampler="ddpm")
    obs = torch.randn(12, 5)
    st = p.new_state(9)
    for o in obs[:5]:
        p.act(st, o[None])
    twin = StreamState.from_tensors(st.to_tensors())
    for o in obs[5:]:
        torch.testing.assert_close(p.act(twin, o[None])[0], p.act(st, o[None])[0])


def test_the_fused_embedding_lets_every_slot_see_every_level():
    """SDP's network fuses the levels into one vector: the first slot's output moves when only
    the last chunk's level changes, and the network refuses a sequence of another length."""
    p = make_sdp()
    x, cond = torch.randn(1, 16, 3), torch.randn(1, 10)
    lo = torch.tensor([[10] * 8 + [60] * 8])
    hi = torch.tensor([[10] * 8 + [99] * 8])
    with torch.no_grad():
        d = (p.model(x, lo, cond) - p.model(x, hi, cond))[0, 0].abs().max()
    assert d > 1e-4
    with pytest.raises(ValueError, match="fuses 16 levels, got 8"):
        p.model(x[:, :8], lo[:, :8], cond)
    assert "level_fuser.weight" in p.model.state_dict()
    rnrdp_cfg = PolicyConfig(kind="rnrdp", obs_dim=5, action_dim=3, buffer_size=16, **SMALL)
    assert "level_fuser.weight" not in build_model(rnrdp_cfg).state_dict()  # the other kinds' weights are unchanged


def test_training_levels_are_constant_per_chunk_and_cover_the_plans():
    g = torch.Generator().manual_seed(0)
    lv = sdp_levels(4000, 16, 8, 100, g)
    assert lv.shape == (4000, 16) and lv.dtype == torch.long
    assert bool((lv[:, :8] == lv[:, :1]).all() and (lv[:, 8:] == lv[:, 8:9]).all())
    assert int(lv.min()) == 0 and int(lv.max()) == 99
    ladder = (lv[:, 8] - lv[:, 0] == 50) & (lv[:, 0] < 50)
    share = ladder.float().mean().item()
    assert 0.33 < share < 0.42  # 1/3 on the ladder, plus independent draws that land on it (1/200 of them)


@pytest.mark.parametrize("fields,msg", [
    (dict(pred_horizon=12, action_horizon=8), "pred_horizon=12, action_horizon=8"),
    (dict(pred_horizon=8, action_horizon=8), "at least 2 whole chunks"),
    (dict(pred_horizon=24, action_horizon=8, num_train_steps_dp=100), "num_train_steps_dp=100"),
])
def test_a_config_that_cannot_stream_names_its_values(fields, msg):
    with pytest.raises(ConfigError, match=msg):
        PolicyConfig(kind="sdp", obs_dim=5, action_dim=3, **fields)


def test_ddpm_takes_every_level_and_the_metadata_says_so():
    with pytest.raises(ValueError, match="50 steps per plan, not 10"):
        make_sdp(sampler="ddpm", num_inference_steps=10)
    m = make_sdp(sampler="ddim", num_inference_steps=8).metadata()
    assert (m["kind"], m["pred_horizon"], m["action_horizon"], m["num_chunks"], m["nfe_per_action"]) == ("sdp", 16, 8, 2, 1.0)
    assert m["description"].startswith("Streaming Diffusion Policy, DDIM-8: a buffer of 2 chunks of T_a = 8")
