"""Diffusion Policy baseline behind the same state/step interface.

One global noise level per chunk ``(B, T_p, C_a)``; the sampler is chosen at serve time:
DDPM over all ``K`` train steps (100) or DDIM with ``n`` steps (1, 2, 4, 8, ...).  After
the last denoising step the actions ``[T_o - 1, T_o - 1 + T_a)`` of the chunk go into the
session's queue; the next ``T_a`` acts pop it without any forward.
"""

from __future__ import annotations

import torch
from torch import Tensor

from rnrdp.policy import Policy, StepStatus
from rnrdp.schedule import ddim_step, ddim_timesteps, ddpm_step
from rnrdp.state import ChunkState

SAMPLERS = ("ddpm", "ddim")


class ActionQueue:
    """A plan's ``T_a`` actions executed one per act from ``state.queue`` (``(B, T_a, C_a)``,
    ``state.queue_left`` still to go), and a plan of ``num_inference_steps`` NFEs when it
    runs out: Diffusion Policy's execution, which SDP and CP share."""

    num_inference_steps: int

    def needs_forward(self, state) -> Tensor:
        return state.queue_left == 0

    def nfe_per_action(self) -> float:
        return self.num_inference_steps / self.cfg.action_horizon

    def _take_action(self, state) -> Tensor:
        idx = self.cfg.action_horizon - state.queue_left  # (B,)
        a = state.queue[torch.arange(state.batch_size, device=state.queue.device), idx]
        state.queue_left = state.queue_left - 1
        return a


class DiffusionPolicy(ActionQueue, Policy[ChunkState]):
    state_cls = ChunkState
    latency_steps = 0  # set_latency: the plan executed this many steps after the observation's

    def __init__(self, *args, sampler: str = "ddpm", num_inference_steps: int | None = None, **kwargs):
        super().__init__(*args, **kwargs)
        if self.cfg.kind != "dp":
            raise ValueError(f"{type(self).__name__} needs a dp config, got kind={self.cfg.kind!r}")
        K = self.cfg.num_train_steps_dp
        if sampler == "ddpm":
            n = K if num_inference_steps is None else num_inference_steps
            if n != K:
                raise ValueError(f"DDPM samples with all {K} train steps; use sampler='ddim' for {n} steps")
            self.timesteps = torch.arange(K - 1, -1, -1)
            self.stride = 1
        elif sampler == "ddim":
            n = 8 if num_inference_steps is None else num_inference_steps
            self.timesteps = ddim_timesteps(K, n)
            self.stride = K // n
        else:
            raise ValueError(f"sampler must be one of {SAMPLERS}, got {sampler!r}")
        self.sampler = sampler
        self.timesteps = self.timesteps.to(self.device)
        self.num_inference_steps = int(self.timesteps.shape[0])

    def set_latency(self, latency_steps: int) -> None:
        """``L``: each act executes the plan for ``L`` steps after its observation's, the step
        its action reaches the robot behind ``L`` periods of round trip (every chunk is cut
        ``L`` slots later); ValueError naming the bound where the queue would not fit."""
        c = self.cfg
        most = c.pred_horizon - (c.obs_horizon - 1) - c.action_horizon
        if not (isinstance(latency_steps, int) and 0 <= latency_steps <= most):
            raise ValueError(f"latency_steps={latency_steps!r} must be an int in [0, {most}] for T_p={c.pred_horizon}, "
                             f"T_o={c.obs_horizon}, T_a={c.action_horizon} (the queue of T_a must fit in the chunk)")
        self.latency_steps = latency_steps

    def _kind_fields(self, batch: int, seed: Tensor, counter: Tensor) -> dict[str, Tensor]:
        c = self.cfg
        return dict(
            chunk=torch.zeros(batch, c.pred_horizon, c.action_dim, device=self.device),
            k=torch.zeros(batch, dtype=torch.long, device=self.device),
            queue=torch.zeros(batch, c.action_horizon, c.action_dim, device=self.device),
            queue_left=torch.zeros(batch, dtype=torch.long, device=self.device),
        )

    @property
    def first_act_nfe(self) -> int:
        return self.num_inference_steps

    def describe(self) -> str:
        c, smp = self.cfg, "DDPM" if self.sampler == "ddpm" else f"DDIM-{self.num_inference_steps}"
        how = {"sync": "plans when its queue runs out", "async": "plans the next chunk while executing this one",
               "rtc": "plans the next chunk while executing this one, inpainting the overlap (RTC)"}[self.execution]
        return (f"Diffusion Policy, {smp}: {self.num_inference_steps} NFE per chunk of T_p = {c.pred_horizon}, executes "
                f"T_a = {c.action_horizon} of it ({self.nfe_per_action():.3g} NFE per action), {how}")

    def step_status(self, state: ChunkState) -> StepStatus:
        # no head is ever discarded; a chunk needs the denoising steps it has not done yet
        nf = self.needs_forward(state).tolist()
        n = self.num_inference_steps
        return StepStatus(nf, [False] * len(nf), [max(1, n - k) for k in state.k.tolist()])

    def _phase_of_row(self, state: ChunkState, row: int) -> str:
        return "chunk"

    def progress(self, state: ChunkState) -> list[dict[str, int]]:
        return [
            {"queue_left": q, "denoise_step": k} if h else {}
            for q, k, h in zip(state.queue_left.tolist(), state.k.tolist(), state.has_obs.tolist())
        ]

    @torch.no_grad()
    def forward(self, state: ChunkState) -> None:
        c = self.cfg
        done = self._denoise_step(state)
        start = c.obs_horizon - 1 + self.latency_steps
        chunk = state.chunk
        state.queue = torch.where(done[:, None, None], chunk[:, start : start + c.action_horizon], state.queue)
        state.queue_left = torch.where(done, torch.full_like(state.queue_left, c.action_horizon), state.queue_left)
        state.k = torch.where(done, torch.zeros_like(state.k), state.k)

    def _denoise_step(self, state: ChunkState) -> Tensor:
        """One NFE on every row's chunk: fresh noise for the rows starting one, the network,
        the sampler's step.  ``(B,)`` bool: the chunks now finished (their ``k`` not reset)."""
        c = self.cfg
        shape = self._start_chunks(state)
        t = self.timesteps[state.k]  # (B,)
        out = self._net_output(state, t[:, None].expand(-1, c.pred_horizon), t)
        if self.sampler == "ddpm":
            step_noise = self._noise(state, shape)
            chunk = ddpm_step(self.schedule, out, state.chunk, t[:, None], step_noise, c.prediction_type)
        else:
            chunk = ddim_step(self.schedule, out, state.chunk, t[:, None], self.stride, c.prediction_type)
        state.chunk = chunk
        state.k = state.k + 1
        return state.k == self.num_inference_steps

    def _start_chunks(self, state: ChunkState) -> tuple[int, int]:
        """Fresh noise into the chunks of the rows starting a plan (``k == 0``); the chunk's
        shape ``(T_p, C_a)``."""
        shape = (self.cfg.pred_horizon, self.cfg.action_dim)
        starting = state.k == 0
        if bool(starting.any()):
            # Only the starters draw: a session's stream must not depend on its batch mates.
            fresh = self._noise(state, shape, rows=starting)
            state.chunk = torch.where(starting[:, None, None], fresh, state.chunk)
        return shape

    def _net_output(self, state: ChunkState, levels: Tensor, t: Tensor) -> Tensor:
        """The network's output for every row's chunk at ``levels`` ``(B, T_p)``."""
        return self.net(state.chunk, levels, self._obs_cond(state))

    def metadata(self) -> dict:
        m = super().metadata()
        m.update(sampler=self.sampler, num_inference_steps=self.num_inference_steps)
        if self.cfg.kind == "dp":
            m.update(latency_steps=self.latency_steps)
        return m
