"""Min-max normalisation to [-1, 1], fitted on the demonstrations and stored in the checkpoint.

The DDPM clips its predicted clean sample to [-1, 1], so actions must live there.
Dimensions that never vary in the data map to 0 and back to their constant value.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import Tensor

_MIN_RANGE = 1e-4


@dataclass(frozen=True)
class MinMaxNormalizer:
    low: Tensor  # (C,)
    high: Tensor  # (C,)
    scale: Tensor = field(init=False, repr=False, compare=False)  # (C,) derived once
    offset: Tensor = field(init=False, repr=False, compare=False)  # (C,)

    def __post_init__(self) -> None:
        # Derived once: normalize / unnormalize run on every control step, where each
        # extra small op costs microseconds.
        span = self.high - self.low
        scale = torch.where(span > _MIN_RANGE, 2.0 / span.clamp(min=_MIN_RANGE), torch.ones_like(span))
        offset = torch.where(span > _MIN_RANGE, -1.0 - self.low * scale, -self.low)
        object.__setattr__(self, "scale", scale)
        object.__setattr__(self, "offset", offset)

    @classmethod
    def fit(cls, data: Tensor) -> "MinMaxNormalizer":
        """``data (N, C)``."""
        if data.dim() != 2 or data.shape[0] == 0:
            raise ValueError(f"expected a non-empty (N, C) tensor, got shape {tuple(data.shape)}")
        data = data.to(torch.float32)
        return cls(low=data.min(dim=0).values, high=data.max(dim=0).values)

    @property
    def dim(self) -> int:
        return int(self.low.shape[0])

    def _like(self, x: Tensor) -> tuple[Tensor, Tensor]:
        s, o = self.scale, self.offset
        if x.dtype != s.dtype or x.device != s.device:
            s, o = s.to(x), o.to(x)
        return s, o

    def normalize(self, x: Tensor) -> Tensor:
        """``(..., C)`` raw -> ``(..., C)`` in [-1, 1] on the fitted range."""
        scale, offset = self._like(x)
        return x * scale + offset

    def unnormalize(self, y: Tensor) -> Tensor:
        scale, offset = self._like(y)
        return (y - offset) / scale

    def state_dict(self) -> dict[str, Tensor]:
        return {"low": self.low.clone(), "high": self.high.clone()}

    @classmethod
    def from_state_dict(cls, d: dict[str, Tensor]) -> "MinMaxNormalizer":
        return cls(low=d["low"].to(torch.float32), high=d["high"].to(torch.float32))

    def to(self, device: torch.device | str) -> "MinMaxNormalizer":
        return MinMaxNormalizer(self.low.to(device), self.high.to(device))
