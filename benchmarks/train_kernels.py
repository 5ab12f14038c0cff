"""The policy CPU recipe's training step, piece by piece, against the alternative layouts and kernel forms.

``train/nomad-cpu.yaml`` at its batch (64), under the recipe's bf16 autocast, forward + backward of each piece,
interleaved, the best of ``--repeats`` repeats, one thread by default (the demo trains each policy on one core):

- **goal fusion** (the encoder's 1x1 + two 3x3 convolutions over the current and goal maps, 8x6 cells): the
  contiguous (NCHW) form the model uses against channels-last (NHWC) weights and input;
- **observation 1x1** (256 maps of 112 channels to 32): the convolution against a batched matrix product;
- **U-Net 1-D convolutions** (kernel 5 at the U-Net's sequence lengths 8 / 4 / 2): the convolution against an
  im2col GEMM and, at length 2, against the kernel cropped to the 3 taps that touch the sequence (the same
  values);
- **the whole U-Net**: bf16 autocast against fp32;
- the fixed cost of a tiny convolution (batch 8) and of one Mish and one dropout call, the floor that per-op
  overhead puts under the U-Net's ~35 convolutions and ~40 activations a step.

Each row prints milliseconds of the form the model uses, of the alternative, and their ratio (> 1: the
alternative is slower). It asserts nothing and prints the load average it ran under.

    python benchmarks/train_kernels.py [--repeats 7 --threads 1]
"""

from __future__ import annotations

import argparse
import copy
import os
import time

import torch
import torch.nn.functional as F
from torch import nn

from metricnet_data.training.model_setup import build_model
from metricnet_data.training.recipe import resolve_config


def _best_ms(fns: dict, repeats: int, inner: int) -> dict:
    """Milliseconds per call of each callable, interleaved, the best of ``repeats`` runs of ``inner`` calls."""
    best = {k: float("inf") for k in fns}
    for f in fns.values():  # warm (oneDNN primitive caches)
        f()
    for _ in range(repeats):
        for k, f in fns.items():
            t0 = time.perf_counter()
            for _ in range(inner):
                f()
            best[k] = min(best[k], (time.perf_counter() - t0) / inner)
    return {k: 1e3 * v for k, v in best.items()}


def _bf16():
    return torch.autocast("cpu", dtype=torch.bfloat16)


def _fwd_bwd(f):
    def run():
        with _bf16():
            y = f()
        y.float().sum().backward()
    return run


def im2col_conv1d(x: torch.Tensor, w: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``conv1d(x, w, b, padding=K // 2)`` as one GEMM over the (B*T, C*K) windows."""
    B, C, T = x.shape
    O, _, K = w.shape
    cols = F.pad(x, (K // 2, K // 2)).unfold(2, K, 1).permute(0, 2, 1, 3).reshape(B * T, C * K)
    return torch.addmm(b, cols, w.reshape(O, C * K).t()).view(B, T, O).transpose(1, 2)


def rows(repeats: int) -> list[tuple[str, float, float]]:
    torch.manual_seed(0)
    cfg = resolve_config("nomad", "nomad-cpu")
    model = build_model("nomad", cfg, None).train()
    enc, unet = model.encoder, model.noise_net
    B = int(cfg["train"]["batch_size"])
    out = []

    fusion = enc.goal_reduce
    fusion_cl = copy.deepcopy(fusion).to(memory_format=torch.channels_last)
    cin = fusion[0].in_channels
    x = torch.randn(B, cin, 8, 6)
    x_cl = x.to(memory_format=torch.channels_last)
    t = _best_ms({"a": _fwd_bwd(lambda: fusion(x)), "b": _fwd_bwd(lambda: fusion_cl(x_cl))}, repeats, 5)
    out.append(("goal fusion: NCHW | channels-last", t["a"], t["b"]))

    red = enc.obs_reduce[0]
    o = torch.randn(B * model.cfg.context, red.in_channels, 8, 6)
    w2 = red.weight.view(red.out_channels, red.in_channels)
    t = _best_ms({"a": _fwd_bwd(lambda: red(o)),
                  "b": _fwd_bwd(lambda: torch.matmul(w2, o.flatten(2)) + red.bias[:, None])}, repeats, 10)
    out.append(("observation 1x1: conv | batched matmul", t["a"], t["b"]))

    for C, O, T in ((32, 32, 8), (64, 64, 4), (128, 128, 2)):
        conv = nn.Conv1d(C, O, 5, padding=2)
        s = torch.randn(B, C, T, requires_grad=True)
        fns = {"a": _fwd_bwd(lambda: conv(s)),
               "b": _fwd_bwd(lambda: im2col_conv1d(s, conv.weight, conv.bias))}
        if T == 2:
            fns["c"] = _fwd_bwd(lambda: F.conv1d(s, conv.weight[:, :, 1:4], conv.bias, padding=1))
        t = _best_ms(fns, repeats, 20)
        out.append((f"1-D conv {C}->{O} at T={T}: conv | im2col GEMM", t["a"], t["b"]))
        if "c" in t:
            out.append((f"1-D conv {C}->{O} at T={T}: conv | 3-tap crop", t["a"], t["c"]))

    a = torch.randn(B, model.cfg.horizon, 2)
    steps = torch.randint(0, model.cfg.num_steps, (B,))
    ctx = torch.randn(B, model.cfg.encoding, requires_grad=True)

    def unet32():
        unet(a, steps, ctx).sum().backward()

    t = _best_ms({"a": _fwd_bwd(lambda: unet(a, steps, ctx)), "b": unet32}, repeats, 5)
    out.append(("U-Net fwd+bwd: bf16 autocast | fp32", t["a"], t["b"]))

    small = nn.Conv1d(32, 32, 5, padding=2)
    s8 = torch.randn(8, 32, 8, requires_grad=True)
    s64 = torch.randn(B, 32, 8, requires_grad=True)
    t = _best_ms({"a": _fwd_bwd(lambda: small(s64)), "b": _fwd_bwd(lambda: small(s8))}, repeats, 20)
    out.append(("1-D conv 32->32 T=8 fwd+bwd: batch 64 | batch 8 (the fixed cost)", t["a"], t["b"]))
    h = torch.randn(B, 32, 8)
    d = torch.randn(B, 5, 2 * model.cfg.encoding)
    t = _best_ms({"a": lambda: F.mish(h), "b": lambda: F.relu(h)}, repeats, 200)
    out.append(("one activation on (64, 32, 8): Mish | ReLU", t["a"], t["b"]))
    t = _best_ms({"a": lambda: F.dropout(d, 0.1, True), "b": lambda: torch.rand_like(d) < 0.9}, repeats, 100)
    out.append(("dropout on (64, 5, 256): F.dropout | a uniform draw alone", t["a"], t["b"]))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    print(f"torch {torch.__version__}, {a.threads} thread(s), load average {os.getloadavg()[0]:.2f}")
    print(f"{'piece':<66}{'model ms':>10}{'alt ms':>9}{'alt/model':>11}")
    for name, m, alt in rows(a.repeats):
        print(f"{name:<66}{m:>10.3f}{alt:>9.3f}{alt / m:>10.2f}x", flush=True)
    print(f"load average after: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
