"""Counter-based per-session Gaussian noise.

A session's noise stream is a pure function of ``(seed, counter)``: every draw seeds a
generator from a hash of the pair and bumps the counter.  The RNG state is therefore two
integers per session (trivially snapshotted or moved to another replica), and a session's
noise never depends on which other sessions share its batch.

Two implementations of such streams:

* :func:`draw` (the CPU default, what every shipped action stream and pinned test uses):
  a CPU ``torch.Generator`` seeded from ``stream_seed(seed, counter)``.
* :func:`draw_hashed` (the device path, used by policies on CUDA): every element is a
  splitmix64 hash of ``(seed, counter, element index)`` turned into a normal by
  Box-Muller, computed with int64 tensor ops on whatever device the tensors live on, so
  noise never crosses the PCIe bus and a CUDA graph can capture it.  Why it gives the same
  numbers on CPU and CUDA: the hash uses only wrapping int64 add / multiply, xor, shifts and
  masks, which are exact and defined identically on both (torch int64 arithmetic wraps
  modulo 2^64 on CPU and CUDA alike); the 24-bit integers it keeps convert to float32
  exactly; only ``log``, ``sqrt`` and ``cos`` of Box-Muller are floating point, and
  those differ between the CPU and CUDA math libraries by at most a few ulps (relative
  ~1e-6), far below the bf16 / fp32 tolerance actions are compared at.
  :func:`hashed_bits_reference` is the same integer math in plain Python integers, the
  oracle the tensor version is tested against.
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


_GOLDEN = 0x9E3779B97F4A7C15  # splitmix64's increment: element k of a draw hashes h + k * golden


def _i64(x: int) -> int:
    """A 64-bit pattern as the signed int64 torch stores."""
    x &= _MASK64
    return x - (1 << 64) if x >> 63 else x


def _shr(x: Tensor, k: int) -> Tensor:
    """Logical right shift of int64 ``x`` (torch's ``>>`` is arithmetic: mask the sign copies)."""
    return (x >> k) & ((1 << (64 - k)) - 1)


def _splitmix64_t(x: Tensor) -> Tensor:
    """:func:`_splitmix64` on int64 tensors (wrapping arithmetic)."""
    x = x + _i64(_GOLDEN)
    x = (x ^ _shr(x, 30)) * _i64(0xBF58476D1CE4E5B9)
    x = (x ^ _shr(x, 27)) * _i64(0x94D049BB133111EB)
    return x ^ _shr(x, 31)


def hashed_bits(seeds: Tensor, counters: Tensor, n: int) -> Tensor:
    """``(B, n)`` int64 hashes: element ``k`` of draw ``counters[i]`` of stream ``seeds[i]``,
    on the device of ``seeds``."""
    h = _splitmix64_t(_splitmix64_t(seeds.long()) ^ counters.long())  # (B,) one key per (seed, counter)
    k = torch.arange(n, device=seeds.device, dtype=torch.long)
    return _splitmix64_t(h[:, None] + k[None] * _i64(_GOLDEN))


def hashed_bits_reference(seed: int, counter: int, n: int) -> list[int]:
    """:func:`hashed_bits` for one row, in plain Python integers (the oracle), as signed int64."""
    h = _splitmix64(_splitmix64(seed & _MASK64) ^ (counter & _MASK64))
    return [_i64(_splitmix64((h + k * _GOLDEN) & _MASK64)) for k in range(n)]


def normals_from_bits(bits: Tensor) -> Tensor:
    """Box-Muller on two 24-bit fields of each hash: ``u1`` in (0, 1], ``u2`` in [0, 1), both
    exact in float32; one standard normal per hash."""
    u1 = (_shr(bits, 40) + 1).to(torch.float32) * 2.0**-24
    u2 = (_shr(bits, 16) & 0xFFFFFF).to(torch.float32) * 2.0**-24
    return torch.sqrt(-2.0 * torch.log(u1)) * torch.cos((2.0 * torch.pi) * u2)


def draw_hashed(seeds: Tensor, counters: Tensor, shape: tuple[int, ...]) -> Tensor:
    """Standard normals ``(B, *shape)`` on the device of ``seeds`` from the hashed streams; row
    ``i`` depends only on ``(seeds[i], counters[i])``, whatever the batch."""
    n = 1
    for d in shape:
        n *= d
    return normals_from_bits(hashed_bits(seeds, counters, n)).reshape(len(seeds), *shape)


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
