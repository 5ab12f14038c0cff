"""Loader throughput: our format-v1 loaders against a naive GNM-folder loader on the same data and cores.

Builds a RECON-like dataset (640x480 JPEG frames, strides 1-5) with the test fixture factory, exports it to the
GNM layout (one JPEG file per frame plus traj_data.pkl), then times, for MetricNet samples and policy samples
(4 context frames + goal), the same sample indices (a seeded random permutation, as training draws them):

- ours: ``MetricNetDataset`` / ``PolicyDataset`` (HDF5 shards, reduced-resolution JPEG decode), returning uint8
  images that ``train`` normalises on the device (``--float-images``: normalised float32 on the CPU instead);
- naive: the way the community's NoMaD/ViNT code loads the GNM layout: PIL opens each frame's file, decodes it
  in full, crops to 4:3 and resizes with PIL (bicubic), converts to a [0, 1] tensor; trajectory poses
  come from traj_data.pkl (read once per trajectory per worker, as their trajectory cache does).

Both go through a torch DataLoader (batch 32) with 0 and 2 workers, in interleaved repeats (best kept). Prints
samples/s and CPU time per sample (main process + workers: robust to other load on a shared machine), their
ratios, and the peak RSS (VmHWM) and private memory of the loader workers. It prints numbers; asserts nothing.

    python benchmarks/loader.py [--trajectories 8 --frames 250 --samples 512 --workdir DIR --keep]
"""

from __future__ import annotations

import argparse
import os
import pickle
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from PIL import Image
from torch.utils.data import DataLoader, Dataset, Subset

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))  # the dataset factory the tests use

from dataset_factory import make_dataset  # noqa: E402

from metricnet_data.core.geometry import to_local  # noqa: E402
from metricnet_data.core.labels import deltas  # noqa: E402
from metricnet_data.core.normalization import to_unit_range  # noqa: E402
from metricnet_data.training.datasets import MetricNetDataset, PolicyDataset  # noqa: E402
from metricnet_data.models.preprocess import IMAGENET_MEAN, IMAGENET_STD, normalise_on_device  # noqa: E402

BATCH = 32


# ---- the GNM export ------------------------------------------------------------------------------------------
def export(root: Path, dest: Path) -> str:
    try:
        from metricnet_data.store.export_gnm import export_gnm
    except ImportError:
        export_gnm = None
    if export_gnm is not None:
        export_gnm(root, dest)
        return "metricnet_data.store.export_gnm"
    # fallback: the layout of specs/datasets.md written here
    import h5py

    from metricnet_data.store.shard_reader import read_poses

    for shard in sorted((root / "shards").glob("*.h5")):
        with h5py.File(shard, "r") as f:
            for tp in read_poses(shard):
                tdir = dest / tp.attrs["dataset"] / tp.traj_id
                tdir.mkdir(parents=True, exist_ok=True)
                images = f["trajectories"][tp.traj_id]["images"]
                for i in range(tp.num_frames):
                    (tdir / f"{i}.jpg").write_bytes(images[i].tobytes())
                with open(tdir / "traj_data.pkl", "wb") as fh:
                    pickle.dump({"position": tp.position, "yaw": tp.yaw}, fh)
    return "benchmark fallback writer"


# ---- the naive loaders ---------------------------------------------------------------------------------------
_MEAN = torch.tensor(IMAGENET_MEAN).view(3, 1, 1)
_STD = torch.tensor(IMAGENET_STD).view(3, 1, 1)


def naive_image(path: Path, size: int) -> torch.Tensor:
    """PIL open + full decode, 4:3 centre crop, PIL resize (bicubic), to a [0, 1] tensor (ToTensor). Like NoMaD,
    the ImageNet normalisation is left to the training step (on the GPU), which favours this loader."""
    img = Image.open(path)
    w, h = img.size
    if w * 3 > h * 4:
        cw, ch = int(h * 4 / 3), h
    else:
        cw, ch = w, int(w * 3 / 4)
    x0, y0 = (w - cw) // 2, (h - ch) // 2
    img = img.crop((x0, y0, x0 + cw, y0 + ch)).resize((size, size), Image.BICUBIC)
    return torch.from_numpy(np.array(img.convert("RGB"), dtype=np.uint8)).permute(2, 0, 1).contiguous().float() / 255.0


class NaiveGNM(Dataset):
    """Reads the GNM folder: one file per frame, poses from traj_data.pkl. ``plans`` fix which frames (the same
    choice our loader makes, so both produce the same samples)."""

    def __init__(self, folder: Path, plans: list[dict], kind: str, size: int, action_stats=None):
        self.folder, self.plans, self.kind, self.size = folder, plans, kind, size
        self.action_stats = action_stats
        self._trajectories: dict[str, dict] = {}

    def __len__(self):
        return len(self.plans)

    def _traj(self, name: str) -> dict:
        if name not in self._trajectories:
            with open(self.folder / name / "traj_data.pkl", "rb") as f:
                self._trajectories[name] = pickle.load(f)
        return self._trajectories[name]

    def __getitem__(self, i):
        p = self.plans[i]
        data = self._traj(p["traj"])
        pos, yaw = np.asarray(data["position"]), np.asarray(data["yaw"]).reshape(-1)
        t, s = p["t"], p["stride"]
        path = pos[t + s * np.arange(0, 9)]
        phi = float(np.linalg.norm(np.diff(path, axis=0), axis=1).mean())
        wp = to_local(pos[t + s * np.arange(1, 9)], pos[t], float(yaw[t])) / phi
        out = {"waypoints": torch.from_numpy(wp.astype(np.float32)), "phi": torch.tensor(phi, dtype=torch.float32)}
        if self.kind == "metricnet":
            out["image"] = naive_image(self.folder / p["traj"] / f"{t}.jpg", self.size)
            return out
        frames = [naive_image(self.folder / p["traj"] / f"{f}.jpg", self.size) for f in p["context"]]
        out["obs"] = torch.cat(frames, 0)
        out["goal"] = naive_image(self.folder / p["goal_traj"] / f"{p['goal_frame']}.jpg", self.size)
        out["actions"] = torch.from_numpy(to_unit_range(deltas(wp), self.action_stats).astype(np.float32))
        out["distance"] = torch.tensor(p["distance"])
        return out


# ---- measurement ---------------------------------------------------------------------------------------------
def _memory(pid: int) -> tuple[float, float]:
    """(peak RSS, current private memory) of a process, MiB."""
    hwm = priv = 0.0
    try:
        for line in open(f"/proc/{pid}/status"):
            if line.startswith("VmHWM:"):
                hwm = int(line.split()[1]) / 1024
        for line in open(f"/proc/{pid}/smaps_rollup"):
            if line.startswith(("Private_Clean:", "Private_Dirty:")):
                priv += int(line.split()[1]) / 1024
    except OSError:
        pass
    return hwm, priv


def _cpu_seconds(pid: int) -> float:
    """User + system CPU time of a process (all its threads), seconds."""
    try:
        fields = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except OSError:
        return 0.0


def measure(ds, indices, workers: int) -> dict:
    """samples/s (wall), CPU ms per sample (main process + workers) and memory of one DataLoader pass."""
    loader = DataLoader(Subset(ds, indices), batch_size=BATCH, num_workers=workers, shuffle=False)
    it = iter(loader)
    n_batches = len(loader)
    next(it)  # warm-up batch (worker start, file opens) is not timed
    pids = [w.pid for w in getattr(it, "_workers", [])] if workers else []
    cpu0 = time.process_time() + sum(_cpu_seconds(p) for p in pids)
    t0 = time.perf_counter()
    n = 0
    for b in range(n_batches - 1):
        batch = next(it)
        n += len(next(iter(batch.values())))
    dt = time.perf_counter() - t0
    # workers prefetch up to 2 batches each beyond the last one received: count their CPU as well
    cpu = time.process_time() + sum(_cpu_seconds(p) for p in pids) - cpu0
    mem = [_memory(p) for p in pids] if workers else [_memory(os.getpid())]
    del it
    return {"rate": n / dt, "cpu_ms": 1e3 * cpu / n, "hwm": max(m[0] for m in mem), "private": max(m[1] for m in mem)}


def best(runs: list[dict]) -> dict:
    """Best of repeated runs: the least disturbed by other load on the machine."""
    return {"rate": max(r["rate"] for r in runs), "cpu_ms": min(r["cpu_ms"] for r in runs),
            "hwm": max(r["hwm"] for r in runs), "private": max(r["private"] for r in runs)}


def per_frame(gnm: Path, n: int = 100, repeats: int = 3) -> dict:
    """Per-frame preprocessing cost, ours vs naive, timed frame by frame in alternation (robust to other load)."""
    from metricnet_data.models.preprocess import load_frame

    paths = sorted((gnm).glob("*/*/*.jpg"))[:n]
    acc: dict[str, float] = {}
    for _ in range(repeats):
        for p in paths:
            for size in (224, 96):
                t0 = time.perf_counter()
                load_frame(p.read_bytes(), size)
                t1 = time.perf_counter()
                naive_image(p, size)
                t2 = time.perf_counter()
                acc[f"ours{size}"] = acc.get(f"ours{size}", 0.0) + t1 - t0
                acc[f"naive{size}"] = acc.get(f"naive{size}", 0.0) + t2 - t1
    return {k: 1e3 * v / (len(paths) * repeats) for k, v in acc.items()}


def plans_for(ours, kind: str, indices) -> list[dict]:
    out = []
    for i in indices:
        k, t, s, _ = ours.segment(int(i))
        name = f"{ours.manifests[0]['name']}/{ours.traj_id(k)}"
        if kind == "metricnet":
            out.append({"traj": name, "t": t, "stride": s})
        else:
            p = ours.plan(int(i))
            out.append({"traj": name, "t": t, "stride": s, "context": list(p.context_frames),
                        "goal_traj": f"{ours.manifests[0]['name']}/{p.goal_traj_id}", "goal_frame": p.goal_frame,
                        "distance": p.distance})
    return out


def check_same(ours, naive, n=8) -> tuple[float, float]:
    """Largest waypoint difference and mean absolute image difference (normalised units) between loaders."""
    wmax = imax = 0.0
    for j in range(n):
        a, b = ours[j], naive[j]
        wmax = max(wmax, float((a["waypoints"] - b["waypoints"]).abs().max()))
        key = "image" if "image" in b else "obs"
        if a[key].dtype == torch.uint8:  # uint8_images: the trainer normalises on the device
            a = dict(a, **{key: normalise_on_device(a[key][None])[0]})
        nb = (b[key].view(-1, 3, *b[key].shape[-2:]) - _MEAN) / _STD  # the naive loader leaves this to the GPU
        imax = max(imax, float((a[key] - nb.view_as(a[key])).abs().mean()))
    return wmax, imax


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--trajectories", type=int, default=8)
    ap.add_argument("--frames", type=int, default=250)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--quality", type=int, default=90, help="JPEG quality of the generated frames")
    ap.add_argument("--noise", type=float, default=8.0, help="grain of the generated frames (detail, JPEG size)")
    ap.add_argument("--samples", type=int, default=384, help="samples timed per run")
    ap.add_argument("--repeats", type=int, default=2, help="interleaved repeats; the best is reported")
    ap.add_argument("--workers", type=int, nargs="+", default=[0, 2])
    ap.add_argument("--kinds", nargs="+", default=["metricnet", "policy"])
    ap.add_argument("--workdir", type=Path, default=None, help="where to build (default: a temporary folder)")
    ap.add_argument("--keep", action="store_true", help="keep the built data (reused by the next run)")
    ap.add_argument("--float-images", action="store_true",
                    help="our loaders normalise on the CPU (float32 images) instead of returning uint8 images that "
                         "the trainer normalises on the device (what `train` uses)")
    ap.add_argument("--torch-threads", type=int, default=1,
                    help="intra-op threads of the main process (DataLoader workers always use 1); with more, a "
                         "busy machine makes torch's batch collation spin and slows every loader alike")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.torch_threads)
    work = args.workdir or Path(tempfile.mkdtemp(prefix="loader-bench-"))
    root, gnm = work / "recon_like", work / "gnm"
    t0 = time.perf_counter()
    if not (root / "manifest.json").exists():
        make_dataset(root, n_traj=args.trajectories, frames=args.frames, image_size=(args.width, args.height),
                     name="recon_like", strides=(1, 2, 3, 4, 5), sources_per_shard=1, noise=args.noise, jpeg_quality=args.quality,
                     workers=min(2, os.cpu_count() or 1))
    if not gnm.exists():
        how = export(root, gnm)
    else:
        how = "reused"
    jpgs = list((gnm / "recon_like").glob("*/*.jpg"))
    print(f"data: {args.trajectories} trajectories x {args.frames} frames of {args.width}x{args.height} JPEG "
          f"(mean {np.mean([p.stat().st_size for p in jpgs[:200]]) / 1024:.0f} KiB), built in "
          f"{time.perf_counter() - t0:.0f} s; shards {sum(p.stat().st_size for p in (root / 'shards').glob('*.h5')) / 2**20:.0f} MiB; "
          f"GNM export: {how}")
    print(f"cores: {os.cpu_count()}, torch threads {torch.get_num_threads()}, batch {BATCH}, "
          f"{args.samples} samples per run (random order, warm page cache for both)")
    pf = per_frame(gnm)
    print("per frame (file/shard bytes -> tensor, alternating frame by frame): "
          + ", ".join(f"{s}x{s}: ours {pf[f'ours{s}']:.2f} ms, naive {pf[f'naive{s}']:.2f} ms "
                      f"({pf[f'naive{s}'] / pf[f'ours{s}']:.1f}x)" for s in (224, 96)))
    rows = []
    for kind in args.kinds:
        cls = MetricNetDataset if kind == "metricnet" else PolicyDataset
        ours = cls([str(root)], uint8_images=not args.float_images)
        size = ours.image_size
        rng = np.random.default_rng(0)
        indices = rng.permutation(len(ours))[: args.samples + BATCH].tolist()
        naive = NaiveGNM(gnm, plans_for(ours, kind, indices), kind, size,
                         getattr(ours, "action_stats", None))
        wdiff, idiff = check_same(Subset(ours, indices), naive)
        print(f"\n{kind}: {len(ours)} segments, image {size}x{size}; same samples: waypoints differ by <= {wdiff:.1e}, "
              f"images by {idiff:.3f} (mean |diff|, normalised units: interpolation, reduced decode)")
        per = ours.memory_bytes() / len(ours)
        print(f"  index + poses held: {ours.memory_bytes() / 2**20:.2f} MiB ({per:.0f} B per segment, shared with "
              f"forked workers; 1.5 M segments would hold {per * 1.5e6 / 2**20:.0f} MiB)")
        for w in args.workers:
            ra, rb = [], []
            for _ in range(args.repeats):  # interleaved, so a burst of other load hits both loaders
                ra.append(measure(ours, indices, w))
                rb.append(measure(naive, list(range(len(indices))), w))
            a, b = best(ra), best(rb)
            rows.append((kind, w, a, b))
            print(f"  workers={w}: ours {a['rate']:6.1f} samples/s, {a['cpu_ms']:5.2f} CPU ms/sample | naive GNM "
                  f"{b['rate']:6.1f} samples/s, {b['cpu_ms']:5.2f} CPU ms/sample | ratio {a['rate'] / b['rate']:.1f}x "
                  f"(CPU {b['cpu_ms'] / a['cpu_ms']:.1f}x)")
            print(f"             peak RSS per {'worker' if w else 'process'}: ours {a['hwm']:.0f} MiB (private "
                  f"{a['private']:.0f}), naive {b['hwm']:.0f} MiB (private {b['private']:.0f})")
    print("\nsummary (target: ratio >= 3x for both kinds; loader worker peak memory < 500 MB)")
    print(f"  load average at the end: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores "
          "(wall-clock ratios suffer from other load; CPU time per sample much less)")
    for kind, w, a, b in rows:
        print(f"  {kind:9s} workers={w}: {a['rate'] / b['rate']:.1f}x samples/s ({a['rate']:.0f} vs {b['rate']:.0f}), "
              f"{b['cpu_ms'] / a['cpu_ms']:.1f}x CPU per sample ({a['cpu_ms']:.2f} vs {b['cpu_ms']:.2f} ms), "
              f"peak RSS {a['hwm']:.0f} MiB per {'worker' if w else 'process'}")
    if not args.keep and args.workdir is None:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
