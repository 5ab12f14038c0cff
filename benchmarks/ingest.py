"""Ingest throughput: our readers (copy JPEGs, stream bags, deserialise only kept messages) against the naive way.

The naive way is what the community's scripts do: load everything, decode every kept frame and re-encode it at
JPEG quality 75, write one JPEG file per frame plus a pickle, one process; for bags also buffer the whole bag in
memory, deserialise every message, and pair images with odometry by sample-and-hold on receive time.

Inputs are generated on the fly in the real formats (RECON-layout HDF5, ROS1 bags written with rosbags' writer)
with 640x480 JPEG frames (~83 kB each). Prints, for each way, the best wall time of N runs, frames/s, MB/s of
input, CPU seconds (process + workers + threads) and frames per CPU second, the speed-ups against the naive way
(OpenCV, a generous baseline; and PIL, as the community's scripts do it), worker scaling, and the peak RSS
(VmHWM) of a fresh process converting one bag 1x and 10x as long. Diagnostic rows show where our time goes:
fsync off; fsync plus the store's sha256 of every source and shard off; and, on the same files, each copied frame
decoded at 1/8 scale (``images.decode_check=true``) instead of only the structural check ingest makes by default.
Compressed bags (bz2 and lz4 chunks) are converted with rosbags' decompression bounded, as ingest always reads
them, and unbounded, to show what the bound costs. Asserts nothing.

    python benchmarks/ingest.py                 # full run (a few minutes on 2 cores)
    python benchmarks/ingest.py --quick         # smaller inputs
    python benchmarks/ingest.py --only recon    # one section: recon, bags, compressed or memory
    python benchmarks/ingest.py --only recon --against /path/to/other/checkout
        # also this checkout's ingest against another checkout's, alternately in fresh processes on the same files,
        # best of --repeat each (before/after figures of a change, both as ratios to the naive PIL way)
"""

from __future__ import annotations

import argparse
import json
import os
import pickle
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import h5py
import numpy as np

W, H = 640, 480
NS = 1_000_000_000
T0 = 1_700_000_000 * NS


# ------------------------------------------------------------------------------------------------ inputs


def natural_frames(k: int = 8, seed: int = 0) -> list[bytes]:
    """k distinct 640x480 JPEGs with image-like statistics (smooth structure + texture), quality 92."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(k):
        base = rng.integers(0, 256, size=(H // 16, W // 16, 3), dtype=np.uint8)
        img = cv2.resize(base, (W, H), interpolation=cv2.INTER_CUBIC)
        img = cv2.add(img, rng.integers(0, 10, size=(H, W, 3), dtype=np.uint8))  # sensor-like noise
        out.append(cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 92])[1].tobytes())
    return out


def make_recon(folder: Path, files: int, frames: int) -> int:
    pool = natural_frames()
    folder.mkdir(parents=True, exist_ok=True)
    total = 0
    for f in range(files):
        jp = [pool[(i + f) % len(pool)] for i in range(frames)]
        width = max(len(b) for b in jp) + 64
        k = np.arange(frames)
        pos = np.stack([0.25 * k * np.cos(0.2 * f), 0.25 * k * np.sin(0.2 * f), np.zeros(frames)], 1)
        with h5py.File(folder / f"jackal_2019-12-19-14-24-{f:02d}_0_r00.hdf5", "w") as h:
            h.create_dataset("images/rgb_left", data=np.array(jp, dtype=f"S{width}"))
            h.create_dataset("jackal/position", data=pos)
            h.create_dataset("jackal/yaw", data=np.full(frames, 0.2 * f))
            h.create_dataset("collision/any", data=np.zeros(frames, bool))
            h.create_dataset("jackal/linear_velocity", data=np.full(frames, 1.0))
        total += frames
    return total


def make_bag(path: Path, seconds: float, image_hz: float = 20.0, odom_hz: float = 50.0, seed: int = 0,
             compression: str | None = None) -> int:
    """A SCAND-like ROS1 bag: CompressedImage on /image_raw/compressed, Odometry on /odom, /cmd on the side;
    ``compression`` "bz2" or "lz4" compresses its chunks."""
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    st = get_typestore(Stores.ROS1_NOETIC)
    T = st.types
    pool = [np.frombuffer(b, np.uint8) for b in natural_frames(seed=seed)]
    path.parent.mkdir(parents=True, exist_ok=True)

    def stamp(ns):
        return T["builtin_interfaces/msg/Time"](sec=ns // NS, nanosec=ns % NS)

    def hdr(ns, frame):
        return T["std_msgs/msg/Header"](seq=0, stamp=stamp(ns), frame_id=frame)

    n_img = int(seconds * image_hz)
    n_odo = int(seconds * odom_hz)
    events = [(int(T0 + i / image_hz * NS), 0, i) for i in range(n_img)]
    events += [(int(T0 + j / odom_hz * NS) + 3000, 1, j) for j in range(n_odo)]
    events += [(int(T0 + k * 0.1 * NS) + 7000, 2, k) for k in range(int(seconds * 10))]
    events.sort()
    v3 = T["geometry_msgs/msg/Vector3"]
    w = Writer(path)
    if compression:
        w.set_compression({"bz2": Writer.CompressionFormat.BZ2, "lz4": Writer.CompressionFormat.LZ4}[compression])
    with w:
        ci = w.add_connection("/image_raw/compressed", "sensor_msgs/msg/CompressedImage", typestore=st)
        co = w.add_connection("/odom", "nav_msgs/msg/Odometry", typestore=st)
        cc = w.add_connection("/cmd", "geometry_msgs/msg/Twist", typestore=st)
        for t, kind, i in events:
            if kind == 0:
                m = T["sensor_msgs/msg/CompressedImage"](header=hdr(t - 20_000_000, "cam"), format="jpeg",
                                                         data=pool[i % len(pool)])
                w.write(ci, t, st.serialize_ros1(m, m.__msgtype__))
            elif kind == 1:
                s = (t - T0) / NS
                pose = T["geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](x=0.6 * s, y=0.1 * s, z=0.0),
                                                   orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0))
                m = T["nav_msgs/msg/Odometry"](
                    header=hdr(t - 3000, "odom"), child_frame_id="base",
                    pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36)),
                    twist=T["geometry_msgs/msg/TwistWithCovariance"](
                        twist=T["geometry_msgs/msg/Twist"](linear=v3(x=0.6, y=0.0, z=0.0), angular=v3(x=0.0, y=0.0, z=0.0)),
                        covariance=np.zeros(36)))
                w.write(co, t, st.serialize_ros1(m, m.__msgtype__))
            else:
                m = T["geometry_msgs/msg/Twist"](linear=v3(x=0.6, y=0.0, z=0.0), angular=v3(x=0.0, y=0.0, z=0.0))
                w.write(cc, t, st.serialize_ros1(m, m.__msgtype__))
    return n_img


def folder_bytes(p: Path) -> int:
    return sum(f.stat().st_size for f in p.rglob("*") if f.is_file())


# ------------------------------------------------------------------------------------------------ the naive way


def _reencode(jpeg: bytes, path: Path, lib: str) -> None:
    """Decode a frame and write it again at quality 75: OpenCV (fast, libjpeg-turbo) or PIL (the scripts' way)."""
    if lib == "pil":
        import io

        from PIL import Image

        Image.open(io.BytesIO(jpeg)).save(path, format="JPEG", quality=75)
    else:
        img = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
        cv2.imwrite(str(path), img, [cv2.IMWRITE_JPEG_QUALITY, 75])


def naive_recon(src: Path, out: Path, lib: str = "cv2") -> int:
    frames = 0
    for f in sorted(src.rglob("*.hdf5")):
        with h5py.File(f, "r") as h:
            imgs = h["images/rgb_left"][()]  # everything in memory
            pos = h["jackal/position"][()][:, :2]
            yaw = h["jackal/yaw"][()]
        d = out / f.stem
        d.mkdir(parents=True, exist_ok=True)
        for i, b in enumerate(imgs):
            _reencode(bytes(b), d / f"{i}.jpg", lib)
            frames += 1
        with open(d / "traj_data.pkl", "wb") as fh:
            pickle.dump({"position": pos, "yaw": yaw}, fh)
    return frames


def naive_bag(src: Path, out: Path, lib: str = "cv2", rate: float = 4.0) -> int:
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    frames = 0
    for bag in sorted(src.rglob("*.bag")):
        with AnyReader([bag], default_typestore=get_typestore(Stores.ROS1_NOETIC)) as r:
            msgs = [(c.topic, t, r.deserialize(raw, c.msgtype)) for c, t, raw in r.messages()]  # whole bag, all types
        d = out / bag.stem
        d.mkdir(parents=True, exist_ok=True)
        last_img = last_odom = None
        next_t = None
        pos, yaw = [], []
        for topic, t, m in msgs:  # sample and hold on receive time
            if topic == "/image_raw/compressed":
                last_img = m
            elif topic == "/odom":
                last_odom = m
            if last_img is None or last_odom is None:
                continue
            if next_t is None or t >= next_t:
                next_t = t + int(NS / rate)
                _reencode(last_img.data.tobytes(), d / f"{frames}.jpg", lib)
                p = last_odom.pose.pose
                pos.append((p.position.x, p.position.y))
                q = p.orientation
                yaw.append(np.arctan2(2 * (q.w * q.z + q.x * q.y), 1 - 2 * (q.y * q.y + q.z * q.z)))
                frames += 1
        with open(d / "traj_data.pkl", "wb") as fh:
            pickle.dump({"position": np.array(pos), "yaw": np.array(yaw)}, fh)
    return frames


# ------------------------------------------------------------------------------------------------ ours


def ours(kind: str, src: Path, out: Path, workers: int, overrides: dict | None = None) -> int:
    from metricnet_data.sources.ingest import ingest

    res = ingest(kind, src, out, workers=workers, force=True, overrides=overrides)
    assert res.exit_code == 0, res.build.rejected
    return int(res.build.manifest["totals"]["frames"])


def ours_no_fsync(kind: str, src: Path, out: Path, workers: int) -> int:
    """Ours with fsync turned into a no-op, i.e. as little durability as the naive way (which never fsyncs)."""
    real = os.fsync
    os.fsync = lambda fd: None
    try:
        return ours(kind, src, out, workers)
    finally:
        os.fsync = real


def ours_compute_only(kind: str, src: Path, out: Path, workers: int) -> int:
    """Diagnostic: ours without the store's integrity work (no fsync, no sha256 of sources and shards)."""
    from metricnet_data.store import units

    real_digest, real_fsync = units.file_digest, os.fsync
    units.file_digest = lambda path, chunk=0, algo="": (os.path.getsize(path) if os.path.isfile(path) else 0, "0" * 64)
    os.fsync = lambda fd: None
    try:
        return ours(kind, src, out, workers)
    finally:
        units.file_digest, os.fsync = real_digest, real_fsync


def ours_decode_check(kind: str, src: Path, out: Path, workers: int) -> int:
    """Ours with every copied frame also decoded at 1/8 scale (``images.decode_check=true``)."""
    return ours(kind, src, out, workers, {"images": {"decode_check": True}})


_ROSBAGS_DECOMPRESSORS: dict = {}


def ours_unbounded(kind: str, src: Path, out: Path, workers: int) -> int:
    """Diagnostic: ours with rosbags' own chunk decompression (no bound on what a chunk inflates to)."""
    import rosbags.rosbag1.reader as r1

    from metricnet_data.sources import bag_io

    real_bound, bounded = bag_io.bound_rosbags_decompression, dict(r1.decompressors)
    bag_io.bound_rosbags_decompression = lambda: None
    r1.decompressors.update(_ROSBAGS_DECOMPRESSORS)
    try:
        return ours(kind, src, out, workers)
    finally:
        bag_io.bound_rosbags_decompression = real_bound
        r1.decompressors.update(bounded)


def timed(fn, *a, repeat: int = 3) -> tuple[float, float, int]:
    """Best wall time of ``repeat`` runs (the machine is shared), the CPU seconds of that run, and its frames."""
    best = None
    for _ in range(repeat):
        c0 = os.times()
        t0 = time.perf_counter()
        n = fn(*a)
        wall = time.perf_counter() - t0
        c1 = os.times()
        cpu = (c1.user - c0.user) + (c1.system - c0.system) + (c1.children_user - c0.children_user) + \
              (c1.children_system - c0.children_system)
        if best is None or wall < best[0]:
            best = (wall, cpu, n)
    return best


def child(mode: str, src: str, out: str) -> None:
    """Run one conversion in this (fresh) process and print its peak RSS."""
    if mode == "ours":
        ours("scand", Path(src), Path(out), 1)
    else:
        naive_bag(Path(src), Path(out))
    # VmHWM is this process's own peak (ru_maxrss would carry the parent's peak across exec)
    hwm = next(line for line in Path("/proc/self/status").read_text().splitlines() if line.startswith("VmHWM"))
    print(json.dumps({"maxrss_mb": int(hwm.split()[1]) / 1024}))


def peak_rss(mode: str, src: Path, out: Path) -> float:
    shutil.rmtree(out, ignore_errors=True)
    p = subprocess.run([sys.executable, __file__, "--child", mode, str(src), str(out)], capture_output=True, text=True,
                       check=True)
    return json.loads(p.stdout.strip().splitlines()[-1])["maxrss_mb"]


# ------------------------------------------------------------------------------------------------ main


def report(title: str, in_bytes: int, rows: list[tuple[str, float, float, int]]) -> dict:
    print(f"\n{title}  (input {in_bytes / 1e6:.1f} MB)")
    print(f"  {'':<34} {'wall':>7}  {'frames':>6}  {'frames/s':>9}  {'MB/s':>7}  {'vs naive':>8}  "
          f"{'CPU s':>6}  {'frames/CPU-s':>12}  {'vs naive':>8}")
    base_fps = rows[0][3] / rows[0][1]
    base_cpu = rows[0][3] / max(rows[0][2], 1e-9)
    out = {}
    for name, sec, cpu, frames in rows:
        fps = frames / sec
        fpc = frames / max(cpu, 1e-9)
        print(f"  {name:<34} {sec:6.2f}s  {frames:6d}  {fps:9.1f}  {in_bytes / 1e6 / sec:7.1f}  x{fps / base_fps:7.1f}  "
              f"{cpu:6.2f}  {fpc:12.1f}  x{fpc / base_cpu:7.1f}")
        out[name] = {"seconds": round(sec, 3), "cpu_seconds": round(cpu, 3), "frames": frames,
                     "frames_per_s": round(fps, 1), "mb_per_s": round(in_bytes / 1e6 / sec, 1),
                     "speedup_vs_naive": round(fps / base_fps, 2), "frames_per_cpu_s": round(fpc, 1),
                     "cpu_speedup_vs_naive": round(fpc / base_cpu, 2)}
    return out


def compare(kind: str, src: Path, work: Path, naive_fn, repeat: int) -> list:
    rows = [("naive, OpenCV (1 process, no fsync)",) + timed(naive_fn, src, work / f"{kind}_naive", "cv2", repeat=repeat)]
    rows.append(("naive, PIL like the scripts",) + timed(naive_fn, src, work / f"{kind}_naive_pil", "pil", repeat=repeat))
    for w in (1, 2):
        rows.append((f"ours --workers {w}",) + timed(ours, kind, src, work / f"{kind}_ours{w}", w, repeat=repeat))
    for w in (1, 2):
        rows.append((f"ours --workers {w}, fsync off",) + timed(ours_no_fsync, kind, src, work / f"{kind}_nf{w}", w,
                                                              repeat=repeat))
    rows.append(("ours --workers 1, no fsync/sha256",) + timed(ours_compute_only, kind, src, work / f"{kind}_co", 1,
                                                             repeat=repeat))
    rows.append(("ours --workers 1, decode check on",) + timed(ours_decode_check, kind, src, work / f"{kind}_dc", 1,
                                                             repeat=repeat))
    return rows


_TREE_CHILD = r"""
import sys, time
sys.path.insert(0, sys.argv[5])
import ingest as B
from pathlib import Path
kind, src, out, w = sys.argv[1], Path(sys.argv[2]), Path(sys.argv[3]), int(sys.argv[4])
B.ours(kind, src, out.with_name(out.name + "-warm"), 1)
t0 = time.perf_counter()
B.ours(kind, src, out, w)
print(time.perf_counter() - t0)
"""


def against(kind: str, src: Path, work: Path, other: Path, naive_fn, repeat: int) -> dict:
    """This tree's ingest and ``other``'s (a checkout of the package), each run in a fresh process importing its
    own tree, alternately (the order flipped every round), with the naive PIL way once a round; best of ``repeat``
    wall times of the conversion call each (imports and a warm-up excluded)."""
    trees = {"this checkout": Path(__file__).resolve().parents[1], "other": Path(other).resolve()}
    best: dict[str, float] = {}
    for r in range(repeat):
        t0 = time.perf_counter()
        frames = naive_fn(src, work / f"{kind}_vs_naive", "pil")
        best["naive PIL"] = min(best.get("naive PIL", 1e18), time.perf_counter() - t0)
        for w in (2, 1):
            for name, tree in (list(trees.items()) if r % 2 == 0 else list(trees.items())[::-1]):
                env = {**os.environ, "PYTHONPATH": str(tree)}
                out = subprocess.run([sys.executable, "-c", _TREE_CHILD, kind, str(src), str(work / f"{kind}_vs_{w}"),
                                      str(w), str(Path(__file__).parent)], env=env, cwd=tree, capture_output=True,
                                     text=True, check=True)
                key = f"{name}, --workers {w}"
                best[key] = min(best.get(key, 1e18), float(out.stdout.strip().splitlines()[-1]))
    print(f"\n{kind}: this checkout against {trees['other']}, alternately, best of {repeat} "
          f"(load average {os.getloadavg()[0]:.1f} at the end)")
    for key, sec in best.items():
        print(f"  {key:<24} {sec:7.2f}s  {frames / sec:9.1f} frames/s  x{best['naive PIL'] / sec:5.2f} the naive PIL way")
    for w in (2, 1):
        print(f"  --workers {w}: this checkout / other x{best[f'other, --workers {w}'] / best[f'this checkout, --workers {w}']:.3f}")
    return {k: round(v, 3) for k, v in best.items()}


def scaling(r: dict) -> None:
    pil = r["naive, PIL like the scripts"]
    for w in (1, 2):
        o = r[f"ours --workers {w}"]
        print(f"  ours --workers {w} vs naive PIL: x{o['frames_per_s'] / pil['frames_per_s']:.1f} wall, "
              f"x{o['frames_per_cpu_s'] / pil['frames_per_cpu_s']:.1f} CPU")
    for tag in ("", ", fsync off"):
        a, b = r[f"ours --workers 1{tag}"], r[f"ours --workers 2{tag}"]
        print(f"  workers 2 / workers 1{tag}: x{b['frames_per_s'] / a['frames_per_s']:.2f} wall")
    o, d = r["ours --workers 1"], r["ours --workers 1, decode check on"]
    print(f"  structural check (default) / decode check, workers 1, same files: x{o['frames_per_s'] / d['frames_per_s']:.2f} "
          f"wall, x{o['frames_per_cpu_s'] / d['frames_per_cpu_s']:.2f} CPU; with the decode check ours is "
          f"x{d['frames_per_s'] / pil['frames_per_s']:.1f} wall, x{d['frames_per_cpu_s'] / pil['frames_per_cpu_s']:.1f} "
          f"CPU the naive PIL way")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--work", type=Path, default=None, help="scratch folder (default: a temporary one)")
    ap.add_argument("--repeat", type=int, default=3, help="runs per measurement; the best wall time is kept")
    ap.add_argument("--json", type=Path, default=None, help="also write the figures here")
    ap.add_argument("--only", action="append", choices=("recon", "bags", "compressed", "memory"),
                    help="run only this section (repeatable; default: all)")
    ap.add_argument("--against", type=Path, default=None, metavar="CHECKOUT",
                    help="recon: also compare this checkout's ingest with the one in CHECKOUT, alternately")
    ap.add_argument("--child", nargs=3, metavar=("MODE", "SRC", "OUT"), help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.child:
        child(*a.child)
        return
    work = a.work or Path(tempfile.mkdtemp(prefix="ingest-bench-"))
    work.mkdir(parents=True, exist_ok=True)
    q = a.quick
    results = {"cpu_count": os.cpu_count(), "load_average_start": os.getloadavg()}
    print(f"{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f} at start (a shared machine makes wall "
          f"times and worker scaling noisy; CPU seconds are steadier)")
    try:
        import rosbags.rosbag1.reader as r1

        _ROSBAGS_DECOMPRESSORS.update(r1.decompressors)  # rosbags' own, before ingest bounds them
        sections = set(a.only or ("recon", "bags", "compressed", "memory"))
        # warm-up (imports, typestores, first parquet write) so no measured run pays for them
        make_recon(work / "warm_recon", files=2, frames=16)
        make_bag(work / "warm_bag" / "w.bag", 3.0)
        ours("recon", work / "warm_recon", work / "warm_out1", 1)
        ours("scand", work / "warm_bag", work / "warm_out2", 1)
        naive_recon(work / "warm_recon", work / "warm_out3", "pil")
        naive_bag(work / "warm_bag", work / "warm_out4", "pil")

        if "recon" in sections:
            rsrc = work / "recon_in"
            make_recon(rsrc, files=4 if q else 32, frames=60 if q else 150)
            rb = folder_bytes(rsrc)
            results["recon"] = report("RECON format, 640x480 JPEG frames (naive: decode + re-encode q75, file per "
                                      "frame)", rb, compare("recon", rsrc, work, naive_recon, a.repeat))
            scaling(results["recon"])
            if a.against:
                results["recon_against"] = against("recon", rsrc, work, a.against, naive_recon, a.repeat)

        secs = 15 if q else 40
        if "bags" in sections:
            bsrc = work / "bags_in"
            for i in range(4):
                make_bag(bsrc / f"run_{i}.bag", secs, seed=i)
            bb = folder_bytes(bsrc)
            results["bags"] = report("ROS1 bags, 20 Hz CompressedImage 640x480 + 50 Hz odometry, kept at 4 Hz "
                                     "(naive: whole bag in memory, every message deserialised, q75)",
                                     bb, compare("scand", bsrc, work, naive_bag, a.repeat))
            scaling(results["bags"])

        if "compressed" in sections:
            results["compressed"] = {}
            for codec in ("bz2", "lz4"):
                csrc = work / f"bags_{codec}"
                for i in range(2):
                    make_bag(csrc / f"run_{i}.bag", secs, seed=i, compression=codec)
                cb = folder_bytes(csrc)
                rows = [("naive, PIL like the scripts",) + timed(naive_bag, csrc, work / f"{codec}_naive", "pil",
                                                                repeat=a.repeat),
                        ("ours --workers 1 (bounded)",) + timed(ours, "scand", csrc, work / f"{codec}_ours", 1,
                                                                 repeat=a.repeat),
                        ("ours --workers 1, unbounded",) + timed(ours_unbounded, "scand", csrc, work / f"{codec}_ub", 1,
                                                                  repeat=a.repeat)]
                r = report(f"ROS1 bags with {codec} chunks (input {cb / 1e6:.0f} MB on disk), kept at 4 Hz", cb, rows)
                results["compressed"][codec] = r
                bo, ub = r["ours --workers 1 (bounded)"], r["ours --workers 1, unbounded"]
                print(f"  the bound costs x{ub['frames_per_s'] / bo['frames_per_s']:.2f} wall, "
                      f"x{ub['frames_per_cpu_s'] / bo['frames_per_cpu_s']:.2f} CPU (unbounded / bounded)")

        if "memory" in sections:
            # one bag 1x vs 10x as long, each converted in a fresh child process
            m1, m10 = work / "mem1", work / "mem10"
            base_s = 10 if q else 20
            make_bag(m1 / "short.bag", base_s)
            make_bag(m10 / "long.bag", base_s * 10)
            mem = {}
            for mode in ("ours", "naive"):
                a1 = peak_rss(mode, m1, work / f"mem_out1_{mode}")
                a10 = peak_rss(mode, m10, work / f"mem_out10_{mode}")
                mem[mode] = {"1x_mb": round(a1, 1), "10x_mb": round(a10, 1), "ratio": round(a10 / a1, 3)}
            results["memory"] = mem
            print(f"\nPeak RSS, one bag of {base_s} s vs {base_s * 10} s ({folder_bytes(m1) / 1e6:.0f} MB vs "
                  f"{folder_bytes(m10) / 1e6:.0f} MB), fresh process each:")
            for mode, v in mem.items():
                print(f"  {mode:<6} 1x {v['1x_mb']:7.1f} MB   10x {v['10x_mb']:7.1f} MB   ratio {v['ratio']:.2f}")
        results["load_average_end"] = os.getloadavg()
        print(f"load average {os.getloadavg()[0]:.1f} at the end")
        if a.json:
            a.json.write_text(json.dumps(results, indent=2))
    finally:
        if a.work is None:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
