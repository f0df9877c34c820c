"""Per-session policy state as plain tensors, stackable into one batch.

A server holds one state with ``B = 1`` per session, stacks the sessions that need a
network evaluation into one ``B = n`` state, runs one forward, and splits the result
back.  Every field is a tensor whose first dimension is ``B``, so a state can be
snapshotted, moved to another process, or restored without any Python objects.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import TypeVar

import torch
from torch import Tensor

S = TypeVar("S", bound="SessionState")


@dataclass
class SessionState:
    """Fields shared by every policy kind (``B`` sessions)."""

    # (B, T_o, frame_dim) observation window, newest last: the normalised state and, for a
    # visual policy, each camera's features of that frame (encoded once, when it arrives)
    obs: Tensor
    has_obs: Tensor  # (B,) bool: False until the first observation arrives
    steps: Tensor  # (B,) long: actions executed so far
    seed: Tensor  # (B,) long: noise stream id (see rnrdp.noise)
    counter: Tensor  # (B,) long: draws taken from the stream

    @property
    def batch_size(self) -> int:
        return int(self.steps.shape[0])

    @classmethod
    def stack(cls: type[S], states: list[S]) -> S:
        if not states:
            raise ValueError("cannot stack zero states")
        return cls(**{f.name: torch.cat([getattr(s, f.name) for s in states]) for f in dataclasses.fields(cls)})

    def split(self: S) -> list[S]:
        # clone(): a session must not keep a view into a batch that is later overwritten.
        return [
            type(self)(**{f.name: getattr(self, f.name)[i : i + 1].clone() for f in dataclasses.fields(self)})
            for i in range(self.batch_size)
        ]

    def to_tensors(self) -> dict[str, Tensor]:
        """Snapshot: a flat dict of tensors (safetensors- and msgpack-friendly)."""
        return {f.name: getattr(self, f.name).detach().cpu().clone() for f in dataclasses.fields(self)}

    @classmethod
    def from_tensors(cls: type[S], d: dict[str, Tensor]) -> S:
        names = {f.name for f in dataclasses.fields(cls)}
        if set(d) != names:
            raise ValueError(f"{cls.__name__} snapshot needs fields {sorted(names)}, got {sorted(d)}")
        return cls(**{k: d[k].clone() for k in names})

    def nbytes(self) -> int:
        return sum(getattr(self, f.name).nbytes for f in dataclasses.fields(self))


@dataclass
class RelayState(SessionState):
    """RNR-DP: the noise-relaying buffer; slot ``j`` holds an action at noise level ``j``."""

    buffer: Tensor  # (B, f, C_a) normalised noisy actions
    warmup: Tensor  # (B,) long: relay steps left whose head is discarded (laddering)
    head: Tensor  # (B, C_a) clean head of the last relay step, waiting to be executed
    has_head: Tensor  # (B,) bool


@dataclass
class ChunkState(SessionState):
    """Diffusion Policy: the chunk being denoised and the queue of actions left to execute."""

    chunk: Tensor  # (B, T_p, C_a) normalised chunk being denoised
    k: Tensor  # (B,) long: denoising steps done on ``chunk`` (0 = not started)
    queue: Tensor  # (B, T_a, C_a) normalised actions of the last chunk
    queue_left: Tensor  # (B,) long: actions of ``queue`` not yet executed


@dataclass
class StreamState(SessionState):
    """Streaming Diffusion Policy: a buffer of ``h`` chunks at increasing noise levels and the
    queue of the last clean chunk's actions."""

    buffer: Tensor  # (B, T_p, C_a) normalised noisy actions, chunk c at its own level
    warmup: Tensor  # (B,) long: denoising steps left before the first plan (a fresh buffer is all noise)
    k: Tensor  # (B,) long: denoising steps done in the current plan
    queue: Tensor  # (B, T_a, C_a) normalised actions of the last clean chunk
    queue_left: Tensor  # (B,) long: actions of ``queue`` not yet executed
