"""What a training run reads: the epoch's batches (seeded permutation, per-rank slices), the loaders, the
datasets of a recipe (with or without the frozen-feature cache), and the statistics and cards a run records
about its data (action normalisation, phi labels, observation spec)."""

from __future__ import annotations

import math
import warnings

import numpy as np
import torch

from ..core.normalization import NOMAD_DELTA_MAX, NOMAD_DELTA_MIN
from ..store.dataset import open_dataset
from ..store.layout import DatasetError
from .distributed import Dist


def epoch_batches(n: int, batch: int, seed: int, epoch: int, dist: Dist, shuffle: bool = True,
                  dataset=None) -> list[list[int]]:
    """The batches (lists of dataset indices) of one epoch for this rank: fixed by (seed, epoch) alone.

    With a ``dataset`` that has sampling ``weights`` (``data.weights`` of the recipe, one per --data folder), the
    epoch's n indices are drawn with replacement, each dataset with its weight (``WeightedDatasetSampler``);
    otherwise they are a permutation."""
    if shuffle and dataset is not None and getattr(dataset, "weights", None) is not None:
        from .datasets import WeightedDatasetSampler

        sampler = WeightedDatasetSampler(dataset, seed=seed, num_samples=n)
        sampler.set_epoch(epoch)
        order = list(sampler)
    elif shuffle:
        g = torch.Generator().manual_seed(int(seed) * 1_000_003 + int(epoch))
        order = torch.randperm(n, generator=g).tolist()
    else:
        order = list(range(n))
    if dist.world > 1:
        per = math.ceil(n / dist.world)
        order = (order + order[: per * dist.world - n])[dist.rank :: dist.world]
    b = max(1, batch // dist.world)
    if not shuffle:
        return [order[i : i + b] for i in range(0, len(order), b)]
    if len(order) < b:  # tiny datasets: one batch of everything (BatchNorm needs > 1 sample)
        return [order] if len(order) > 1 else []
    return [order[i : i + b] for i in range(0, len(order) - b + 1, b)]  # drop the incomplete batch


class BatchedView(torch.utils.data.Dataset):
    """A dataset with ``get_batch(indices)`` (training.datasets) as the DataLoader's batch fetch: each batch is
    built at once (``__getitems__``) instead of sample by sample and collated."""

    def __init__(self, ds):
        self.ds = ds

    def __len__(self) -> int:
        return len(self.ds)

    def __getitem__(self, i):
        return self.ds[i]

    def __getitems__(self, indices):
        return self.ds.get_batch(indices)


def _ready_batch(batch):
    """The collation of a batch :class:`BatchedView` already built."""
    return batch


def make_loader(ds, batches: list[list[int]], workers: int, seed: int, epoch: int, pin: bool):
    from torch.utils.data import DataLoader

    g = torch.Generator().manual_seed(int(seed) * 7919 + int(epoch))
    batched = hasattr(ds, "get_batch")
    return DataLoader(
        BatchedView(ds) if batched else ds,
        batch_sampler=batches,
        collate_fn=_ready_batch if batched else None,
        num_workers=int(workers),
        generator=g,
        pin_memory=pin,
        persistent_workers=False,
        prefetch_factor=4 if workers else None,
    )


def mirror_share(cfg: dict) -> float:
    """The recipe's ``data.mirror``: a probability, or ValueError naming the key."""
    v = (cfg.get("data") or {}).get("mirror") or 0
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0.0 <= float(v) <= 1.0:
        raise ValueError(f"data.mirror must be a probability in [0, 1] (got {v!r})")
    return float(v)


def prepare_features(roots: list[str], cfg: dict, say=print):
    """The FeatureSpec of a cached-feature recipe after caching every dataset (None for image recipes)."""
    from ..models.encoders.frame_encoder import FrameEncoder
    from .features import build_cache, feature_config

    f = feature_config(cfg.get("model") or {})
    if not f:
        return None
    enc = FrameEncoder.from_config(f)
    for r in roots:
        build_cache(r, enc, say=say)
    if mirror_share(cfg) > 0:
        mirrored = FrameEncoder.for_spec(enc.spec.mirrored(), f.get("weights"))
        for r in roots:
            build_cache(r, mirrored, say=say)
    return enc.spec


def build_datasets(kind: str, roots: list[str], cfg: dict, features=None):
    """(train, test) datasets over the format-v1 folders ``roots`` (metricnet_data.training.datasets)."""
    from . import datasets as dsmod

    data = dict(cfg.get("data") or {})
    weights = data.pop("weights", None)
    extra = data.pop("loader", {}) or {}
    mirror = mirror_share(cfg)  # the share of training samples seen in a mirror
    data.pop("mirror", None)
    from .kinds import training_of

    tk = training_of(kind)
    cls, kw = tk.dataset_args(cfg)
    kw["uint8_images"] = True  # images cross the worker queues as uint8 and are normalised on the device
    kw["features"] = features
    kw.update(extra)
    if mirror > 0:
        train = cls(roots, "train", weights, mirror=mirror, **kw)
        kw = tk.after_mirrored_train(train, kw)
    else:
        train = cls(roots, "train", weights, **kw)
    try:
        test = cls(roots, "test", None, **tk.test_kwargs(kw))
    except DatasetError as e:
        if "no test segments" not in str(e):
            raise
        warnings.warn(f"{e}: training without test metrics (re-split with `metricnet-data index DATASET "
                      "--test-fraction F`)", UserWarning)
        test = None
    return train, test


def _stats_to_minmax(obj) -> tuple[list[float], list[float]] | None:
    if obj is None:
        return None
    if callable(obj) and not hasattr(obj, "min"):
        obj = obj()
    if isinstance(obj, dict):
        if "delta" in obj:
            obj = obj["delta"]
        if "min" in obj and "max" in obj:
            return [float(x) for x in obj["min"]], [float(x) for x in obj["max"]]
        return None
    if hasattr(obj, "min") and hasattr(obj, "max"):
        return [float(x) for x in obj.min], [float(x) for x in obj.max]
    return None


def action_stats_of(ds) -> dict:
    """The per-axis delta min/max the policy dataset normalised its actions with (NoMaD fallback otherwise)."""
    for name in ("action_stats", "delta_stats", "action_normalisation", "action_normalization", "stats"):
        if hasattr(ds, name):
            mm = _stats_to_minmax(getattr(ds, name))
            if mm is not None:
                src = getattr(ds, "action_stats_source", None) or f"dataset.{name}"
                return {"delta_min": mm[0], "delta_max": mm[1], "source": src}
    warnings.warn("the policy dataset exposes no action statistics; using NoMaD's fallback constants", UserWarning)
    return {"delta_min": list(NOMAD_DELTA_MIN), "delta_max": list(NOMAD_DELTA_MAX), "source": "nomad fallback"}


def label_phis(ds) -> np.ndarray | None:
    """All phi labels of a dataset without loading images, when the dataset can say them."""
    for name in ("phis", "phi_values", "phi"):
        v = getattr(ds, name, None)
        if v is not None and not isinstance(v, (int, float)):
            v = v() if callable(v) else v
            return np.asarray(v, dtype=np.float64)
    seg = getattr(ds, "segments", None)
    if seg is not None and hasattr(seg, "columns") and "phi_gt" in seg.columns:
        return seg["phi_gt"].to_numpy(dtype=np.float64)
    return None


def dataset_cards(roots: list[str]) -> list[dict]:
    """What a checkpoint records of each training dataset: its name, format and labels, the manifest's sha256,
    and what ``eval scalenet`` needs to tell a re-split or moved copy of it (the content digest) and the groups it
    trained on. A folder that does not open as a dataset is recorded by its path alone."""
    cards = []
    for r in roots:
        card = {"path": str(r)}
        try:
            ds = open_dataset(r, any_version=True)
            man = ds.manifest
            card.update({k: man.get(k) for k in ("name", "format_version", "labels") if k in man})
            card["manifest_sha256"] = ds.manifest_sha256
            card["content_sha256"] = ds.content_digest
            card["train_groups"] = ds.split_groups("train")
        except (OSError, ValueError, DatasetError):
            pass
        cards.append(card)
    return cards


def observation_spec(roots: list[str]) -> dict:
    """How the training frames were made (synthetic datasets): size, anti-aliasing, JPEG quality.

    ``eval sim`` renders its observations the same way (train/eval image parity) and warns when told otherwise.
    Real datasets record only their camera size (``{"synthetic": false}``)."""
    specs = []
    for r in roots:
        try:
            c = open_dataset(r, any_version=True).config
        except (OSError, ValueError, DatasetError):
            continue
        if "image_size" in c and "jpeg_quality" in c and "camera" in c:
            specs.append({"synthetic": True, "image_size": [int(v) for v in c["image_size"]],
                          "antialias": bool((c.get("render") or {}).get("antialias", True)),
                          "jpeg_quality": int(c["jpeg_quality"])})
        else:
            specs.append({"synthetic": False})
    syn = [s for s in specs if s.get("synthetic")]
    if not syn:
        return {"synthetic": False}
    first = syn[0]
    return dict(first, consistent=all(s == first for s in syn), datasets=len(specs))
