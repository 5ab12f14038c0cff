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

    def forward(self, x: torch.Tensor, cond: torch.Tensor, film_in: torch.Tensor | None = None) -> torch.Tensor:
        """``film_in``: ``Mish(cond)`` where the caller has it (the U-Net computes it once for all its blocks)."""
        h = self.block1(x)
        f = self.film(cond) if film_in is None else self.film[1](film_in)
        if self.predict_scale:
            scale, shift = f.chunk(2, dim=-1)
            h = h * (1 + scale[:, :, None]) + shift[:, :, None]
        else:
            h = h + f[:, :, None]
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
        m = self.down[0][0].film[0](c)  # every block's FiLM starts with the same Mish(c): computed once
        x = sample.transpose(1, 2)
        skips = []
        for res1, res2, down in self.down:
            x = res2(res1(x, c, m), c, m)
            skips.append(x)
            x = down(x)
        for block in self.mid:
            x = block(x, c, m)
        for res1, res2, upsample in self.up:
            x = torch.cat([x, skips.pop()], dim=1)
            x = upsample(res2(res1(x, c, m), c, m))
        return self.final(x).transpose(1, 2)


# ---------------------------------------------------------------------------------------------------------
# The sampling form: the same weights, laid out for the closed loop's many rows of one fixed length


def fast_mish(x: torch.Tensor) -> torch.Tensor:
    """Mish, x tanh(softplus(x)), with one exponential: tanh(log(1 + e)) = n / (n + 2), n = e (e + 2), e = exp(x)
    (clamped at x = 20, where the ratio is 1 in float32). Within 1e-6 of ``torch.nn.functional.mish``, and about
    1.5x faster on CPU: torch's kernel evaluates softplus and tanh separately."""
    e = torch.exp(x.clamp(max=20.0))
    n = (e + 2.0).mul_(e)
    return (n / (n + 2.0)).mul_(x)


class DenseConv1d(nn.Module):
    """A Conv1d or ConvTranspose1d (zero padding) on inputs of one length, as the dense linear map it is:
    (B, C_in, T) -> (B, C_out, T_out) by one matrix product on the contiguous (B, C_in T) rows, with no
    im2col copy. The matrix is the convolution of the identity basis (each entry one weight, exactly); at the
    U-Net's lengths (8, 4, 2) and widths it is a larger GEMM than the convolution's, but one that runs near the
    CPU's peak, where oneDNN's direct 1-D convolution does not."""

    def __init__(self, conv: nn.Module, length: int):
        super().__init__()
        import torch.nn.functional as F

        if getattr(conv, "padding_mode", "zeros") != "zeros":
            raise ValueError("DenseConv1d handles zero padding only")
        cin, T = conv.in_channels, int(length)
        with torch.no_grad():
            eye = torch.eye(cin * T, dtype=conv.weight.dtype, device=conv.weight.device).view(cin * T, cin, T)
            if isinstance(conv, nn.ConvTranspose1d):
                out = F.conv_transpose1d(eye, conv.weight, None, conv.stride, conv.padding, conv.output_padding,
                                         conv.groups, conv.dilation)
            else:
                out = F.conv1d(eye, conv.weight, None, conv.stride, conv.padding, conv.dilation, conv.groups)
            self.cin, self.length, self.cout, self.out_length = cin, T, out.shape[1], out.shape[2]
            self.register_buffer("matrix", out.reshape(cin * T, -1).contiguous())
            bias = conv.bias if conv.bias is not None else torch.zeros(self.cout, dtype=out.dtype)
            self.register_buffer("bias", bias.detach().repeat_interleave(self.out_length).contiguous())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        B = x.shape[0]
        # a product then a sum, not addmm: TorchScript's optimiser splits addmm so, and a trace must give eager's bits
        return torch.add(torch.mm(x.reshape(B, -1), self.matrix), self.bias).view(B, self.cout, self.out_length)


class SamplingUnet1D(nn.Module):
    """``ConditionalUnet1D`` for sampling: many rows of one length ``length`` that share a few conditioning rows.

    ``forward(sample (B, T, C), timestep (1,), ctx (R, E), rows (B,) long)``: row b is conditioned on ctx[rows[b]]
    at the one ``timestep`` of this denoising step. Against ``ConditionalUnet1D(sample, timestep.expand(B),
    ctx[rows])`` it computes the same function from the same weights, rounded differently (about 1e-6 on
    outputs of order 1): the time MLP runs once, the FiLM projections once per conditioning row (not per
    sample row), every convolution is a ``DenseConv1d`` and every Mish ``fast_mish``. A snapshot: it copies the
    convolution weights when built (``NoMaD`` rebuilds it when the U-Net's parameters change)."""

    def __init__(self, net: ConditionalUnet1D, length: int):
        super().__init__()
        T = int(length)
        factor = 2 ** (net.levels - 1)
        if T % factor:
            raise ValueError(f"sequence length {T} must be divisible by {factor} for {net.levels} U-Net levels")
        self.length = T
        self.time_scale = net.time_scale
        self.time_embed_dim = net.time_embed_dim
        self.time_mlp = net.time_mlp
        self.levels = net.levels

        def block(b: FiLMResBlock, t: int) -> nn.ModuleDict:
            skip = b.skip if isinstance(b.skip, nn.Identity) else DenseConv1d(b.skip, t)
            return nn.ModuleDict({"conv1": DenseConv1d(b.block1.conv, t), "norm1": b.block1.norm,
                                  "conv2": DenseConv1d(b.block2.conv, t), "norm2": b.block2.norm,
                                  "film": b.film[1], "skip": skip})

        self.predict_scale = net.mid[0].predict_scale
        self.down = nn.ModuleList()
        t = T
        for res1, res2, down in net.down:
            d = nn.Identity() if isinstance(down, nn.Identity) else DenseConv1d(down, t)
            self.down.append(nn.ModuleList([block(res1, t), block(res2, t), d]))
            t = t if isinstance(down, nn.Identity) else t // 2
        self.mid = nn.ModuleList([block(b, t) for b in net.mid])
        self.up = nn.ModuleList()
        for res1, res2, upsample in net.up:
            self.up.append(nn.ModuleList([block(res1, t), block(res2, t), DenseConv1d(upsample, t)]))
            t *= 2
        self.final_conv = DenseConv1d(net.final[0].conv, t)
        self.final_norm = net.final[0].norm
        self.final_out = DenseConv1d(net.final[1], t)

    def _res(self, b: nn.ModuleDict, x: torch.Tensor, film_in: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
        h = fast_mish(b["norm1"](b["conv1"](x)))
        f = b["film"](film_in).index_select(0, rows)
        if self.predict_scale:
            scale, shift = f.chunk(2, dim=-1)
            h = h * (1 + scale[:, :, None]) + shift[:, :, None]
        else:
            h = h + f[:, :, None]
        return fast_mish(b["norm2"](b["conv2"](h))) + b["skip"](x)

    def forward(self, sample: torch.Tensor, timestep: torch.Tensor, ctx: torch.Tensor,
                rows: torch.Tensor) -> torch.Tensor:
        B, T, C = sample.shape
        if T != self.length:
            raise ValueError(f"this sampling U-Net is laid out for length {self.length}, got {T}")
        temb = self.time_mlp(timestep_embedding(timestep.reshape(1).float() * self.time_scale, self.time_embed_dim))
        film_in = fast_mish(torch.cat([temb.expand(ctx.shape[0], -1), ctx], dim=-1))
        x = sample.transpose(1, 2).contiguous()
        skips = []
        for res1, res2, down in self.down:
            x = self._res(res2, self._res(res1, x, film_in, rows), film_in, rows)
            skips.append(x)
            x = down(x)
        for b in self.mid:
            x = self._res(b, x, film_in, rows)
        for res1, res2, upsample in self.up:
            x = torch.cat([x, skips.pop()], dim=1)
            x = upsample(self._res(res2, self._res(res1, x, film_in, rows), film_in, rows))
        x = fast_mish(self.final_norm(self.final_conv(x)))
        return self.final_out(x).transpose(1, 2)
