"""A stand-in policy client for tests of the loops (no server, no torch)."""

from __future__ import annotations

import itertools
import time

import numpy as np


class FakeClient:
    """``act`` sleeps ``delay_s`` (or ``delays[i]`` for the i-th call) and returns a constant action."""

    _ids = itertools.count()

    def __init__(self, action_dim: int, delay_s: float = 0.0, delays=None, first_delay_s: float = 0.0, value: float = 0.0):
        self.action_dim = action_dim
        self.delay_s = delay_s
        self.delays = list(delays) if delays is not None else None
        self.first_delay_s = first_delay_s
        self.value = value
        self.calls = 0
        self.obs_seen: list[np.ndarray] = []
        self.last_timing: dict = {}
        self.closed = False
        self.resets: list = []
        self.session_id = f"fake-{next(self._ids)}"
        self.metadata = {"name": "fake", "kind": "rnrdp", "nfe_per_action": 1.0}

    def act(self, obs):
        d = self.first_delay_s if self.calls == 0 and self.first_delay_s else (
            self.delays[self.calls] if self.delays is not None and self.calls < len(self.delays) else self.delay_s
        )
        if d:
            time.sleep(d)
        self.obs_seen.append(np.asarray(obs).copy())
        self.last_timing = {"rtt_ms": d * 1e3, "queue_ms": 0.0, "compute_ms": d * 1e3, "nfe": 1, "step": self.calls}
        self.calls += 1
        return np.full(self.action_dim, self.value + self.calls, np.float32)

    def reset(self, seed=None, first_obs=None):
        self.resets.append((seed, None if first_obs is None else np.asarray(first_obs).copy()))
        return {"nfe": 7, "seed": seed}

    def close(self):
        self.closed = True


class ResetlessClient(FakeClient):
    """A client that cannot be re-seeded: the loops treat its first act as the warm-up."""

    reset = None
