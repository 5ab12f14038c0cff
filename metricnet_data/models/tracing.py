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

``dynamic_batch=True`` keys the traces by the inputs' shapes without their first axis: one trace serves every
batch size (the closed loop's row count changes whenever a run ends), and each new full shape is checked bit for
bit against eager on its first call before the trace is used for it (a failed check: that shape runs eager).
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
    MAX_SHAPES = 256  # dynamic_batch: full shapes checked per trace (then the record restarts)

    def __init__(self, module: nn.Module, dynamic_batch: bool = False):
        self.module = module
        self.dynamic_batch = bool(dynamic_batch)
        self._traced: dict = {}
        self._shapes: dict = {}  # dynamic_batch: key -> {full shapes: whether the trace matched eager there}

    def __call__(self, *args):
        m = self.module
        if (torch.is_grad_enabled() or m.training or not tracing_enabled()
                or not all(isinstance(a, torch.Tensor) for a in args)):
            return m(*args)
        dims = (lambda a: tuple(a.shape)[1:]) if self.dynamic_batch else (lambda a: tuple(a.shape))
        key = tuple((dims(a), a.ndim, a.dtype, a.device) for a in args)
        fn = self._traced.get(key)
        if fn is None:
            if len(self._traced) >= self.MAX_SIGNATURES:
                self._traced.clear()
                self._shapes.clear()
            fn = self._traced[key] = self._trace(args)
            if fn is not False and self.dynamic_batch:
                self._shapes[key] = {tuple(tuple(a.shape) for a in args): True}
        if fn is False:
            return m(*args)
        if self.dynamic_batch:
            seen = self._shapes.setdefault(key, {})
            full = tuple(tuple(a.shape) for a in args)
            ok = seen.get(full)
            if ok is None:  # a new batch size: the trace must give eager's bits there too
                if len(seen) >= self.MAX_SHAPES:
                    seen.clear()
                ref = m(*args)
                try:
                    out = fn(*args)
                    ok = bool(torch.equal(out, ref))
                except Exception:  # noqa: BLE001 - the trace does not run at this shape: eager
                    ok = False
                seen[full] = ok
                return ref
            if not ok:
                return m(*args)
        return fn(*args)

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
