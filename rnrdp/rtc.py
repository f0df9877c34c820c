"""Real-time chunking (RTC) for DDPM / DDIM: the soft mask and guidance through the
denoiser's clean estimate.

RTC (Black et al., "Real-Time Execution of Action Chunking Flow Policies", 2025) is written
for flow matching, ``x_tau = tau * x0 + (1 - tau) * eps`` (``tau = 1`` clean).  A
variance-preserving chunk ``x_t = sqrt(abar) x0 + sqrt(1 - abar) eps`` is the same path
rescaled: with ``s = sqrt(abar) + sqrt(1 - abar)``,

    x_tau = x_t / s,   tau = sqrt(abar) / s,

so every DDPM / DDIM level has an exact flow time.  The velocity is ``v = x0_hat - eps_hat``
and RTC's guided velocity is

    v' = v + min(beta, (1 - tau) / (tau * r^2)) * J^T diag(W) (Y - x0_hat),
    r^2 = (1 - tau)^2 / (tau^2 + (1 - tau)^2),   J = d x0_hat / d x_tau,

with ``Y`` the previous chunk's actions at the same times and ``W`` the soft mask.  The
guided pair that still satisfies ``x_tau = tau x0' + (1 - tau) eps'`` is

    x0' = x_tau + (1 - tau) v',   eps' = x_tau - tau v',

and the sampler's own update (:func:`rnrdp.schedule.ddim_step` / ``ddpm_step``) is applied
to ``eps'`` unchanged, so the chunk moves along the guided estimate.  ``docs/realtime.md``
writes the derivation out.
"""

from __future__ import annotations

import functools
import math

import torch
from torch import Tensor

DEFAULT_BETA = 5.0  # RTC's guidance-weight clip


@functools.lru_cache(maxsize=256)  # a few (delay, overlap) pairs per model; callers only read it
def soft_mask(horizon: int, delay: int, overlap: int) -> Tensor:
    """RTC's weights over the ``horizon`` actions of a new chunk from the current step on,
    ``(horizon,)``: 1 on the first ``delay`` (they execute while the chunk is computed),
    exponentially decaying over the rest of the first ``overlap``, 0 after.

    ``c_i = (overlap - i) / (overlap - delay + 1)``, ``w_i = c_i (e^{c_i} - 1) / (e - 1)``
    for ``delay <= i < overlap``."""
    if not 0 <= delay <= overlap <= horizon:
        raise ValueError(f"need 0 <= delay <= overlap <= horizon, got delay={delay}, overlap={overlap}, horizon={horizon}")
    w = torch.zeros(horizon)
    w[:delay] = 1.0
    span = overlap - delay + 1
    for i in range(delay, overlap):
        c = (overlap - i) / span
        w[i] = c * (math.exp(c) - 1.0) / (math.e - 1.0)
    return w


def flow_time(alpha_bar: Tensor) -> tuple[Tensor, Tensor]:
    """``(tau, s)`` of VP levels with cumulative alphas ``alpha_bar`` (see the module)."""
    a, b = alpha_bar.sqrt(), (1 - alpha_bar).sqrt()
    s = a + b
    return a / s, s


def guidance_weight(tau: Tensor, beta: float) -> Tensor:
    """``min(beta, (1 - tau) / (tau r^2))``: RTC's step size, clipped."""
    one = 1 - tau
    r2 = one**2 / (tau**2 + one**2)
    return torch.clamp(one / (tau * r2), max=beta)


def x0_and_eps(out: Tensor, x_t: Tensor, alpha_bar: Tensor, prediction_type: str) -> tuple[Tensor, Tensor]:
    """The clean estimate and the noise estimate of a network output (unclipped, so the
    guidance has a gradient everywhere); ``alpha_bar`` broadcasts over ``x_t``."""
    a, b = alpha_bar.sqrt(), (1 - alpha_bar).sqrt()
    if prediction_type == "epsilon":
        return (x_t - b * out) / a, out
    if prediction_type == "sample":
        return out, (x_t - a * out) / b
    if prediction_type == "v_prediction":
        return a * x_t - b * out, b * x_t + a * out
    raise ValueError(f"unknown prediction_type {prediction_type!r}")


def as_output(x0: Tensor, eps: Tensor, alpha_bar: Tensor, prediction_type: str) -> Tensor:
    """The network output that means ``(x0, eps)`` at ``alpha_bar``."""
    if prediction_type == "epsilon":
        return eps
    if prediction_type == "sample":
        return x0
    return alpha_bar.sqrt() * eps - (1 - alpha_bar).sqrt() * x0


def traced_for_grad(model, cfg, device):
    """``model`` traced (not frozen: autograd must run through it), or ``None`` if the trace
    does not reproduce the module's outputs and input gradients on a two-row check."""
    import warnings

    L, c_in = cfg.pred_horizon, cfg.obs_horizon * cfg.frame_dim
    g = torch.Generator().manual_seed(0)
    example = (torch.randn(1, L, cfg.action_dim, generator=g).to(device), torch.zeros(1, L, dtype=torch.long, device=device),
               torch.randn(1, c_in, generator=g).to(device))
    x = torch.randn(2, L, cfg.action_dim, generator=g).to(device)
    lv = torch.randint(0, cfg.num_train_steps, (2, 1), generator=g).expand(-1, L).to(device)
    cond = torch.randn(2, c_in, generator=g).to(device)
    try:
        with torch.inference_mode(False), warnings.catch_warnings():
            warnings.simplefilter("ignore")  # tracer notes about shape-dependent Python ints (L is fixed)
            traced = torch.jit.trace(model, example, check_trace=False)
            grads = []
            for net in (traced, traced, model):  # the first calls of a graph optimise it
                xx = x.clone().requires_grad_(True)
                out = net(xx, lv, cond)
                grads.append((out.detach(), torch.autograd.grad(out, xx, torch.ones_like(out))[0]))
        (o1, g1), (o2, g2) = grads[1], grads[2]
        if torch.allclose(o1, o2, rtol=1e-4, atol=1e-5) and torch.allclose(g1, g2, rtol=1e-3, atol=1e-4):
            return traced
    except Exception:  # noqa: BLE001 - an exotic build without TorchScript: the module
        pass
    return None


def guided_output(net, x_t: Tensor, levels: Tensor, cond: Tensor, alpha_bar: Tensor, target: Tensor, weights: Tensor,
                  beta: float, prediction_type: str) -> Tensor:
    """One RTC-guided network evaluation: the output ``(B, L, C_a)`` a sampler step takes,
    moved so the chunk's clean estimate follows ``target`` where ``weights`` ``(B, L)`` are
    non-zero.  ``alpha_bar``: ``(B,)`` cumulative alphas of each row's level.  Costs one
    forward and one backward through ``net`` (an eager module: autograd is needed)."""
    with torch.inference_mode(False), torch.enable_grad():
        # clones: tensors made in inference mode (a server's worker) cannot enter autograd
        ab = alpha_bar.clone().view(-1, 1, 1)
        tau, s = flow_time(ab)
        x_tau = (x_t.clone() / s).requires_grad_(True)
        out = net(x_tau * s, levels.clone(), cond.clone())
        x0, eps = x0_and_eps(out, x_tau * s, ab, prediction_type)
        err = (target.clone() - x0) * weights.clone()[..., None]
        (vjp,) = torch.autograd.grad(x0, x_tau, grad_outputs=err.detach())
        x_tau, x0, eps = x_tau.detach(), x0.detach(), eps.detach()
        v = x0 - eps + guidance_weight(tau, beta) * vjp
        x0_g, eps_g = x_tau + (1 - tau) * v, x_tau - tau * v
        return as_output(x0_g, eps_g, ab, prediction_type)
