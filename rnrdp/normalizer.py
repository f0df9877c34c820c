"""Min-max normalisation to [-1, 1], fitted on the demonstrations and stored in the checkpoint.

The DDPM clips its predicted clean sample to [-1, 1], so actions must live there.

**Range floor** (``min_range``).  A dimension whose demo range is tiny but non-zero would be
scaled by ``2 / span``: Relocate's obs dim 5 spans 6.9e-4 and was scaled by ~2900, so a
closed-loop wobble of 1e-3 became 3.25 normalised, far outside anything the network saw.
With a floor ``m``, a span below ``m`` is widened symmetrically about its midpoint to ``m``
before the scale is taken: the data still maps inside [-1, 1] (into ``±span/m``), but no
dimension is amplified by more than ``2 / m``.  Spans ``>= m`` are untouched (bit-identical
to the unfloored normaliser).

* :data:`DEFAULT_MIN_RANGE` (0.02) is what new fits use: 1% of the [-1, 1] action range,
  ~1.1 degree on a hinge, 2 cm on a slide or position.  On the shipped demos it touches only
  degenerate dimensions (Relocate obs dim 5 at 6.9e-4, next smallest 0.035; six Relocate
  action dims at <= 2e-3, next 0.039; StackCube's resting cube height at 0.0084, next
  0.04) and leaves every dimension that carries task motion alone.
* Exactly constant dimensions map to 0 and back to their constant, bit-exactly: their range
  is the floor rounded up to make ``2 / range`` a power of two (so between ``m`` and ``2m``),
  which makes the scale and its inverse exact.
* ``min_range=None`` is the normaliser from before the floor (what a state dict with only
  ``low``/``high`` means): spans ``<= 1e-4`` pass through unscaled (``x - low``), every
  other span is scaled by ``2 / span``.  Old checkpoints load with it and behave as before.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
from torch import Tensor

LEGACY_MIN_RANGE = 1e-4  # the pre-floor threshold, kept for min_range=None
DEFAULT_MIN_RANGE = 0.02


def _pow2_at_most(x: float) -> float:
    """The largest power of two ``<= x`` (``x > 0``)."""
    return 2.0 ** math.floor(math.log2(x))


@dataclass(frozen=True)
class MinMaxNormalizer:
    low: Tensor  # (C,) data minimum
    high: Tensor  # (C,) data maximum
    min_range: float | None = None  # floor on high - low; None = the pre-floor behaviour
    scale: Tensor = field(init=False, repr=False, compare=False)  # (C,) derived once
    offset: Tensor = field(init=False, repr=False, compare=False)  # (C,)

    def __post_init__(self) -> None:
        # Derived once: normalize / unnormalize run on every control step, where each
        # extra small op costs microseconds.
        span = self.high - self.low
        if self.min_range is None:
            scale = torch.where(
                span > LEGACY_MIN_RANGE, 2.0 / span.clamp(min=LEGACY_MIN_RANGE), torch.ones_like(span)
            )
            offset = torch.where(span > LEGACY_MIN_RANGE, -1.0 - self.low * scale, -self.low)
        else:
            m = float(self.min_range)
            if not (math.isfinite(m) and m > 0):
                raise ValueError(f"min_range must be a finite number > 0 (or None), got {self.min_range!r}")
            object.__setattr__(self, "min_range", m)
            wide = span >= m
            mid = (self.low + self.high) / 2
            # Constant dims get the floor's scale rounded down to a power of two: multiplying
            # and dividing by it is exact, so 0 maps back to the constant bit-exactly.
            floor_scale = torch.where(span > 0, torch.full_like(span, 2.0 / m), torch.full_like(span, _pow2_at_most(2.0 / m)))
            scale = torch.where(wide, 2.0 / span.clamp(min=m), floor_scale)
            # Wide dims keep the unfloored expression so their results are bit-identical to it.
            offset = torch.where(wide, -1.0 - self.low * scale, -(mid * scale))
        object.__setattr__(self, "scale", scale)
        object.__setattr__(self, "offset", offset)

    @classmethod
    def fit(cls, data: Tensor, min_range: float | None = DEFAULT_MIN_RANGE) -> "MinMaxNormalizer":
        """``data (N, C)``; ``min_range``: the floor on each dimension's range (None: no floor,
        the pre-floor behaviour)."""
        if data.dim() != 2 or data.shape[0] == 0:
            raise ValueError(f"expected a non-empty (N, C) tensor, got shape {tuple(data.shape)}")
        data = data.to(torch.float32)
        return cls(low=data.min(dim=0).values, high=data.max(dim=0).values, min_range=min_range)

    @property
    def dim(self) -> int:
        return int(self.low.shape[0])

    @property
    def floored(self) -> Tensor:
        """``(C,)`` bool: the dimensions whose range was widened to the floor."""
        if self.min_range is None:
            return torch.zeros_like(self.low, dtype=torch.bool)
        return (self.high - self.low) < self.min_range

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
        """``(..., C)`` normalised -> raw.  With a floor, ``[-1, 1]`` maps to the widened range,
        so a floored dimension can come back up to ``min_range / 2`` beyond its data range
        (``min_range`` for a constant one)."""
        scale, offset = self._like(y)
        return (y - offset) / scale

    def state_dict(self) -> dict[str, Tensor]:
        d = {"low": self.low.clone(), "high": self.high.clone()}
        if self.min_range is not None:  # absent = the pre-floor behaviour, as old checkpoints say
            d["min_range"] = torch.tensor(self.min_range, dtype=torch.float64)
        return d

    @classmethod
    def from_state_dict(cls, d: dict[str, Tensor]) -> "MinMaxNormalizer":
        m = d.get("min_range")
        return cls(
            low=d["low"].to(torch.float32),
            high=d["high"].to(torch.float32),
            min_range=None if m is None else float(m),
        )

    def to(self, device: torch.device | str) -> "MinMaxNormalizer":
        return MinMaxNormalizer(self.low.to(device), self.high.to(device), self.min_range)
