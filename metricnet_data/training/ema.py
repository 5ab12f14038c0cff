"""Exponential moving average of model weights with NoMaD's warm-up (decay = 1 - (1 + step)^-power)."""

from __future__ import annotations

import copy

import torch
from torch import nn


class EMA:
    """The averaged copy of a model. ``update`` runs as a few fused multi-tensor ops (``torch._foreach_*``) over
    every trained parameter at once: per element the same ``e * d + p * (1 - d)`` as one ``mul_``/``add_`` pair
    per tensor, so the averaged weights are the same bytes, at a fraction of the per-tensor dispatch cost."""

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
        avg, new, frozen, frozen_src = [], [], [], []
        for e, p in zip(self.model.parameters(), model.parameters()):
            if p.requires_grad:
                avg.append(e)
                new.append(p.detach() if p.dtype == e.dtype else p.detach().to(e.dtype))
            else:
                frozen.append(e)
                frozen_src.append(p.detach())
        if avg:
            torch._foreach_mul_(avg, d)
            torch._foreach_add_(avg, new, alpha=1.0 - d)
        if frozen:
            torch._foreach_copy_(frozen, frozen_src)
        bufs = list(self.model.buffers())
        if bufs:
            torch._foreach_copy_(bufs, [b.detach() for b in model.buffers()])
        self.steps += 1
