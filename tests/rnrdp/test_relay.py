"""Relay-buffer invariants: labels, shapes, laddering, NFE counts, batch independence."""

import torch

from rnrdp import noise
from rnrdp.relay import RelayPolicy
from rnrdp.schedule import predict_x0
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
    """Laddering is f relay steps on the first observation, the head of the last one kept:
    replayed by hand from the session's noise stream, the served head is slot 0 of that
    f-th step, which sits at level 0, so it is the network's clean prediction and does not
    depend on the step's noise at all."""
    p = relay_policy
    f, ca = p.cfg.buffer_size, p.cfg.action_dim
    obs = torch.randn(1, p.cfg.obs_dim, generator=torch.Generator().manual_seed(4))
    fresh = p.new_state(3)
    buf, counter = fresh.buffer.clone(), fresh.counter.clone()
    st = p.new_state(3)
    p.observe(st, obs)
    forwards = 0
    while bool(p.needs_forward(st)):
        p.forward(st)
        forwards += 1
    assert forwards == f and st.has_head.item() and st.warmup.item() == 0
    cond = st.obs.flatten(1)
    for _ in range(f):  # step noise first, then the tail's, as the policy draws them
        step_noise = noise.draw(st.seed, counter, (f, ca))
        tail = noise.draw(st.seed, counter + 1, (1, ca))
        counter = counter + 2
        last_buf, out = buf, p.relay_step(buf, cond, step_noise)
        buf = torch.cat([out[:, 1:], tail], dim=1)
    torch.testing.assert_close(st.head, out[:, 0])
    torch.testing.assert_close(st.buffer, buf)
    assert st.counter.item() == counter.item()
    # clean: the network's x0 prediction for slot 0, whatever noise the step draws
    eps = p.net(last_buf, p.levels[None], cond)
    x0 = predict_x0(p.schedule, eps, last_buf, p.levels[None], p.cfg.prediction_type)
    torch.testing.assert_close(st.head, x0[:, 0])
    other = p.relay_step(last_buf, cond, 10 * torch.randn_like(last_buf))
    torch.testing.assert_close(other[:, 0], st.head)
    assert not torch.allclose(other[:, 1:], out[:, 1:])  # the noisy slots do take the step noise


def test_relay_shift_pushes_fresh_noise_at_tail(relay_policy):
    """One relay step after laddering: the new buffer is the denoised old one shifted left
    by a slot (each slot one level less noisy), with the session's next N(0, I) draw at the
    tail and the denoised slot 0 as the head."""
    p = relay_policy
    f, ca = p.cfg.buffer_size, p.cfg.action_dim
    st = p.new_state(0)
    p.act(st, torch.zeros(1, p.cfg.obs_dim))
    before, c0 = st.buffer.clone(), st.counter.clone()
    p.observe(st, torch.ones(1, p.cfg.obs_dim))
    cond = st.obs.flatten(1)
    p.forward(st)
    step_noise = noise.draw(st.seed, c0, (f, ca))
    tail = noise.draw(st.seed, c0 + 1, (1, ca))
    out = p.relay_step(before, cond, step_noise)
    torch.testing.assert_close(st.buffer[:, :-1], out[:, 1:])
    torch.testing.assert_close(st.buffer[:, -1:], tail)
    torch.testing.assert_close(st.head, out[:, 0])
    assert st.counter.item() == c0.item() + 2  # step noise + tail noise
    # the tail is fresh: neither the old tail nor the step's noise
    assert not torch.allclose(tail, before[:, -1:]) and not torch.allclose(tail[:, 0], step_noise[:, -1])


def test_pure_noise_init_costs_one_nfe(policy_factory):
    p = policy_factory("rnrdp", cfg=dict(buffer_size=8), init="noise")
    st = p.new_state(0)
    _, nfe = p.act(st, torch.zeros(1, p.cfg.obs_dim))
    assert nfe.tolist() == [1]


def test_matched_laddering_labels_follow_the_levels_the_slots_hold(policy_factory):
    """ladder-matched: with w warm-up steps left slot j is labelled max(j, w), so the first
    forward sees the all-noise buffer at the top level everywhere and the f-th forward the
    steady-state labels; replayed by hand from the noise stream, the served head and buffer
    are that laddering's, and they differ from the release's labels (ladder)."""
    p = policy_factory("rnrdp", cfg=dict(buffer_size=8), init="ladder-matched")
    f, ca = p.cfg.buffer_size, p.cfg.action_dim
    assert p.labels(torch.tensor([f - 1]))[0].tolist() == [f - 1] * f
    assert p.labels(torch.tensor([3, 0])).tolist() == [[3, 3, 3, 3, 4, 5, 6, 7], list(range(f))]
    assert p.labels(torch.tensor([0, 0])).shape == (1, f)  # no row ladders: the shared labels
    obs = torch.randn(1, p.cfg.obs_dim, generator=torch.Generator().manual_seed(4))
    st = p.new_state(3)
    buf, counter = st.buffer.clone(), st.counter.clone()
    a, nfe = p.act(st, obs)
    assert nfe.tolist() == [f]
    for w in range(f - 1, -1, -1):
        step_noise = noise.draw(st.seed, counter, (f, ca))
        tail = noise.draw(st.seed, counter + 1, (1, ca))
        counter = counter + 2
        labels = torch.maximum(torch.arange(f), torch.tensor(w))[None]
        out = p.relay_step(buf, st.obs.flatten(1), step_noise, labels)
        buf = torch.cat([out[:, 1:], tail], dim=1)
    torch.testing.assert_close(st.buffer, buf)
    torch.testing.assert_close(a, p.action_normalizer.unnormalize(out[:, 0]))
    plain = policy_factory("rnrdp", cfg=dict(buffer_size=8), init="ladder")
    plain.net.load_state_dict(p.net.state_dict())
    st2 = plain.new_state(3)
    plain.act(st2, obs)
    assert not torch.allclose(st2.buffer, st.buffer)


def test_matched_laddering_row_batched_with_relaying_rows_acts_as_alone(policy_factory):
    """A session laddering with matched labels ((B, f) labels) in one forward with sessions
    already relaying gets the actions it gets alone, and so do they."""
    p = policy_factory("rnrdp", cfg=dict(buffer_size=8), init="ladder-matched")
    torch.manual_seed(2)
    obs_seq = torch.randn(6, p.cfg.obs_dim)

    def alone(seed, start):
        st = p.new_state(seed)
        return torch.cat([p.act(st, o[None])[0] for o in obs_seq[start:]])

    st = p.new_state([5, 6])
    old = [p.act(st, obs_seq[k][None].expand(2, -1))[0] for k in range(2)]
    late = p.new_state(7)  # joins at step 2, while 5 and 6 relay
    both = RelayState.stack([st, late])
    got = [p.act(both, obs_seq[k][None].expand(3, -1))[0] for k in range(2, 6)]
    seq = torch.stack(old + [g[:2] for g in got], 1)
    for i, s in enumerate((5, 6)):
        torch.testing.assert_close(seq[i], alone(s, 0))
    torch.testing.assert_close(torch.stack([g[2] for g in got]), alone(7, 2))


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
