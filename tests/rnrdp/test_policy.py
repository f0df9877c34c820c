"""The compiled inference graph: same actions as the module, any batch, both kinds."""

from __future__ import annotations

import pytest
import torch


def _episode(pol, seeds, obs_seq):
    st = pol.new_state(seeds)
    out = []
    with torch.inference_mode():
        for o in obs_seq:
            a, nfe = pol.act(st, o)
            out.append((a.clone(), nfe.clone()))
    return out


@pytest.mark.parametrize("kind,cfg", [("rnrdp", dict(buffer_size=12)), ("rnrdp", dict(buffer_size=7)), ("dp", dict(pred_horizon=8, action_horizon=4))])
@pytest.mark.parametrize("batch", [1, 5])
def test_compiled_policy_gives_the_modules_actions(policy_factory, kind, cfg, batch):
    eager = policy_factory(kind, cfg=cfg, seed=3)
    comp = policy_factory(kind, cfg=cfg, seed=3)
    assert comp.compile_for_inference() and comp.compiled and comp.net is not comp.model
    assert not eager.compiled and eager.net is eager.model
    g = torch.Generator().manual_seed(1)
    obs = [torch.randn(batch, 5, generator=g) * 2 for _ in range(10)]
    seeds = list(range(batch))
    for (a1, n1), (a2, n2) in zip(_episode(eager, seeds, obs), _episode(comp, seeds, obs)):
        assert torch.equal(n1, n2)
        torch.testing.assert_close(a2, a1, rtol=1e-5, atol=1e-6)



# -- what a server reads instead of guessing the kind ------------------------------------------
def _step_until_action(pol, st, obs):
    """Forwards on a ``B = 1`` state until its action is ready, recording the status seen
    before each forward."""
    seen = []
    pol.observe(st, obs)
    while True:
        s = pol.step_status(st)
        seen.append((s.needs_forward[0], s.discards_head[0], s.forwards_left[0], pol.phase(st)[0]))
        if not s.needs_forward[0]:
            return seen
        pol.forward(st)


def test_relay_step_status_counts_the_ladder_down(policy_factory):
    f = 6
    pol = policy_factory("rnrdp", cfg=dict(buffer_size=f))
    st = pol.new_state(0)
    assert pol.phase(st) == ["fresh"] and pol.progress(st) == [{}]
    assert pol.first_act_nfe == f and pol.init == "ladder" and not pol.uses_cuda_graphs
    with torch.inference_mode():
        seen = _step_until_action(pol, st, torch.zeros(1, 5))
        # f - 1 discarded heads, then the emitting forward, then the action is ready
        assert [x[2] for x in seen[:-1]] == list(range(f, 0, -1))
        assert [x[1] for x in seen] == [True] * (f - 1) + [False, False]
        assert [x[3] for x in seen] == ["laddering"] * (f - 1) + ["relaying", "relaying"]
        assert seen[-1][0] is False and len(seen) == f + 1
        assert pol.progress(st) == [{"warmup_left": 0}]
        pol.pop_action(st)
        s = pol.step_status(st)
        assert s.needs_forward == [True] and s.discards_head == [False] and s.forwards_left == [1]


def test_relay_noise_init_acts_after_one_forward(policy_factory):
    pol = policy_factory("rnrdp", cfg=dict(buffer_size=6), init="noise")
    assert pol.first_act_nfe == 1 and pol.init == "noise"
    with torch.inference_mode():
        seen = _step_until_action(pol, pol.new_state(0), torch.zeros(1, 5))
    assert len(seen) == 2 and seen[0][:3] == (True, False, 1)


def test_dp_step_status_counts_denoising_steps_and_the_queue(policy_factory):
    pol = policy_factory("dp", cfg=dict(pred_horizon=8, action_horizon=4), sampler="ddim", num_inference_steps=4)
    assert pol.first_act_nfe == 4 and pol.init is None and not pol.uses_cuda_graphs
    st = pol.new_state([0, 1])
    assert pol.phase(st) == ["fresh", "fresh"]
    with torch.inference_mode():
        seen = _step_until_action(pol, pol.new_state(0), torch.zeros(1, 5))
        assert [x[2] for x in seen[:-1]] == [4, 3, 2, 1] and not any(x[1] for x in seen)
        assert {x[3] for x in seen} == {"chunk"}
        one = pol.new_state(0)
        pol.act(one, torch.zeros(1, 5))
        assert pol.progress(one) == [{"queue_left": 3, "denoise_step": 0}]
        assert pol.step_status(one).needs_forward == [False]  # three queued actions left


def test_step_status_is_per_row(policy_factory):
    """A stacked state reports each session's own status (a ladder next to a relay)."""
    pol = policy_factory("rnrdp", cfg=dict(buffer_size=5))
    with torch.inference_mode():
        old = pol.new_state(0)
        pol.act(old, torch.zeros(1, 5))
        new = pol.new_state(1)
        both = pol.state_cls.stack([old, new])
        pol.observe(both, torch.zeros(2, 5))
        s = pol.step_status(both)
    assert s.needs_forward == [True, True] and s.discards_head == [False, True] and s.forwards_left == [1, 5]
    assert pol.phase(both) == ["relaying", "laddering"]


def test_share_weights_keeps_the_twins_network(policy_factory):
    a = policy_factory("dp", cfg=dict(pred_horizon=8, action_horizon=4), sampler="ddim", num_inference_steps=2)
    b = policy_factory("dp", cfg=dict(pred_horizon=8, action_horizon=4), sampler="ddpm")
    assert a.compile_for_inference()
    b.share_weights(a)
    assert b.net is a.net and b.compiled and b.first_act_nfe == b.cfg.num_train_steps_dp
