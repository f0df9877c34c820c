"""Min-max normalisation to [-1, 1], fitted on the demonstrations and stored in the checkpoint.

The DDPM clips its predicted clean sample to [-1, 1], so actions must live there.
Dimensions that never vary in the data map to 0 and back to their constant value.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

_MIN_RANGE = 1e-4


@dataclass(frozen=True)
class MinMaxNormalizer:
    low: Tensor  # (C,)
    high: Tensor  # (C,)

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

    def _scale_offset(self) -> tuple[Tensor, Tensor]:
        span = self.high - self.low
        scale = torch.where(span > _MIN_RANGE, 2.0 / span.clamp(min=_MIN_RANGE), torch.ones_like(span))
        offset = torch.where(span > _MIN_RANGE, -1.0 - self.low * scale, -self.low)
        return scale, offset

    def normalize(self, x: Tensor) -> Tensor:
        """``(..., C)`` raw -> ``(..., C)`` in [-1, 1] on the fitted range."""
        scale, offset = self._scale_offset()
        return x * scale.to(x) + offset.to(x)

    def unnormalize(self, y: Tensor) -> Tensor:
        scale, offset = self._scale_offset()
        return (y - offset.to(y)) / scale.to(y)

    def state_dict(self) -> dict[str, Tensor]:
        return {"low": self.low.clone(), "high": self.high.clone()}

    @classmethod
    def from_state_dict(cls, d: dict[str, Tensor]) -> "MinMaxNormalizer":
        return cls(low=d["low"].to(torch.float32), high=d["high"].to(torch.float32))

    def to(self, device: torch.device | str) -> "MinMaxNormalizer":
        return MinMaxNormalizer(self.low.to(device), self.high.to(device))
