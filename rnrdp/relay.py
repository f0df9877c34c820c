"""RNR-DP's noise-relaying buffer policy.

The buffer ``(B, f, C_a)`` holds actions at noise levels ``[0, 1, ..., f-1]`` (slot 0 the
least noisy).  One relay step: one forward on the whole buffer conditioned on the newest
``T_o`` observations, every slot ``j`` stepped from level ``j`` to ``j - 1`` in one tensor
op, the now-clean head popped, the rest shifted left, and fresh ``N(0, I)`` pushed at
the tail.

Laddering initialisation runs ``f - 1`` relay steps on the first observation, discarding
the head each time, so a session's first act costs ``f`` NFEs and every later act 1.
``init="ladder"`` labels those steps' slots ``0..f-1`` as the authors' release does, though
the buffer starts as pure noise everywhere.  ``init="ladder-matched"`` labels each slot with
the level it really holds, as the paper's text describes the laddering: all slots start at
the top level ``f - 1`` and each is lowered one level per step until it reaches its own,
so with ``w`` warm-up steps left slot ``j`` is labelled ``max(j, w)`` (derivation in
docs/concepts.md, "Laddering labels").  ``init="noise"`` skips the laddering: the first act costs 1 NFE.
"""

from __future__ import annotations

import torch
from torch import Tensor

from rnrdp.policy import Policy, StepStatus
from rnrdp.schedule import ddpm_step
from rnrdp.state import RelayState

INIT_MODES = ("ladder", "ladder-matched", "noise")


class RelayPolicy(Policy[RelayState]):
    state_cls = RelayState
    execution = "relay"
    graphs = None  # rnrdp.cuda_graphs.BucketedRelayStep once attached (CUDA): the relay step replayed

    def __init__(self, *args, init: str = "ladder", **kwargs):
        super().__init__(*args, **kwargs)
        if self.cfg.kind != "rnrdp":
            raise ValueError(f"RelayPolicy needs an rnrdp config, got kind={self.cfg.kind!r}")
        if init not in INIT_MODES:
            raise ValueError(f"init must be one of {INIT_MODES}, got {init!r}")
        self.init = init
        f = self.cfg.buffer_size
        self.levels = torch.arange(f, device=self.device)  # (f,) fixed slot labels

    def _kind_fields(self, batch: int, seed: Tensor, counter: Tensor) -> dict[str, Tensor]:
        f, ca = self.cfg.buffer_size, self.cfg.action_dim
        buffer = self._draw(seed, counter, (f, ca))
        counter += 1
        warm = 0 if self.init == "noise" else f - 1
        return dict(
            buffer=buffer,
            warmup=torch.full((batch,), warm, dtype=torch.long, device=self.device),
            head=torch.zeros(batch, ca, device=self.device),
            has_head=torch.zeros(batch, dtype=torch.bool, device=self.device),
        )

    def needs_forward(self, state: RelayState) -> Tensor:
        return ~state.has_head

    def nfe_per_action(self) -> float:
        return 1.0

    @property
    def first_act_nfe(self) -> int:
        return 1 if self.init == "noise" else self.cfg.buffer_size

    def describe(self) -> str:
        return (f"RNR-DP: a noise-relaying buffer of f = {self.cfg.buffer_size} actions, one denoising step on the "
                f"newest observation per action (1 NFE; init {self.init}, first act {self.first_act_nfe} NFE)")

    @property
    def uses_cuda_graphs(self) -> bool:
        return self.graphs is not None

    def step_status(self, state: RelayState) -> StepStatus:
        # needs_forward == ~has_head; a laddering row's next head is discarded, and the
        # session needs its remaining warm-up steps plus the one that emits
        nf = [not h for h in state.has_head.tolist()]  # one tensor op fewer: this runs on every act
        wl = state.warmup.tolist()
        return StepStatus(nf, [w > 0 and f for w, f in zip(wl, nf)], [w + 1 for w in wl])

    def _phase_of_row(self, state: RelayState, row: int) -> str:
        laddering = int(state.warmup[row]) > 0 and not bool(state.has_head[row])
        return "laddering" if laddering else "relaying"

    def progress(self, state: RelayState) -> list[dict[str, int]]:
        return [{"warmup_left": w} if h else {} for w, h in zip(state.warmup.tolist(), state.has_obs.tolist())]

    def labels(self, warmup: Tensor) -> Tensor:
        """The slots' noise labels for rows with ``warmup (B,)`` warm-up steps left: ``(1, f)``
        ``[0..f-1]`` shared by every row, or with ``ladder-matched`` while any row ladders,
        ``(B, f)`` ``max(j, warmup)``."""
        if self.init != "ladder-matched" or not bool((warmup > 0).any()):
            return self.levels[None]
        return torch.maximum(self.levels[None], warmup[:, None])

    def relay_step(self, buffer: Tensor, obs_cond: Tensor, step_noise: Tensor, levels: Tensor | None = None) -> Tensor:
        """One NFE: ``buffer (B, f, C_a)`` at ``levels`` (``(1|B, f)``, default ``[0..f-1]``)
        -> denoised ``(B, f, C_a)``, every slot one level lower (``[clean, 0, ..., f-2]``)."""
        if levels is None:
            levels = self.levels[None]  # (1, f): every session's slots carry the same labels
        eps = self.net(buffer, levels, obs_cond)
        return ddpm_step(self.schedule, eps, buffer, levels, step_noise, self.cfg.prediction_type)

    @torch.no_grad()
    def forward(self, state: RelayState) -> None:
        out, tail = self._relay_outputs(state)
        emit = state.warmup == 0
        state.head = torch.where(emit[:, None], out[:, 0], state.head)
        state.has_head = state.has_head | emit
        state.warmup = (state.warmup - 1).clamp(min=0)
        state.buffer = torch.cat([out[:, 1:], tail], dim=1)

    def _relay_outputs(self, state: RelayState) -> tuple[Tensor, Tensor]:
        """The denoised buffer ``(B, f, C_a)`` and the fresh tail ``(B, 1, C_a)``: draws
        ``counter`` (step noise) and ``counter + 1`` (tail) of every session's stream."""
        levels = self.labels(state.warmup)
        if self.graphs is not None and levels.shape[0] == 1:  # the graphs are captured on the shared labels
            out, tail = self.graphs(state.buffer, self._obs_cond(state), state.seed, state.counter)
            state.counter = state.counter + 2
            return out, tail
        f, ca = self.cfg.buffer_size, self.cfg.action_dim
        step_noise = self._noise(state, (f, ca))
        tail = self._noise(state, (1, ca))
        return self.relay_step(state.buffer, self._obs_cond(state), step_noise, levels), tail

    def _take_action(self, state: RelayState) -> Tensor:
        state.has_head = torch.zeros_like(state.has_head)
        return state.head
