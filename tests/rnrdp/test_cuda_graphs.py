"""The bucketed relay step: padding changes no session's actions (tested on CPU without
capture); on a CUDA machine the captured graphs give the CPU reference's actions.  The
CUDA tests skip where there is no CUDA device."""

from __future__ import annotations

import pytest
import torch

from rnrdp.cuda_graphs import BucketedRelayStep, attach, buckets
from rnrdp.precision import TOLERANCE, apply_precision

cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device here")
F, OBS = 8, 5


def _obs(t=12, s=5):
    return torch.randn(t, s, OBS, generator=torch.Generator().manual_seed(5)) * 2


def _run(pol, seeds, obs):
    st = pol.new_state(seeds)
    with torch.inference_mode():
        return torch.stack([pol.act(st, o.to(pol.device))[0].cpu() for o in obs], 1)


def _hashed(policy_factory, device="cpu", graphs=False, max_batch=8, **kw):
    p = policy_factory("rnrdp", cfg=dict(buffer_size=F), seed=4, device=device, **kw)
    p.hashed_noise = True
    if graphs:
        p.graphs = BucketedRelayStep(p, max_batch, capture=torch.device(device).type == "cuda")
    return p


def test_buckets_are_powers_of_two_up_to_max_batch():
    assert buckets(1) == [1] and buckets(8) == [1, 2, 4, 8] and buckets(33) == [1, 2, 4, 8, 16, 32, 64]
    step = BucketedRelayStep(None, 32, capture=False)
    assert [step.bucket(b) for b in (1, 2, 3, 5, 32, 33)] == [1, 2, 4, 8, 32, None]


def test_padded_buckets_give_the_unpadded_steps_actions(policy_factory):
    ref = _hashed(policy_factory)
    pad = _hashed(policy_factory, graphs=True, max_batch=4)
    obs = _obs()
    want = _run(ref, [0, 1, 2, 3, 4], obs)
    # B = 3 pads to the bucket of 4; B = 5 is beyond the largest bucket (4) and runs unpadded
    torch.testing.assert_close(_run(pad, [0, 1, 2], obs[:, :3]), want[:3])
    torch.testing.assert_close(_run(pad, [0, 1, 2, 3, 4], obs), want)
    for s in range(5):  # alone (bucket 1) as batched
        torch.testing.assert_close(_run(pad, [s], obs[:, s : s + 1]), want[s : s + 1])
    assert set(pad.graphs._slots) == {1, 4}  # buckets used: 1 and 4 (B = 5 ran unpadded)


def test_attach_is_for_relay_policies_on_cuda_only(policy_factory):
    assert not attach(policy_factory("rnrdp", cfg=dict(buffer_size=F)), 8)
    assert not attach(policy_factory("dp", cfg=dict(pred_horizon=8, action_horizon=4)), 8)


@cuda
def test_cuda_graphs_give_the_cpu_reference_actions(policy_factory):
    cpu = _hashed(policy_factory)
    gpu = policy_factory("rnrdp", cfg=dict(buffer_size=F), seed=4, device="cuda")
    assert gpu.noise_on_device and attach(gpu, 8)
    obs = _obs()
    want = _run(cpu, [0, 1, 2, 3, 4], obs)
    torch.testing.assert_close(_run(gpu, [0, 1, 2, 3, 4], obs), want, rtol=1e-3, atol=1e-3)
    torch.testing.assert_close(_run(gpu, [2], obs[:, 2:3]), want[2:3], rtol=1e-3, atol=1e-3)
    assert all(slot[0] is not None for slot in gpu.graphs._slots.values())  # every bucket captured


@cuda
def test_bf16_on_cuda_within_the_tolerance_of_the_cpu_reference(policy_factory):
    cpu = _hashed(policy_factory)
    gpu = policy_factory("rnrdp", cfg=dict(buffer_size=F), seed=4, device="cuda")
    info = apply_precision(gpu, "bf16", max_batch=8)
    assert info.precision == "bf16", info.note
    assert attach(gpu, 8)
    obs = _obs()
    gap = (_run(gpu, [0, 1, 2, 3, 4], obs) - _run(cpu, [0, 1, 2, 3, 4], obs)).abs().max() / 6.0
    assert gap <= TOLERANCE
