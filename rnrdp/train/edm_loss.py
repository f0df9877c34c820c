"""DP-EDM's training loss (:mod:`rnrdp.edm`); :func:`rnrdp.train.loop.diffusion_loss` hands
an ``edm`` config to it."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from rnrdp.config import PolicyConfig, TrainConfig
from rnrdp.edm import f_target, network_levels, precondition, train_sigmas
from rnrdp.train.errors import TrainError
from rnrdp.train.forward import conditioned_forward


def edm_loss(
    model: nn.Module,
    cfg: PolicyConfig,
    tcfg: TrainConfig,
    obs: Tensor,
    actions: Tensor,
    gen: torch.Generator,
    precision: str = "fp32",
    images: dict[str, Tensor] | None = None,
) -> Tensor:
    """DP-EDM's loss (:mod:`rnrdp.edm`), arguments as :func:`rnrdp.train.loop.diffusion_loss`'s: one
    ``ln(sigma) ~ N(-1.2, 1.2^2)`` per chunk, ``x = a + sigma n``, and the mean over the
    batch's elements of ``lambda(sigma) (D(x; sigma) - a)^2``, computed as the equal
    ``(F(c_in x; c_noise) - (a - c_skip x) / c_out)^2`` (unit weight on the network's output,
    better conditioned at small sigma).  Scalar fp32."""
    if tcfg.loss_weight != "uniform":
        raise TrainError(f"loss_weight={tcfg.loss_weight!r} does not apply to DP-EDM: its loss weight is EDM's "
                         "lambda(sigma); use 'uniform'")
    b, L = actions.shape[:2]
    dev = actions.device
    sigma = train_sigmas(b, gen).to(dev)  # (B,)
    noise = torch.randn(actions.shape, generator=gen).to(dev)
    noisy = actions + sigma[:, None, None] * noise
    _, _, c_in, c_noise = precondition(sigma)
    levels = network_levels(c_noise)[:, None].expand(b, L)  # (B, L) float
    pred = conditioned_forward(model, cfg, tcfg, c_in[:, None, None] * noisy, levels, obs, gen, precision, images)
    return F.mse_loss(pred.float(), f_target(actions, noisy, sigma))
