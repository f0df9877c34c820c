"""Diffusion Policy executed asynchronously, and with real-time chunking (RTC).

Synchronous DP (:class:`rnrdp.dp.DiffusionPolicy`) computes the next chunk when the queue
is empty, so the robot waits for all its NFEs.  Here, with delay ``d`` (control steps):

* the act that finds ``d`` actions left in the queue starts the next chunk, conditioned on
  that act's observation, and is answered from the old queue at once;
* its forwards run in the background (a server runs them between acts,
  :attr:`Policy.background`); the next ``d - 1`` acts are answered from the old queue too;
* the act after those switches to the new chunk, skipping its first ``d`` actions: their
  time passed while the chunk was computed (the old chunk executed them).  If the chunk is
  not finished by then that act waits for the rest of its forwards.

Counted in acts, not seconds, so a session's actions stay a pure function of its seed and
observations whatever the timing and batching.  Indices, with ``start = T_o - 1`` the
chunk slot of the observation's own step: a chunk started with ``lag`` actions left runs
``chunk[start + lag : start + lag + T_a]``, so ``d <= T_a`` and ``start + d + T_a <= T_p``.

``mode="rtc"`` adds RTC's inpainting (:mod:`rnrdp.rtc`): every denoising step of the new
chunk is guided so its first ``overlap`` actions from the current step follow what the old
chunk planned for the same steps: fully on the ``d`` that execute from the old chunk
during inference, decaying after.  Training-free; it costs a backward per NFE.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from rnrdp import rtc
from rnrdp.dp import DiffusionPolicy
from rnrdp.policy import StepStatus
from rnrdp.state import ChunkState

MODES = ("sync", "async", "rtc")


@dataclass
class AsyncChunkState(ChunkState):
    """:class:`ChunkState` plus the chunk computed while the queue runs on (``B`` rows)."""

    cond: Tensor  # (B, T_o * frame_dim) conditioning of the chunk being denoised (its start act's window)
    denoising: Tensor  # (B,) bool: a chunk is being denoised (``k`` steps done)
    ready: Tensor  # (B,) bool: a finished chunk waits for the queue to run out
    lag: Tensor  # (B,) long: old actions executed between the chunk's start and its switch
    plan: Tensor  # (B, T_p, C_a) the chunk the queue was cut from, in full
    plan_offset: Tensor  # (B,) long: index in ``plan`` of ``queue[0]``; -1 before the first chunk
    target: Tensor  # (B, T_p, C_a) RTC: the old plan at the new chunk's steps
    weights: Tensor  # (B, T_p) RTC: the soft mask (0 where nothing is planned)


def max_delay(pred_horizon: int, obs_horizon: int, action_horizon: int, latency_steps: int = 0) -> int:
    """The largest ``d`` whose skipped actions and queue still fit in a chunk (cut
    ``latency_steps`` later, :meth:`rnrdp.dp.DiffusionPolicy.set_latency`)."""
    return min(action_horizon, pred_horizon - (obs_horizon - 1) - latency_steps - action_horizon)


class AsyncDiffusionPolicy(DiffusionPolicy):
    state_cls = AsyncChunkState
    background = True

    def __init__(self, *args, mode: str = "async", delay_steps: int = 1, overlap: int | None = None,
                 beta: float = rtc.DEFAULT_BETA, **kwargs):
        super().__init__(*args, **kwargs)
        if mode not in ("async", "rtc"):
            raise ValueError(f"mode must be 'async' or 'rtc' here (sync is DiffusionPolicy), got {mode!r}")
        if not beta > 0:
            raise ValueError(f"beta={beta} must be > 0 (RTC's guidance-weight clip)")
        self.execution = self.mode = mode
        self.beta = float(beta)
        self.set_delay(delay_steps, overlap)

    def set_delay(self, delay_steps: int, overlap: int | None = None) -> None:
        """``d`` and RTC's overlap (default ``max(d, T_p - T_o + 1 - T_a)``, RTC's ``H - s``);
        ValueError naming the bounds for values that do not fit the chunk."""
        c = self.cfg
        dmax = max_delay(c.pred_horizon, c.obs_horizon, c.action_horizon, self.latency_steps)
        if not 1 <= delay_steps <= dmax:
            shift = f", latency_steps={self.latency_steps}" if self.latency_steps else ""
            raise ValueError(
                f"delay_steps={delay_steps} must be in [1, {dmax}] for T_p={c.pred_horizon}, T_o={c.obs_horizon}, "
                f"T_a={c.action_horizon}{shift} (the skipped actions and the next T_a must fit in the chunk)"
            )
        if overlap is None:
            overlap = max(delay_steps, self._horizon - c.action_horizon)
        if not delay_steps <= overlap <= self._horizon:
            raise ValueError(
                f"overlap={overlap} must be in [delay_steps={delay_steps}, {self._horizon}]: the chunk has "
                f"{self._horizon} actions from the current step (T_p={c.pred_horizon} - (T_o - 1))"
            )
        self.delay_steps, self.overlap = int(delay_steps), int(overlap)

    @property
    def _start(self) -> int:
        """The chunk slot of the step this act's action executes at (the observation's, plus
        the latency shift)."""
        return self.cfg.obs_horizon - 1 + self.latency_steps

    @property
    def _horizon(self) -> int:
        return self.cfg.pred_horizon - self._start  # actions from the current step on

    def set_latency(self, latency_steps: int) -> None:
        """:meth:`DiffusionPolicy.set_latency`, keeping ``d`` and the overlap inside the
        chunk (ValueError otherwise; nothing changes then)."""
        old = self.latency_steps
        super().set_latency(latency_steps)
        try:
            self.set_delay(self.delay_steps, None if self.mode != "rtc" else min(self.overlap, self._horizon))
        except ValueError:
            self.latency_steps = old
            raise

    # -- state ------------------------------------------------------------------------------
    def _kind_fields(self, batch: int, seed: Tensor, counter: Tensor) -> dict[str, Tensor]:
        c, dev = self.cfg, self.device
        out = super()._kind_fields(batch, seed, counter)
        out.update(
            cond=torch.zeros(batch, c.obs_horizon * c.frame_dim, device=dev),
            denoising=torch.zeros(batch, dtype=torch.bool, device=dev),
            ready=torch.zeros(batch, dtype=torch.bool, device=dev),
            lag=torch.zeros(batch, dtype=torch.long, device=dev),
            plan=torch.zeros(batch, c.pred_horizon, c.action_dim, device=dev),
            plan_offset=torch.full((batch,), -1, dtype=torch.long, device=dev),
            target=torch.zeros(batch, c.pred_horizon, c.action_dim, device=dev),
            weights=torch.zeros(batch, c.pred_horizon, device=dev),
        )
        return out

    def observe(self, state: AsyncChunkState, obs) -> None:
        """Push the observation, switch to a finished chunk whose queue ran out, and start
        the next chunk if the queue is down to ``d`` actions."""
        super().observe(state, obs)
        self._switch(state, state.ready & (state.queue_left == 0))
        due = ~state.denoising & ~state.ready & (state.queue_left <= self.delay_steps)
        if bool(due.any()):
            self._begin(state, due)

    def _begin(self, state: AsyncChunkState, rows: Tensor) -> None:
        r3 = rows[:, None, None]
        state.cond = torch.where(rows[:, None], state.obs.flatten(1), state.cond)
        state.lag = torch.where(rows, state.queue_left, state.lag)
        state.k = torch.where(rows, torch.zeros_like(state.k), state.k)
        state.denoising = state.denoising | rows
        if self.mode == "rtc":
            target, weights = self._rtc_target(state)
            state.target = torch.where(r3, target, state.target)
            state.weights = torch.where(rows[:, None], weights, state.weights)

    def _rtc_target(self, state: AsyncChunkState) -> tuple[Tensor, Tensor]:
        """For a chunk starting now: the old plan at its slots ``(B, T_p, C_a)`` and the soft
        mask ``(B, T_p)`` (0 before the current step and past the old plan's end)."""
        c = self.cfg
        T, st = c.pred_horizon, self._start
        now = state.plan_offset + c.action_horizon - state.queue_left  # plan index of this act's action
        j = torch.arange(T, device=self.device)
        src = now[:, None] + j[None] - st  # (B, T): plan index of slot j
        valid = (state.plan_offset[:, None] >= 0) & (src >= 0) & (src < T) & (j[None] >= st)
        idx = src.clamp(0, T - 1)
        target = torch.gather(state.plan, 1, idx[..., None].expand(-1, -1, c.action_dim))
        mask = torch.zeros(state.batch_size, T, device=self.device)
        for b, lag in enumerate(state.queue_left.tolist()):
            mask[b, st:] = rtc.soft_mask(self._horizon, int(lag), max(int(lag), self.overlap))
        return target, mask * valid

    def _switch(self, state: AsyncChunkState, rows: Tensor) -> None:
        """The finished chunk becomes the queue, ``lag`` actions in."""
        if not bool(rows.any()):
            return
        c = self.cfg
        off = self._start + state.lag  # (B,)
        idx = off[:, None] + torch.arange(c.action_horizon, device=self.device)[None]
        cut = torch.gather(state.chunk, 1, idx.clamp(max=c.pred_horizon - 1)[..., None].expand(-1, -1, c.action_dim))
        r3 = rows[:, None, None]
        state.queue = torch.where(r3, cut, state.queue)
        state.plan = torch.where(r3, state.chunk, state.plan)
        state.plan_offset = torch.where(rows, off, state.plan_offset)
        state.queue_left = torch.where(rows, torch.full_like(state.queue_left, c.action_horizon), state.queue_left)
        state.ready = state.ready & ~rows

    # -- the policy interface ------------------------------------------------------------------
    def needs_forward(self, state: AsyncChunkState) -> Tensor:
        return state.queue_left == 0

    def wants_background(self, state: AsyncChunkState) -> Tensor:
        """``(B,)`` bool: a chunk is being denoised that no act is waiting for yet."""
        return state.denoising & (state.queue_left > 0)

    def nfe_per_action(self) -> float:
        return self.num_inference_steps / self.cfg.action_horizon

    def _obs_cond(self, state: AsyncChunkState) -> Tensor:
        return state.cond

    @torch.no_grad()
    def forward(self, state: AsyncChunkState) -> None:
        if not bool(state.denoising.all()):
            raise RuntimeError("forward on a session with no chunk being denoised")
        done = self._denoise_step(state)
        state.denoising = state.denoising & ~done
        state.ready = state.ready | done
        state.k = torch.where(done, torch.zeros_like(state.k), state.k)
        self._switch(state, done & (state.queue_left == 0))  # an act is waiting for it

    def _net_output(self, state: AsyncChunkState, levels: Tensor, t: Tensor) -> Tensor:
        """RTC: the rows with a plan to follow get the guided output (the others, the plain one)."""
        guided = state.weights.sum(1) > 0 if self.mode == "rtc" else None
        if guided is not None and bool(guided.all()):
            return self._guided(state, levels, t)
        out = self.net(state.chunk, levels, state.cond)
        if guided is not None and bool(guided.any()):
            idx = guided.nonzero().flatten()
            sub = AsyncChunkState(**{k: v[idx] for k, v in state.__dict__.items()})
            out = out.clone()
            out[idx] = self._guided(sub, levels[idx], t[idx])
        return out

    def _guided(self, state: AsyncChunkState, levels: Tensor, t: Tensor) -> Tensor:
        ab = self.schedule.alphas_cumprod[t]
        return rtc.guided_output(self._grad_net(), state.chunk, levels, state.cond, ab, state.target, state.weights,
                                 self.beta, self.cfg.prediction_type)

    _traced = None

    def prepare(self) -> None:
        """Build what guided forwards need (the traced graph) now rather than on a session's
        first guided chunk, which would then wait for it."""
        if self.mode == "rtc":
            self._grad_net()

    def _grad_net(self):
        """The network for guided forwards, which need a backward: a traced TorchScript graph
        (not frozen, so autograd runs through it; forward + backward 1.45x faster than the
        module at batch 1 on this CPU), checked against the module once; else the module."""
        if self._traced is None:
            self._traced = rtc.traced_for_grad(self.model, self.cfg, self.device) or self.model
        return self._traced

    def step_status(self, state: AsyncChunkState) -> StepStatus:
        nf = self.needs_forward(state).tolist()
        n = self.num_inference_steps
        return StepStatus(nf, [False] * len(nf), [max(1, n - k) for k in state.k.tolist()])

    def progress(self, state: AsyncChunkState) -> list[dict[str, int]]:
        rows = zip(state.queue_left.tolist(), state.k.tolist(), state.has_obs.tolist(), state.denoising.tolist(),
                   state.ready.tolist())
        return [{"queue_left": q, "denoise_step": k, "next_chunk_denoising": int(d), "next_chunk_ready": int(r)}
                if h else {} for q, k, h, d, r in rows]

    def metadata(self) -> dict:
        m = super().metadata()
        m.update(delay_steps=self.delay_steps,
                 overlap=self.overlap if self.mode == "rtc" else None, rtc_beta=self.beta if self.mode == "rtc" else None)
        return m
