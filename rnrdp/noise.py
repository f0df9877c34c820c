"""Counter-based per-session Gaussian noise.

A session's noise stream is a pure function of ``(seed, counter)``: every draw seeds a
generator from a hash of the pair and bumps the counter.  The RNG state is therefore two
integers per session (trivially snapshotted or moved to another replica), and a session's
noise never depends on which other sessions share its batch.  Noise is always drawn on the
CPU so actions agree between CPU and CUDA servers.
"""

from __future__ import annotations

import threading

import torch
from torch import Tensor

_MASK64 = (1 << 64) - 1
_local = threading.local()  # one generator per thread: model workers may run in parallel


def _generator() -> torch.Generator:
    gen = getattr(_local, "gen", None)
    if gen is None:
        gen = _local.gen = torch.Generator(device="cpu")
    return gen


def _splitmix64(x: int) -> int:
    x = (x + 0x9E3779B97F4A7C15) & _MASK64
    x = ((x ^ (x >> 30)) * 0xBF58476D1CE4E5B9) & _MASK64
    x = ((x ^ (x >> 27)) * 0x94D049BB133111EB) & _MASK64
    return x ^ (x >> 31)


def stream_seed(seed: int, counter: int) -> int:
    """63-bit generator seed for draw number ``counter`` of the stream ``seed``."""
    return _splitmix64(_splitmix64(seed & _MASK64) ^ (counter & _MASK64)) >> 1


def draw(seeds: Tensor, counters: Tensor, shape: tuple[int, ...]) -> Tensor:
    """One standard-normal tensor ``(B, *shape)`` on the CPU, row ``i`` from draw ``counters[i]``
    of stream ``seeds[i]``.  The caller advances its counters."""
    gen = _generator()
    if len(seeds) == 1:  # a lone session (the per-act path): no scatter into a batch
        gen.manual_seed(stream_seed(seeds.tolist()[0], counters.tolist()[0]))
        return torch.randn((1, *shape), generator=gen)
    out = torch.empty((len(seeds), *shape), dtype=torch.float32)
    for i, (s, c) in enumerate(zip(seeds.tolist(), counters.tolist())):
        gen.manual_seed(stream_seed(s, c))
        out[i] = torch.randn(shape, generator=gen)
    return out
