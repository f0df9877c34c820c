"""Exponential moving average of weights with Diffusion Policy's warm-up decay.

``decay(step) = clamp(1 - (1 + step) ** -power, 0, max_decay)``: early steps track the
weights closely, late steps average over thousands of iterations.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn


class EMA:
    def __init__(self, model: nn.Module, power: float = 0.75, max_decay: float = 0.9999):
        self.power, self.max_decay = power, max_decay
        self.step = 0
        self.shadow: dict[str, Tensor] = {k: v.detach().clone() for k, v in model.state_dict().items()}

    def decay(self) -> float:
        return min(max(1.0 - (1.0 + self.step) ** -self.power, 0.0), self.max_decay)

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        d = self.decay()
        for k, v in model.state_dict().items():
            s = self.shadow[k]
            if v.dtype.is_floating_point:
                s.mul_(d).add_(v.detach(), alpha=1.0 - d)
            else:
                s.copy_(v)
        self.step += 1

    def state_dict(self) -> dict:
        return {"step": self.step, "shadow": self.shadow}

    def load_state_dict(self, d: dict) -> None:
        self.step = int(d["step"])
        self.shadow = {k: v.clone() for k, v in d["shadow"].items()}
