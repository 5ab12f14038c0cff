"""The frozen-encoder feature cache: encode throughput, and training samples/s with the cache against the naive way.

Builds a dataset of 128x96 frames with the test fixture factory, then measures:

- cache build: frames/s through ``build_cache`` (JPEG decode + Lite0 trunk in the encoder's runtime, batched, on
  every core; ``benchmarks/encoder_runtimes.py`` compares the runtimes);
- one frame's encoding (the closed loop's call), trunk and stride-16 layers;
- MetricNet samples/s with cached features (``MetricNetDataset(features=...)``: a memory-mapped read per sample)
  against the naive way of using a frozen encoder: decode the sample's JPEG and run the encoder every time
  (what training without a cache does at every epoch);
- the same for policy samples (4 context frames + goal: 5 frames per sample).

Prints numbers; asserts nothing.

    python benchmarks/features.py [--trajectories 6 --frames 120 --samples 400 --workdir DIR --keep]
    python benchmarks/features.py --against /path/to/other/checkout [--repeat 3 --per-shard 1]
        # only the cache build, this checkout's against another checkout's: each in a fresh process on its own copy
        # of one dataset, alternately, best of --repeat, trunk and stride 16; then whether the caches' bytes agree
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from dataset_factory import make_dataset  # noqa: E402

from metricnet_data.training.datasets import MetricNetDataset, PolicyDataset  # noqa: E402
from metricnet_data.models.encoders.frame_encoder import FrameEncoder  # noqa: E402
from metricnet_data.models.encoders.runtime import available_threads  # noqa: E402
from metricnet_data.training.features import build_cache  # noqa: E402


def _rate(fn, idx) -> float:
    t = time.perf_counter()
    for i in idx:
        fn(int(i))
    return len(idx) / (time.perf_counter() - t)


_TREE_CHILD = r"""
import sys, time
from pathlib import Path
from metricnet_data.models.encoders.frame_encoder import FrameEncoder
from metricnet_data.training.features import build_cache
root, layer = Path(sys.argv[1]), sys.argv[2]
enc = FrameEncoder("lite0", (128, 96), layer=layer)
build_cache(root, enc, progress=False, force=True)
t = time.perf_counter()
build_cache(root, enc, progress=False, force=True)
print(time.perf_counter() - t)
"""


def against(root: Path, work: Path, other: Path, repeat: int) -> None:
    """The cache build (encoder start-up excluded) of this checkout and of ``other``, alternately; caches compared."""
    import hashlib
    import json
    import os
    import subprocess

    trees = {"this checkout": ROOT, "other": Path(other).resolve()}
    copies = {}
    for name in trees:
        copies[name] = work / ("ds-" + name.replace(" ", "-"))
        shutil.copytree(root, copies[name], ignore=shutil.ignore_patterns("features"))
    frames = json.loads((root / "manifest.json").read_text())["totals"]["frames"]
    best: dict = {}
    for r in range(repeat):
        for layer in ("trunk", "stride16"):
            for name, tree in (list(trees.items()) if r % 2 == 0 else list(trees.items())[::-1]):
                out = subprocess.run([sys.executable, "-c", _TREE_CHILD, str(copies[name]), layer], cwd=tree,
                                     env={**os.environ, "PYTHONPATH": str(tree)}, capture_output=True, text=True,
                                     check=True)
                best[(layer, name)] = min(best.get((layer, name), 1e18), float(out.stdout.strip().splitlines()[-1]))
    print(f"cache build, this checkout against {trees['other']}, alternately, best of {repeat}; {frames} frames "
          f"(load average {os.getloadavg()[0]:.1f} at the end)")
    for layer in ("trunk", "stride16"):
        a, b = best[(layer, "this checkout")], best[(layer, "other")]
        print(f"  {layer:<9} this checkout {frames / a:7.0f} frames/s   other {frames / b:7.0f} frames/s   "
              f"this checkout / other x{b / a:.3f}")

    def digests(d):
        return {p.relative_to(d).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
                for p in sorted((d / "features").rglob("*")) if p.is_file() and not p.name.startswith(".")}

    same = digests(copies["this checkout"]) == digests(copies["other"])
    print(f"  the two trees' caches (both layers) are {'byte-identical' if same else 'DIFFERENT'}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trajectories", type=int, default=6)
    ap.add_argument("--frames", type=int, default=120)
    ap.add_argument("--samples", type=int, default=400)
    ap.add_argument("--workdir", type=Path, default=None)
    ap.add_argument("--keep", action="store_true")
    ap.add_argument("--against", type=Path, default=None, metavar="CHECKOUT",
                    help="only compare the cache build with the one in CHECKOUT, alternately")
    ap.add_argument("--repeat", type=int, default=3, help="--against: rounds; the best time of each is kept")
    ap.add_argument("--per-shard", type=int, default=2, help="trajectories per shard of the generated dataset")
    a = ap.parse_args()
    torch.set_num_threads(1)
    work = a.workdir or Path(tempfile.mkdtemp(prefix="mnd-feat-"))
    try:
        root = make_dataset(work / "ds", n_traj=a.trajectories, frames=a.frames, image_size=(128, 96),
                            strides=(1, 2, 3), sources_per_shard=a.per_shard)
        if a.against:
            against(root, work, a.against, a.repeat)
            return
        enc = FrameEncoder("lite0", (128, 96))
        n_frames = a.trajectories * a.frames
        t = time.perf_counter()
        build_cache(root, enc, progress=False)
        dt = time.perf_counter() - t
        print(f"cache build: {n_frames} frames in {dt:.1f} s = {n_frames / dt:.0f} frames/s (Lite0 trunk at 128x96, "
              f"{enc.runtime.name}, {available_threads()} threads)")
        frame = np.random.default_rng(1).integers(0, 256, (96, 128, 3), dtype=np.uint8)
        for layer in ("trunk", "stride16"):
            e = FrameEncoder("lite0", (128, 96), layer=layer)
            e.encode_rgb(frame)  # set-up, not throughput
            r = _rate(lambda i, e=e: e.encode_rgb(frame), np.arange(60))
            print(f"encode one frame ({layer}, {e.runtime.name}, 1 thread): {r:.0f} frames/s")
        rng = np.random.default_rng(0)
        for name, cls, kw, per in (("MetricNet", MetricNetDataset, {}, 1),
                                   ("policy", PolicyDataset, {"context": 4}, 5)):
            cached = cls([root], "all", features=enc.spec, **kw)
            plain = cls([root], "all", image_size=128, uint8_images=True, **kw)
            idx = rng.permutation(len(cached))[: a.samples]
            k_frames = {}

            def naive(i, ds=plain, cached=cached):
                # the frozen encoder without a cache: decode the sample's JPEGs and encode each one, every time
                if isinstance(ds, PolicyDataset):
                    p = ds.plan(i)
                    frames = list(p.context_frames) + [p.goal_frame]
                    jp = ds.jpegs(p.traj, frames)
                else:
                    k, t0, _s, _phi = ds.segment(i)
                    jp = ds.jpegs(k, [t0])
                return [enc.encode_jpeg(b) for b in jp]

            r_cache = _rate(lambda i: cached[i], idx)
            r_naive = _rate(naive, idx[: max(20, a.samples // 8)])
            k_frames[name] = per
            print(f"{name:9s} samples/s: cached {r_cache:8.0f}   decode+encode each sample {r_naive:6.1f}   "
                  f"ratio {r_cache / r_naive:6.0f}x   ({per} frame(s) per sample)")
    finally:
        if not a.keep and a.workdir is None:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
