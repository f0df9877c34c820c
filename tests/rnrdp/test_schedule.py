"""The vectorised schedule against diffusers' schedulers (test-only oracle)."""

import pytest
import torch

from rnrdp.schedule import (
    add_noise, ddim_step, ddim_timesteps, ddpm_step, make_schedule, predict_x0, prediction_target,
)

diffusers = pytest.importorskip("diffusers")


def ddpm_oracle(f: int, prediction_type: str = "epsilon"):
    s = diffusers.DDPMScheduler(
        num_train_timesteps=f,
        beta_schedule="squaredcos_cap_v2",
        clip_sample=True,
        prediction_type=prediction_type,
        variance_type="fixed_small",
    )
    s.set_timesteps(f)
    return s


@pytest.mark.parametrize("f", [1, 2, 4, 32, 74, 84])
@pytest.mark.parametrize("prediction_type", ["epsilon", "sample", "v_prediction"])
def test_vectorised_relay_step_equals_diffusers_slot_by_slot(f, prediction_type):
    torch.manual_seed(f)
    B, C = 3, 7
    sample = torch.randn(B, f, C) * 1.5
    model_out = torch.randn(B, f, C)
    noise = torch.randn(B, f, C)
    ours = ddpm_step(make_schedule(f), model_out, sample, torch.arange(f).expand(B, f), noise, prediction_type)

    oracle = ddpm_oracle(f, prediction_type)
    for j in range(f):  # the authors' release: one scheduler.step per slot
        # diffusers draws its variance noise from the generator; feed the same noise by seeding
        # a generator and reproducing the draw it will make.
        seed = 1000 + j
        expected_noise = torch.randn(sample[:, j].shape, generator=torch.Generator().manual_seed(seed))
        ref = oracle.step(model_out[:, j], j, sample[:, j], generator=torch.Generator().manual_seed(seed)).prev_sample
        mine = ddpm_step(
            make_schedule(f), model_out[:, j : j + 1], sample[:, j : j + 1], torch.tensor([j]), expected_noise[:, None],
            prediction_type,
        )[:, 0]
        torch.testing.assert_close(mine, ref, atol=2e-6, rtol=1e-5)
        if j > 0:
            # The full-buffer call with this slot's noise must agree too.
            n = noise.clone()
            n[:, j] = expected_noise
            full = ddpm_step(make_schedule(f), model_out, sample, torch.arange(f).expand(B, f), n, prediction_type)
            torch.testing.assert_close(full[:, j], ref, atol=2e-6, rtol=1e-5)
    # slot 0 is the final step: clipped clean sample, no noise added
    ref0 = oracle.step(model_out[:, 0], 0, sample[:, 0]).prev_sample
    torch.testing.assert_close(ours[:, 0], ref0, atol=2e-6, rtol=1e-5)


def test_final_step_is_clipped_to_unit_range():
    f = 8
    sample = torch.full((2, f, 3), 50.0)
    out = ddpm_step(make_schedule(f), torch.zeros_like(sample), sample, torch.arange(f).expand(2, f), torch.zeros_like(sample))
    assert out[:, 0].abs().max() <= 1.0 + 1e-6
    ref = ddpm_oracle(f).step(torch.zeros(2, 3), 0, torch.full((2, 3), 50.0)).prev_sample
    torch.testing.assert_close(out[:, 0], ref)


def test_betas_and_add_noise_match_diffusers():
    for f in (4, 84, 100):
        o = ddpm_oracle(f)
        s = make_schedule(f)
        torch.testing.assert_close(s.betas, o.betas, atol=0, rtol=0)
        torch.testing.assert_close(s.alphas_cumprod, o.alphas_cumprod, atol=0, rtol=0)
        x0, n = torch.randn(5, 16, 3), torch.randn(5, 16, 3)
        t = torch.randint(0, f, (5,))
        torch.testing.assert_close(add_noise(s, x0, n, t[:, None]), o.add_noise(x0, n, t), atol=1e-6, rtol=1e-5)


@pytest.mark.parametrize("prediction_type", ["epsilon", "sample", "v_prediction"])
@pytest.mark.parametrize("steps", [1, 2, 4, 8])
def test_ddim_chain_equals_diffusers(steps, prediction_type):
    K = 100
    o = diffusers.DDIMScheduler(
        num_train_timesteps=K, beta_schedule="squaredcos_cap_v2", clip_sample=True, set_alpha_to_one=True,
        steps_offset=0, prediction_type=prediction_type,
    )
    o.set_timesteps(steps)
    ts = ddim_timesteps(K, steps)
    assert ts.tolist() == o.timesteps.tolist()
    s = make_schedule(K)
    torch.manual_seed(steps)
    x_ref = x = torch.randn(2, 16, 4)
    for t in ts.tolist():
        eps = torch.sin(x * 3.0 + t)  # any deterministic "model"
        x = ddim_step(s, eps, x, torch.tensor([t, t])[:, None], K // steps, prediction_type)
        x_ref = o.step(torch.sin(x_ref * 3.0 + t), t, x_ref).prev_sample
        torch.testing.assert_close(x, x_ref, atol=1e-5, rtol=1e-5)


def test_ddpm_chain_with_mixed_timesteps_per_element():
    """A Diffusion Policy batch mixes sessions at different timesteps: each row must step
    exactly as it would alone."""
    K = 100
    s = make_schedule(K)
    x, eps, n = torch.randn(3, 16, 2), torch.randn(3, 16, 2), torch.randn(3, 16, 2)
    t = torch.tensor([99, 50, 0])
    both = ddpm_step(s, eps, x, t[:, None], n)
    for i in range(3):
        alone = ddpm_step(s, eps[i : i + 1], x[i : i + 1], t[i : i + 1, None], n[i : i + 1])
        torch.testing.assert_close(both[i : i + 1], alone)


@pytest.mark.parametrize("prediction_type", ["epsilon", "sample", "v_prediction"])
def test_the_training_target_is_what_predict_x0_inverts(prediction_type):
    """A network that outputs its training target exactly recovers the clean actions at every level."""
    f = 24
    s = make_schedule(f)
    x0, n = torch.rand(4, f, 3) * 2 - 1, torch.randn(4, f, 3)
    t = torch.arange(f).expand(4, f)
    noisy = add_noise(s, x0, n, t)
    target = prediction_target(s, x0, n, t, prediction_type)
    torch.testing.assert_close(predict_x0(s, target, noisy, t, prediction_type), x0, atol=1e-4, rtol=1e-4)
    if prediction_type == "v_prediction":  # the noise where the signal dominates, minus the actions at the tail
        ab = s.alphas_cumprod
        assert ab[0] > 0.9 and ab[-1] < 0.01
        torch.testing.assert_close(target[:, 0], n[:, 0], atol=0.35, rtol=0)
        torch.testing.assert_close(target[:, -1], -x0[:, -1], atol=0.1, rtol=0)
    with pytest.raises(ValueError, match="prediction_type"):
        prediction_target(s, x0, n, t, "velocity")
