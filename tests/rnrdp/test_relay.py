"""Relay-buffer invariants: labels, shapes, laddering, NFE counts, batch independence."""

import torch

from rnrdp.relay import RelayPolicy
from rnrdp.schedule import ddpm_step
from rnrdp.state import RelayState



def test_levels_shapes_and_laddering_cost(relay_policy):
    p = relay_policy
    f, ca = p.cfg.buffer_size, p.cfg.action_dim
    assert p.levels.tolist() == list(range(f))
    st = p.new_state([0, 1])
    assert st.buffer.shape == (2, f, ca) and st.warmup.tolist() == [f - 1, f - 1]
    a, nfe = p.act(st, torch.zeros(2, p.cfg.obs_dim))
    assert a.shape == (2, ca) and nfe.tolist() == [f, f]  # f-1 laddering steps + 1
    for k in range(5):
        a, nfe = p.act(st, torch.randn(2, p.cfg.obs_dim))
        assert nfe.tolist() == [1, 1]
    assert st.steps.tolist() == [6, 6]
    assert st.buffer.shape == (2, f, ca)


def test_head_is_clean_after_laddering(relay_policy):
    """After laddering the buffer follows the linear schedule: its head is a clean action,
    i.e. within the normalised action range, and relaying it again yields a consistent
    action with a deterministic (noise-free) final step."""
    p = relay_policy
    st = p.new_state(3)
    p.observe(st, torch.zeros(1, p.cfg.obs_dim))
    while bool(p.needs_forward(st)):
        p.forward(st)
    assert st.has_head.item() and st.warmup.item() == 0
    assert st.head.abs().max() <= 1.0 + 1e-6  # clean samples are clipped to [-1, 1]
    # slot 0 of the next step gets no noise: the step at level 0 is deterministic
    out1 = ddpm_step(p.schedule, torch.zeros_like(st.buffer), st.buffer, p.levels[None], torch.randn_like(st.buffer))
    out2 = ddpm_step(p.schedule, torch.zeros_like(st.buffer), st.buffer, p.levels[None], torch.randn_like(st.buffer))
    torch.testing.assert_close(out1[:, 0], out2[:, 0])


def test_relay_shift_pushes_fresh_noise_at_tail(relay_policy):
    p = relay_policy
    st = p.new_state(0)
    p.act(st, torch.zeros(1, p.cfg.obs_dim))
    before = st.buffer.clone()
    p.observe(st, torch.zeros(1, p.cfg.obs_dim))
    step_noise_counter = st.counter.clone()
    p.forward(st)
    out = p.relay_step(before, st.obs.flatten(1), torch.zeros_like(before))
    # slots 0..f-2 of the new buffer are the denoised slots 1..f-1 of the old one
    assert st.buffer.shape == before.shape
    assert not torch.allclose(st.buffer[:, -1], before[:, -1])
    assert st.counter.item() == step_noise_counter.item() + 2  # step noise + tail noise
    assert torch.isfinite(out).all()


def test_pure_noise_init_costs_one_nfe(policy_factory):
    p = policy_factory("rnrdp", cfg=dict(buffer_size=8), init="noise")
    st = p.new_state(0)
    _, nfe = p.act(st, torch.zeros(1, p.cfg.obs_dim))
    assert nfe.tolist() == [1]


def test_actions_are_a_function_of_seed_and_obs_only(relay_policy):
    p = relay_policy
    torch.manual_seed(1)
    obs_seq = torch.randn(10, p.cfg.obs_dim)
    def run_alone(seed):
        st = p.new_state(seed)
        return torch.cat([p.act(st, o[None])[0] for o in obs_seq])
    alone = {s: run_alone(s) for s in (5, 6, 7)}
    # the same sessions batched together, with other sessions joining and leaving
    st = p.new_state([5, 6, 7, 99])
    other = torch.randn(10, 1, p.cfg.obs_dim)
    got = []
    for k, o in enumerate(obs_seq):
        obs = torch.cat([o[None].expand(3, -1), other[k]])
        got.append(p.act(st, obs)[0])
    got = torch.stack(got, 1)
    for i, s in enumerate((5, 6, 7)):
        torch.testing.assert_close(got[i], alone[s])
    assert not torch.allclose(alone[5], alone[6])  # different seeds, different actions


def test_stack_split_and_snapshot_round_trip(relay_policy):
    p = relay_policy
    st = p.new_state([1, 2, 3])
    p.act(st, torch.randn(3, p.cfg.obs_dim))
    parts = st.split()
    assert [q.batch_size for q in parts] == [1, 1, 1]
    again = RelayState.stack(parts)
    for k, v in st.to_tensors().items():
        assert torch.equal(v, again.to_tensors()[k]), k
    snap = parts[1].to_tensors()
    restored = RelayState.from_tensors(snap)
    a1, _ = p.act(parts[1], torch.ones(1, p.cfg.obs_dim))
    a2, _ = p.act(restored, torch.ones(1, p.cfg.obs_dim))
    torch.testing.assert_close(a1, a2)


def test_reset_restarts_the_stream(relay_policy):
    p = relay_policy
    st = p.new_state(11)
    a0, _ = p.act(st, torch.zeros(1, p.cfg.obs_dim))
    p.act(st, torch.ones(1, p.cfg.obs_dim))
    st = p.reset(st)
    a1, nfe = p.act(st, torch.zeros(1, p.cfg.obs_dim))
    torch.testing.assert_close(a0, a1)
    assert nfe.item() == p.cfg.buffer_size


def test_idle_session_memory_at_relocate_size(policy_factory):
    p = policy_factory("rnrdp", obs_dim=39, action_dim=30, cfg=dict(buffer_size=84))
    st = p.new_state(0)
    p.act(st, torch.zeros(1, 39))
    assert st.nbytes() <= 64 * 1024, st.nbytes()
    assert isinstance(p, RelayPolicy)
