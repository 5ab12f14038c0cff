"""Data-parallel training under ``torchrun``: how the model is wrapped, and the collectives the loop needs.

``wrap_model`` is generic over recipes, it never names a model's modules:

* a model without trainable parameters (every encoder frozen, or features precomputed and no trainable part
  left) is not wrapped: there is nothing to average and each rank runs the same frozen model;
* frozen parameters (``requires_grad`` False) are not DDP's business: it neither averages nor waits for them;
* ``find_unused_parameters`` is switched on only where it is needed: one probe forward/backward on the first
  batch (on the bare model, its buffers and random generators restored afterwards) lists the trainable
  parameters that receive no gradient, e.g. EfficientNet's classifier ``_fc`` that the encoders keep so that an
  ImageNet file loads strictly but never call. The ranks agree on the answer (an all-reduce), and the recipe
  key ``train.ddp_find_unused`` (``auto`` | ``true`` | ``false``) overrides it;
* BatchNorm layers compute their batch statistics over the global batch (``train.sync_batchnorm``, default
  true): torch's ``SyncBatchNorm`` on CUDA (nccl), :class:`AllReduceBatchNorm` on CPU (gloo), so one step on N
  ranks with batch B each is the step one process takes with batch N x B (the test checks it to float
  tolerance). Parameter and buffer names do not change, so checkpoints load into a plain model.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Callable, Iterable

import torch
from torch import nn


def _dist():
    import torch.distributed as tdist

    return tdist


def active() -> bool:
    tdist = _dist()
    return tdist.is_available() and tdist.is_initialized() and tdist.get_world_size() > 1


# ---------------------------------------------------------------------------------------------- collectives
def all_reduce_sum(values: Iterable[float], device) -> list[float]:
    """The element-wise sum over the ranks of a few numbers (the values themselves outside a process group)."""
    vals = [float(v) for v in values]
    if not active():
        return vals
    t = torch.tensor(vals, dtype=torch.float64, device=device)
    _dist().all_reduce(t)
    return [float(x) for x in t.cpu()]


def gather_objects(obj) -> list:
    """``obj`` of every rank, in rank order (``[obj]`` outside a process group)."""
    if not active():
        return [obj]
    out = [None] * _dist().get_world_size()
    _dist().all_gather_object(out, obj)
    return out


# ---------------------------------------------------------------------------------------------- batch norm
class _SumOverRanks(torch.autograd.Function):
    """All-reduce (sum) with its gradient: d(sum over ranks)/d(local) is the sum over ranks of the gradients."""

    @staticmethod
    def forward(ctx, t):
        t = t.clone()
        _dist().all_reduce(t)
        return t

    @staticmethod
    def backward(ctx, g):
        g = g.contiguous().clone()
        _dist().all_reduce(g)
        return g


class AllReduceBatchNorm(nn.modules.batchnorm._BatchNorm):
    """BatchNorm over the global batch for CPU process groups (torch's SyncBatchNorm is GPU-only).

    Two passes as ``F.batch_norm`` does (mean, then the centred second moment), each summed over the ranks with
    the autograd-aware all-reduce, so gradients flow through the statistics exactly as in one process."""

    def _check_input_dim(self, input):
        if input.dim() < 2:
            raise ValueError(f"expected at least 2D input (got {input.dim()}D input)")

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not (self.training and active()):
            return super().forward(x)
        all_reduce = _SumOverRanks.apply
        dims = [0] + list(range(2, x.dim()))
        shape = [1, -1] + [1] * (x.dim() - 2)
        xf = x.float()
        n_local = torch.tensor([xf.numel() / xf.shape[1]], dtype=xf.dtype, device=x.device)
        first = all_reduce(torch.cat([xf.sum(dims), n_local]))
        n = first[-1]
        mean = first[:-1] / n
        centred = xf - mean.reshape(shape)
        var = all_reduce((centred * centred).sum(dims)) / n
        y = centred * torch.rsqrt(var + self.eps).reshape(shape)
        if self.affine:
            y = y * self.weight.reshape(shape) + self.bias.reshape(shape)
        if self.track_running_stats:
            with torch.no_grad():
                self.num_batches_tracked += 1
                m = self.momentum if self.momentum is not None else 1.0 / float(self.num_batches_tracked)
                self.running_mean.mul_(1 - m).add_(mean.detach().to(self.running_mean.dtype), alpha=m)
                unbiased = var.detach() * (n / (n - 1).clamp_min(1))
                self.running_var.mul_(1 - m).add_(unbiased.to(self.running_var.dtype), alpha=m)
        return y.to(x.dtype)


def _convert_cpu_batchnorm(module: nn.Module) -> nn.Module:
    out = module
    if isinstance(module, nn.modules.batchnorm._BatchNorm) and not isinstance(module, AllReduceBatchNorm):
        out = AllReduceBatchNorm(module.num_features, module.eps, module.momentum, module.affine,
                                 module.track_running_stats)
        if module.affine:
            out.weight, out.bias = module.weight, module.bias  # the same Parameter objects (optimiser, EMA)
        if module.track_running_stats:
            out.running_mean, out.running_var = module.running_mean, module.running_var
            out.num_batches_tracked = module.num_batches_tracked
        out.train(module.training)
    for name, child in module.named_children():
        out.add_module(name, _convert_cpu_batchnorm(child))
    return out


def sync_batchnorm(model: nn.Module, device: torch.device) -> int:
    """Convert the BatchNorm layers of ``model`` in place to global-batch statistics; returns how many."""
    count = sum(isinstance(m, nn.modules.batchnorm._BatchNorm) for m in model.modules())
    if not count:
        return 0
    for name, child in list(model.named_children()):
        new = (nn.SyncBatchNorm.convert_sync_batchnorm(child) if device.type == "cuda"
               else _convert_cpu_batchnorm(child))
        if new is not child:
            model.add_module(name, new)
    return count


# ---------------------------------------------------------------------------------------------- unused params
def unused_parameters(model: nn.Module, loss_fn: Callable[[], torch.Tensor],
                      generators: Iterable[torch.Generator] = ()) -> list[str]:
    """Names of the trainable parameters that get no gradient from ``loss_fn()`` (one forward/backward).

    Leaves no trace: the buffers (BatchNorm running statistics), the global and the given generators' states
    are restored and the gradients cleared."""
    gens = list(generators)
    buffers = {n: b.detach().clone() for n, b in model.named_buffers()}
    cpu_rng = torch.get_rng_state()
    cuda_rng = torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None
    gen_states = [g.get_state() for g in gens]
    params = dict(model.named_parameters())
    for p in params.values():
        p.grad = None
    try:
        loss_fn().backward()
        return [n for n, p in params.items() if p.requires_grad and p.grad is None]
    finally:
        for p in params.values():
            p.grad = None
        with torch.no_grad():
            for n, b in model.named_buffers():
                if n in buffers:
                    b.copy_(buffers[n])
        torch.set_rng_state(cpu_rng)
        if cuda_rng is not None:
            torch.cuda.set_rng_state_all(cuda_rng)
        for g, s in zip(gens, gen_states):
            g.set_state(s)


def wrap_model(model: nn.Module, device: torch.device, *, probe: Callable[[], torch.Tensor] | None = None,
               generators: Iterable[torch.Generator] = (), find_unused="auto", sync_bn: bool = True,
               say: Callable[[str], None] = print) -> nn.Module:
    """The module the training step calls: ``model`` itself in one process, else DDP around it (see above)."""
    if not active():
        return model
    rank0 = _dist().get_rank() == 0
    trainable = [p for p in model.parameters() if p.requires_grad]
    if not trainable:
        if rank0:
            say("distributed: the model has no trainable parameters; ranks run it unwrapped")
        return model
    if sync_bn:
        n_bn = sync_batchnorm(model, device)
        if n_bn and rank0:
            say(f"distributed: {n_bn} BatchNorm layers use global-batch statistics")
    mode = str(find_unused).lower()
    if mode not in ("auto", "true", "false"):
        raise ValueError(f"train.ddp_find_unused must be auto, true or false, got {find_unused!r}")
    if mode == "auto":
        unused = unused_parameters(model, probe, generators) if probe is not None else []
        flag = all_reduce_sum([len(unused)], device)[0] > 0  # every rank takes the same decision
        if unused and rank0:
            shown = ", ".join(unused[:4]) + (", ..." if len(unused) > 4 else "")
            say(f"distributed: {len(unused)} trainable parameters take no part in the loss ({shown}); "
                "DDP looks for unused parameters every step")
    else:
        flag = mode == "true"
    from torch.nn.parallel import DistributedDataParallel as DDP

    return DDP(model, device_ids=[device.index] if device.type == "cuda" else None, find_unused_parameters=flag)


# ------------------------------------------------------------------------ the process group of a torchrun launch
@dataclass
class Dist:
    world: int = 1
    rank: int = 0
    local_rank: int = 0

    @property
    def main(self) -> bool:
        return self.rank == 0


def init_distributed(device: str) -> Dist:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return Dist()
    import torch.distributed as tdist

    rank, local = int(os.environ["RANK"]), int(os.environ.get("LOCAL_RANK", "0"))
    if not tdist.is_initialized():
        tdist.init_process_group("nccl" if device.startswith("cuda") else "gloo")
    if device.startswith("cuda"):
        torch.cuda.set_device(local)
    return Dist(world, rank, local)
