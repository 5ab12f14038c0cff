"""The frozen Lite0 encoder in each inference runtime: frames/s at 128x96 and the distance to torch eager.

Runtimes: torch eager one frame at a time (what the cache did before it had a runtime), eager batched, traced
(``models.tracing``), ``torch.compile`` (inductor; minutes of compilation, ``--no-compile`` skips it), ONNX Runtime
and OpenVINO (each skipped with a note when not installed). Each is measured

- on 1 thread (one caller, one intra-op thread),
- on N threads as the cache build uses them: N callers at once, each on one intra-op thread (torch's thread
  count is global to a process, so the torch rows use N spawned processes instead),
- on N intra-op threads with one caller,

and compared with eager on natural frames (scikit-image's photographs, cropped and resized as the cache does) and
noise: the largest distance in float16 ulps per value (``runtime.float16_ulps``: the ulp of the larger value,
at least that of 1/4), the largest absolute difference, and whether a frame's output depends on the batch.
Then the cache build end to end (``build_cache``: decode, crop, resize, encode, write) on a made dataset, with the
runtime the package picks against the torch fallback one frame at a time on 1 and on N worker processes.

Prints numbers; asserts nothing. Timings on shared cores vary; the ratios are measured in one run.

    python benchmarks/encoder_runtimes.py [--layer trunk] [--threads 2] [--seconds 3] [--no-compile]
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import shutil
import sys
import tempfile
import threading
import time
import warnings
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from metricnet_data.models.encoders import runtime as rt  # noqa: E402
from metricnet_data.models.encoders.frame_encoder import FrameEncoder, _Trunk  # noqa: E402

W, H = 128, 96
BATCH = 32


def natural_frames(n: int) -> np.ndarray:
    """uint8 (n, 3, H, W): crops of scikit-image's photographs (the cache's crop and resize), then noise."""
    import cv2

    from metricnet_data.models.preprocess import crop_box

    pics = []
    try:
        from skimage import data

        for name in ("astronaut", "coffee", "chelsea", "rocket", "immunohistochemistry", "hubble_deep_field"):
            try:
                im = getattr(data, name)()
            except Exception:  # noqa: BLE001 - a sample that needs a download
                continue
            if im.ndim == 3 and im.shape[2] == 3:
                pics.append(np.ascontiguousarray(im[..., :3]))
    except ImportError:
        pass
    rng = np.random.default_rng(0)
    out = []
    for i in range(n):
        if pics and i % 4 != 3:
            im = pics[i % len(pics)]
            s = rng.uniform(0.4, 1.0)
            h, w = int(im.shape[0] * s), int(im.shape[1] * s)
            y, x = rng.integers(0, im.shape[0] - h + 1), rng.integers(0, im.shape[1] - w + 1)
            im = im[y:y + h, x:x + w]
            x0, y0, cw, ch = crop_box(im.shape[1], im.shape[0])
            im = cv2.resize(np.ascontiguousarray(im[y0:y0 + ch, x0:x0 + cw]), (W, H), interpolation=cv2.INTER_AREA)
        else:
            im = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
        out.append(im.transpose(2, 0, 1))
    return np.stack(out)


def normalise(u8: np.ndarray) -> np.ndarray:
    return (u8.astype(np.float32) - np.float32(127.0)) / np.float32(128.0)


def rate(fn, x: np.ndarray, batch: int, seconds: float) -> float:
    fn(x[:batch])  # warm-up (and compilation)
    n, i, t = 0, 0, time.perf_counter()
    while time.perf_counter() - t < seconds:
        j = (i * batch) % (len(x) - batch + 1)
        fn(x[j:j + batch])
        n += batch
        i += 1
    return n / (time.perf_counter() - t)


def rate_threads(fn, x: np.ndarray, batch: int, seconds: float, threads: int) -> float:
    fn(x[:batch])
    counts = [0] * threads
    stop = time.perf_counter() + seconds

    def loop(k):
        i = k
        while time.perf_counter() < stop:
            j = (i * batch) % (len(x) - batch + 1)
            fn(x[j:j + batch])
            counts[k] += batch
            i += threads

    t = time.perf_counter()
    ts = [threading.Thread(target=loop, args=(k,)) for k in range(threads)]
    for th in ts:
        th.start()
    for th in ts:
        th.join()
    return sum(counts) / (time.perf_counter() - t)


def _torch_proc(args):
    layer, mode, batch, seconds, start = args
    torch.set_num_threads(1)
    m = _module(layer)
    fn = _torch_fn(m, mode)
    x = normalise(natural_frames(64))
    while time.time() < start:  # every process starts its timing together
        time.sleep(0.001)
    return rate(fn, x, batch, seconds) if mode != "compile" else 0.0


def rate_procs(layer: str, mode: str, batch: int, seconds: float, procs: int) -> float:
    start = time.time() + 25.0  # time for the processes to load the weights (and trace) before the clock starts
    with mp.get_context("spawn").Pool(procs) as pool:
        return sum(pool.map(_torch_proc, [(layer, mode, batch, seconds, start)] * procs))


def _module(layer: str) -> torch.nn.Module:
    from metricnet_data.models.encoders.lite0 import load_lite0

    net, _ = load_lite0()
    return _Trunk(net, layer).eval()


def _torch_fn(m: torch.nn.Module, mode: str):
    if mode == "traced":
        r = rt.TorchRuntime(m, traced=True)
        return r.run
    if mode == "compile":
        c = torch.compile(m, dynamic=False)

        @torch.no_grad()
        def run(x):
            return c(torch.from_numpy(x)).numpy()

        return run

    @torch.no_grad()
    def eager(x):
        return m(torch.from_numpy(np.ascontiguousarray(x))).numpy()

    return eager


def distances(fn, x: np.ndarray, ref: np.ndarray, batch: int) -> tuple[float, float, bool]:
    """(max float16 ulps to eager, max |difference|, whether frame-at-a-time equals batched bit for bit)."""
    one = np.concatenate([fn(x[i:i + 1]) for i in range(len(x))])
    many = np.concatenate([fn(x[i:i + batch]) for i in range(0, len(x), batch)])
    return (float(rt.float16_ulps(one, ref).max()), float(np.abs(one - ref).max()), bool(np.array_equal(one, many)))


def cache_build(threads: int) -> list[tuple[str, float]]:
    from dataset_factory import make_dataset

    from metricnet_data.training.features import build_cache

    work = Path(tempfile.mkdtemp(prefix="mnd-enc-"))
    rows = []
    try:
        root = make_dataset(work / "ds", n_traj=8, frames=120, image_size=(W, H), strides=(1,))
        n = 8 * 120
        for label, env, workers in (("torch, one frame at a time, 1 process", "torch", 1),
                                    (f"torch, one frame at a time, {threads} worker processes", "torch", threads),
                                    ("runtime (auto), threads on every core, 1 process", "auto", 1)):
            os.environ[rt.RUNTIME_ENV] = env
            enc = FrameEncoder("lite0", (W, H))
            shutil.rmtree(root / "features", ignore_errors=True)
            t = time.perf_counter()
            build_cache(root, enc, progress=False, workers=workers)
            dt = time.perf_counter() - t
            rows.append((f"{label} [{enc.runtime.name}]", n / dt))
        os.environ.pop(rt.RUNTIME_ENV, None)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--layer", default="trunk", choices=["trunk", "stride16", "stage6"])
    ap.add_argument("--threads", type=int, default=2, help="threads / processes for the parallel columns")
    ap.add_argument("--seconds", type=float, default=3.0, help="timing window per cell")
    ap.add_argument("--frames", type=int, default=64, help="frames for the distance to eager")
    ap.add_argument("--no-compile", action="store_true", help="skip torch.compile (minutes of compilation)")
    ap.add_argument("--no-cache-build", action="store_true", help="skip the end-to-end cache build")
    a = ap.parse_args()
    warnings.simplefilter("ignore")
    torch.set_num_threads(1)
    n_thr = max(2, a.threads)
    m = _module(a.layer)
    u8 = natural_frames(max(a.frames, BATCH))
    x = normalise(u8)
    ref = _torch_fn(m, "eager")  # eager, one frame at a time: the reference of every distance
    ref_out = np.concatenate([ref(x[i:i + 1]) for i in range(len(x))])
    print(f"Lite0 {a.layer} at {W}x{H}: {len(x)} frames (photographs and noise), largest |value| "
          f"{np.abs(ref_out).max():.3f}, float16 step there {float(np.spacing(np.float16(np.abs(ref_out).max()))):.2e}")
    print(f"{'runtime':34s} {'1 thr':>8s} {f'{n_thr} callers':>11s} {f'{n_thr} intra':>9s}   "
          f"{'ulps':>5s} {'max|d|':>9s} {'batch-invariant':>15s}")
    onnx_bytes = rt.export_onnx(m, torch.zeros(1, 3, H, W))
    rows = []
    base = None
    for name, batch in (("torch eager", 1), ("torch eager", BATCH), ("torch traced", 1), ("torch.compile", BATCH),
                        ("onnxruntime", 1), ("onnxruntime", BATCH), ("openvino", 1), ("openvino", BATCH)):
        label = f"{name}, batch {batch}"
        if name == "torch.compile" and a.no_compile:
            continue
        try:
            if name.startswith("torch"):
                mode = {"torch eager": "eager", "torch traced": "traced", "torch.compile": "compile"}[name]
                fn = _torch_fn(m, mode)
                one = rate(fn, x, batch, a.seconds)
                par = rate_procs(a.layer, mode, batch, a.seconds, n_thr) if mode != "compile" else float("nan")
                torch.set_num_threads(n_thr)
                intra = rate(fn, x, batch, a.seconds)
                torch.set_num_threads(1)
            else:
                if not rt._installed(name):
                    print(f"{label:34s} not installed (`pip install {name}`)")
                    continue
                r = rt.OnnxRuntime(m, None, onnx_bytes) if name == "onnxruntime" else rt.OpenVinoRuntime(m, None,
                                                                                                      onnx_bytes)
                fn = r.run
                one = rate(fn, x, batch, a.seconds)
                par = rate_threads(fn, x, batch, a.seconds, n_thr)
                intra_r = _intra(name, m, onnx_bytes, n_thr)
                intra = rate(intra_r.run, x, batch, a.seconds)
            ulps, dmax, inv = distances(fn, x, ref_out, BATCH)
        except Exception as e:  # noqa: BLE001 - a runtime that does not run here: say so, go on
            print(f"{label:34s} failed: {type(e).__name__}: {str(e)[:100]}")
            continue
        if base is None:
            base = one
        rows.append((label, one))
        print(f"{label:34s} {one:8.0f} {par:11.0f} {intra:9.0f}   {ulps:5.1f} {dmax:9.2e} {str(inv):>15s}")
    if base:
        print("ratio to torch eager one frame at a time on 1 thread: "
              + ", ".join(f"{lab} {r / base:.1f}x" for lab, r in rows[1:]))
    print(f"tolerance: {rt.TOLERANCE_ULPS:g} float16 ulp per value (runtime.float16_ulps, floor 1/4)")
    if not a.no_cache_build:
        print(f"cache build end to end (decode + crop + resize + encode + write, Lite0 trunk at {W}x{H}, 960 frames):")
        rows = cache_build(n_thr)
        for label, r in rows:
            print(f"  {label:66s} {r:7.0f} frames/s")
        print(f"  ratio of the runtime build to the torch build on {n_thr} workers: {rows[2][1] / rows[1][1]:.1f}x, "
              f"to 1 process: {rows[2][1] / rows[0][1]:.1f}x")


def _intra(name: str, m, onnx_bytes: bytes, threads: int):
    """The runtime on ``threads`` intra-op threads with one caller."""
    if name == "onnxruntime":
        import onnxruntime as ort

        so = ort.SessionOptions()
        so.intra_op_num_threads = threads
        so.inter_op_num_threads = 1
        so.log_severity_level = 3
        sess = ort.InferenceSession(onnx_bytes, so, providers=["CPUExecutionProvider"])

        class R:
            def run(self, x):
                return sess.run(None, {"x": x})[0]

        return R()
    import openvino as ov

    core = ov.Core()
    cm = core.compile_model(core.read_model(onnx_bytes), "CPU", {"INFERENCE_NUM_THREADS": threads,
                                                                 "INFERENCE_PRECISION_HINT": "f32",
                                                                 "PERFORMANCE_HINT": "LATENCY"})
    req = cm.create_infer_request()

    class R2:
        def run(self, x):
            return np.array(req.infer({0: x})[cm.output(0)])

    return R2()


if __name__ == "__main__":
    main()
