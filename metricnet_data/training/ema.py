"""Exponential moving average of model weights with NoMaD's warm-up (decay = 1 - (1 + step)^-power)."""

from __future__ import annotations

import copy

import torch
from torch import nn


class EMA:
    def __init__(self, model: nn.Module, power: float = 0.75, max_decay: float = 0.9999, min_decay: float = 0.0):
        self.model = copy.deepcopy(model).eval()
        for p in self.model.parameters():
            p.requires_grad_(False)
        self.power, self.max_decay, self.min_decay = float(power), float(max_decay), float(min_decay)
        self.steps = 0

    def decay(self) -> float:
        value = 1.0 - (1.0 + self.steps) ** (-self.power)
        return min(self.max_decay, max(self.min_decay, value))

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        d = self.decay()
        for e, p in zip(self.model.parameters(), model.parameters()):
            if p.requires_grad:
                e.mul_(d).add_(p.detach().to(e.dtype), alpha=1.0 - d)
            else:
                e.copy_(p.detach())
        for e, b in zip(self.model.buffers(), model.buffers()):
            e.copy_(b)
        self.steps += 1
