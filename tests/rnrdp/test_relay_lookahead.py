"""RNR-DP with look-ahead (rnrdp.relay_lookahead): each act executes slot d's clean estimate of
the same relay forward; the buffer relays exactly as the plain relay's; d = 0 is the relay;
one NFE per action; batching changes nothing."""

import pytest
import torch

from rnrdp.checkpoint import build_policy, load_checkpoint, policy_class
from rnrdp.relay_lookahead import LookaheadRelayPolicy
from rnrdp.schedule import predict_x0
from rnrdp.state import RelayState
from rnrdp_server.testing import make_checkpoint
from tests.rnrdp.conftest import make_policy


def _pair(d, prediction_type="sample"):
    relay = make_policy("rnrdp", cfg=dict(buffer_size=8, prediction_type=prediction_type))
    ahead = LookaheadRelayPolicy(relay.cfg, relay.model, relay.obs_normalizer, relay.action_normalizer, lookahead=d)
    return relay, ahead


def _obs(t):
    return torch.tensor([[0.2 * t, -0.1 * t, 0.3, 0.0, 0.05 * t]])


@pytest.mark.parametrize("prediction_type", ["sample", "epsilon"])
def test_each_act_executes_slot_ds_clean_estimate_and_the_buffer_relays_as_the_relays(prediction_type):
    relay, ahead = _pair(3, prediction_type)
    a_st, r_st = ahead.new_state(5), relay.new_state(5)
    with torch.inference_mode():
        for t in range(10):
            # slot 3's estimate from the forward this act runs, on the relay's own state
            if t > 0:
                probe = RelayState(**{k: v.clone() for k, v in r_st.__dict__.items()})
                relay.observe(probe, _obs(t))
                out = relay.net(probe.buffer, relay.levels[None], relay._obs_cond(probe))
                want = predict_x0(relay.schedule, out[:, 3:4], probe.buffer[:, 3:4], torch.tensor([[3]]),
                                  prediction_type)[:, 0]
            a, nfe = ahead.act(a_st, _obs(t))
            r, _ = relay.act(r_st, _obs(t))
            torch.testing.assert_close(a_st.buffer, r_st.buffer)  # the same relay, draw for draw
            assert torch.equal(a_st.counter, r_st.counter)
            if t > 0:
                assert int(nfe) == 1
                torch.testing.assert_close(a, ahead.action_normalizer.unnormalize(want))
                assert not torch.allclose(a, r)  # not the head


def test_d_zero_is_the_plain_relay():
    relay, ahead = _pair(0)
    a_st, r_st = ahead.new_state(2), relay.new_state(2)
    with torch.inference_mode():
        for t in range(6):
            torch.testing.assert_close(ahead.act(a_st, _obs(t))[0], relay.act(r_st, _obs(t))[0])


def test_sessions_batched_act_as_alone():
    _, ahead = _pair(2)
    with torch.inference_mode():
        alone = [ahead.act(st := ahead.new_state(9), _obs(0))[0]]
        alone += [ahead.act(st, _obs(t))[0] for t in range(1, 5)]
        both = ahead.new_state([9, 4])
        together = [ahead.act(both, torch.cat([_obs(t), _obs(-t)]))[0][:1] for t in range(5)]
    torch.testing.assert_close(torch.cat(together), torch.cat(alone))


def test_lookahead_is_a_slot_of_the_buffer_and_a_checkpoint_builds_it(tmp_path):
    relay = make_policy("rnrdp", cfg=dict(buffer_size=8))
    with pytest.raises(ValueError, match=r"lookahead=8 must be an int in \[0, f - 1 = 7\]"):
        LookaheadRelayPolicy(relay.cfg, relay.model, relay.obs_normalizer, relay.action_normalizer, lookahead=8)
    assert policy_class("rnrdp", "lookahead") is LookaheadRelayPolicy
    ck = load_checkpoint(make_checkpoint(tmp_path / "r.pt", "rnrdp"))
    p = build_policy(ck, execution="lookahead", lookahead=2)
    assert p.execution == "lookahead" and p.metadata()["delay_steps"] == 2 and "look-ahead d = 2" in p.describe()
    assert not p.uses_cuda_graphs
