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

Departures from Prasad et al.: the teacher is this project's DDPM-trained DP (sample or
epsilon prediction over 100 discrete levels), not an EDM model, and the objective is
Song et al.'s consistency distillation on that discrete path rather than the Consistency
Trajectory Model's any-to-any jumps.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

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
