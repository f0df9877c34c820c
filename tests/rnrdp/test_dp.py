"""Diffusion Policy baseline: chunking, NFE accounting, samplers, batch independence."""

import pytest
import torch



@pytest.mark.parametrize("sampler,steps,nfe", [("ddpm", None, 100), ("ddim", 1, 1), ("ddim", 2, 2), ("ddim", 4, 4), ("ddim", 8, 8)])
def test_chunk_queue_and_nfe(sampler, steps, nfe, policy_factory):
    p = policy_factory("dp", cfg=dict(action_horizon=8), sampler=sampler, num_inference_steps=steps)
    st = p.new_state([0, 1])
    costs = []
    n_acts = 9 if sampler == "ddpm" else 17  # DDPM's 100 NFEs per chunk are slow on 2 cores
    for _ in range(n_acts):
        a, n = p.act(st, torch.randn(2, p.cfg.obs_dim))
        assert a.shape == (2, p.cfg.action_dim)
        costs.append(n.tolist())
    # one act in T_a pays for the denoise, the other T_a - 1 are free
    assert costs == (([[nfe, nfe]] + [[0, 0]] * 7) * 2 + [[nfe, nfe]])[:n_acts]
    assert p.nfe_per_action() == nfe / 8


def test_executed_actions_start_at_last_observed_step(policy_factory):
    p = policy_factory("dp", cfg=dict(action_horizon=4, obs_horizon=2), sampler="ddim", num_inference_steps=2)
    st = p.new_state(0)
    p.observe(st, torch.zeros(1, p.cfg.obs_dim))
    while bool(p.needs_forward(st)):
        p.forward(st)
    chunk = st.chunk.clone()
    actions = torch.cat([p.pop_action(st) for _ in range(4)])
    torch.testing.assert_close(actions, p.action_normalizer.unnormalize(chunk[0, 1:5]))


def test_ddpm_requires_all_steps(policy_factory):
    with pytest.raises(ValueError, match="DDPM samples with all 100"):
        policy_factory("dp", sampler="ddpm", num_inference_steps=10)


def test_batch_independence_with_sessions_at_different_phases(policy_factory):
    p = policy_factory("dp", cfg=dict(action_horizon=4), sampler="ddim", num_inference_steps=4)
    obs = torch.randn(9, p.cfg.obs_dim)
    alone_st = p.new_state(3)
    alone = torch.cat([p.act(alone_st, o[None])[0] for o in obs])
    # session 3 shares a batch with a session that started two steps later
    st_a = p.new_state(3)
    st_b = p.new_state(4)
    out = [p.act(st_a, obs[0:1])[0], p.act(st_a, obs[1:2])[0]]
    from rnrdp.state import ChunkState
    both = ChunkState.stack([st_a, st_b])
    for o in obs[2:]:
        out.append(p.act(both, torch.cat([o[None], torch.randn(1, p.cfg.obs_dim)]))[0][:1])
    torch.testing.assert_close(torch.cat(out), alone)
