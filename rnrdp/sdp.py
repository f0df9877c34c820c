"""Streaming Diffusion Policy (Høeg, Du and Egeland, 2024) behind the same state/step interface.

The buffer ``(B, T_p, C_a)`` holds ``h = T_p / T_a`` chunks of ``T_a`` actions; every action of
chunk ``c`` carries the same noise level, and the levels rise chunk by chunk.  With ``K`` train
steps and ``s = K / h`` levels per chunk, a plan starts with chunk ``c`` at level
``(c + 1) s - 1`` (the last chunk pure noise) and lowers every chunk by ``s`` levels in ``n``
denoising steps, each one NFE on the whole buffer conditioned on the newest observations.
Then chunk 0 is clean: its ``T_a`` actions go into the queue, the buffer shifts left by a
chunk, and a chunk of fresh noise joins the tail, already at the level the next plan starts
from.  So a plan costs ``n`` NFEs, not DP's full chain, and the next ``T_a - 1`` acts pop the
queue without a forward, as Diffusion Policy's do.

Samplers: ``ddpm`` (the paper's: ``n = s`` single-level steps, ``s / T_a`` NFEs per action,
6.25 at ``K = 100``, ``h = 2``, ``T_a = 8``), or ``ddim`` with ``n`` deterministic steps per
plan (strides as equal as integers allow: 50 levels in 8 steps are 6, 6, 7, 6, 6, 7, 6, 6).

A fresh buffer is pure noise everywhere.  Before the first plan it is brought to the plan's
starting levels by ``(h - 1) n`` warm-up steps: every chunk still above its starting level is
lowered with the others, the ones that have reached theirs are held (they are labelled and
left unchanged), so no slot is ever labelled with a level it does not hold.  A session's
first act costs ``h n`` NFEs.

The network (:class:`rnrdp.model.NoiseAwareUnet1D` with ``fuse_levels = T_p``) fuses the
slots' level embeddings into one vector, as SDP's does; its training levels are
:func:`rnrdp.train.levels.sdp_levels`.
"""

from __future__ import annotations

import torch
from torch import Tensor

from rnrdp.dp import ActionQueue
from rnrdp.policy import Policy, StepStatus
from rnrdp.schedule import ddim_step, ddpm_step
from rnrdp.state import StreamState

SAMPLERS = ("ddpm", "ddim")


def plan_strides(levels: int, steps: int) -> list[int]:
    """``steps`` integer strides that sum to ``levels``, as equal as they can be."""
    if not 1 <= steps <= levels:
        raise ValueError(f"a plan lowers every chunk by {levels} levels: num_inference_steps must be in [1, {levels}], "
                         f"got {steps}")
    cuts = [round(i * levels / steps) for i in range(steps + 1)]
    return [b - a for a, b in zip(cuts, cuts[1:])]


class StreamingPolicy(ActionQueue, Policy[StreamState]):
    state_cls = StreamState

    def __init__(self, *args, sampler: str = "ddpm", num_inference_steps: int | None = None, **kwargs):
        super().__init__(*args, **kwargs)
        c = self.cfg
        if c.kind != "sdp":
            raise ValueError(f"StreamingPolicy needs an sdp config, got kind={c.kind!r}")
        if sampler not in SAMPLERS:
            raise ValueError(f"sampler must be one of {SAMPLERS}, got {sampler!r}")
        h, K = c.num_chunks, c.num_train_steps_dp
        s = K // h
        if sampler == "ddpm":
            if num_inference_steps not in (None, s):
                raise ValueError(f"DDPM lowers each chunk one level a step: {s} steps per plan, not "
                                 f"{num_inference_steps}; use sampler='ddim' for fewer")
            n = s
        else:
            n = 8 if num_inference_steps is None else num_inference_steps
        strides = plan_strides(s, n)
        self.sampler, self.num_inference_steps, self.levels_per_chunk = sampler, n, s
        self.warmup_steps = (h - 1) * n
        dev = self.device
        self.strides = torch.tensor(strides, device=dev)  # (n,)
        self.offsets = torch.tensor([sum(strides[:i]) for i in range(n)], device=dev)  # (n,) levels lowered before step i
        chunk = torch.arange(c.pred_horizon, device=dev) // c.action_horizon
        self.start_levels = (chunk + 1) * s - 1  # (T_p,) each slot's level when a plan starts

    def _kind_fields(self, batch: int, seed: Tensor, counter: Tensor) -> dict[str, Tensor]:
        c = self.cfg
        buffer = self._draw(seed, counter, (c.pred_horizon, c.action_dim))
        counter += 1
        zeros = dict(dtype=torch.long, device=self.device)
        return dict(
            buffer=buffer,
            warmup=torch.full((batch,), self.warmup_steps, **zeros),
            k=torch.zeros(batch, **zeros),
            queue=torch.zeros(batch, c.action_horizon, c.action_dim, device=self.device),
            queue_left=torch.zeros(batch, **zeros),
        )

    @property
    def first_act_nfe(self) -> int:
        return self.warmup_steps + self.num_inference_steps

    def describe(self) -> str:
        c, smp = self.cfg, "DDPM" if self.sampler == "ddpm" else f"DDIM-{self.num_inference_steps}"
        return (f"Streaming Diffusion Policy, {smp}: a buffer of {c.num_chunks} chunks of T_a = {c.action_horizon} at "
                f"rising noise levels; {self.num_inference_steps} NFE per plan clean the head chunk "
                f"({self.nfe_per_action():.3g} NFE per action)")

    def step_status(self, state: StreamState) -> StepStatus:
        # a warm-up step's output is no action yet: like RNR-DP's laddering, it only primes the buffer
        nf = self.needs_forward(state).tolist()
        wl, kl = state.warmup.tolist(), state.k.tolist()
        n = self.num_inference_steps
        return StepStatus(nf, [w > 0 and f for w, f in zip(wl, nf)], [w + n - k for w, k in zip(wl, kl)])

    def _phase_of_row(self, state: StreamState, row: int) -> str:
        return "warming" if int(state.warmup[row]) > 0 else "streaming"

    def progress(self, state: StreamState) -> list[dict[str, int]]:
        rows = zip(state.warmup.tolist(), state.k.tolist(), state.queue_left.tolist(), state.has_obs.tolist())
        return [{"warmup_left": w, "denoise_step": k, "queue_left": q} if h else {} for w, k, q, h in rows]

    def labels(self, state: StreamState) -> tuple[Tensor, Tensor, Tensor]:
        """Every row's slot levels ``(B, T_p)``, which slots this step lowers ``(B, T_p)`` bool,
        and by how many levels ``(B,)``."""
        warm = state.warmup > 0
        n, K, s = self.num_inference_steps, self.cfg.num_train_steps_dp, self.levels_per_chunk
        done = self.warmup_steps - state.warmup  # warm-up steps taken
        i = torch.where(warm, done % n, state.k)  # the step's place in its block of n strides
        off = self.offsets[i]
        start = self.start_levels[None]
        level = (K - 1) - (done // n) * s - off  # (B,) where the warm-up has brought the chunks still above theirs
        warm_labels = torch.maximum(start, level[:, None])
        labels = torch.where(warm[:, None], warm_labels, start - off[:, None])
        lowered = ~warm[:, None] | (level[:, None] > start)
        return labels, lowered, self.strides[i]

    @torch.no_grad()
    def forward(self, state: StreamState) -> None:
        c = self.cfg
        labels, lowered, stride = self.labels(state)
        out = self.net(state.buffer, labels, self._obs_cond(state))
        if self.sampler == "ddpm":
            step_noise = self._noise(state, (c.pred_horizon, c.action_dim))
            stepped = ddpm_step(self.schedule, out, state.buffer, labels, step_noise, c.prediction_type, stride[:, None])
        else:
            stepped = ddim_step(self.schedule, out, state.buffer, labels, stride[:, None], c.prediction_type)
        buffer = torch.where(lowered[..., None], stepped, state.buffer)
        warm = state.warmup > 0
        k = torch.where(warm, state.k, state.k + 1)
        state.warmup = (state.warmup - 1).clamp(min=0)
        done = k == self.num_inference_steps
        if bool(done.any()):
            # Only the finishers draw: a session's stream must not depend on its batch mates.
            ta = c.action_horizon
            fresh = self._noise(state, (ta, c.action_dim), rows=done)
            d = done[:, None, None]
            state.queue = torch.where(d, buffer[:, :ta], state.queue)
            buffer = torch.where(d, torch.cat([buffer[:, ta:], fresh], dim=1), buffer)
            state.queue_left = torch.where(done, torch.full_like(state.queue_left, ta), state.queue_left)
            k = torch.where(done, torch.zeros_like(k), k)
        state.buffer, state.k = buffer, k

    def metadata(self) -> dict:
        m = super().metadata()
        m.update(sampler=self.sampler, num_inference_steps=self.num_inference_steps, num_chunks=self.cfg.num_chunks)
        return m
