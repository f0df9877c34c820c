"""Diffusion Policy's ConditionalUnet1D with RNR-DP's noise-aware conditioning.

Shapes: actions ``(B, L, C_a)`` where ``L = f`` (RNR-DP buffer) or ``T_p`` (Diffusion
Policy chunk); per-slot noise levels ``(B, L)``; flattened observation window
``(B, T_o * C_o)``.

Each slot's level goes through a sinusoidal embedding and an MLP, the observation window
is concatenated to every slot's embedding, and the resulting conditioning *sequence*
``(B, L, C_emb + T_o*C_o)`` modulates every residual block by per-timestep FiLM.  The
sequence is resampled to each UNet level's length so FiLM stays aligned with the slots.
A Diffusion Policy model is the same network fed one level repeated over the chunk.
Streaming Diffusion Policy's (``fuse_levels = L``) fuses the ``L`` slots' level embeddings
into one vector (a linear map of their concatenation), as its paper does, and gives every
slot that vector: each slot sees all levels, none its own.

Any ``L >= 1`` works: down-sampling rounds lengths up, and up-sampled features are
cropped to the skip connection's length.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn


class SinusoidalEmbedding(nn.Module):
    def __init__(self, dim: int):
        super().__init__()
        if dim % 2:
            raise ValueError(f"embedding dim must be even, got {dim}")
        half = dim // 2
        freqs = torch.exp(torch.arange(half, dtype=torch.float32) * -(math.log(10000.0) / (half - 1)))
        self.register_buffer("freqs", freqs, persistent=False)

    def forward(self, levels: Tensor) -> Tensor:
        """``levels (...)`` -> ``(..., dim)``."""
        x = levels.to(self.freqs.dtype)[..., None] * self.freqs
        return torch.cat([x.sin(), x.cos()], dim=-1)


class Conv1dBlock(nn.Sequential):
    def __init__(self, c_in: int, c_out: int, kernel_size: int, n_groups: int):
        super().__init__(
            nn.Conv1d(c_in, c_out, kernel_size, padding=kernel_size // 2),
            nn.GroupNorm(n_groups, c_out),
            nn.Mish(),
        )


class FiLMResidualBlock(nn.Module):
    """Two conv blocks; the first's output is scaled and shifted per channel *and* per timestep.

    The FiLM layer is ``Linear(Mish(cond))`` on the conditioning sequence
    ``cond = [level embedding ; observation window]``.  Because Mish is elementwise and the
    observation part is the same on every slot, it is computed as
    ``W_e Mish(emb) + (W_o Mish(obs) + b)`` broadcast over slots: the same function, without
    repeating the observation projection ``L`` times (and with ``emb`` shared across the batch
    when every session has the same levels, as in a relay buffer).
    """

    def __init__(self, c_in: int, c_out: int, cond_dim: int, kernel_size: int, n_groups: int, embed_dim: int):
        super().__init__()
        self.blocks = nn.ModuleList(
            [Conv1dBlock(c_in, c_out, kernel_size, n_groups), Conv1dBlock(c_out, c_out, kernel_size, n_groups)]
        )
        self.c_out, self.embed_dim = c_out, embed_dim
        self.cond_encoder = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * c_out))
        self.residual = nn.Conv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    def film(self, emb: Tensor, obs: Tensor) -> Tensor:
        """``emb (B or 1, L, C_emb)``, ``obs (B, T_o*C_o)`` -> ``(B, 2*C_out, L)``."""
        lin = self.cond_encoder[1]
        w_e, w_o = lin.weight[:, : self.embed_dim], lin.weight[:, self.embed_dim :]
        per_slot = F.linear(F.mish(emb), w_e)  # (B|1, L, 2C)
        per_sample = F.linear(F.mish(obs), w_o, lin.bias)  # (B, 2C)
        return (per_slot + per_sample[:, None]).transpose(1, 2)

    def forward(self, x: Tensor, emb: Tensor, obs: Tensor) -> Tensor:
        """``x (B, C_in, L)``, ``emb (B or 1, L, C_emb)``, ``obs (B, T_o*C_o)`` -> ``(B, C_out, L)``."""
        out = self.blocks[0](x)
        film = self.film(emb, obs)
        scale, bias = film[:, : self.c_out], film[:, self.c_out :]
        out = scale * out + bias
        out = self.blocks[1](out)
        return out + self.residual(x)


def resample_sequence(cond: Tensor, length: int) -> Tensor:
    """``(B, L, C)`` -> ``(B, length, C)`` by average pooling (identity when lengths agree)."""
    if cond.shape[1] == length:
        return cond
    return F.adaptive_avg_pool1d(cond.transpose(1, 2), length).transpose(1, 2)


class NoiseAwareUnet1D(nn.Module):
    """Denoiser ``eps_theta(actions, levels, obs_window)``.

    Args:
        action_dim: ``C_a``.
        obs_cond_dim: ``T_o * C_o``, the flattened observation window.
        step_embed_dim: ``C_emb`` (64 in the paper).
        down_dims: channels per UNet level (``[64, 128, 256]`` in the paper).
    """

    def __init__(
        self,
        action_dim: int,
        obs_cond_dim: int,
        step_embed_dim: int = 64,
        down_dims: tuple[int, ...] = (64, 128, 256),
        kernel_size: int = 5,
        n_groups: int = 8,
        full_res_skip: bool = False,
        fuse_levels: int = 0,
    ):
        super().__init__()
        self.level_encoder = nn.Sequential(
            SinusoidalEmbedding(step_embed_dim),
            nn.Linear(step_embed_dim, step_embed_dim * 4),
            nn.Mish(),
            nn.Linear(step_embed_dim * 4, step_embed_dim),
        )
        # SDP: one embedding of all L levels; absent (no weights) for the per-slot kinds
        self.fuse_levels = fuse_levels
        if fuse_levels:
            self.level_fuser = nn.Linear(fuse_levels * step_embed_dim, step_embed_dim)
        cond_dim = step_embed_dim + obs_cond_dim
        dims = [action_dim, *down_dims]
        pairs = list(zip(dims[:-1], dims[1:]))

        def block(ci: int, co: int) -> FiLMResidualBlock:
            return FiLMResidualBlock(ci, co, cond_dim, kernel_size, n_groups, step_embed_dim)

        self.down = nn.ModuleList()
        for i, (ci, co) in enumerate(pairs):
            last = i == len(pairs) - 1
            self.down.append(
                nn.ModuleList([block(ci, co), block(co, co), nn.Identity() if last else nn.Conv1d(co, co, 3, 2, 1)])
            )
        mid = down_dims[-1]
        self.mid = nn.ModuleList([block(mid, mid), block(mid, mid)])
        self.up = nn.ModuleList()
        # As in Diffusion Policy, every up level upsamples and the full-resolution skip is unused.
        # That squeezes the noisy input through the half-resolution features, which starves
        # high-dimensional actions (C_a = 30) of capacity in small models; ``full_res_skip``
        # adds one more up level that concatenates it.
        for ci, co in reversed(pairs[1:]):
            self.up.append(nn.ModuleList([block(co * 2, ci), block(ci, ci), nn.ConvTranspose1d(ci, ci, 4, 2, 1)]))
        self.full_res_skip = full_res_skip
        if full_res_skip:
            c0 = down_dims[0]
            self.up.append(nn.ModuleList([block(c0 * 2, c0), block(c0, c0), nn.Identity()]))
        self.final = nn.Sequential(
            Conv1dBlock(down_dims[0], down_dims[0], kernel_size, n_groups), nn.Conv1d(down_dims[0], action_dim, 1)
        )

    def level_embedding(self, levels: Tensor) -> Tensor:
        """``levels (B|1, L)`` -> ``(B|1, L, C_emb)``: each slot's own, or (SDP) the fused one on every slot."""
        emb = self.level_encoder(levels)
        if not self.fuse_levels:
            return emb
        if levels.shape[1] != self.fuse_levels:
            raise ValueError(f"this network fuses {self.fuse_levels} levels, got {levels.shape[1]}")
        return self.level_fuser(emb.flatten(1))[:, None].expand(-1, levels.shape[1], -1)

    def conditioning(self, levels: Tensor, obs_cond: Tensor) -> Tensor:
        """``levels (B, L)``, ``obs_cond (B, T_o*C_o)`` -> conditioning sequence ``(B, L, C_emb + T_o*C_o)``."""
        emb = self.level_embedding(levels)
        obs = obs_cond[:, None, :].expand(-1, levels.shape[1], -1)
        return torch.cat([emb, obs], dim=-1)

    def forward(self, actions: Tensor, levels: Tensor, obs_cond: Tensor) -> Tensor:
        """``actions (B, L, C_a)``, ``levels (B, L)`` long (or ``(1, L)``, shared by the whole
        batch), ``obs_cond (B, T_o*C_o)`` -> ``(B, L, C_a)``."""
        emb = self.level_embedding(levels)  # (B|1, L, C_emb): the per-slot half of the conditioning
        x = actions.transpose(1, 2)
        skips = []
        for res1, res2, downsample in self.down:
            e = resample_sequence(emb, x.shape[-1])
            x = res2(res1(x, e, obs_cond), e, obs_cond)
            skips.append(x)
            x = downsample(x)
        if not self.full_res_skip:
            skips = skips[1:]
        e = resample_sequence(emb, x.shape[-1])
        for res in self.mid:
            x = res(x, e, obs_cond)
        for res1, res2, upsample in self.up:
            skip = skips.pop()
            x = torch.cat([x[..., : skip.shape[-1]], skip], dim=1)
            e = resample_sequence(emb, x.shape[-1])
            x = res2(res1(x, e, obs_cond), e, obs_cond)
            x = upsample(x)
        x = x[..., : actions.shape[1]]
        return self.final(x).transpose(1, 2)


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters() if p.requires_grad)
