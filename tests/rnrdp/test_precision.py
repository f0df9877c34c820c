"""bf16 forwards: the check against fp32, the auto threshold, and batch independence at
each precision."""

from __future__ import annotations

import pytest
import torch

from rnrdp import precision
from rnrdp.precision import MixedNet, apply_precision, check_actions, threshold_from

CFG = {"rnrdp": dict(buffer_size=8), "dp": dict(pred_horizon=8, action_horizon=4)}
KW = {"rnrdp": {}, "dp": dict(sampler="ddim", num_inference_steps=4)}  # DDPM's 100 steps would only slow the test


def _run(pol, seeds, obs):
    """Actions ``(sessions, T, C_a)`` of ``seeds`` batched together on ``obs (T, S, C_o)``."""
    st = pol.new_state(seeds)
    with torch.inference_mode():
        return torch.stack([pol.act(st, o)[0] for o in obs], 1)


def _obs(t=10, s=5, dim=5):
    return torch.randn(t, s, dim, generator=torch.Generator().manual_seed(3)) * 2


def test_threshold_is_where_bf16_wins_from_there_on():
    rows = lambda pairs: [{"batch": b, "fp32_ms": f, "bf16_ms": h} for b, f, h in pairs]  # noqa: E731
    assert threshold_from(rows([(1, 5, 10), (8, 20, 24), (32, 68, 52), (128, 246, 113)])) == 32
    assert threshold_from(rows([(1, 5, 4), (8, 20, 15), (32, 68, 52)])) == 1
    assert threshold_from(rows([(1, 5, 10), (8, 20, 15), (32, 68, 70)])) is None  # a win below a loss is noise
    assert threshold_from(rows([(1, 5, 10), (32, 68, 65)])) is None  # 4% is not MIN_GAIN


def test_mixed_net_switches_at_the_threshold(policy_factory):
    p = policy_factory("rnrdp", cfg=CFG["rnrdp"])
    calls = []

    def bf16(*x):
        calls.append(x[0].shape[0])
        return p.model(*x).to(torch.bfloat16)

    net = MixedNet(p.model, bf16, threshold=4)
    x = precision.example_inputs(p, 3)
    with torch.inference_mode():
        assert torch.equal(net(*x), p.model(*x)) and calls == []
        out = net(*precision.example_inputs(p, 4))
    assert calls == [4] and out.dtype == torch.float32


@pytest.mark.parametrize("kind", ["rnrdp", "dp"])
@pytest.mark.parametrize("compiled", [False, True])
def test_bf16_actions_pass_the_check_and_are_batch_independent(policy_factory, kind, compiled):
    ref = policy_factory(kind, cfg=CFG[kind], seed=2, **KW[kind])
    p = policy_factory(kind, cfg=CFG[kind], seed=2, **KW[kind])
    if compiled:
        assert p.compile_for_inference()
    info = apply_precision(p, "bf16", max_batch=8)
    assert info.precision == "bf16" and info.bf16_from_batch == 1 and isinstance(p.net, MixedNet)
    if compiled:  # the second graph, traced under autocast
        assert isinstance(p.net.bf16, torch.jit.ScriptModule)
    chk = info.check
    assert 0 < chk["max_rel"] <= precision.TOLERANCE  # bf16 does change actions, within the tolerance
    span = 6.0  # the fixture's action range: [-3, 3]
    obs = _obs()
    batched = _run(p, [0, 1, 2, 3, 4], obs)
    alone = torch.cat([_run(p, [s], obs[:, s : s + 1]) for s in range(5)])
    assert (batched - alone).abs().max() / span <= precision.TOLERANCE
    fp32 = _run(ref, [0, 1, 2, 3, 4], obs)
    gap = (batched - fp32).abs().max() / span
    assert 0 < gap <= precision.TOLERANCE


@pytest.mark.parametrize("kind", ["rnrdp", "dp"])
def test_fp32_stays_exactly_as_before(policy_factory, kind):
    p = policy_factory(kind, cfg=CFG[kind], seed=2, **KW[kind])
    net = p.net
    info = apply_precision(p, "fp32", max_batch=8)
    assert p.net is net and info.precision == "fp32" and info.bf16_from_batch is None
    obs = _obs()
    batched = _run(p, [0, 1, 2, 3, 4], obs)
    for s in range(5):
        torch.testing.assert_close(batched[s : s + 1], _run(p, [s], obs[:, s : s + 1]))


def test_a_network_failing_the_check_stays_fp32(policy_factory, monkeypatch):
    p = policy_factory("rnrdp", cfg=CFG["rnrdp"])
    net = p.net
    monkeypatch.setattr(precision, "TOLERANCE", 1e-9)  # no bf16 network is that close
    info = apply_precision(p, "bf16", max_batch=8)
    assert p.net is net and info.precision == "fp32" and info.bf16_from_batch is None
    assert "bf16 check failed" in info.note and info.check["max_rel"] > 1e-9


def test_auto_measures_a_sweep_and_picks_its_threshold(policy_factory):
    p = policy_factory("rnrdp", cfg=CFG["rnrdp"])
    info = apply_precision(p, "auto", max_batch=8)
    rows = info.check["sweep"]
    assert [r["batch"] for r in rows] == [1, 2, 4, 8]
    assert all(r["fp32_ms"] > 0 and r["bf16_ms"] > 0 for r in rows)
    thr = threshold_from(rows)
    assert info.bf16_from_batch == thr
    if thr is None:
        assert info.precision == "fp32" and "not faster" in info.note
    else:
        assert isinstance(p.net, MixedNet) and p.net.threshold == thr


def test_check_actions_reports_raw_and_relative_gaps(policy_factory):
    p = policy_factory("dp", cfg=CFG["dp"], **KW["dp"])
    same = check_actions(p, p.net, p.net)
    assert same["max_abs"] == 0 and same["max_rel"] == 0 and same["acts"] == 4


def test_unknown_precision_is_refused(policy_factory):
    with pytest.raises(ValueError, match="precision must be one of auto, fp32, bf16"):
        apply_precision(policy_factory("rnrdp", cfg=CFG["rnrdp"]), "fp16", 8)
