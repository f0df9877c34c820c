"""Consistency Policy (Prasad et al., RSS 2024): a student distilled from a Diffusion Policy
teacher to map any point of the teacher's denoising path straight to its clean end.

It plans and executes chunks exactly as :class:`rnrdp.dp.DiffusionPolicy` does (same
network, same ``T_p`` / ``T_a`` windows, same queue); only the sampler differs.  A chain of
``n`` steps visits the levels ``t_i = round((K - 1)(1 - i / n))``: at each one the student's
clean estimate ``x0 = f(x_t, t)`` is taken and, except after the last, noised again to the
next level with fresh noise from the session's stream.  ``n = 1`` is the one-step policy
(``K - 1`` straight to the chunk), ``n = 8`` the 8-step chain of the papers' tables.

The student is trained by :func:`rnrdp.train.distill.consistency_loss`.
"""

from __future__ import annotations

import torch
from torch import Tensor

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


class ConsistencyPolicy(DiffusionPolicy):
    def __init__(self, *args, sampler: str = "cm", num_inference_steps: int | None = None, **kwargs):
        Policy.__init__(self, *args, **kwargs)  # DiffusionPolicy's own samplers do not apply
        if self.cfg.kind != "cp":
            raise ValueError(f"ConsistencyPolicy needs a cp config, got kind={self.cfg.kind!r}")
        if sampler not in SAMPLERS:
            raise ValueError(f"a Consistency Policy samples with its chain ('cm'), got sampler={sampler!r}")
        n = 1 if num_inference_steps is None else num_inference_steps
        self.sampler = "cm"
        self.timesteps = chain_timesteps(self.cfg.num_train_steps_dp, n).to(self.device)
        self.num_inference_steps = n
        self.stride = 0  # unused: the chain jumps to the clean estimate

    def describe(self) -> str:
        c, n = self.cfg, self.num_inference_steps
        chain = "one step" if n == 1 else f"a {n}-step chain"
        return (f"Consistency Policy, {chain}: {n} NFE per chunk of T_p = {c.pred_horizon}, executes "
                f"T_a = {c.action_horizon} of it ({self.nfe_per_action():.3g} NFE per action)")

    def _denoise_step(self, state: ChunkState) -> Tensor:
        """One NFE on every row's chunk: the student's clean estimate at the row's level,
        noised to the chain's next level unless this was the last.  ``(B,)`` bool: finished."""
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
