"""DDPM / DDIM noise schedules as pure tensor functions.

Symbols (fixed once for the whole code base):

* ``f``   -- relay buffer capacity = number of DDPM train timesteps of an RNR-DP model.
* ``K``   -- number of train timesteps of a Diffusion Policy model (100).
* ``B``   -- batch (sessions), ``C_a`` action dim.

Every function here is stateless: it takes a :class:`Schedule` (plain tensors) plus
tensors and returns tensors.  Timesteps are per-element tensors, so one call steps
slot ``j`` of every buffer from level ``j`` to ``j - 1`` at once (RNR-DP), or every
session's chunk from its own timestep (Diffusion Policy in a mixed batch).

The arithmetic follows ``diffusers.DDPMScheduler`` / ``DDIMScheduler`` with
``squaredcos_cap_v2`` betas, ``clip_sample=True`` (range 1), ``variance_type=fixed_small``
and ``set_alpha_to_one=True`` exactly, so results match it to float32 rounding.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

PREDICTION_TYPES = ("epsilon", "sample", "v_prediction")


@dataclass(frozen=True)
class Schedule:
    """Precomputed DDPM quantities for ``num_steps`` train timesteps (all float32, ``(T,)``)."""

    betas: Tensor
    alphas: Tensor
    alphas_cumprod: Tensor

    @property
    def num_steps(self) -> int:
        return int(self.betas.shape[0])

    def to(self, device: torch.device | str) -> "Schedule":
        return Schedule(self.betas.to(device), self.alphas.to(device), self.alphas_cumprod.to(device))


def squaredcos_cap_v2_betas(num_steps: int, max_beta: float = 0.999) -> Tensor:
    """Cosine schedule of Nichol & Dhariwal: ``(num_steps,)`` float32 betas.

    Computed in Python floats and cast once, as diffusers does, so the betas agree bitwise.
    """
    if num_steps < 1:
        raise ValueError(f"num_steps must be >= 1, got {num_steps}")

    def alpha_bar(t: float) -> float:
        return math.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2

    betas = [min(1 - alpha_bar((i + 1) / num_steps) / alpha_bar(i / num_steps), max_beta) for i in range(num_steps)]
    return torch.tensor(betas, dtype=torch.float32)


def make_schedule(num_steps: int) -> Schedule:
    betas = squaredcos_cap_v2_betas(num_steps)
    alphas = 1.0 - betas
    return Schedule(betas=betas, alphas=alphas, alphas_cumprod=torch.cumprod(alphas, dim=0))


def _expand(x: Tensor, like: Tensor) -> Tensor:
    """Broadcast a per-element coefficient of shape ``t.shape`` over ``like``'s trailing dims."""
    return x.reshape(x.shape + (1,) * (like.dim() - x.dim()))


def add_noise(s: Schedule, x0: Tensor, noise: Tensor, t: Tensor) -> Tensor:
    """Forward process q(x_t | x_0).

    ``x0``, ``noise``: ``(B, L, C_a)``; ``t``: integer levels broadcastable to ``(B, L)``
    (per-slot for RNR-DP, ``(B, 1)`` for one global level per chunk).
    """
    ab = s.alphas_cumprod[t]
    return _expand(ab.sqrt(), x0) * x0 + _expand((1 - ab).sqrt(), x0) * noise


def predict_x0(s: Schedule, model_output: Tensor, sample: Tensor, t: Tensor, prediction_type: str = "epsilon") -> Tensor:
    """Predicted clean sample, clipped to [-1, 1]. Shapes as in :func:`add_noise`."""
    if prediction_type == "epsilon":
        ab = _expand(s.alphas_cumprod[t], sample)
        x0 = (sample - (1 - ab) ** 0.5 * model_output) / ab**0.5
    elif prediction_type == "sample":
        x0 = model_output
    elif prediction_type == "v_prediction":  # v = sqrt(abar) eps - sqrt(1 - abar) x0
        ab = _expand(s.alphas_cumprod[t], sample)
        x0 = ab**0.5 * sample - (1 - ab) ** 0.5 * model_output
    else:
        raise ValueError(f"prediction_type must be one of {PREDICTION_TYPES}, got {prediction_type!r}")
    return x0.clamp(-1.0, 1.0)


def prediction_target(s: Schedule, x0: Tensor, noise: Tensor, t: Tensor, prediction_type: str) -> Tensor:
    """What the network learns to output for ``x0`` noised with ``noise`` at levels ``t``
    (shapes as in :func:`add_noise`): the noise, the clean sample, or the velocity
    ``v = sqrt(abar) eps - sqrt(1 - abar) x0``."""
    if prediction_type == "epsilon":
        return noise
    if prediction_type == "sample":
        return x0
    if prediction_type == "v_prediction":
        ab = _expand(s.alphas_cumprod[t], x0)
        return ab**0.5 * noise - (1 - ab) ** 0.5 * x0
    raise ValueError(f"prediction_type must be one of {PREDICTION_TYPES}, got {prediction_type!r}")


def ddpm_step(
    s: Schedule,
    model_output: Tensor,
    sample: Tensor,
    t: Tensor,
    noise: Tensor,
    prediction_type: str = "epsilon",
    stride: int = 1,
) -> Tensor:
    """One reverse DDPM step from level ``t`` to ``t - stride``, elementwise over ``t``.

    ``model_output``, ``sample``, ``noise``: ``(B, L, C_a)``; ``t``: long, broadcastable to
    ``(B, L)``.  At ``t - stride < 0`` the step lands on the clean sample and adds no noise.
    For RNR-DP ``t = [0, 1, ..., f-1]`` per slot: the whole buffer moves one level in one op.
    """
    t = t.to(torch.long)
    prev_t = t - stride
    ab_t = s.alphas_cumprod[t]
    ab_prev = torch.where(prev_t >= 0, s.alphas_cumprod[prev_t.clamp(min=0)], torch.ones_like(ab_t))
    beta_prod_t = 1 - ab_t
    beta_prod_prev = 1 - ab_prev
    alpha_t = ab_t / ab_prev
    beta_t = 1 - alpha_t

    x0 = predict_x0(s, model_output, sample, t, prediction_type)
    coef_x0 = ab_prev**0.5 * beta_t / beta_prod_t
    coef_xt = alpha_t**0.5 * beta_prod_prev / beta_prod_t
    mean = _expand(coef_x0, sample) * x0 + _expand(coef_xt, sample) * sample

    variance = (beta_prod_prev / beta_prod_t * beta_t).clamp(min=1e-20)
    std = torch.where(t > 0, variance**0.5, torch.zeros_like(variance))
    return mean + _expand(std, sample) * noise


def ddim_timesteps(num_train_steps: int, num_inference_steps: int) -> Tensor:
    """Descending DDIM timesteps with 'leading' spacing and offset 0: ``(num_inference_steps,)`` long."""
    if not 1 <= num_inference_steps <= num_train_steps:
        raise ValueError(f"num_inference_steps must be in [1, {num_train_steps}], got {num_inference_steps}")
    ratio = num_train_steps // num_inference_steps
    return (torch.arange(num_inference_steps) * ratio).flip(0).to(torch.long)


def ddim_step(
    s: Schedule,
    model_output: Tensor,
    sample: Tensor,
    t: Tensor,
    stride: int,
    prediction_type: str = "epsilon",
) -> Tensor:
    """Deterministic (eta = 0) DDIM step from ``t`` to ``t - stride``; ``alpha_prev = 1`` past 0."""
    t = t.to(torch.long)
    prev_t = t - stride
    ab_t = s.alphas_cumprod[t]
    ab_prev = torch.where(prev_t >= 0, s.alphas_cumprod[prev_t.clamp(min=0)], torch.ones_like(ab_t))
    ab_t_e, ab_prev_e = _expand(ab_t, sample), _expand(ab_prev, sample)
    if prediction_type == "epsilon":
        x0 = (sample - (1 - ab_t_e) ** 0.5 * model_output) / ab_t_e**0.5
        eps = model_output
    elif prediction_type == "sample":
        x0 = model_output
        eps = (sample - ab_t_e**0.5 * x0) / (1 - ab_t_e) ** 0.5
    elif prediction_type == "v_prediction":
        x0 = ab_t_e**0.5 * sample - (1 - ab_t_e) ** 0.5 * model_output
        eps = (1 - ab_t_e) ** 0.5 * sample + ab_t_e**0.5 * model_output
    else:
        raise ValueError(f"prediction_type must be one of {PREDICTION_TYPES}, got {prediction_type!r}")
    x0 = x0.clamp(-1.0, 1.0)
    return ab_prev_e**0.5 * x0 + (1 - ab_prev_e) ** 0.5 * eps
