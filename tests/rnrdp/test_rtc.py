"""RTC for DDPM / DDIM (rnrdp.rtc): the soft mask, the flow-time mapping, and that the
guidance pulls a trained DP's new chunk towards the old plan."""

import math

import numpy as np
import pytest
import torch

from rnrdp import rtc
from rnrdp.config import PolicyConfig
from rnrdp.dp_async import AsyncDiffusionPolicy
from rnrdp.normalizer import MinMaxNormalizer
from rnrdp.policy import build_model
from rnrdp.schedule import add_noise, ddim_step, make_schedule, prediction_target


def test_soft_mask_is_rtcs():
    w = rtc.soft_mask(15, 3, 7)
    assert w[:3].tolist() == [1.0, 1.0, 1.0] and w[7:].abs().sum() == 0
    c = (7 - 4) / (7 - 3 + 1)
    assert w[4].item() == pytest.approx(c * (math.exp(c) - 1) / (math.e - 1))
    assert bool((w[3:8][1:] < w[3:8][:-1]).all())  # decaying over the overlap
    with pytest.raises(ValueError, match="delay=4, overlap=3"):
        rtc.soft_mask(15, 4, 3)


def test_flow_time_rescales_the_vp_path_exactly():
    s = make_schedule(100)
    ab = s.alphas_cumprod[torch.tensor([0, 30, 99])]
    tau, scale = rtc.flow_time(ab)
    x0, eps = torch.randn(3), torch.randn(3)
    x_t = ab.sqrt() * x0 + (1 - ab).sqrt() * eps
    assert torch.allclose(x_t / scale, tau * x0 + (1 - tau) * eps, atol=1e-6)
    assert bool((rtc.guidance_weight(tau, 5.0) <= 5.0).all())


@pytest.mark.parametrize("pred", ["epsilon", "sample", "v_prediction"])
def test_zero_weights_change_nothing(pred):
    torch.manual_seed(0)
    cfg = PolicyConfig(kind="dp", obs_dim=2, action_dim=1, down_dims=(8, 16), step_embed_dim=8, prediction_type=pred)
    net = build_model(cfg).eval()
    s = make_schedule(100)
    x, lv, cond = torch.randn(2, 16, 1), torch.full((2, 16), 40), torch.randn(2, 4)
    plain = net(x, lv, cond)
    guided = rtc.guided_output(net, x, lv, cond, s.alphas_cumprod[lv[:, 0]], torch.randn(2, 16, 1),
                               torch.zeros(2, 16), 5.0, pred)
    assert torch.allclose(plain, guided, atol=1e-5)


def _train_bimodal_dp(iters=300, batch=64):
    """A tiny DP on demos with two modes for one observation: ramp up or ramp down from x."""
    torch.manual_seed(0)
    cfg = PolicyConfig(kind="dp", obs_dim=2, action_dim=1, down_dims=(16, 32, 64), step_embed_dim=16, pred_horizon=16,
                       action_horizon=8, obs_horizon=2, prediction_type="epsilon")
    model, sch = build_model(cfg), make_schedule(cfg.num_train_steps)
    opt = torch.optim.AdamW(model.parameters(), 3e-3)
    g, i = torch.Generator().manual_seed(0), torch.arange(16)
    for _ in range(iters):
        x = torch.rand(batch, generator=g) * 1.2 - 0.6
        sign = torch.where(torch.rand(batch, generator=g) < 0.5, -1.0, 1.0)
        act = (x[:, None] + sign[:, None] * 0.06 * (i[None] - 1))[..., None]
        obs = torch.stack([x, torch.zeros(batch)], -1)[:, None].expand(-1, 2, -1)
        lv = torch.randint(0, 100, (batch, 1), generator=g).expand(-1, 16)
        noise = torch.randn(act.shape, generator=g)
        loss = ((model(add_noise(sch, act, noise, lv), lv, obs.flatten(1)) - noise) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    return cfg, model.eval(), sch


def test_guidance_reduces_the_prefix_mismatch_of_a_trained_dp():
    """Against a plan in either mode, the guided chunk's first d actions from the current
    step are closer to it than the unguided (async) chunk's, over 24 noise seeds."""
    cfg, model, sch = _train_bimodal_dp()
    one = MinMaxNormalizer(low=-torch.ones(1), high=torch.ones(1))
    pol = AsyncDiffusionPolicy(cfg, model, MinMaxNormalizer(low=-torch.ones(2), high=torch.ones(2)), one,
                               sampler="ddim", num_inference_steps=8, mode="rtc", delay_steps=3)
    i, x = torch.arange(16), 0.1
    weights = torch.zeros(1, 16)
    weights[0, 1:] = rtc.soft_mask(15, 3, 7)
    cond = torch.tensor([[x, 0.0, x, 0.0]])
    err = {}
    for guided in (False, True):
        errs = []
        for seed in range(24):
            target = (x + (1 if seed % 2 else -1) * 0.06 * (i - 1))[None, :, None]
            c = torch.randn(1, 16, 1, generator=torch.Generator().manual_seed(seed))
            with torch.inference_mode():
                for t in pol.timesteps.tolist():
                    tt = torch.tensor([t])
                    lv = tt[:, None].expand(-1, 16)
                    out = (rtc.guided_output(model, c, lv, cond, sch.alphas_cumprod[tt], target, weights, 5.0, "epsilon")
                           if guided else model(c, lv, cond))
                    c = ddim_step(sch, out, c, tt[:, None], pol.stride, "epsilon")
            errs.append(float((c - target)[0, 1:4].abs().mean()))
        err[guided] = float(np.mean(errs))
    assert err[True] < 0.9 * err[False], err


def test_prediction_target_round_trip_of_x0_and_eps():
    s = make_schedule(100)
    ab = s.alphas_cumprod[torch.tensor([50])].view(1, 1, 1)
    x0, eps = torch.randn(1, 4, 2), torch.randn(1, 4, 2)
    x_t = ab.sqrt() * x0 + (1 - ab).sqrt() * eps
    for pred in ("epsilon", "sample", "v_prediction"):
        out = prediction_target(s, x0, eps, torch.tensor([[50]]), pred)
        a, b = rtc.x0_and_eps(out, x_t, ab, pred)
        assert torch.allclose(a, x0, atol=1e-4) and torch.allclose(b, eps, atol=1e-4)
        assert torch.allclose(rtc.as_output(a, b, ab, pred), out, atol=1e-4)
