"""Every command that reads user files, against every kind of hostile input that applies to what it reads.

``DOORS`` lists the commands (one line each: what they read, how they are called); ``KINDS`` lists the hostile
inputs, each crafted by a small function from a good input of the same type. Every applicable pair is one cell:

- a clear named error (exit 2 or 3; ``verify`` reports problems with exit 1) or a named skip (exit 0 where the
  command does not read the damaged part), and never a Python traceback;
- nothing written outside the command's output (every file of the cell's folder compared before and after,
  link targets included);
- the rest of the data kept (raw sources: the good source beside the hostile one is converted, exit 3);
- no hang (each cell runs under a timeout) and, for the bombs, bounded memory: those cells run in a subprocess
  whose peak resident memory (``resource.getrusage``) must stay under ``MAX_RSS_MB``.

A new command joins the matrix with one line in ``DOORS``; a new danger with one entry in ``KINDS``.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import h5py
import numpy as np
import pytest
from typer.testing import CliRunner

from dataset_factory import make_dataset
from fixtures_raw import BagSpec, write_gnm_traj, write_recon, write_ros1_bag, write_ros2_bag

ROOT = Path(__file__).resolve().parents[1]
MAX_RSS_MB = 900  # a bomb cell's whole process: Python, the package and what it read
TIMEOUT_S = float(os.environ.get("METRICNET_MATRIX_TIMEOUT_S", "90"))  # per cell: longer is a hang
runner = CliRunner()


# ------------------------------------------------------------------------------------------------ inputs
@dataclass
class Cell:
    """One crafted input: the paths a door's command line needs, and what the cell may write."""

    tmp: Path
    ds: Path | None = None  # a format-v1 dataset
    src: Path | None = None  # a raw source folder (one good source, one hostile)
    file: Path | None = None  # a single input file (.pth)
    config: Path | None = None  # a YAML file handed to --pipeline / --config / --original-config
    sets: list[str] = field(default_factory=list)
    extra: list[str] = field(default_factory=list)  # more options for the command
    name: str | None = None
    good_source: str | None = None  # the source that must still be converted
    subprocess: bool = False  # bombs: measured in a child process
    want: str = ""  # a phrase the message must hold (the danger named); "a|b": either
    never: list[str] = field(default_factory=list)  # files (relative to the output) that must not appear

    @property
    def out(self) -> Path:
        return self.tmp / "out"


_CACHE: dict[str, Path] = {}


def _good(kind: str, base: Path) -> Path:
    """A good input of ``kind``, built once per session and copied into each cell."""
    if kind not in _CACHE:
        p = base / f"good-{kind}"
        if kind == "dataset":
            make_dataset(p, n_traj=2, frames=12, image_size=(64, 48), strides=(1,), sources_per_shard=1)
        elif kind == "recon":
            write_recon(p / "good.hdf5", n=20)
        elif kind == "gnm":
            write_gnm_traj(p / "good_traj", n=20)
        elif kind == "ros1":
            write_ros1_bag(p / "good.bag", BagSpec(duration_s=2.0, extra_topics=False), compression="bz2")
        elif kind == "ros2":
            write_ros2_bag(p / "good" / "00000001", BagSpec(image_topic="/fisheye_image/compressed",
                                                             odom_topic="/odometry", duration_s=2.0,
                                                             extra_topics=False))
        elif kind == "pth":
            import torch

            p.mkdir(parents=True)
            torch.save({"w": torch.zeros(4)}, p / "model.pth")
        _CACHE[kind] = p
    return _CACHE[kind]


def _copy(kind: str, c: Cell) -> Path:
    dst = c.tmp / kind
    shutil.copytree(_good(kind, c.tmp.parent.parent / "good"), dst, symlinks=True)
    return dst


ALIAS_BOMB = "a: &a [x,x,x,x,x,x,x,x,x]\n" + "".join(
    f"{chr(98 + i)}: &{chr(98 + i)} [{','.join(['*' + chr(97 + i)] * 9)}]\n" for i in range(8))


# -- datasets
def _manifest(c: Cell, edit) -> None:
    m = json.loads((c.ds / "manifest.json").read_text())
    edit(m)
    (c.ds / "manifest.json").write_text(json.dumps(m))


def k_manifest_outside(c: Cell):
    c.ds = _copy("dataset", c)
    outside = c.tmp / "outside"
    outside.mkdir()
    first = json.loads((c.ds / "manifest.json").read_text())["shards"][0]["file"]
    shutil.copy(c.ds / "shards" / first, outside / first)
    _manifest(c, lambda m: m["shards"][0].update(file=f"../../outside/{first}"))


def k_manifest_types(c: Cell):
    c.ds = _copy("dataset", c)
    _manifest(c, lambda m: m.update(shards=5, totals=[1], labels="x"))


def k_shards_link(c: Cell):
    c.ds = _copy("dataset", c)
    shutil.move(c.ds / "shards", c.tmp / "elsewhere")
    (c.ds / "shards").symlink_to(c.tmp / "elsewhere")


def k_features_link(c: Cell):
    c.ds = _copy("dataset", c)
    (c.tmp / "elsewhere").mkdir()
    (c.ds / "features").symlink_to(c.tmp / "elsewhere")


def k_shard_flipped(c: Cell):
    c.ds = _copy("dataset", c)
    p = sorted((c.ds / "shards").glob("*.h5"))[0]
    b = bytearray(p.read_bytes())
    i = b.rfind(b"\xff\xd9") - 40  # inside the last JPEG: a damaged file that still opens
    b[i] ^= 0xFF
    p.write_bytes(bytes(b))


def k_shard_bomb(c: Cell):
    """Every trajectory's poses replaced by never-written arrays of 8 million rows (a few KB on disk)."""
    c.ds = _copy("dataset", c)
    c.subprocess, c.want = True, "inflate"
    for p in sorted((c.ds / "shards").glob("*.h5")):
        with h5py.File(p, "a") as f:
            for g in f["trajectories"].values():
                for name, shape in (("position", (8_000_000, 2)), ("yaw", (8_000_000,)), ("time", (8_000_000,))):
                    del g[name]
                    g.create_dataset(name, shape=shape, dtype="f8", chunks=(65536,) + shape[1:])
    from metricnet_data.store.layout import file_sha256

    def listed(m):  # crafted consistently: the manifest lists the bombs' own bytes, so only the cap can refuse
        for sh in m["shards"]:
            p = c.ds / "shards" / sh["file"]
            sh.update(bytes=p.stat().st_size, sha256=file_sha256(p))

    _manifest(c, listed)


# -- raw sources
def k_recon_compressed_bomb(c: Cell):
    c.src = _copy("recon", c)
    c.good_source, c.subprocess, c.want = "good.hdf5", True, "bomb"
    write_recon(c.src / "bomb.hdf5", n=20)
    with h5py.File(c.src / "bomb.hdf5", "a") as f:  # 200 MB of zeros in ~200 KB of gzip
        del f["collision/any"]
        ds = f.create_dataset("collision/any", shape=(20, 10_000_000), dtype="u1", chunks=(1, 10_000_000),
                              compression="gzip", compression_opts=9)
        for i in range(20):
            ds[i] = np.zeros(10_000_000, dtype=np.uint8)


def k_recon_fifo(c: Cell):
    c.src = _copy("recon", c)
    c.good_source = "good.hdf5"
    os.mkfifo(c.src / "fifo.hdf5")


def k_recon_link_out(c: Cell):
    c.src = _copy("recon", c)
    c.good_source = "good.hdf5"
    write_recon(c.tmp / "secret.hdf5", n=20)
    (c.src / "linked.hdf5").symlink_to(c.tmp / "secret.hdf5")


def k_name_markup(c: Cell):
    c.src = _copy(c.door_input, c)  # type: ignore[attr-defined]
    c.name = "[/]\x1b[31mred"


def k_set_strides_huge(c: Cell):
    c.src = _copy(c.door_input, c)  # type: ignore[attr-defined]
    c.sets = ["labels.strides=1-100000000"]


def k_pipeline_alias_bomb(c: Cell):
    if c.door_input != "synth":  # type: ignore[attr-defined]
        c.src = _copy(c.door_input, c)  # type: ignore[attr-defined]
    c.config = c.tmp / "bomb.yaml"
    c.config.write_text(ALIAS_BOMB)


def k_gnm_pkl_link_out(c: Cell):
    c.src = _copy("gnm", c)
    c.good_source = "good_traj"
    write_gnm_traj(c.tmp / "foreign", n=20)
    write_gnm_traj(c.src / "linked_traj", n=20)
    (c.src / "linked_traj" / "traj_data.pkl").unlink()
    (c.src / "linked_traj" / "traj_data.pkl").symlink_to(c.tmp / "foreign" / "traj_data.pkl")


def k_gnm_fifo(c: Cell):
    c.src = _copy("gnm", c)
    c.good_source = "good_traj"
    write_gnm_traj(c.src / "fifo_traj", n=20)
    (c.src / "fifo_traj" / "traj_data.pkl").unlink()
    os.mkfifo(c.src / "fifo_traj" / "traj_data.pkl")


def k_ros1_bz2_bomb(c: Cell):
    """A bag whose one bz2 chunk inflates to 64 MB of zeros from a few KB."""
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    c.src = _copy("ros1", c)
    c.good_source, c.subprocess, c.want = "good.bag", True, "bomb"
    st = get_typestore(Stores.ROS1_NOETIC)
    w = Writer(c.src / "bomb.bag")
    w.set_compression(Writer.CompressionFormat.BZ2)
    w.chunk_threshold = 1 << 30  # one chunk for all messages
    Img = st.types["sensor_msgs/msg/CompressedImage"]
    Hdr, Time = st.types["std_msgs/msg/Header"], st.types["builtin_interfaces/msg/Time"]
    with w:
        conn = w.add_connection("/image_raw/compressed", Img.__msgtype__, typestore=st)
        for i in range(4):
            msg = Img(header=Hdr(seq=i, stamp=Time(sec=1 + i, nanosec=0), frame_id="c"), format="jpeg",
                      data=np.zeros(16 << 20, dtype=np.uint8))
            w.write(conn, (1 + i) * 10**9, st.serialize_ros1(msg, msg.__msgtype__))


def k_ros2_fifo(c: Cell):
    c.src = _copy("ros2", c)
    c.good_source = "good"
    shutil.copytree(c.src / "good", c.src / "fifo", symlinks=True)
    os.mkfifo(c.src / "fifo" / "00000001" / "extra.db3")


def k_ros2_storage_link_out(c: Cell):
    c.src = _copy("ros2", c)
    c.good_source = "good"
    shutil.copytree(c.src / "good", c.tmp / "foreign")
    shutil.copytree(c.src / "good", c.src / "linked")
    for f in (c.src / "linked" / "00000001").glob("*.db3"):
        f.unlink()
        f.symlink_to(c.tmp / "foreign" / "00000001" / f.name)


def k_ros2_metadata_alias_bomb(c: Cell):
    c.src = _copy("ros2", c)
    c.good_source = "good"
    shutil.copytree(c.src / "good", c.src / "bomb")
    (c.src / "bomb" / "00000001" / "metadata.yaml").write_text(ALIAS_BOMB)


def k_ros2_zstd_bomb(c: Cell):
    """A file-compressed bag whose storage file inflates to 256 MB of zeros from a few KB."""
    try:
        from compression import zstd
    except ImportError:
        from backports import zstd

    c.src = _copy("ros2", c)
    c.good_source, c.subprocess, c.want = "good", True, "bomb"
    bag = c.src / "bomb" / "00000001"
    shutil.copytree(c.src / "good" / "00000001", bag)
    meta = (bag / "metadata.yaml").read_text()
    db = next(bag.glob("*.db3"))
    with zstd.open(bag / (db.name + ".zstd"), "wb") as z:
        z.write(db.read_bytes())
        for _ in range(256):
            z.write(bytes(1 << 20))
    db.unlink()
    meta = meta.replace(f"- {db.name}", f"- {db.name}.zstd").replace("compression_mode: ''", "compression_mode: FILE")
    meta = meta.replace("compression_format: ''", "compression_format: zstd")
    (bag / "metadata.yaml").write_text(meta)


# -- files and settings
def k_pth_zip_bomb(c: Cell):
    """A .pth whose zip directory declares 2 GB for an entry of a few bytes."""
    import struct

    c.file, c.want = c.tmp / "bomb.pth", "zip bomb|damaged or crafted"
    p = _copy("pth", c) / "model.pth"
    b = bytearray(p.read_bytes())
    cd = b.rfind(b"PK\x01\x02")  # patch the last central-directory entry's uncompressed size
    b[cd + 24: cd + 28] = struct.pack("<I", 2_000_000_000)
    c.file.write_bytes(bytes(b))


def k_pth_legacy_bomb(c: Cell):
    """A legacy-format .pth whose pickle declares a storage of 4 billion floats."""
    import torch

    # refused by its declared storage, or (released checkpoints) as not the zip container torch.save writes
    c.file, c.want, c.subprocess = c.tmp / "legacy.pth", "storage|zip container", True
    torch.save({"w": torch.zeros(7)}, c.file, _use_new_zipfile_serialization=False)
    b = c.file.read_bytes()
    c.file.write_bytes(b.replace(b"K\x07N", b"J\x00\x00\x00\x40N", 1))  # 7 floats -> 2**30


def k_fifo_file(c: Cell):
    c.file = c.tmp / "fifo.pth"
    os.mkfifo(c.file)


def k_original_config_alias_bomb(c: Cell):
    c.file = _copy("pth", c) / "model.pth"
    c.config = c.tmp / "orig.yaml"
    c.config.write_text(ALIAS_BOMB)


def k_original_config_wrong_shapes(c: Cell):
    c.file = _copy("pth", c) / "model.pth"
    c.config = c.tmp / "orig.yaml"
    c.config.write_text("context_size: [1, 2]\naction_stats: 5\ndown_dims: {a: 1}\nencoding_size: 1.0e+12\n")


def _recipe(c: Cell, text: str):
    c.ds = _copy("dataset", c)
    c.config = c.tmp / "recipe.yaml"
    c.config.write_text((ROOT / "train" / "scalenet-tiny.yaml").read_text() + text)


def k_recipe_alias_bomb(c: Cell):
    c.ds = _copy("dataset", c)
    c.config = c.tmp / "recipe.yaml"
    c.config.write_text(ALIAS_BOMB)


def k_recipe_unknown_key(c: Cell):
    _recipe(c, "\nbogus_section: {a: 1}\n")


def k_recipe_float_size(c: Cell):
    _recipe(c, "")
    c.sets = ["model.d_model=64.5"]


def k_set_model_scalar(c: Cell):
    _recipe(c, "")
    c.sets = ["model=5"]


def k_set_lr_overflow(c: Cell):
    _recipe(c, "")
    c.sets = ["train.lr=1e400"]


def k_set_huge_width(c: Cell):
    _recipe(c, "")
    c.sets = ["model.d_model=100000000"]


def k_weights_depth_fifo(c: Cell):
    _recipe(c, "")
    (c.tmp / "depth").mkdir()
    os.mkfifo(c.tmp / "depth" / "model.safetensors")
    c.extra = ["--weights-depth", str(c.tmp / "depth")]


def k_weights_effnet_zip_bomb(c: Cell):
    _recipe(c, "")
    k_pth_zip_bomb(c)
    c.extra = ["--weights-effnet", str(c.file)]


def k_synth_unknown_set(c: Cell):
    c.sets = ["nav.bogus_key=1"]


def k_synth_huge_size(c: Cell):
    c.sets = ["image_size=[100000, 100000]"]


def _episodes_src(c: Cell, config: str | None):
    c.src = c.tmp / "bench"
    (c.tmp / "scenes").mkdir()
    (c.src / "scene1").mkdir(parents=True)
    c.extra = ["--scenes", str(c.tmp / "scenes")]
    if config is not None:
        (c.src / "scene1" / "scene_config.yaml").write_text(config)


def k_episodes_alias_bomb(c: Cell):
    _episodes_src(c, ALIAS_BOMB)


def k_episodes_fifo(c: Cell):
    _episodes_src(c, None)
    os.mkfifo(c.src / "scene1" / "scene_config.yaml")


def k_episodes_glb_outside(c: Cell):
    (c.tmp / "secret.glb").write_bytes(b"glTF")
    _episodes_src(c, f"glb_path: {c.tmp / 'secret.glb'}\nnum_agents: 1\n")


def _report(c: Cell, results) -> Path:
    r = c.tmp / "report"
    r.mkdir()
    (r / "results.json").write_text(json.dumps(results))
    c.src = r
    return r


def k_report_rows_wrong_type(c: Cell):
    _report(c, {"settings": {}, "results": [5, "x", {"condition": [1]}]})


def k_report_linked_plots(c: Cell):
    r = _report(c, {"settings": {}, "results": []})
    (c.tmp / "private").mkdir()
    (c.tmp / "private" / "a.png").write_bytes(b"\x89PNG")
    (r / "trajectories").symlink_to(c.tmp / "private")
    c.never = ["trajectories/a.png"]  # nothing is copied out through the link


def k_seeds_huge(c: Cell):
    c.ds = _copy("dataset", c)
    c.extra = ["--seeds", "100000000"]


def k_limit_negative(c: Cell):
    c.ds = _copy("dataset", c)
    c.extra = ["--limit", "-1"]


KINDS: dict[str, Callable[[Cell], None]] = {k[2:]: v for k, v in globals().items() if k.startswith("k_")}


# ------------------------------------------------------------------------------------------------ doors
def _ingest(kind):
    def argv(c: Cell):
        return (["ingest", kind, str(c.src), "--out", str(c.out)] + (["--name", c.name] if c.name else [])
                + (["--pipeline", str(c.config)] if c.config else []) + [x for s in c.sets for x in ("--set", s)])
    return argv


def _train(c: Cell):
    return (["train", "scalenet", "--data", str(c.ds), "--out", str(c.out),
             "--config", str(c.config or "scalenet-tiny"),
             "--device", "cpu"] + [x for s in c.sets for x in ("--set", s)] + c.extra)


# name: (input type, command line, hostile kinds that apply, kinds whose damage this door never reads)
DATASET_KINDS = ("manifest_outside", "manifest_types", "shards_link", "features_link", "shard_flipped", "shard_bomb")
SHARDLESS = ("shards_link", "features_link", "shard_flipped", "shard_bomb")
DOORS: dict[str, tuple[str, Callable[[Cell], list[str]], tuple[str, ...], tuple[str, ...]]] = {
    "features": ("dataset", lambda c: ["features", str(c.ds)], DATASET_KINDS, ("shard_flipped",)),
    "index": ("dataset", lambda c: ["index", str(c.ds), "--strides", "1-2"], DATASET_KINDS,
              ("features_link", "shard_flipped")),
    "verify": ("dataset", lambda c: ["verify", str(c.ds)], DATASET_KINDS, ("features_link",)),
    "inspect": ("dataset", lambda c: ["inspect", str(c.ds)], DATASET_KINDS, SHARDLESS),
    "stats": ("dataset", lambda c: ["stats", str(c.ds)], DATASET_KINDS, SHARDLESS),
    "export gnm": ("dataset", lambda c: ["export", "gnm", str(c.ds), str(c.out)], DATASET_KINDS, ("features_link",)),
    "train": ("dataset", _train, DATASET_KINDS[:3] + ("shard_flipped", "shard_bomb"), ()),
    "report": ("dataset", lambda c: ["report", str(c.ds), "--out", str(c.out), "--samples", "1"],
               DATASET_KINDS[:2] + ("shards_link", "shard_bomb"), ()),
    "ingest recon": ("recon", _ingest("recon"), ("recon_compressed_bomb", "recon_fifo", "recon_link_out",
                                                 "name_markup", "set_strides_huge", "pipeline_alias_bomb"), ()),
    "ingest gnm": ("gnm", _ingest("gnm"), ("gnm_pkl_link_out", "gnm_fifo", "name_markup"), ()),
    "ingest scand": ("ros1", _ingest("scand"), ("ros1_bz2_bomb",), ()),
    "ingest sacson": ("ros2", _ingest("sacson"), ("ros2_fifo", "ros2_storage_link_out", "ros2_metadata_alias_bomb",
                                                  "ros2_zstd_bomb"), ()),
    "synth": ("synth", lambda c: (["synth", "--scenes", "procedural", "--out", str(c.out), "--trajectories", "1"]
                                  + (["--pipeline", str(c.config)] if c.config else [])
                                  + [x for s in c.sets for x in ("--set", s)]),
              ("synth_unknown_set", "synth_huge_size", "pipeline_alias_bomb"), ()),
    "import nomad": ("pth", lambda c: (["import", "nomad", str(c.file), "--out", str(c.out)]
                                       + (["--original-config", str(c.config)] if c.config else [])),
                     ("pth_zip_bomb", "pth_legacy_bomb", "fifo_file", "original_config_alias_bomb",
                      "original_config_wrong_shapes"), ()),
    "import scalenet": ("pth", lambda c: ["import", "scalenet", str(c.file), "--out", str(c.out)],
                        ("pth_zip_bomb", "pth_legacy_bomb", "fifo_file"), ()),
    "import flownav": ("pth", lambda c: ["import", "flownav", str(c.file), "--out", str(c.out)],
                       ("pth_zip_bomb", "pth_legacy_bomb", "fifo_file"), ()),
    "import episodes": ("episodes", lambda c: ["import", "episodes", str(c.src), "--out", str(c.out)] + c.extra,
                        ("episodes_alias_bomb", "episodes_fifo", "episodes_glb_outside"), ()),
    "export episodes": ("dataset", lambda c: ["export", "episodes", str(c.ds), "--out", str(c.out)],
                        ("manifest_outside", "manifest_types", "shards_link"), ()),
    "eval sim": ("dataset", lambda c: (["eval", "sim", "--episodes", str(c.ds), "--out", str(c.out), "--seeds", "1"]
                                       + c.extra),
                 ("manifest_outside", "manifest_types", "shards_link", "shard_bomb", "seeds_huge", "limit_negative"),
                 ()),
    "eval combine": ("report", lambda c: ["eval", "combine", str(c.src), "--out", str(c.out)],
                     ("report_rows_wrong_type", "report_linked_plots"), ("report_linked_plots",)),
    "train --config/--set/--weights": ("recipe", _train, ("recipe_alias_bomb", "recipe_unknown_key",
                                                          "recipe_float_size", "set_model_scalar", "set_lr_overflow",
                                                          "set_huge_width", "weights_depth_fifo",
                                                          "weights_effnet_zip_bomb"), ()),
}
CELLS = [(door, kind) for door, (_, _, kinds, _) in DOORS.items() for kind in kinds]


# ------------------------------------------------------------------------------------------------ running
def _snapshot(root: Path, skip: list[Path]) -> dict:
    out = {}
    for dirpath, dirnames, filenames in os.walk(root, followlinks=False):
        d = Path(dirpath)
        if any(d == s or s in d.parents for s in skip):
            dirnames[:] = []
            continue
        for n in dirnames + filenames:
            p = d / n
            if any(p == s for s in skip):
                continue
            st = os.lstat(p)
            out[str(p.relative_to(root))] = (st.st_mode, st.st_size, st.st_mtime_ns if not os.path.isdir(p) else 0)
    return out


def _in_process(argv: list[str]) -> tuple[int, str]:
    from metricnet_data.cli.main import app

    box: dict = {}

    def go():
        r = runner.invoke(app, argv)
        exc = r.exception if not isinstance(r.exception, SystemExit) else None
        tb = ""
        if exc is not None:
            import traceback

            tb = "Traceback\n" + "".join(traceback.format_exception(exc))
        box["r"] = (r.exit_code, r.output + tb)

    t = threading.Thread(target=go, daemon=True)
    t.start()
    t.join(TIMEOUT_S)
    assert not t.is_alive(), f"{argv}: still running after {TIMEOUT_S} s (a hang)"
    return box["r"]


CHILD = """
import json, resource, sys
from typer.testing import CliRunner
from metricnet_data.cli.main import app
r = CliRunner().invoke(app, json.loads(sys.argv[1]))
tb = ""
if r.exception is not None and not isinstance(r.exception, SystemExit):
    import traceback
    tb = "Traceback\\n" + "".join(traceback.format_exception(r.exception))
sys.stdout.write(r.output + tb)
# this process's own peak: VmHWM belongs to the address space made at exec, where ru_maxrss also counts the pages
# of the forked parent (pytest, gigabytes after a long run) that this process shared before its exec
try:
    peak = next(int(l.split()[1]) for l in open("/proc/self/status") if l.startswith("VmHWM:")) / 1024
except (OSError, StopIteration):
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
sys.stdout.write("\\n@@" + json.dumps([r.exit_code, peak]))
"""


def _in_child(argv: list[str]) -> tuple[int, str, float]:
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), str(ROOT / "tests")]), METRICNET_PROGRESS="0")
    try:
        p = subprocess.run([sys.executable, "-c", CHILD, json.dumps(argv)], capture_output=True, text=True,
                           timeout=TIMEOUT_S, env=env)
    except subprocess.TimeoutExpired:
        raise AssertionError(f"{argv}: still running after {TIMEOUT_S} s (a hang); killed") from None
    text, _, tail = p.stdout.rpartition("\n@@")
    assert tail, f"{argv}: the child died (rc {p.returncode}): {p.stderr[-2000:]}"
    code, rss = json.loads(tail)
    return code, text + p.stderr, rss


# kinds that hang an unguarded reader (FIFOs block forever, alias bombs expand without end): run in a child
# process so that a hang is killed at the timeout instead of leaving a thread behind
HANGS = ("recon_fifo", "gnm_fifo", "ros2_fifo", "fifo_file", "weights_depth_fifo", "episodes_fifo",
         "pipeline_alias_bomb", "ros2_metadata_alias_bomb", "original_config_alias_bomb", "recipe_alias_bomb",
         "episodes_alias_bomb")


def _run_cell(door: str, kind: str, tmp: Path):
    typ, argv_of, _, unread = DOORS[door]
    c = Cell(tmp=tmp)
    c.door_input = typ  # type: ignore[attr-defined]
    KINDS[kind](c)
    argv = argv_of(c)
    writable = [c.out] + ([c.ds] if door in ("features", "index") and c.ds else [])
    before = _snapshot(tmp, writable)
    if c.subprocess or kind in HANGS:
        code, text, rss = _in_child(argv)
    else:
        (code, text), rss = _in_process(argv), None
    return c, code, text, rss, before, _snapshot(tmp, writable), unread


@pytest.fixture(scope="module")
def cells_base(tmp_path_factory):
    return tmp_path_factory.mktemp("matrix")


@pytest.mark.parametrize("door, kind", CELLS, ids=[f"{d}-{k}" for d, k in CELLS])
def test_hostile_cell(door, kind, cells_base):
    tmp = cells_base / "cells" / f"{door.replace(' ', '_').replace('/', '_')}-{kind}"
    tmp.mkdir(parents=True)
    c, code, text, rss, before, after, unread = _run_cell(door, kind, tmp)
    ok = {2, 3} | ({1} if door == "verify" else set()) | ({0} if kind in unread else set())
    flat = " ".join(text.split())
    assert "Traceback" not in text, f"{door} x {kind}: a traceback:\n{text[-3000:]}"
    assert code in ok, f"{door} x {kind}: exit {code} (expected {sorted(ok)}):\n{text[-2000:]}"
    assert before == after, (f"{door} x {kind}: files outside the output changed: "
                             f"{sorted(set(before.items()) ^ set(after.items()))[:6]}")
    if code != 0 and c.want:
        said = flat.lower() + " " + _rejections(c).lower()
        named = any(w in said for w in c.want.split("|"))
        assert named, f"{door} x {kind}: the danger is not named:\n{flat[-1500:]}"
    for rel in c.never:
        assert not (c.out / rel).exists(), f"{door} x {kind}: {rel} read through a link and written"
    if rss is not None:
        assert rss < MAX_RSS_MB, f"{door} x {kind}: peak memory {rss:.0f} MB (at most {MAX_RSS_MB} MB)"
    if c.good_source is not None and code == 3:
        m = json.loads((c.out / "manifest.json").read_text())
        ok_sources = {s["key"] for s in m["sources"] if s["status"] == "ok"}
        assert any(c.good_source in k for k in ok_sources), f"{door} x {kind}: the good source was lost: {m['sources']}"
    if "\x1b" in (c.name or ""):
        assert "\x1b" not in text, f"{door} x {kind}: a terminal escape sequence printed raw"


def _rejections(c: Cell) -> str:
    m = c.out / "manifest.json"
    if not m.is_file():
        return ""
    return " ".join(s.get("reason", "") for s in json.loads(m.read_text()).get("sources", []))


def test_every_door_has_cells():
    # guards the table: each command that reads user files is in it, with at least one hostile kind
    assert len(CELLS) >= 40
    assert all(kinds for _, _, kinds, _ in DOORS.values())
    assert set(k for _, k in CELLS) <= set(KINDS)
