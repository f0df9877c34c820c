"""Consistency distillation of a Diffusion Policy teacher into a Consistency Policy
(:mod:`rnrdp.cp`).

A training window's chunk ``x0 (B, T_p, C_a)`` is noised to a level ``t`` drawn per sample.
The teacher takes one deterministic DDIM step from ``t`` to ``s = t - cp_skip``. The
student ``f`` must give the same clean estimate from both points:
``f(x_t, t) = f(x_s, s)``. The right side is computed without gradient (the stop-gradient
target of consistency training, with the online weights: EMA rate 0). Where ``s`` falls
below level 0, the teacher's step has already landed on its clean estimate, and that is the
target. This boundary ties the chain to the teacher. Beside it, the plain denoising loss on
the demos (weight ``cp_dsm_weight``) keeps the student on the data, as Consistency Policy's
training does.

From a DP teacher (kind ``dp``) this departs from Prasad et al.: the teacher is this
project's DDPM-trained DP (sample or epsilon prediction over 100 discrete levels), not an
EDM model.  From a DP-EDM teacher (:func:`edm_consistency_loss`, ``cp_teacher = "edm"``) it
is their setting: the teacher's Heun step between neighbouring levels of a Karras grid of
``cp_edm_steps`` levels (Song et al.'s consistency distillation with an EDM teacher).  Both
use Song et al.'s objective rather than the Consistency Trajectory Model's any-to-any jumps.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from rnrdp import edm
from rnrdp.config import PolicyConfig, TrainConfig
from rnrdp.schedule import add_noise, ddim_step, predict_x0, prediction_target


def consistency_loss(
    student: nn.Module, teacher: nn.Module, cfg: PolicyConfig, tcfg: TrainConfig, schedule,
    obs: Tensor, actions: Tensor, gen: torch.Generator, precision: str = "fp32",
) -> Tensor:
    """``obs (B, T_o, C_o)``, ``actions (B, T_p, C_a)``, both normalised -> scalar fp32 loss."""
    b, L = actions.shape[:2]
    dev, pt = actions.device, cfg.prediction_type
    cond = obs.flatten(1)
    t = torch.randint(0, cfg.num_train_steps, (b, 1), generator=gen).to(dev)
    noise = torch.randn(actions.shape, generator=gen).to(dev)
    x_t = add_noise(schedule, actions, noise, t)
    s = t - tcfg.cp_skip
    autocast = torch.autocast(dev.type, dtype=torch.bfloat16, enabled=precision == "bf16")
    with torch.no_grad(), autocast:
        x_s = ddim_step(schedule, teacher(x_t, t.expand(b, L), cond).float(), x_t, t, tcfg.cp_skip, pt)
        s0 = s.clamp(min=0)
        target = predict_x0(schedule, student(x_s, s0.expand(b, L), cond).float(), x_s, s0, pt)
        target = torch.where((s < 0)[..., None], x_s, target)
    with autocast:
        out = student(x_t, t.expand(b, L), cond)
    out = out.float()
    loss = F.mse_loss(predict_x0(schedule, out, x_t, t, pt), target)
    if tcfg.cp_dsm_weight:
        loss = loss + tcfg.cp_dsm_weight * F.mse_loss(out, prediction_target(schedule, actions, noise, t, pt))
    return loss


def edm_consistency_loss(
    student: nn.Module, teacher: nn.Module, cfg: PolicyConfig, tcfg: TrainConfig,
    obs: Tensor, actions: Tensor, gen: torch.Generator, precision: str = "fp32",
) -> Tensor:
    """Consistency distillation of a DP-EDM teacher (:mod:`rnrdp.edm`): ``obs (B, T_o, C_o)``,
    ``actions (B, T_p, C_a)``, both normalised -> scalar fp32 loss.

    Levels are the ``N = cp_edm_steps`` Karras levels ``sigma_0 = 80 > ... > sigma_{N-1} =
    0.002``; per sample one pair ``(sigma_i, sigma_{i+1})`` is drawn.  ``x_i = a + sigma_i z``;
    the teacher takes one Heun step of its ODE to ``x_{i+1}`` (its denoiser clipped to ``[-1, 1]``,
    as it samples); the student must agree: ``f(x_i; sigma_i) = f(x_{i+1}; sigma_{i+1})``, the
    right side without gradient (online weights).  At ``sigma_min`` ``f`` is the identity, so
    the last pair's target is the teacher's step itself.  Beside it, ``cp_dsm_weight`` times the
    mean squared error of ``f(a + sigma z'; sigma)`` to ``a`` at EDM's training levels keeps the
    student on the data."""
    b = actions.shape[0]
    dev = actions.device
    cond = obs.flatten(1)
    grid = edm.heun_sigmas(tcfg.cp_edm_steps)[:-1].to(dev)  # (N,) descending, sigma_min last
    i = torch.randint(0, tcfg.cp_edm_steps - 1, (b,), generator=gen).to(dev)
    s_hi, s_lo = grid[i], grid[i + 1]
    noise = torch.randn(actions.shape, generator=gen).to(dev)
    x_hi = actions + s_hi[:, None, None] * noise
    autocast = torch.autocast(dev.type, dtype=torch.bfloat16, enabled=precision == "bf16")
    with torch.no_grad(), autocast:
        x_lo = edm.heun_step(lambda x, s: edm.denoiser(teacher, x, s, cond), x_hi, s_hi, s_lo)
        target = edm.denoiser(student, x_lo, s_lo, cond, clip=False, consistency=True)
    with autocast:
        out = edm.denoiser(student, x_hi, s_hi, cond, clip=False, consistency=True)
    loss = F.mse_loss(out, target.float())
    if tcfg.cp_dsm_weight:
        sigma = edm.train_sigmas(b, gen).to(dev).clamp(min=edm.SIGMA_MIN)
        noisy = actions + sigma[:, None, None] * torch.randn(actions.shape, generator=gen).to(dev)
        with autocast:
            den = edm.denoiser(student, noisy, sigma, cond, clip=False, consistency=True)
        loss = loss + tcfg.cp_dsm_weight * F.mse_loss(den, actions)
    return loss
