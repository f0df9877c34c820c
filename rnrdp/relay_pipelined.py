"""RNR-DP pipelined: the head is returned at once and the next relay step runs after the
reply, so no forward sits between an observation and its action.

A plain relay step (:class:`rnrdp.relay.RelayPolicy`) runs on the act's own observation
before the act is answered: the action is as fresh as it can be, and late by one forward.
Once a forward takes longer than the control period every action is late.  Here an act

1. pushes its observation,
2. is answered with the head the previous relay step left (conditioned on the previous
   act's observations: one control step older),
3. leaves one relay step owed, on the window as it is now; a server runs it between acts
   (:attr:`Policy.background`).

If the next act comes before that step has run, it waits for it (the step still uses the
window it was owed on), so a session's actions remain a pure function of its seed and
observations.  Still one NFE per action; laddering is unchanged (the first act waits for
its ``f`` NFEs).

:class:`PipelinedLookaheadRelayPolicy` executes the plan for the step the action arrives
at (slot 1 of the owed step's buffer) instead of that step's head.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from rnrdp.relay import RelayPolicy
from rnrdp.relay_lookahead import LookaheadRelayPolicy
from rnrdp.state import RelayState


@dataclass
class PipelinedRelayState(RelayState):
    cond: Tensor  # (B, T_o * frame_dim) the window the owed relay step conditions on
    owed: Tensor  # (B,) bool: a relay step is owed on ``cond`` (set when a head is popped)


class PipelinedRelayPolicy(RelayPolicy):
    state_cls = PipelinedRelayState
    background = True
    execution = "pipelined"

    def _kind_fields(self, batch: int, seed: Tensor, counter: Tensor) -> dict[str, Tensor]:
        out = super()._kind_fields(batch, seed, counter)
        c = self.cfg
        out.update(cond=torch.zeros(batch, c.obs_horizon * c.frame_dim, device=self.device),
                   owed=torch.zeros(batch, dtype=torch.bool, device=self.device))
        return out

    def observe(self, state: PipelinedRelayState, obs) -> None:
        super().observe(state, obs)
        # without an owed step (laddering, a fresh session) the next step uses this window
        state.cond = torch.where(state.owed[:, None], state.cond, state.obs.flatten(1))

    def _obs_cond(self, state: PipelinedRelayState) -> Tensor:
        return state.cond

    @torch.no_grad()
    def forward(self, state: PipelinedRelayState) -> None:
        super().forward(state)
        state.owed = torch.zeros_like(state.owed)

    def _take_action(self, state: PipelinedRelayState) -> Tensor:
        head = super()._take_action(state)
        state.cond = state.obs.flatten(1)
        state.owed = torch.ones_like(state.owed)
        return head

    def wants_background(self, state: PipelinedRelayState) -> Tensor:
        return state.owed & ~state.has_head


class PipelinedLookaheadRelayPolicy(PipelinedRelayPolicy, LookaheadRelayPolicy):
    """Pipelined, executing slot ``d``'s clean estimate instead of the head (default ``d = 1``).

    A pipelined act's action comes from the relay step owed on the previous act's window,
    so it reaches the robot one control step after the observation it was computed from:
    the pipeline's own delay.  Slot 1 of that step's buffer plans exactly that step, so at
    ``d = 1`` every action is the plan for the step it executes at, with no forward between
    an act and its reply (:mod:`rnrdp.relay_lookahead`); ``d > 1`` also covers whole periods
    of network latency.  The same relay, draws and NFE as :class:`PipelinedRelayPolicy`:
    its actions are those of a :class:`~rnrdp.relay_lookahead.LookaheadRelayPolicy` fed each
    observation one act late.
    """

    execution = "pipelined-lookahead"

    def __init__(self, *args, lookahead: int = 1, **kwargs):
        super().__init__(*args, lookahead=lookahead, **kwargs)
