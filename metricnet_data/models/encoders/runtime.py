"""The frozen encoder's inference runtime: Lite0 up to a cached layer, exported to ONNX and run by ONNX Runtime.

The feature cache and the closed loop run the same frozen network on every frame. In torch eager its depthwise
convolutions are memory-bound and a 128x96 frame costs about 15 ms on one thread whatever the batch; ONNX Runtime
(fused convolution + activation, blocked NCHWc layout) runs the same graph about 5x faster on one thread
(``benchmarks/encoder_runtimes.py`` prints the table: torch eager, traced, ``torch.compile``, ONNX Runtime and
OpenVINO, on 1 and 2 threads, each one's distance to eager).

Runtimes, fastest first (``PREFERENCE``); ``METRICNET_ENCODER_RUNTIME`` picks one (``auto``, the default, takes the
first that is installed and passes the tolerance check):

* ``onnxruntime``: the module exported in memory (``torch.onnx.export``; nothing is written to disk), one session
  per encoder on one intra-op thread. A session is safe to call from several threads at once, so the cache build
  spreads batches over the cores with threads (``map_ordered``). Its output for a frame does not depend on the
  batch it is in or on the thread count (checked by the benchmark), so cached and on-the-fly features agree.
* ``openvino``: the same ONNX graph compiled for the CPU in float32 on one thread, one infer request per thread.
* ``torch``: the eager module, traced per input signature (``models.tracing``), one frame at a time on one
  intra-op thread: the fallback when neither runtime is installed (a one-line note says so).

Tolerance: a runtime's features equal torch eager's within one float16 ulp per value (:func:`float16_ulps`, with
values under 1/4 measured against the ulp at 1/4, 2.4e-4: a kernel's rounding is absolute, 3e-5 to 9e-5 here on
maps whose largest values are 18 to 57, while a float16 ulp shrinks towards zero), the rounding the cache applies
anyway. Every runtime is checked against
eager on probe frames when it is made; one that fails falls back to the next, with a note.
"""

from __future__ import annotations

import os
import sys
import threading
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from typing import Callable, Iterable, Iterator

import numpy as np
import torch

RUNTIME_ENV = "METRICNET_ENCODER_RUNTIME"
PREFERENCE = ("onnxruntime", "openvino", "torch")
ULP_FLOOR = 2.0 ** -2  # values smaller than this are compared at its float16 ulp (2^-12 = 2.4e-4): an absolute floor
TOLERANCE_ULPS = 1.0
MAX_THREADS = 8

_NOTED: set = set()


def note_once(message: str) -> None:
    """One line on stderr, once per process and message (the runtime fallbacks)."""
    if message not in _NOTED:
        _NOTED.add(message)
        print(f"metricnet-data: note: {message}", file=sys.stderr, flush=True)


def float16_ulps(a, b, floor: float = ULP_FLOOR) -> np.ndarray:
    """Per value, how many float16 ulps apart ``a`` and ``b`` are once both are rounded to float16; the ulp is
    that of the larger magnitude, or of ``floor`` when both are smaller (near zero a float16 ulp shrinks to 2^-24,
    far below any kernel's rounding). 0 where the float16 values are equal."""
    a16 = np.asarray(a, dtype=np.float32).astype(np.float16)
    b16 = np.asarray(b, dtype=np.float32).astype(np.float16)
    if a16.shape != b16.shape:
        raise ValueError(f"float16_ulps: shapes {a16.shape} and {b16.shape} differ")
    mag = np.maximum(np.maximum(np.abs(a16), np.abs(b16)), np.float16(floor))
    ulp = np.spacing(mag).astype(np.float32)
    return np.abs(a16.astype(np.float32) - b16.astype(np.float32)) / ulp


def available_threads() -> int:
    """The cores this process may run on (its CPU affinity), at most MAX_THREADS."""
    try:
        n = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        n = os.cpu_count() or 1
    return max(1, min(MAX_THREADS, n))


def export_onnx(module: torch.nn.Module, example: torch.Tensor) -> bytes:
    """``module`` (eval mode, one float32 NCHW input) as an ONNX graph in memory, the batch axis dynamic."""
    import io
    import warnings

    buf = io.BytesIO()
    with warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore")  # the exporter's deprecation and constant-folding notes
        torch.onnx.export(module, (example,), buf, dynamo=False, input_names=["x"], output_names=["y"],
                          dynamic_axes={"x": {0: "batch"}, "y": {0: "batch"}}, opset_version=17,
                          do_constant_folding=True)
    return buf.getvalue()


class TorchRuntime:
    """The eager module, traced per signature, one frame at a time on one intra-op thread (the kernels and so the
    bits of oneDNN depend on the batch and the thread count: one frame on one thread is the closed loop's case)."""

    name = "torch"
    concurrent = False  # torch's thread count is global to the process: one caller at a time

    def __init__(self, module: torch.nn.Module, traced: bool = True):
        from ..tracing import TracedPerSignature

        self.module = module.eval()
        self._fn = TracedPerSignature(self.module) if traced else self.module

    @torch.no_grad()
    def run(self, x: np.ndarray) -> np.ndarray:
        threads = torch.get_num_threads()
        if threads != 1:
            torch.set_num_threads(1)
        try:
            t = torch.from_numpy(np.ascontiguousarray(x, dtype=np.float32))
            return np.concatenate([self._fn(t[i:i + 1]).numpy() for i in range(len(t))]) if len(t) else \
                self.module(t).numpy()
        finally:
            if threads != 1:
                torch.set_num_threads(threads)


class OnnxRuntime:
    """An ONNX Runtime CPU session on one intra-op thread; ``run`` may be called from several threads at once."""

    name = "onnxruntime"
    concurrent = True

    def __init__(self, module: torch.nn.Module, example: torch.Tensor, onnx_bytes: bytes | None = None):
        import onnxruntime as ort

        so = ort.SessionOptions()
        so.intra_op_num_threads = 1  # parallelism comes from concurrent calls (map_ordered), never inside one
        so.inter_op_num_threads = 1
        so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        so.log_severity_level = 3
        self.session = ort.InferenceSession(onnx_bytes or export_onnx(module, example), so,
                                            providers=["CPUExecutionProvider"])
        self._input = self.session.get_inputs()[0].name

    def run(self, x: np.ndarray) -> np.ndarray:
        return self.session.run(None, {self._input: np.ascontiguousarray(x, dtype=np.float32)})[0]


class OpenVinoRuntime:
    """The ONNX graph compiled by OpenVINO for the CPU, float32 (no bf16 down-cast), one thread, one infer request
    per calling thread."""

    name = "openvino"
    concurrent = True

    def __init__(self, module: torch.nn.Module, example: torch.Tensor, onnx_bytes: bytes | None = None):
        import openvino as ov

        core = ov.Core()
        model = core.read_model(onnx_bytes or export_onnx(module, example))
        self.compiled = core.compile_model(model, "CPU", {"INFERENCE_NUM_THREADS": 1, "NUM_STREAMS": 1,
                                                          "INFERENCE_PRECISION_HINT": "f32",
                                                          "PERFORMANCE_HINT": "LATENCY"})
        self._local = threading.local()

    def run(self, x: np.ndarray) -> np.ndarray:
        req = getattr(self._local, "req", None)
        if req is None:
            req = self._local.req = self.compiled.create_infer_request()
        out = req.infer({0: np.ascontiguousarray(x, dtype=np.float32)})
        return np.array(out[self.compiled.output(0)], dtype=np.float32, copy=True)


def probe_frames(input_shape: tuple[int, int], n: int = 2) -> np.ndarray:
    """Fixed float32 (n, 3, H, W) inputs in Lite0's normalised range: uniform noise and a smooth gradient."""
    h, w = input_shape
    rng = np.random.default_rng(20240531)
    noise = rng.integers(0, 256, (max(1, n - 1), 3, h, w)).astype(np.float32)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    grad = np.stack([255 * xx / max(1, w - 1), 255 * yy / max(1, h - 1), 255 * (xx + yy) / max(1, w + h - 2)])
    x = np.concatenate([noise, grad[None]])[:n]
    return (x - 127.0) / 128.0


def _build(name: str, module, example, onnx_bytes):
    if name == "torch":
        return TorchRuntime(module)
    if name == "onnxruntime":
        return OnnxRuntime(module, example, onnx_bytes)
    if name == "openvino":
        return OpenVinoRuntime(module, example, onnx_bytes)
    raise ValueError(f"encoder runtime {name!r}: use one of auto, {', '.join(PREFERENCE)}")


def requested_runtime() -> str:
    """``METRICNET_ENCODER_RUNTIME`` (``auto`` when unset); ValueError names the choices."""
    v = os.environ.get(RUNTIME_ENV, "auto").strip().lower() or "auto"
    if v != "auto" and v not in PREFERENCE:
        raise ValueError(f"{RUNTIME_ENV}={v!r}: use one of auto, {', '.join(PREFERENCE)}")
    return v


_MADE: dict = {}
_MADE_LOCK = threading.Lock()


def shared_runtime(key: tuple, module: torch.nn.Module, input_shape: tuple[int, int]):
    """``make_runtime`` once per process for ``key`` (the weights' digest, the layer, the input size): the plain and
    the mirrored encoder of a spec, and every handle of one checkpoint, share one exported graph."""
    full = (tuple(key), tuple(int(v) for v in input_shape), requested_runtime())
    with _MADE_LOCK:
        rt = _MADE.get(full)
        if rt is None:
            if len(_MADE) >= 8:
                _MADE.clear()
            rt = _MADE[full] = make_runtime(module, input_shape)
        return rt


def make_runtime(module: torch.nn.Module, input_shape: tuple[int, int], name: str | None = None,
                 check: bool = True):
    """The runtime for the frozen ``module`` at (H, W) inputs: ``name`` (default: ``METRICNET_ENCODER_RUNTIME``,
    ``auto``) or, for ``auto``, the first of PREFERENCE that is installed and, with ``check``, within the
    tolerance of eager on probe frames. A named runtime that is missing or fails falls back the same way, with a
    one-line note; ``torch`` always works."""
    want = name or requested_runtime()
    if want != "auto" and want not in PREFERENCE:
        raise ValueError(f"encoder runtime {want!r}: use one of auto, {', '.join(PREFERENCE)}")
    order = list(PREFERENCE) if want == "auto" else [want] + [p for p in PREFERENCE if p != want]
    installed = [c for c in order if c == "torch" or _installed(c)]
    first = order[0]
    if first not in installed:
        note_once(f"{first} is not installed: the frozen encoder runs in {installed[0]} "
                  f"(`pip install {first}` for about 5x the frames/s)")
    module = module.eval()
    h, w = input_shape
    example = torch.zeros(1, 3, int(h), int(w))
    onnx_bytes = None
    reference = None
    for i, cand in enumerate(installed):
        if cand == "torch":
            return TorchRuntime(module)
        then = installed[i + 1]
        try:
            if onnx_bytes is None:
                onnx_bytes = export_onnx(module, example)
            rt = _build(cand, module, example, onnx_bytes)
            if check:
                probe = probe_frames((h, w))
                if reference is None:
                    reference = TorchRuntime(module, traced=False).run(probe)
                ulps = float(float16_ulps(rt.run(probe), reference).max())
                if ulps > TOLERANCE_ULPS:
                    note_once(f"{cand} differs from torch eager by {ulps:.1f} float16 ulps on the probe frames "
                              f"(tolerance {TOLERANCE_ULPS:g}): the frozen encoder runs in {then}")
                    continue
            return rt
        except Exception as e:  # noqa: BLE001 - any export or runtime failure: the next runtime
            note_once(f"{cand} could not run the frozen encoder ({type(e).__name__}: {str(e)[:160]}): it runs in "
                      f"{then}")
    return TorchRuntime(module)


def _installed(package: str) -> bool:
    import importlib.util

    try:
        return importlib.util.find_spec(package) is not None
    except (ImportError, ValueError):
        return False


def map_ordered(fn: Callable, items: Iterable, threads: int) -> Iterator:
    """``fn(item)`` for each item, on ``threads`` threads, yielded in the items' order; at most ``2 * threads``
    items are taken from the iterable ahead of the results (bounded memory whatever its length). The first
    exception raised by ``fn`` propagates (in order) once the items before it are yielded."""
    threads = max(1, int(threads))
    if threads == 1:
        for it in items:
            yield fn(it)
        return
    with ThreadPoolExecutor(threads, thread_name_prefix="encoder") as pool:
        pending: deque = deque()
        try:
            for it in items:
                pending.append(pool.submit(fn, it))
                if len(pending) >= 2 * threads:
                    yield pending.popleft().result()
            while pending:
                yield pending.popleft().result()
        finally:
            for f in pending:
                f.cancel()
