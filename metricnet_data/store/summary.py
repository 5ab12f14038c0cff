"""What is in a dataset, for `inspect` and `stats` (reads the manifest and the index tables only)."""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import numpy as np

from .dataset import open_dataset


def dataset_stats(root: str | Path) -> dict:
    ds = open_dataset(root, any_version=True)
    m = ds.manifest
    segs = ds.segments()
    trajs = ds.trajectories()
    cams = Counter()
    if len(trajs):
        for c in trajs["camera"]:
            d = json.loads(c or "{}")
            cams[f"{d.get('model', '?')} {d.get('width', '?')}x{d.get('height', '?')}"] += 1
    per_ds = {}
    for ds in sorted(set(trajs["dataset"]) if len(trajs) else []):
        t = trajs[trajs["dataset"] == ds]
        s = segs[segs["dataset"] == ds]
        phi = s["phi_gt"].to_numpy()
        step = float(t["length_m"].sum() / max(1, (t["frames"] - 1).clip(lower=0).sum()))
        per_ds[ds] = {
            "trajectories": int(len(t)),
            "frames": int(t["frames"].sum()),
            "length_km": float(t["length_m"].sum() / 1000.0),
            "hours": float(t["duration_s"].sum() / 3600.0),
            "mean_step_m": step,
            "segments": int(len(s)),
            "segments_per_split": {k: int(v) for k, v in s.groupby("split").size().items()},
            "segments_per_stride": {str(int(k)): int(v) for k, v in s.groupby("stride").size().items()},
            "phi_gt": {
                "mean": float(phi.mean()) if len(phi) else None,
                "p05": float(np.quantile(phi, 0.05)) if len(phi) else None,
                "median": float(np.median(phi)) if len(phi) else None,
                "p95": float(np.quantile(phi, 0.95)) if len(phi) else None,
            },
            "environment": sorted(set(t["environment"])),
            "robot": sorted(set(t["robot"])),
        }
    return {
        "name": m["name"],
        "format_version": m["format_version"],
        "tool_version": m["tool_version"],
        "created": m["created"],
        "totals": m["totals"],
        "datasets": per_ds,
        "cameras": dict(sorted(cams.items())),
        "labels": m["labels"],
        "delta": m["label_stats"]["delta"],
        "rejected": [{"source": s["key"], "reason": s["reason"]} for s in m["sources"] if s["status"] != "ok"],
    }
