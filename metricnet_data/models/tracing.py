"""Inference-time tracing that keeps the numbers: a module traced once per input signature, checked bit-equal.

The closed loop calls small modules on batches of one: the U-Net ``num_steps`` times a plan on K 8-step sequences,
and, where no inference runtime is installed, Lite0's trunk once a frame on one 128x96 image (the torch fallback of
``models.encoders.runtime``). At those sizes much of an eager call is Python dispatch over the modules, which a
TorchScript trace removes (``benchmarks/eval.py`` and ``benchmarks/encoder_runtimes.py`` print the ratio).
The trace runs the same kernels in the same order, so its output is the eager output; each signature's trace is
kept only if that holds bit for bit on the inputs it was traced with, over its first calls (the profiling
executor re-optimises a graph on its early runs). Otherwise that signature stays eager, as it does whenever
autograd is on, the module is training, an input is not a tensor, or tracing fails (torch has deprecated
``torch.jit.trace``: when a release drops it, these paths run eager, only slower). ``METRICNET_TRACE=0`` turns it
off everywhere.
"""

from __future__ import annotations

import os

import torch
from torch import nn


def tracing_enabled() -> bool:
    return os.environ.get("METRICNET_TRACE", "1") != "0"


class TracedPerSignature:
    """``module(*tensors)``, traced per (shape, dtype, device) signature of the inputs. A plain object, not a
    submodule: wrapping a model's part leaves its state dict and parameters unchanged."""

    CHECK_CALLS = 3
    MAX_SIGNATURES = 8

    def __init__(self, module: nn.Module):
        self.module = module
        self._traced: dict = {}

    def __call__(self, *args):
        m = self.module
        if (torch.is_grad_enabled() or m.training or not tracing_enabled()
                or not all(isinstance(a, torch.Tensor) for a in args)):
            return m(*args)
        key = tuple((tuple(a.shape), a.dtype, a.device) for a in args)
        fn = self._traced.get(key)
        if fn is None:
            if len(self._traced) >= self.MAX_SIGNATURES:
                self._traced.clear()
            fn = self._traced[key] = self._trace(args)
        return fn(*args) if fn is not False else m(*args)

    def _trace(self, args):
        import warnings

        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # TracerWarnings: shape checks are constant for one signature
                traced = torch.jit.trace(self.module, args, check_trace=False)
                ref = self.module(*args)
                for _ in range(self.CHECK_CALLS):
                    if not torch.equal(traced(*args), ref):
                        return False
        except Exception:  # noqa: BLE001 - any tracing failure: this signature runs eager
            return False
        return traced
