"""RNR-DP pipelined (rnrdp.relay_pipelined): each act gets the head of the relay step owed on
the previous act's window, at once; one NFE per action; timing changes nothing."""

import torch

from rnrdp.relay_pipelined import PipelinedRelayPolicy
from tests.rnrdp.conftest import make_policy


def _pair():
    relay = make_policy("rnrdp", cfg=dict(buffer_size=8))
    pipe = PipelinedRelayPolicy(relay.cfg, relay.model, relay.obs_normalizer, relay.action_normalizer)
    return relay, pipe


def _obs(t):
    return torch.tensor([[0.2 * t, -0.1 * t, 0.3, 0.0, 0.05 * t]])


def _drive(pol, steps, background=True, seed=3):
    st = pol.new_state(seed)
    acts, nfes = [], []
    with torch.inference_mode():
        for t in range(steps):
            a, nfe = pol.act(st, _obs(t))
            acts.append(a[0])
            nfes.append(int(nfe))
            while background and bool(pol.wants_background(st).any()):
                pol.forward(st)
    return torch.stack(acts), nfes


def test_actions_are_the_relay_steps_conditioned_one_act_earlier():
    """Pipelined act t executes what a plain relay session would on observations
    0, 0, 1, ..., t-1 (the first act's own observation after laddering)."""
    relay, pipe = _pair()
    got, nfes = _drive(pipe, 12)
    st = relay.new_state(3)
    want = []
    with torch.inference_mode():
        for t in range(12):
            a, _ = relay.act(st, _obs(max(t - 1, 0)))
            want.append(a[0])
    assert torch.allclose(got, torch.stack(want), atol=1e-6)
    assert nfes == [8] + [0] * 11  # laddering, then never waited for


def test_a_late_step_is_waited_for_and_gives_the_same_actions():
    _, pipe = _pair()
    eager, _ = _drive(pipe, 10)
    late, nfes = _drive(pipe, 10, background=False)
    assert torch.equal(eager, late) and nfes == [8] + [1] * 9


def test_snapshot_with_a_step_owed():
    _, pipe = _pair()
    st = pipe.new_state(1)
    with torch.inference_mode():
        for t in range(3):
            pipe.act(st, _obs(t))
        assert bool(pipe.wants_background(st)[0])
        copy = type(st).from_tensors(st.to_tensors())
        a, _ = pipe.act(st, _obs(9))
        b, _ = pipe.act(copy, _obs(9))
    assert torch.equal(a, b)
    assert pipe.metadata()["execution"] == "pipelined" and pipe.nfe_per_action() == 1.0
