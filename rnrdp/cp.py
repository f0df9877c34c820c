"""Consistency Policy (Prasad et al., RSS 2024): a student distilled from a Diffusion Policy
teacher to map any point of the teacher's denoising path straight to its clean end.

It plans and executes chunks exactly as :class:`rnrdp.dp.DiffusionPolicy` does (same
network, same ``T_p`` / ``T_a`` windows, same queue); only the sampler differs.  A chain of
``n`` steps visits the levels ``t_i = round((K - 1)(1 - i / n))``: at each one the student's
clean estimate ``x0 = f(x_t, t)`` is taken and, except after the last, noised again to the
next level with fresh noise from the session's stream.  ``n = 1`` is the one-step policy
(``K - 1`` straight to the chunk), ``n = 8`` the 8-step chain of the papers' tables.

The student is trained by :func:`rnrdp.train.distill.consistency_loss`.

From an EDM teacher (``cp_teacher = "edm"``, the Consistency Policy paper's own setting, and
the RNR-DP paper's: "CPs are trained using the best checkpoints of EDMs") the student is
EDM-parametrised instead: ``f(x; sigma) = c_skip x + c_out F(c_in x; c_noise)`` with the
consistency boundary ``f(x; sigma_min) = x`` (:func:`rnrdp.edm.consistency_precondition`),
and a chain of ``n`` steps visits ``n`` of the ``n + 1`` Karras levels from ``sigma_max = 80``
to ``sigma_min`` (:func:`edm_chain_sigmas`): it starts from ``80 z``, and each step's clean
estimate, clipped to ``[-1, 1]``, is noised to the next level as ``x0 + sqrt(sigma^2 -
sigma_min^2) z``.  Trained by :func:`rnrdp.train.distill.edm_consistency_loss`.
"""

from __future__ import annotations

import torch
from torch import Tensor

from rnrdp import edm
from rnrdp.dp import DiffusionPolicy
from rnrdp.policy import Policy
from rnrdp.schedule import add_noise, predict_x0
from rnrdp.state import ChunkState

SAMPLERS = ("cm",)


def chain_timesteps(num_train_steps: int, steps: int) -> Tensor:
    """``(steps,)`` descending levels of an ``steps``-step consistency chain, from ``K - 1``."""
    if not 1 <= steps <= num_train_steps:
        raise ValueError(f"a consistency chain takes 1 to {num_train_steps} steps, got {steps}")
    top = num_train_steps - 1
    return torch.tensor([round(top * (1 - i / steps)) for i in range(steps)], dtype=torch.long)


def edm_chain_sigmas(steps: int) -> Tensor:
    """``(steps,)`` float32 descending levels of an EDM student's ``steps``-step chain: the
    first ``steps`` of the ``steps + 1`` Karras levels from ``sigma_max`` to ``sigma_min``
    (the last, ``sigma_min``, is where ``f`` is the identity: no NFE is spent there)."""
    if not isinstance(steps, int) or steps < 1:
        raise ValueError(f"a consistency chain takes at least 1 step, got {steps!r}")
    return edm.heun_sigmas(steps + 1)[:steps]


class ConsistencyPolicy(DiffusionPolicy):
    def __init__(self, *args, sampler: str = "cm", num_inference_steps: int | None = None, **kwargs):
        Policy.__init__(self, *args, **kwargs)  # DiffusionPolicy's own samplers do not apply
        if self.cfg.kind != "cp":
            raise ValueError(f"ConsistencyPolicy needs a cp config, got kind={self.cfg.kind!r}")
        if sampler not in SAMPLERS:
            raise ValueError(f"a Consistency Policy samples with its chain ('cm'), got sampler={sampler!r}")
        n = 1 if num_inference_steps is None else num_inference_steps
        self.sampler = "cm"
        self.from_edm = self.cfg.cp_teacher == "edm"
        if self.from_edm:
            self.sigmas = edm_chain_sigmas(n).to(self.device)
            self.timesteps = None  # DDPM levels: none here
        else:
            self.timesteps = chain_timesteps(self.cfg.num_train_steps_dp, n).to(self.device)
        self.num_inference_steps = n
        self.stride = 0  # unused: the chain jumps to the clean estimate

    def describe(self) -> str:
        c, n = self.cfg, self.num_inference_steps
        chain = "one step" if n == 1 else f"a {n}-step chain"
        teacher = ", distilled from DP-EDM" if self.from_edm else ""
        return (f"Consistency Policy{teacher}, {chain}: {n} NFE per chunk of T_p = {c.pred_horizon}, executes "
                f"T_a = {c.action_horizon} of it ({self.nfe_per_action():.3g} NFE per action)")

    def _denoise_step(self, state: ChunkState) -> Tensor:
        """One NFE on every row's chunk: the student's clean estimate at the row's level,
        noised to the chain's next level unless this was the last.  ``(B,)`` bool: finished."""
        if self.from_edm:
            return self._edm_step(state)
        c = self.cfg
        shape = self._start_chunks(state)
        t = self.timesteps[state.k]  # (B,)
        out = self._net_output(state, t[:, None].expand(-1, c.pred_horizon), t)
        x0 = predict_x0(self.schedule, out, state.chunk, t[:, None], c.prediction_type)
        last = state.k == self.num_inference_steps - 1
        if bool(last.all()):
            state.chunk = x0
        else:
            # Only the rows going on draw: a session's stream must not depend on its batch mates.
            z = self._noise(state, shape, rows=~last)
            t_next = self.timesteps[(state.k + 1).clamp(max=self.num_inference_steps - 1)]
            state.chunk = torch.where(last[:, None, None], x0, add_noise(self.schedule, x0, z, t_next[:, None]))
        state.k = state.k + 1
        return state.k == self.num_inference_steps

    def _edm_step(self, state: ChunkState) -> Tensor:
        """:meth:`_denoise_step` for an EDM-parametrised student (``sigma`` levels)."""
        starting = state.k == 0
        shape = self._start_chunks(state)  # unit noise for the starters, drawn as DP draws it
        n = self.num_inference_steps
        sigma = self.sigmas[state.k]  # (B,)
        x = torch.where(starting[:, None, None], state.chunk * self.sigmas[0], state.chunk)
        x0 = edm.denoiser(self.net, x, sigma, self._obs_cond(state), clip=True, consistency=True)
        last = state.k == n - 1
        if bool(last.all()):
            state.chunk = x0
        else:
            z = self._noise(state, shape, rows=~last)
            s_next = self.sigmas[(state.k + 1).clamp(max=n - 1)]
            renoised = x0 + (s_next**2 - edm.SIGMA_MIN**2).sqrt()[:, None, None] * z
            state.chunk = torch.where(last[:, None, None], x0, renoised)
        state.k = state.k + 1
        return state.k == n
