"""The conditioned network call every training loss shares."""

from __future__ import annotations

import torch
from torch import Tensor, nn

from rnrdp.config import PolicyConfig, TrainConfig
from rnrdp.vision import frame_conditioning


def conditioned_forward(model: nn.Module, cfg: PolicyConfig, tcfg: TrainConfig, x: Tensor, levels: Tensor,
                        obs: Tensor, gen: torch.Generator, precision: str = "fp32",
                        images: dict[str, Tensor] | None = None) -> Tensor:
    """``model(x (B, L, C_a), levels (B, L), obs)`` under the run's precision, ``(B, L, C_a)``.

    A visual policy's state window is blanked for a ``tcfg.state_dropout`` share of the
    samples (drawn from ``gen``, after the caller's noise, so the stream order is the one the
    losses always had), and its frames ``images {key: (B, T_o, H, W, C)}`` are encoded here,
    inside the autocast, so the encoder trains through the same loss."""
    b = x.shape[0]
    if cfg.is_visual and tcfg.state_dropout > 0:
        blank = torch.rand(b, generator=gen) < tcfg.state_dropout  # (B,): these samples act from the camera
        obs = torch.where(blank.to(obs.device)[:, None, None], torch.zeros_like(obs), obs)
    with torch.autocast(x.device.type, dtype=torch.bfloat16, enabled=precision == "bf16"):
        if cfg.is_visual:
            obs = frame_conditioning(model.obs_encoder, obs, {k: v.to(x.device) for k, v in images.items()}, gen)
        return model(x, levels, obs.flatten(1))
