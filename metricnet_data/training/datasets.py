"""Torch datasets over one or more format-v1 datasets: MetricNet samples and policy (NoMaD/FlowNav) samples.

What is held in memory: the segment index (a few numpy arrays, ~20 bytes per segment) and every trajectory's
poses (read once at start, 24 bytes per frame). Images stay in the HDF5 shards and are read per sample through
:class:`~metricnet_data.store.shard_reader.ShardReader`, which opens files lazily in each process (DataLoader
workers open their own handles) and keeps a bounded number open. Each JPEG a sample needs is decoded once, at
the smallest DCT-reduced resolution that still covers the output size (see ``preprocess.decode_jpeg``).

Every sample is a pure function of (index, seed, epoch): random goal draws of :class:`PolicyDataset` use a
generator seeded with ``(seed, epoch, index)``; call ``set_epoch`` before each epoch (it reaches DataLoader
workers when they are started per epoch, i.e. ``persistent_workers=False``).

Typical training use::

    ds = PolicyDataset(["data/recon", "data/sacson"], weights=[1.0, 2.0])
    sampler = make_weighted_sampler(ds, seed=0)          # each dataset drawn with its weight
    loader = DataLoader(ds, batch_size=256, sampler=sampler, num_workers=8)
    for epoch in range(epochs):
        ds.set_epoch(epoch); sampler.set_epoch(epoch)
        for batch in loader: ...
    checkpoint["action_stats"] = ds.action_stats.to_dict(); checkpoint["labels"] = ds.label_config
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Sequence

import numpy as np
import torch
from torch.utils.data import Dataset, Sampler

from ..core.geometry import to_local
from ..core.labels import deltas
from ..core.normalization import MinMax, to_unit_range
from ..store.dataset import open_dataset
from ..store.layout import DatasetError
from ..store.shard_reader import ShardReader
from ..models.preprocess import PREPROCESS_CONFIG, load_frame, load_frame_uint8

SPLITS = ("train", "test", "all")


@dataclass(frozen=True)
class PolicyPlan:
    """Which frames one policy sample uses (cheap to compute; what ``__getitem__`` then loads)."""

    index: int
    traj: int  # trajectory number inside the dataset object
    traj_id: str
    t: int
    stride: int
    context_frames: tuple[int, ...]  # oldest first, the current frame t last
    goal_traj: int
    goal_traj_id: str
    goal_frame: int
    distance: int  # strided steps from t to the goal (max_goal_dist for negatives)
    negative: bool
    action_mask: bool
    mirror: bool = False  # the sample seen in a mirror: every frame flipped left-right, the waypoints' y negated


class _SegmentDataset(Dataset):
    """Segments and poses of several datasets, and per-process image access. Not used directly."""

    def __init__(self, roots, split: str = "train", weights: Sequence[float] | None = None, horizon: int = 8,
                 context: int = 1, seed: int = 0, uint8_images: bool = False, features=None, mirror: float = 0.0):
        if isinstance(roots, (str, Path)):
            roots = [roots]
        self.roots = [str(r) for r in roots]
        if not self.roots:
            raise ValueError("no dataset given: pass at least one dataset folder")
        if split not in SPLITS:
            raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
        if weights is not None:
            if not isinstance(weights, (list, tuple)) or not all(
                    isinstance(w, (int, float)) and not isinstance(w, bool) for w in weights):
                raise ValueError(f"sampling weights (data.weights) must be a list of numbers, one per dataset "
                                 f"(got {weights!r}), e.g. --set 'data.weights=[1.0, 2.0]'")
            weights = [float(w) for w in weights]
            if len(weights) != len(self.roots):
                raise ValueError(f"{len(weights)} sampling weights for {len(self.roots)} datasets")
            if any(not np.isfinite(w) or w < 0 for w in weights) or sum(weights) <= 0:
                raise ValueError(f"sampling weights must be finite, >= 0 and not all 0 (got {weights})")
        self.split = split
        self.weights = weights
        self.horizon = int(horizon)
        self.context = int(context)
        self.seed = int(seed)
        self.epoch = 0
        self.uint8_images = bool(uint8_images)  # images uint8 (normalised later on the device) or float32
        self._frame = load_frame_uint8 if uint8_images else load_frame
        self.datasets: list = []  # a store.dataset.Dataset per root
        self._load()
        self._readers: list[ShardReader] | None = None
        # frozen-encoder features instead of images (training.features): one read-only store per dataset
        self.features = features
        self._stores = None
        if features is not None:
            self._stores = [ds.feature_store(features) for ds in self.datasets]
        # the mirror augmentation: with probability `mirror` a training sample is seen in a mirror (every frame
        # flipped left-right, the waypoints' y negated); exact for centred cameras (the synthetic ones)
        if not 0.0 <= float(mirror) <= 1.0:
            raise ValueError(f"data.mirror must be a probability in [0, 1] (got {mirror})")
        self.mirror = float(mirror)
        self._mirror_stores = None
        if features is not None and self.mirror > 0:
            self._mirror_stores = [ds.feature_store(features.mirrored()) for ds in self.datasets]

    def decode(self, k: int, frame: int, data: bytes, size: int) -> torch.Tensor:
        """One preprocessed frame; an undecodable JPEG names the dataset, shard, trajectory and frame."""
        try:
            return self._frame(data, size)
        except ValueError as e:
            root = self.roots[int(self._traj_root[k])]
            raise DatasetError(f"{root}: shard {self._shards[self._traj_shard[k]]}, trajectory {self.traj_id(k)}, "
                               f"frame {frame}: {e}; run `metricnet-data verify {root}`") from None

    def feats(self, k: int, frames: Sequence[int], mirror: bool = False) -> torch.Tensor:
        """Cached float16 features (n, C, h, w) of frames of trajectory number k (of the mirrored frames)."""
        stores = self._mirror_stores if mirror else self._stores
        arr = stores[int(self._traj_root[k])].frames(self.traj_id(k), frames)
        return torch.from_numpy(np.ascontiguousarray(arr))

    def feats_of(self, wanted: Sequence[tuple[int, int, bool]]) -> torch.Tensor:
        """Cached float16 features (n, C, h, w) of the frames ``wanted``, each (trajectory number, frame, mirrored),
        in that order: one store read per trajectory (and mirror), each frame read once."""
        groups: dict[tuple[bool, int], list[int]] = {}
        for j, (k, _f, m) in enumerate(wanted):
            groups.setdefault((bool(m), int(k)), []).append(j)
        out = None
        for (m, k), js in groups.items():
            frames = np.asarray([wanted[j][1] for j in js], dtype=np.int64)
            uniq, inv = np.unique(frames, return_inverse=True)
            stores = self._mirror_stores if m else self._stores
            arr = stores[int(self._traj_root[k])].frames(self.traj_id(k), uniq)
            if out is None:
                out = np.empty((len(wanted), *arr.shape[1:]), dtype=arr.dtype)
            out[js] = arr[inv.reshape(-1)]
        return torch.from_numpy(out)

    def batch_waypoints(self, idx: np.ndarray) -> np.ndarray:
        """``metric_waypoints`` of the samples ``idx`` (B, H, 2), the same float64 values sample by sample."""
        k, t, s = self._seg_traj[idx], self._seg_t[idx].astype(np.int64), self._seg_stride[idx].astype(np.int64)
        now = self._traj_start[k] + t
        pts = self._pos[now[:, None] + s[:, None] * np.arange(1, self.horizon + 1)]
        # the same scalar cos/sin of each yaw as to_local, then the same element-wise arithmetic
        yaw = [float(y) for y in self._yaw[now]]
        c = np.asarray([np.cos(y) for y in yaw], dtype=np.float64)[:, None]
        sn = np.asarray([np.sin(y) for y in yaw], dtype=np.float64)[:, None]
        d = np.asarray(pts, dtype=np.float64) - np.asarray(self._pos[now], dtype=np.float64)[:, None]
        return np.stack([c * d[..., 0] + sn * d[..., 1], -sn * d[..., 0] + c * d[..., 1]], axis=-1)

    def get_batch(self, indices: Sequence[int]) -> dict:
        """The samples ``indices`` as one batch, equal to the default collation of ``self[i]`` for each i."""
        from torch.utils.data import default_collate

        return default_collate([self[int(i)] for i in indices])

    # ---- index ----------------------------------------------------------------------------------------
    @property
    def manifests(self) -> list[dict]:
        """Each dataset's checked manifest, in the order of ``roots``."""
        return [ds.manifest for ds in self.datasets]

    def _open(self, root: str):
        ds = open_dataset(root)
        labels = ds.labels
        if int(labels.get("horizon", -1)) != self.horizon:
            raise DatasetError(
                f"{root}: its segments were labelled with horizon {labels.get('horizon')}, the loader asks for "
                f"{self.horizon}; rebuild the index (`metricnet-data index {root} --horizon {self.horizon}`) or "
                f"pass horizon={labels.get('horizon')}")
        if int(labels.get("context", 1)) < self.context:
            raise DatasetError(
                f"{root}: its segments guarantee {labels.get('context')} context frames, the loader needs "
                f"{self.context}; rebuild the index (`metricnet-data index {root} --context {self.context}`)")
        ds.check_index()
        return ds

    def _load(self) -> None:
        pos, yaw, traj_len, traj_root, traj_shard, traj_ids = [], [], [], [], [], []
        seg_traj, seg_t, seg_stride, seg_phi, seg_root = [], [], [], [], []
        self._shards: list[str] = []
        shard_code: dict[tuple[int, str], int] = {}
        for r, root in enumerate(self.roots):
            ds = self._open(root)
            self.datasets.append(ds)
            segs = ds.segments(columns=["traj_id", "shard", "t", "stride", "phi_gt", "split"])
            if self.split != "all":
                segs = segs[segs["split"] == self.split]
            wanted = set(segs["traj_id"].unique())
            local: dict[str, int] = {}
            listed = set(ds.shard_names)
            for sh in sorted(set(segs["shard"].unique())):
                if sh not in listed:
                    raise DatasetError(f"{root}: segments.parquet names shard {str(sh)[:80]!r}, which the manifest "
                                       f"does not list; run `metricnet-data verify {root}`")
                path = ds.shard_path(sh)
                if not path.is_file():
                    raise DatasetError(f"{path}: shard missing; run `metricnet-data verify {root}`")
                ds.checked_shard_path(sh)  # the bytes the manifest lists, hashed once per file
                code = shard_code.setdefault((r, sh), len(self._shards))
                if code == len(self._shards):
                    self._shards.append(sh)
                for tp in ds.poses(sh):
                    if tp.traj_id not in wanted or tp.traj_id in local:
                        continue
                    local[tp.traj_id] = len(traj_ids)
                    traj_ids.append(tp.traj_id)
                    pos.append(tp.position)
                    yaw.append(tp.yaw)
                    traj_len.append(tp.num_frames)
                    traj_root.append(r)
                    traj_shard.append(code)
            k = segs["traj_id"].map(local)
            if k.isna().any():
                missing = sorted(set(segs["traj_id"][k.isna()]))[:5]
                raise DatasetError(f"{root}: segments name trajectories absent from their shards ({missing}); "
                                   f"run `metricnet-data verify {root}`")
            # compact columns (22 bytes per segment): shared copy-on-write by forked workers, never copied
            seg_traj.append(k.to_numpy(np.int32))
            seg_t.append(segs["t"].to_numpy(np.int32))
            seg_stride.append(segs["stride"].to_numpy(np.int32))
            seg_phi.append(segs["phi_gt"].to_numpy(np.float64))
            seg_root.append(np.full(len(segs), r, dtype=np.int16))
        self._traj_ids = np.array(traj_ids, dtype=object)
        self._traj_len = np.asarray(traj_len, dtype=np.int64)
        self._traj_root = np.asarray(traj_root, dtype=np.int64)
        self._traj_shard = np.asarray(traj_shard, dtype=np.int64)
        self._traj_start = np.concatenate([[0], np.cumsum(self._traj_len)[:-1]]).astype(np.int64)
        self._pos = np.concatenate(pos) if pos else np.zeros((0, 2))
        self._yaw = np.concatenate(yaw) if yaw else np.zeros(0)
        self._seg_traj = np.concatenate(seg_traj)
        self._seg_t = np.concatenate(seg_t)
        self._seg_stride = np.concatenate(seg_stride)
        self._seg_phi = np.concatenate(seg_phi)
        self._seg_root = np.concatenate(seg_root)
        self.root_counts = np.bincount(self._seg_root, minlength=len(self.roots))
        if len(self._seg_t) == 0:
            raise DatasetError(f"no {self.split} segments in {', '.join(self.roots)}")
        n = self._traj_len[self._seg_traj]
        lo = self._seg_t.astype(np.int64) - (self.context - 1) * self._seg_stride
        hi = self._seg_t.astype(np.int64) + self.horizon * self._seg_stride
        bad = (lo < 0) | (hi >= n) | (self._seg_phi <= 0) | ~np.isfinite(self._seg_phi)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            root = self.roots[int(self._seg_root[i])]
            raise DatasetError(f"{root}: segment of {self._traj_ids[self._seg_traj[i]]} at t={self._seg_t[i]} "
                               f"stride {self._seg_stride[i]} points outside its trajectory or has phi_gt "
                               f"{self._seg_phi[i]}; run `metricnet-data verify {root}`")

    def memory_bytes(self) -> int:
        """Bytes held by the index and poses (what a worker shares with the main process)."""
        return int(sum(a.nbytes for a in (self._seg_traj, self._seg_t, self._seg_stride, self._seg_phi,
                                          self._seg_root, self._pos, self._yaw, self._traj_len, self._traj_root,
                                          self._traj_shard, self._traj_start)))

    @property
    def label_config(self) -> dict:
        """The labelling definitions the samples follow (for checkpoints): common fields plus each dataset's."""
        first = self.manifests[0].get("labels", {})
        return {
            "image_size": getattr(self, "image_size", None),
            "horizon": self.horizon,
            "context": self.context,
            "phi_definition": first.get("phi_definition", ""),
            "waypoints": "future poses t + k*stride (k = 1..horizon) in the frame of pose t (x forward, y left), "
                         "divided by phi_gt",
            "split": self.split,
            "datasets": [{"root": root, "name": m.get("name", ""), "labels": m.get("labels", {}),
                          "segments": int(c)} for root, m, c in zip(self.roots, self.manifests, self.root_counts)],
            "preprocess": copy.deepcopy(PREPROCESS_CONFIG),
            "mirror": self.mirror,
        }

    def __len__(self) -> int:
        return len(self._seg_t)

    @property
    def phis(self) -> np.ndarray:
        """phi_gt (m) of every sample, in sample order, without touching images (a read-only view)."""
        v = self._seg_phi.view()
        v.flags.writeable = False
        return v

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def sample_weights(self) -> np.ndarray:
        """Per-sample probabilities: each dataset drawn with its weight, uniformly within it."""
        w = np.asarray(self.weights if self.weights is not None else self.root_counts, dtype=np.float64)
        counts = np.maximum(self.root_counts, 1)
        p = (w / w.sum() / counts)[self._seg_root]
        return p / p.sum()

    # ---- one segment ----------------------------------------------------------------------------------
    def segment(self, i: int) -> tuple[int, int, int, float]:
        """(trajectory number, t, stride, phi_gt) of sample i."""
        if not 0 <= i < len(self):
            raise IndexError(f"sample {i} out of range (dataset has {len(self)})")
        return int(self._seg_traj[i]), int(self._seg_t[i]), int(self._seg_stride[i]), float(self._seg_phi[i])

    def traj_id(self, k: int) -> str:
        return str(self._traj_ids[k])

    def metric_waypoints(self, i: int) -> np.ndarray:
        """The horizon future poses (H, 2) of sample i in metres, in the current frame."""
        k, t, s, _ = self.segment(i)
        base = self._traj_start[k]
        idx = base + t + s * np.arange(1, self.horizon + 1)
        return to_local(self._pos[idx], self._pos[base + t], float(self._yaw[base + t]))

    def normalised_waypoints(self, i: int) -> np.ndarray:
        return self.metric_waypoints(i) / self.segment(i)[3]

    def _reader(self, r: int) -> ShardReader:
        if self._readers is None:  # at most ~48 shard files open per process across all datasets
            per_root = max(8, 48 // len(self.roots))
            self._readers = [ds.reader(max_open=per_root) for ds in self.datasets]
        return self._readers[r]

    def jpegs(self, k: int, frames: Sequence[int]) -> list[bytes]:
        """JPEG bytes of frames of trajectory number k."""
        return self._reader(int(self._traj_root[k])).jpegs(self._shards[self._traj_shard[k]], self.traj_id(k), frames)

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_readers"] = None  # every process opens its own files
        return state


MAX_DEPTH_PIXELS = 2048 * 2048  # a depth frame larger than this is refused before it is read
DEPTH_READ_PIXELS = 1 << 22  # pixels of depth held in memory at once (a few frames a read)
MAX_DEPTH_CHUNK_BYTES = 64 << 20  # an HDF5 chunk of depth larger than this is refused (reads inflate whole chunks)
DEPTH_MEMO_BYTES = 256 << 20  # the per-process memo of depth cells is cleared beyond this
_MISSING = object()


def _cell_means(d: np.ndarray, rows: np.ndarray, cols: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(n, H, W) range in metres -> ((n, cells) mean log range of the valid pixels, (n, cells) mask)."""
    valid = np.isfinite(d) & (d > 0)
    with np.errstate(over="ignore", invalid="ignore"):
        logd = np.where(valid, np.log(np.clip(np.where(valid, d, 1.0), 1e-3, 1e3)), 0.0)
    sums = np.add.reduceat(np.add.reduceat(logd, rows, axis=1), cols, axis=2)
    counts = np.add.reduceat(np.add.reduceat(valid.astype(np.float64), rows, axis=1), cols, axis=2)
    m = counts > 0
    tgt = np.where(m, sums / np.maximum(counts, 1), 0.0).reshape(len(d), -1).astype(np.float32)
    return tgt, m.reshape(len(d), -1).astype(np.float32)


class MetricNetDataset(_SegmentDataset):
    """MetricNet samples: the current frame and the normalised future trajectory, with phi_gt as the target.

    Sample: ``image`` float32 (3, S, S) ImageNet-normalised RGB (4:3 centre crop; with ``uint8_images`` uint8 RGB,
    normalised on the device by ``preprocess.normalise_batch``), ``waypoints`` float32 (H, 2)
    = A / phi_gt in the current frame, ``phi`` float32 () metres, ``stride`` int64, ``dataset_index`` int64
    (position of its dataset in ``roots``).
    """

    def __init__(self, roots, split: str = "train", weights: Sequence[float] | None = None, image_size: int = 224,
                 horizon: int = 8, seed: int = 0, uint8_images: bool = False, features=None, mirror: float = 0.0,
                 depth_cells: tuple[int, int] | None = None):
        super().__init__(roots, split, weights, horizon=horizon, context=1, seed=seed, uint8_images=uint8_images,
                         features=features, mirror=mirror)
        self.image_size = int(image_size)
        # the auxiliary depth target (model.aux_depth): the renderer's depth of the frame, as log metres per image
        # cell of a (h, w) grid; trajectories without depth (real recordings) give a zero mask
        self.depth_cells = None if depth_cells is None else (int(depth_cells[0]), int(depth_cells[1]))

    def depth_target(self, k: int, t: int, mirror: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """(log depth, mask), each (h*w,) float32 row-major over the image cells, of frame t of trajectory k: the
        mean log range of the valid pixels (> 0, finite; 0 marks pixels outside a fisheye's field of view) of each
        cell of the 4:3 centre crop; mask 0 where a cell has none, or the trajectory has no depth. A trajectory's
        cells are computed once, from bounded reads of its depth (per process; 16 bytes a frame and cell)."""
        memo = self.__dict__.setdefault("_depth_memo", {})
        cells = memo.get(k, _MISSING)
        if cells is not _MISSING and mirror and cells is not None and cells[1] is None:
            cells = _MISSING  # computed without the mirrored cells (mirror 0): once more, with them
        if cells is _MISSING:
            if self.__dict__.get("_depth_memo_bytes", 0) > DEPTH_MEMO_BYTES:
                memo.clear()
                self._depth_memo_bytes = 0
            cells = memo[k] = self._depth_cells_of(k, mirrored=mirror or self.mirror > 0)
            self._depth_memo_bytes = self.__dict__.get("_depth_memo_bytes", 0) + sum(
                a.nbytes for pair in (cells or ()) if pair is not None for a in pair)
        if cells is None:
            n = self.depth_cells[0] * self.depth_cells[1]
            return np.zeros(n, np.float32), np.zeros(n, np.float32)
        target, mask = cells[1] if mirror else cells[0]
        return target[t], mask[t]

    def __getstate__(self):
        state = super().__getstate__()
        state.pop("_depth_memo", None)  # each process computes its own
        state.pop("_depth_memo_bytes", None)
        return state

    def _depth_cells_of(self, k: int, mirrored: bool = True):
        import h5py

        from ..models.preprocess import crop_box

        gh, gw = self.depth_cells
        n = int(self._traj_len[k])
        reader = self._reader(int(self._traj_root[k]))
        shard, tid = self._shards[self._traj_shard[k]], self.traj_id(k)
        root = self.roots[int(self._traj_root[k])]
        flips = (False, True) if mirrored else (False,)  # the mirrored cells only where samples mirror
        acc = {f: [] for f in flips}
        try:
            grp = reader.group(shard, tid)
            ds = grp.get("depth") if "depth" in grp else None
            if ds is None:
                return None
            if not isinstance(ds, h5py.Dataset):
                raise ValueError(f"'depth' is a {type(ds).__name__}, not a dataset")
            if ds.ndim != 3 or ds.shape[0] < n or ds.shape[1] * ds.shape[2] > MAX_DEPTH_PIXELS or not (
                    np.issubdtype(ds.dtype, np.floating) or np.issubdtype(ds.dtype, np.unsignedinteger)):
                raise ValueError(f"depth dataset of shape {ds.shape} and dtype {ds.dtype}: expected (frames, H, W), "
                                 f"a frame per pose, float metres or uint16 millimetres, at most {MAX_DEPTH_PIXELS} "
                                 "pixels a frame")
            if ds.chunks is not None and int(np.prod(ds.chunks)) * ds.dtype.itemsize > MAX_DEPTH_CHUNK_BYTES:
                raise ValueError(f"depth chunks of {ds.chunks}: over {MAX_DEPTH_CHUNK_BYTES >> 20} MB each (a read "
                                 "decompresses whole chunks)")
            x0, y0, w, h = crop_box(ds.shape[2], ds.shape[1])
            if h < gh or w < gw:
                raise ValueError(f"depth frames of {ds.shape[2]}x{ds.shape[1]}: the 4:3 crop {w}x{h} is smaller "
                                 f"than the {gw}x{gh} grid of image cells")
            rows = np.linspace(0, h, gh + 1).round().astype(int)[:-1]
            cols = np.linspace(0, w, gw + 1).round().astype(int)[:-1]
            per = max(1, DEPTH_READ_PIXELS // (h * w))  # frames a read: at most DEPTH_READ_PIXELS pixels in memory
            for lo in range(0, n, per):
                d = np.asarray(ds[lo:min(n, lo + per), y0:y0 + h, x0:x0 + w], np.float64)
                if np.issubdtype(ds.dtype, np.integer):
                    d = d / 1000.0
                for flip in flips:
                    acc[flip].append(_cell_means(d[:, :, ::-1] if flip else d, rows, cols))
        except (KeyError, OSError, ValueError, TypeError, MemoryError) as e:
            raise DatasetError(f"{root}: shard {shard}, trajectory {tid}: unreadable depth ({type(e).__name__}: "
                               f"{e}); run `metricnet-data verify {root}`") from None
        plain, mirrored = ((np.concatenate([a[0] for a in acc[f]]), np.concatenate([a[1] for a in acc[f]]))
                           if f in acc else None for f in (False, True))
        return plain, mirrored

    def mirrored(self, i: int) -> bool:
        """Whether sample i is seen in a mirror this epoch; deterministic in (seed, epoch, i)."""
        return self.mirror > 0 and np.random.default_rng([self.seed, self.epoch, int(i)]).random() < self.mirror

    def __getitem__(self, i: int) -> dict:
        i = int(i)
        k, t, s, phi = self.segment(i)
        wp = self.metric_waypoints(i) / phi
        mirror = self.mirrored(i)
        if self.features is not None:
            image = {"feat": self.feats(k, [t], mirror)[0]}
        else:
            frame = self.decode(k, t, self.jpegs(k, [t])[0], self.image_size)
            image = {"image": torch.flip(frame, dims=[-1]) if mirror else frame}
        if mirror:  # the same path in the mirrored room: the same scale
            wp = wp * np.array([1.0, -1.0])
        if self.depth_cells is not None:
            target, mask = self.depth_target(k, t, mirror)
            image.update(depth_cells=torch.from_numpy(target), depth_mask=torch.from_numpy(mask))
        return {
            **image,
            "waypoints": torch.from_numpy(wp.astype(np.float32)),
            "phi": torch.tensor(phi, dtype=torch.float32),
            "stride": torch.tensor(s, dtype=torch.int64),
            "dataset_index": torch.tensor(int(self._seg_root[i]), dtype=torch.int64),
        }


    def get_batch(self, indices: Sequence[int]) -> dict:
        """The samples ``indices`` as one batch, equal to the default collation of ``self[i]`` for each i (cached
        features: vectorised, one feature read per trajectory)."""
        if self.features is None:
            return super().get_batch(indices)
        idx = np.asarray([int(i) for i in indices], dtype=np.int64)
        if idx.size and (idx.min() < 0 or idx.max() >= len(self)):
            bad = idx[(idx < 0) | (idx >= len(self))][0]
            raise IndexError(f"sample {bad} out of range (dataset has {len(self)})")
        k, t = self._seg_traj[idx], self._seg_t[idx]
        phi = self._seg_phi[idx]
        mirror = [self.mirrored(int(i)) for i in idx]
        wp = self.batch_waypoints(idx) / phi[:, None, None]
        wp[np.asarray(mirror, dtype=bool), :, 1] *= -1.0  # the same path in the mirrored room: the same scale
        out = {"feat": self.feats_of([(int(a), int(b), m) for a, b, m in zip(k, t, mirror)])}
        if self.depth_cells is not None:
            cells = [self.depth_target(int(a), int(b), m) for a, b, m in zip(k, t, mirror)]
            out.update(depth_cells=torch.from_numpy(np.stack([c[0] for c in cells])),
                       depth_mask=torch.from_numpy(np.stack([c[1] for c in cells])))
        out.update(
            waypoints=torch.from_numpy(wp.astype(np.float32)),
            phi=torch.from_numpy(phi.astype(np.float32)),
            stride=torch.from_numpy(self._seg_stride[idx].astype(np.int64)),
            dataset_index=torch.from_numpy(self._seg_root[idx].astype(np.int64)),
        )
        return out


class PolicyDataset(_SegmentDataset):
    """Policy samples as NoMaD trains: context frames, a goal frame (or a negative), normalised actions.

    Goal: with probability ``negative_prob`` a random frame of another trajectory of the same dataset and split
    (a *negative*: ``distance`` = ``max_goal_dist``, ``action_mask`` 0); otherwise frame ``t + d*stride`` of the
    same trajectory, d uniform in ``[min_goal_dist, min(max_goal_dist, (T-1-t)//stride)]``. ``action_mask`` is 1
    for positives with ``min_action_dist <= d <= max_action_dist`` (NoMaD: 3 < d < 20, i.e. 4..19).
    NoMaD itself never draws d = 0 as a positive (offset 0 means "negative"); set ``min_goal_dist=1`` for that.

    Sample (images uint8 RGB with ``uint8_images``, as MetricNetDataset):
    ``obs`` float32 (3*context, S, S) frames t-(context-1)*stride .. t, oldest first, stacked on
    channels; ``goal`` float32 (3, S, S); ``actions`` float32 (H, 2) deltas of A / phi_gt mapped to [-1, 1] with
    ``action_stats`` (not clipped); ``waypoints`` float32 (H, 2) = A / phi_gt; ``distance`` int64;
    ``action_mask`` float32; ``phi`` float32; ``goal_is_negative`` bool; ``stride``, ``dataset_index`` int64.
    """

    def __init__(self, roots, split: str = "train", weights: Sequence[float] | None = None, image_size: int = 96,
                 context: int = 4, horizon: int = 8, max_goal_dist: int = 20, min_goal_dist: int = 0,
                 min_action_dist: int = 4, max_action_dist: int = 19, negative_prob: float = 0.05, seed: int = 0,
                 action_stats: MinMax | dict | None = None, uint8_images: bool = False, features=None,
                 mirror: float = 0.0):
        super().__init__(roots, split, weights, horizon=horizon, context=context, seed=seed,
                         uint8_images=uint8_images, features=features, mirror=mirror)
        if not 0 <= min_goal_dist <= min(max_goal_dist, horizon):
            raise ValueError(f"need 0 <= min_goal_dist <= max_goal_dist and <= horizon (the distance every segment "
                             f"guarantees); got {min_goal_dist}, {max_goal_dist}, {horizon}")
        if not 0.0 <= negative_prob <= 1.0:
            raise ValueError(f"negative_prob must be in [0, 1] (got {negative_prob})")
        self.image_size = int(image_size)
        self.max_goal_dist = int(max_goal_dist)
        self.min_goal_dist = int(min_goal_dist)
        self.min_action_dist = int(min_action_dist)
        self.max_action_dist = int(max_action_dist)
        self.negative_prob = float(negative_prob)
        self.action_stats, self.action_stats_source = self._action_stats(action_stats)
        if self.mirror > 0 and self.action_stats_source != "given":
            # a mirrored sample negates the lateral deltas: the lateral range must hold both signs
            lo, hi = list(self.action_stats.min), list(self.action_stats.max)
            m = max(abs(lo[1]), abs(hi[1]))
            lo[1], hi[1] = -m, m
            self.action_stats = MinMax(tuple(lo), tuple(hi), self.action_stats.count)
        self._build_negative_pools()

    def _action_stats(self, given) -> tuple[MinMax, str]:
        if given is not None:
            return (given if isinstance(given, MinMax) else MinMax.from_dict(given)), "given"
        merged = None
        for m in self.manifests:
            d = m.get("label_stats", {}).get("delta")
            if not d or d.get("fallback") or not d.get("count"):
                continue
            mm = MinMax.from_dict(d)
            merged = mm if merged is None else merged.merge(mm)
        if merged is None:
            return MinMax.nomad_default(), "nomad_default"
        return merged, "manifest"

    @property
    def label_config(self) -> dict:
        cfg = super().label_config
        cfg.update({
            "actions": "per-step deltas of waypoints / phi_gt mapped to [-1, 1] per axis with action_stats",
            "action_stats": self.action_stats.to_dict(),
            "action_stats_source": self.action_stats_source,
            "max_goal_dist": self.max_goal_dist, "min_goal_dist": self.min_goal_dist,
            "action_distance": [self.min_action_dist, self.max_action_dist], "negative_prob": self.negative_prob,
        })
        return cfg

    def _build_negative_pools(self) -> None:
        # trajectory numbers are contiguous per dataset (loaded root by root)
        n = len(self._traj_ids)
        self._root_first = np.searchsorted(self._traj_root, np.arange(len(self.roots)), side="left")
        self._root_last = np.searchsorted(self._traj_root, np.arange(len(self.roots)), side="right")
        self._has_negatives = n > 1 and self.negative_prob > 0

    def _other_trajectory(self, k: int, rng: np.random.Generator) -> int:
        r = int(self._traj_root[k])
        lo, hi = int(self._root_first[r]), int(self._root_last[r])
        if hi - lo < 2:  # alone in its dataset: take one from any dataset
            lo, hi = 0, len(self._traj_ids)
        j = lo + int(rng.integers(hi - lo - 1))
        return j + 1 if j >= k else j

    def plan(self, i: int) -> PolicyPlan:
        """The frames sample i uses; deterministic in (seed, epoch, i)."""
        k, t, s, _ = self.segment(int(i))
        rng = np.random.default_rng([self.seed, self.epoch, int(i)])
        context = tuple(t - s * c for c in range(self.context - 1, -1, -1))
        negative = self._has_negatives and rng.random() < self.negative_prob
        if negative:
            g = self._other_trajectory(k, rng)
            frame = int(rng.integers(self._traj_len[g]))
            d = self.max_goal_dist
        else:
            g = k
            top = max(min(self.max_goal_dist, (int(self._traj_len[k]) - 1 - t) // s), self.min_goal_dist)
            d = int(rng.integers(self.min_goal_dist, top + 1))
            frame = t + d * s
        mask = (not negative) and self.min_action_dist <= d <= self.max_action_dist
        mirror = self.mirror > 0 and rng.random() < self.mirror  # drawn last: mirror 0 keeps the other draws
        return PolicyPlan(int(i), k, self.traj_id(k), t, s, context, g, self.traj_id(g), frame, d, bool(negative),
                          bool(mask), bool(mirror))

    def __getitem__(self, i: int) -> dict:
        i = int(i)
        p = self.plan(i)
        size = self.image_size
        frames = list(p.context_frames)
        if not p.negative and p.goal_frame not in frames:
            frames.append(p.goal_frame)  # read with the context frames; d = 0 reuses the current frame
        if self.features is not None:
            fe = self.feats(p.traj, frames, p.mirror)
            decoded = dict(zip(frames, fe))
            goal = self.feats(p.goal_traj, [p.goal_frame], p.mirror)[0] if p.negative else decoded[p.goal_frame]
            images = {"obs_feat": torch.stack([decoded[f] for f in p.context_frames]), "goal_feat": goal}
        else:
            decoded = {f: self.decode(p.traj, f, b, size) for f, b in zip(frames, self.jpegs(p.traj, frames))}
            if p.negative:
                goal = self.decode(p.goal_traj, p.goal_frame, self.jpegs(p.goal_traj, [p.goal_frame])[0], size)
            else:
                goal = decoded[p.goal_frame]
            if p.mirror:
                decoded = {f: torch.flip(v, dims=[-1]) for f, v in decoded.items()}
                goal = torch.flip(goal, dims=[-1])
            images = {"obs": torch.cat([decoded[f] for f in p.context_frames], dim=0), "goal": goal}
        wp = self.metric_waypoints(i) / self._seg_phi[i]
        if p.mirror:
            wp = wp * np.array([1.0, -1.0])
        actions = to_unit_range(deltas(wp), self.action_stats)
        return {
            **images,
            "actions": torch.from_numpy(actions.astype(np.float32)),
            "waypoints": torch.from_numpy(wp.astype(np.float32)),
            "distance": torch.tensor(p.distance, dtype=torch.int64),
            "action_mask": torch.tensor(1.0 if p.action_mask else 0.0, dtype=torch.float32),
            "phi": torch.tensor(float(self._seg_phi[i]), dtype=torch.float32),
            "goal_is_negative": torch.tensor(p.negative, dtype=torch.bool),
            "stride": torch.tensor(p.stride, dtype=torch.int64),
            "dataset_index": torch.tensor(int(self._seg_root[i]), dtype=torch.int64),
        }


    def get_batch(self, indices: Sequence[int]) -> dict:
        """The samples ``indices`` as one batch, equal to the default collation of ``self[i]`` for each i (cached
        features: the per-sample draws of :meth:`plan`, then vectorised labels and one feature read per
        trajectory)."""
        if self.features is None:
            return super().get_batch(indices)
        plans = [self.plan(int(i)) for i in indices]
        idx = np.asarray([p.index for p in plans], dtype=np.int64)
        C = self.context
        wanted = [(p.traj, f, p.mirror) for p in plans for f in p.context_frames]
        wanted += [(p.goal_traj, p.goal_frame, p.mirror) for p in plans]
        fe = self.feats_of(wanted)
        B = len(plans)
        obs = fe[: B * C].reshape(B, C, *fe.shape[1:])
        goal = fe[B * C:]
        wp = self.batch_waypoints(idx) / self._seg_phi[idx][:, None, None]
        wp[np.asarray([p.mirror for p in plans], dtype=bool), :, 1] *= -1.0
        actions = to_unit_range(deltas(wp), self.action_stats)
        return {
            "obs_feat": obs,
            "goal_feat": goal,
            "actions": torch.from_numpy(actions.astype(np.float32)),
            "waypoints": torch.from_numpy(wp.astype(np.float32)),
            "distance": torch.tensor([p.distance for p in plans], dtype=torch.int64),
            "action_mask": torch.tensor([1.0 if p.action_mask else 0.0 for p in plans], dtype=torch.float32),
            "phi": torch.from_numpy(self._seg_phi[idx].astype(np.float32)),
            "goal_is_negative": torch.tensor([p.negative for p in plans], dtype=torch.bool),
            "stride": torch.tensor([p.stride for p in plans], dtype=torch.int64),
            "dataset_index": torch.from_numpy(self._seg_root[idx].astype(np.int64)),
        }


class WeightedDatasetSampler(Sampler[int]):
    """Draws sample indices with replacement: dataset r with probability weights[r] / sum, uniform within it.

    Two-stage draws (dataset, then index) scale to any number of samples (``torch.multinomial`` is limited to
    2**24 categories). Deterministic in (seed, epoch); ``set_epoch`` chooses the epoch, otherwise each pass
    over the sampler advances it by one.
    """

    def __init__(self, dataset: _SegmentDataset, seed: int = 0, num_samples: int | None = None,
                 weights: Sequence[float] | None = None):
        w = weights if weights is not None else dataset.weights
        w = np.asarray(w if w is not None else dataset.root_counts, dtype=np.float64)
        counts = np.asarray(dataset.root_counts)
        if len(w) != len(counts):
            raise ValueError(f"{len(w)} weights for {len(counts)} datasets")
        for r in np.flatnonzero((counts == 0) & (w > 0)):
            raise DatasetError(f"{dataset.roots[r]}: weight {w[r]} but no {dataset.split} segments to draw")
        self.probabilities = torch.as_tensor(w / w.sum(), dtype=torch.float64)
        self.counts = torch.as_tensor(counts, dtype=torch.int64)
        order = np.argsort(dataset._seg_root, kind="stable")  # sample indices grouped by dataset
        self._by_root = torch.as_tensor(order, dtype=torch.int64)
        self._first = torch.as_tensor(np.concatenate([[0], np.cumsum(counts)[:-1]]), dtype=torch.int64)
        self.num_samples = int(num_samples if num_samples is not None else len(dataset))
        self.seed = int(seed)
        self.epoch = 0
        self.generator = torch.Generator()

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return self.num_samples

    def __iter__(self) -> Iterator[int]:
        self.generator.manual_seed(self.seed * 1_000_003 + self.epoch)
        self.epoch += 1
        chunk = 1 << 16
        left = self.num_samples
        while left > 0:
            n = min(chunk, left)
            r = torch.multinomial(self.probabilities, n, replacement=True, generator=self.generator)
            u = torch.rand(n, generator=self.generator, dtype=torch.float64)
            within = torch.clamp((u * self.counts[r]).long(), max=self.counts[r] - 1)
            yield from self._by_root[self._first[r] + within].tolist()
            left -= n


def make_weighted_sampler(dataset: _SegmentDataset, seed: int = 0, num_samples: int | None = None,
                          weights: Sequence[float] | None = None) -> WeightedDatasetSampler:
    """A sampler drawing each dataset with its weight (the dataset's ``weights`` unless given), whatever its size."""
    return WeightedDatasetSampler(dataset, seed=seed, num_samples=num_samples, weights=weights)
