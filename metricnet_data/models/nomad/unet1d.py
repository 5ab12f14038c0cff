"""A conditional 1-D U-Net over action sequences (B, T, C) with FiLM conditioning.

The conditioning vector is ``[time embedding, context]``: a sinusoidal embedding of the diffusion step (DDPM) or of
the flow time (flow matching, scaled by ``time_scale``) through a small MLP, concatenated with the policy's
context vector. Every residual block maps it to a per-channel shift (``cond_predict_scale=False``: the official
NoMaD setting, diffusion_policy's default) or to a per-channel scale and shift (``cond_predict_scale=True``,
``h * (1 + scale) + shift``: our earlier default) applied after its first convolution. Down path: one level per entry of ``down_dims`` (64/128/256 for NoMaD), two residual blocks each,
stride-2 downsampling between levels; two middle blocks; a mirrored up path with skip connections.
"""

from __future__ import annotations

import math

import torch
from torch import nn


def timestep_embedding(t: torch.Tensor, dim: int) -> torch.Tensor:
    """(B,) float times -> (B, dim) sine/cosine features."""
    half = dim // 2
    freq = torch.exp(-math.log(10000.0) * torch.arange(half, device=t.device, dtype=torch.float32) / max(half - 1, 1))
    ang = t.float()[:, None] * freq[None, :]
    emb = torch.cat([ang.sin(), ang.cos()], dim=-1)
    if dim % 2:
        emb = torch.cat([emb, torch.zeros_like(emb[:, :1])], dim=-1)
    return emb


def _groups(ch: int, want: int) -> int:
    g = min(want, ch)
    while ch % g:
        g -= 1
    return g


class ConvNormAct(nn.Module):
    def __init__(self, cin: int, cout: int, kernel: int, groups: int):
        super().__init__()
        self.conv = nn.Conv1d(cin, cout, kernel, padding=kernel // 2)
        self.norm = nn.GroupNorm(_groups(cout, groups), cout)
        self.act = nn.Mish()

    def forward(self, x):
        return self.act(self.norm(self.conv(x)))


class FiLMResBlock(nn.Module):
    def __init__(self, cin: int, cout: int, cond_dim: int, kernel: int, groups: int, predict_scale: bool = True):
        super().__init__()
        self.predict_scale = bool(predict_scale)
        self.block1 = ConvNormAct(cin, cout, kernel, groups)
        self.block2 = ConvNormAct(cout, cout, kernel, groups)
        self.film = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, (2 if self.predict_scale else 1) * cout))
        self.skip = nn.Conv1d(cin, cout, 1) if cin != cout else nn.Identity()

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        h = self.block1(x)
        if self.predict_scale:
            scale, shift = self.film(cond).chunk(2, dim=-1)
            h = h * (1 + scale[:, :, None]) + shift[:, :, None]
        else:
            h = h + self.film(cond)[:, :, None]
        return self.block2(h) + self.skip(x)


class ConditionalUnet1D(nn.Module):
    def __init__(
        self,
        input_dim: int = 2,
        cond_dim: int = 256,
        down_dims: tuple[int, ...] = (64, 128, 256),
        time_embed_dim: int = 256,
        kernel_size: int = 5,
        groups: int = 8,
        time_scale: float = 1.0,
        cond_predict_scale: bool = True,
    ):
        super().__init__()
        ps = bool(cond_predict_scale)
        self.time_scale = float(time_scale)
        self.time_embed_dim = time_embed_dim
        self.time_mlp = nn.Sequential(
            nn.Linear(time_embed_dim, time_embed_dim * 4), nn.Mish(), nn.Linear(time_embed_dim * 4, time_embed_dim)
        )
        total_cond = time_embed_dim + cond_dim
        dims = [input_dim, *down_dims]
        self.down = nn.ModuleList()
        for i, (cin, cout) in enumerate(zip(dims[:-1], dims[1:])):
            last = i == len(down_dims) - 1
            self.down.append(
                nn.ModuleList(
                    [
                        FiLMResBlock(cin, cout, total_cond, kernel_size, groups, ps),
                        FiLMResBlock(cout, cout, total_cond, kernel_size, groups, ps),
                        nn.Conv1d(cout, cout, 3, stride=2, padding=1) if not last else nn.Identity(),
                    ]
                )
            )
        mid = down_dims[-1]
        self.mid = nn.ModuleList(
            [FiLMResBlock(mid, mid, total_cond, kernel_size, groups, ps), FiLMResBlock(mid, mid, total_cond, kernel_size, groups, ps)]
        )
        self.up = nn.ModuleList()
        rev = list(reversed(down_dims))
        for i, (cin, cout) in enumerate(zip(rev[:-1], rev[1:])):
            self.up.append(
                nn.ModuleList(
                    [
                        FiLMResBlock(cin * 2, cout, total_cond, kernel_size, groups, ps),
                        FiLMResBlock(cout, cout, total_cond, kernel_size, groups, ps),
                        nn.ConvTranspose1d(cout, cout, 4, stride=2, padding=1),
                    ]
                )
            )
        self.final = nn.Sequential(
            ConvNormAct(down_dims[0], down_dims[0], kernel_size, groups), nn.Conv1d(down_dims[0], input_dim, 1)
        )
        self.levels = len(down_dims)

    def forward(self, sample: torch.Tensor, timestep: torch.Tensor | float, cond: torch.Tensor) -> torch.Tensor:
        """sample (B, T, C), timestep scalar or (B,), cond (B, cond_dim) -> (B, T, C)."""
        B, T, _ = sample.shape
        factor = 2 ** (self.levels - 1)
        if T % factor:
            raise ValueError(f"sequence length {T} must be divisible by {factor} for {self.levels} U-Net levels")
        t = torch.as_tensor(timestep, device=sample.device, dtype=torch.float32)
        if t.ndim == 0:
            t = t.expand(B)
        c = torch.cat([self.time_mlp(timestep_embedding(t * self.time_scale, self.time_embed_dim)), cond], dim=-1)
        x = sample.transpose(1, 2)
        skips = []
        for res1, res2, down in self.down:
            x = res2(res1(x, c), c)
            skips.append(x)
            x = down(x)
        for block in self.mid:
            x = block(x, c)
        for res1, res2, upsample in self.up:
            x = torch.cat([x, skips.pop()], dim=1)
            x = upsample(res2(res1(x, c), c))
        return self.final(x).transpose(1, 2)
