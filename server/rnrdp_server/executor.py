"""The torch side of one served model: stacking session states, forwards in shards, warm-up.

An :class:`Executor` turns the worker's lists of sessions into tensors and back: it stacks
``B = 1`` states into one ``B = n`` state, pushes observations, runs exactly one
``policy.forward`` per call (on CPU cut into up to ``shards`` parallel single-threaded
shards of at least ``min_shard`` sessions), reads every row's step status from the policy
(:meth:`rnrdp.policy.Policy.step_status`), and pops actions as ``(B, C_a)`` float32 numpy.
It decides nothing about who runs when (:mod:`rnrdp_server.scheduler`) and answers nobody
(:mod:`rnrdp_server.worker`).
"""

from __future__ import annotations

import logging
import time
from concurrent.futures import ThreadPoolExecutor
from typing import Any, Sequence, TypeVar

import numpy as np
import torch

from rnrdp.policy import Policy, StepStatus

log = logging.getLogger("rnrdp_server")

T = TypeVar("T")


def obs_batch(obs: list):
    """The observations of ``len(obs)`` jobs as one batch for ``policy.observe``: ``(B, C_o)``,
    or a visual policy's map of ``(B, ...)`` tensors."""
    if isinstance(obs[0], dict):
        return {k: torch.from_numpy(np.stack([o[k] for o in obs]) if len(obs) > 1 else obs[0][k][None]) for k in obs[0]}
    return torch.from_numpy(np.stack(obs) if len(obs) > 1 else obs[0][None])


def _forward_in_inference_mode(policy: Policy, state) -> None:
    with torch.inference_mode():  # thread-local: each shard thread enters it
        policy.forward(state)


class Executor:
    """Forwards of one policy; ``shards > 1`` keeps a pool of ``shards - 1`` threads."""

    def __init__(self, policy: Policy, shards: int, min_shard: int, delay_s: float = 0.0, name: str = ""):
        self.policy = policy
        self.name = name
        self.min_shard = min_shard
        self.delay_s = delay_s  # --forward-delay-ms: every forward made this much longer
        self.shards = max(1, shards)
        self._pool = (
            ThreadPoolExecutor(self.shards - 1, thread_name_prefix=f"rnrdp-shard-{name}") if self.shards > 1 else None
        )

    def stop(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=False, cancel_futures=True)

    # -- states -------------------------------------------------------------------------------
    def new_state(self, seed: int):
        return self.policy.new_state(seed)

    def observe(self, state, obs: list) -> None:
        """Push ``len(obs)`` observations into the ``B = len(obs)`` ``state``."""
        self.policy.observe(state, obs_batch(obs))

    def stack_states(self, states: list):
        """One ``B = n`` state from the sessions' ``B = 1`` states (one is returned as it is)."""
        return type(states[0]).stack(states) if len(states) > 1 else states[0]

    def split(self, state, n: int) -> list:
        """``state``'s ``n`` rows as ``B = 1`` states of their own (no views into the batch)."""
        return state.split() if n > 1 else [state]

    def status(self, state) -> StepStatus:
        return self.policy.step_status(state)

    def forwards_before_action(self, state) -> int:
        """Forwards a ``B = 1`` state needs before its next action."""
        st = self.policy.step_status(state)
        return st.forwards_left[0] if st.needs_forward[0] else 0

    def pop_actions(self, state) -> np.ndarray:
        """The ready actions ``(B, C_a)`` float32; a fresh array, so its rows can go out
        uncopied."""
        a = self.policy.pop_action(state)
        if a.device.type != "cpu" or a.dtype != torch.float32:
            a = a.to("cpu", torch.float32)
        return a.numpy()

    # -- forwards -----------------------------------------------------------------------------
    def groups(self, items: Sequence[T]) -> list[list[T]]:
        """``items`` cut into contiguous shards of at least ``min_shard`` sessions, one per
        shard thread."""
        k = min(self.shards, len(items) // max(1, self.min_shard)) if self._pool is not None else 1
        if k <= 1:
            return [list(items)] if not isinstance(items, list) else [items]
        q, r = divmod(len(items), k)
        out, i = [], 0
        for g in range(k):
            n = q + (g < r)
            out.append(list(items[i : i + n]))
            i += n
        return out

    def forward(self, states: list) -> None:
        """``policy.forward`` on every stacked state; shards after the first run on the
        pool's threads at the same time.

        Why shards and not intra-op threads: a forward is a few hundred small ops, and an
        OpenMP team either sleeps between them (a wake-up per op: batched forwards 1.6x
        slower on this VM) or spins (several times slower as soon as another process wants
        the core).  Independent single-threaded forwards need neither."""
        self._forward(states)
        if self.delay_s:
            time.sleep(self.delay_s)

    def _forward(self, states: list) -> None:
        pol = self.policy
        rest = states[1:]
        futures = [self._pool.submit(_forward_in_inference_mode, pol, st) for st in rest] if rest else []
        try:
            pol.forward(states[0])
        finally:
            errors = [f.exception() for f in futures]
        for e in errors:
            if e is not None:
                raise e

    def warmup(self) -> None:
        """Throwaway forwards: the first calls into torch are slow (allocator, kernels),
        on every shard thread."""
        try:
            pol = self.policy
            st = pol.new_state(0)
            pol.observe(st, pol.zero_obs(1))
            pol.forward(st)
            n = self.shards if self._pool is not None else 1
            sts = [pol.new_state(list(range(self.min_shard))) for _ in range(n)]
            for x in sts:
                pol.observe(x, pol.zero_obs(self.min_shard))
            self._forward(sts)  # no --forward-delay-ms: it stands in for slow real forwards only
        except Exception:  # noqa: BLE001 - a broken model reports on its first request
            log.exception("warm-up forward failed on model %s", self.name)


def executor_for(policy: Any, shards: int, min_shard: int, delay_s: float, name: str) -> Executor:
    """The executor of a served policy: shards only on CPU (a GPU forward is one launch
    stream; splitting it gains nothing)."""
    on_cpu = torch.device(policy.device).type == "cpu"
    return Executor(policy, shards if on_cpu else 1, min_shard, delay_s, name)
