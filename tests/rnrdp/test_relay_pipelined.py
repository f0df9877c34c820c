"""RNR-DP pipelined (rnrdp.relay_pipelined): each act gets the head of the relay step owed on
the previous act's window, at once; one NFE per action; timing changes nothing.  Pipelined
look-ahead: the same, executing slot d's clean estimate (a look-ahead relay one act late)."""

import pytest
import torch

from rnrdp.checkpoint import build_policy, load_checkpoint, policy_class
from rnrdp.relay_lookahead import LookaheadRelayPolicy
from rnrdp.relay_pipelined import PipelinedLookaheadRelayPolicy, PipelinedRelayPolicy
from rnrdp_server.testing import make_checkpoint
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


def _one_act_late(pol, steps, seed=3):
    """``pol``'s actions on observations 0, 0, 1, ..., steps - 2 (the first act's own
    observation after laddering)."""
    st = pol.new_state(seed)
    with torch.inference_mode():
        return torch.stack([pol.act(st, _obs(max(t - 1, 0)))[0][0] for t in range(steps)])


def test_actions_are_the_relay_steps_conditioned_one_act_earlier():
    relay, pipe = _pair()
    got, nfes = _drive(pipe, 12)
    assert torch.allclose(got, _one_act_late(relay, 12), atol=1e-6)
    assert nfes == [8] + [0] * 11  # laddering, then never waited for


@pytest.mark.parametrize("d", [1, 2])
def test_pipelined_lookahead_is_the_lookahead_relay_one_act_late(d):
    relay, pipe = _pair()
    ahead = PipelinedLookaheadRelayPolicy(relay.cfg, relay.model, relay.obs_normalizer, relay.action_normalizer,
                                          lookahead=d)
    plain = LookaheadRelayPolicy(relay.cfg, relay.model, relay.obs_normalizer, relay.action_normalizer, lookahead=d)
    got, nfes = _drive(ahead, 12)
    assert torch.allclose(got, _one_act_late(plain, 12), atol=1e-6)
    assert nfes == [8] + [0] * 11
    heads, _ = _drive(pipe, 12)
    assert not torch.allclose(got[1:], heads[1:], atol=1e-4)  # a later slot than the head
    late, _ = _drive(ahead, 12, background=False)  # the owed step waited for: the same actions
    assert torch.equal(got, late)


def test_pipelined_lookahead_defaults_to_the_pipelines_own_step_and_a_checkpoint_builds_it(tmp_path):
    relay, _ = _pair()
    p = PipelinedLookaheadRelayPolicy(relay.cfg, relay.model, relay.obs_normalizer, relay.action_normalizer)
    assert p.lookahead == 1 and p.background and p.execution == "pipelined-lookahead"
    with pytest.raises(ValueError, match=r"lookahead=8 must be an int in \[0, f - 1 = 7\]"):
        p.set_lookahead(8)
    assert policy_class("rnrdp", "pipelined-lookahead") is PipelinedLookaheadRelayPolicy
    built = build_policy(load_checkpoint(make_checkpoint(tmp_path / "r.pt", "rnrdp")), execution="pipelined-lookahead",
                         lookahead=3)
    m = built.metadata()
    assert m["execution"] == "pipelined-lookahead" and m["delay_steps"] == 3 and not built.uses_cuda_graphs
    assert "look-ahead d = 3" in built.describe()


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
