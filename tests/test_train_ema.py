"""The training step's fused EMA update keeps a run's bytes."""

from __future__ import annotations

import torch
from torch import nn

from metricnet_data.training.ema import EMA


def _per_tensor_update(ema: EMA, model: nn.Module) -> None:
    """The reference: one ``mul_``/``add_`` pair per parameter."""
    d = ema.decay()
    with torch.no_grad():
        for e, p in zip(ema.model.parameters(), model.parameters()):
            if p.requires_grad:
                e.mul_(d).add_(p.detach().to(e.dtype), alpha=1.0 - d)
            else:
                e.copy_(p.detach())
        for e, b in zip(ema.model.buffers(), model.buffers()):
            e.copy_(b)
    ema.steps += 1


def _net() -> nn.Module:
    torch.manual_seed(0)
    net = nn.Sequential(nn.Conv2d(3, 8, 3), nn.BatchNorm2d(8), nn.ReLU(), nn.Flatten(), nn.Linear(8 * 4 * 4, 5))
    net[0].bias.requires_grad_(False)  # a frozen parameter is copied, not averaged
    return net


def test_fused_ema_is_bit_identical_to_the_per_tensor_loop():
    net = _net()
    fused, ref = EMA(net), EMA(net)
    g = torch.Generator().manual_seed(1)
    for _ in range(7):
        with torch.no_grad():
            for p in net.parameters():
                p.add_(torch.randn(p.shape, generator=g))
            net[1].running_mean.add_(torch.randn(8, generator=g))
        fused.update(net)
        _per_tensor_update(ref, net)
    a, b = fused.model.state_dict(), ref.model.state_dict()
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k
    assert torch.equal(a["0.bias"], net[0].bias) and torch.equal(a["1.running_mean"], net[1].running_mean)
    assert not torch.equal(a["4.weight"], net[4].weight)  # averaged, not copied
