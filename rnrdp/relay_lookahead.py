"""RNR-DP with look-ahead: under a delay of ``d`` control steps, execute the buffer's plan for
the step the action will reach the robot, not the head.

An act's action reaches the robot ``d`` steps after the observation it was computed from
(reply latency, a slow forward). The plain relay executes the head, the action for the
observation's own step, so every action is ``d`` steps stale and the loop runs with a
delay of ``d`` in its feedback. The buffer already plans those steps: slot ``j`` holds the
action ``j`` steps after the observation, and one relay forward gives the network's clean
estimate of every slot. Here the act executes slot ``d``'s clean estimate
``x0_hat[:, d]`` (clipped to the action range, as every clean estimate), the plan for the step it will act on; the
buffer relays exactly as the plain relay's does (head popped, every slot one level lower,
fresh noise at the tail), so nothing else changes: one NFE per action, the same laddering,
the same noise streams. ``d = 0`` is the plain relay.

This is the relay's counterpart of DP's asynchronous execution, which skips the ``d`` actions
of a new chunk that executed while it was computed (:mod:`rnrdp.dp_async`). It is not in the
RNR-DP paper. Slot ``d`` sits at noise level ``d`` of ``f``: its estimate is less certain than
the head's, which ``bench/simulated_delay.py`` measures against the stale head.
"""

from __future__ import annotations

import torch

from rnrdp.relay import RelayPolicy
from rnrdp.schedule import ddpm_step, predict_x0
from rnrdp.state import RelayState


class LookaheadRelayPolicy(RelayPolicy):
    execution = "lookahead"

    def __init__(self, *args, lookahead: int = 1, **kwargs):
        super().__init__(*args, **kwargs)
        self.set_lookahead(lookahead)

    def set_lookahead(self, lookahead: int) -> None:
        """``d``; ValueError naming the bounds for a slot the buffer does not have."""
        f = self.cfg.buffer_size
        if not (isinstance(lookahead, int) and 0 <= lookahead < f):
            raise ValueError(f"lookahead={lookahead!r} must be an int in [0, f - 1 = {f - 1}] (a slot of the buffer)")
        self.lookahead = lookahead

    def describe(self) -> str:
        return super().describe() + f"; executes slot {self.lookahead}'s clean estimate (look-ahead d = {self.lookahead})"

    @property
    def uses_cuda_graphs(self) -> bool:
        return False  # the captured graphs return the stepped buffer only, not the slot estimates

    @torch.no_grad()
    def forward(self, state: RelayState) -> None:
        """:meth:`RelayPolicy.forward`, emitting slot ``d``'s clean estimate ``(B, C_a)``."""
        f, ca, d = self.cfg.buffer_size, self.cfg.action_dim, self.lookahead
        levels = self.labels(state.warmup)
        step_noise = self._noise(state, (f, ca))  # the same draws, in the same order, as the relay's
        tail = self._noise(state, (1, ca))
        out = self.net(state.buffer, levels, self._obs_cond(state))
        stepped = ddpm_step(self.schedule, out, state.buffer, levels, step_noise, self.cfg.prediction_type)
        lv = levels.expand(state.batch_size, f)[:, d : d + 1]
        ahead = predict_x0(self.schedule, out[:, d : d + 1], state.buffer[:, d : d + 1], lv, self.cfg.prediction_type)[:, 0]
        emit = state.warmup == 0
        state.head = torch.where(emit[:, None], stepped[:, 0] if d == 0 else ahead, state.head)
        state.has_head = state.has_head | emit
        state.warmup = (state.warmup - 1).clamp(min=0)
        state.buffer = torch.cat([stepped[:, 1:], tail], dim=1)

    def metadata(self) -> dict:
        m = super().metadata()
        m.update(delay_steps=self.lookahead)  # the name DP -async / -rtc report their d under
        return m

