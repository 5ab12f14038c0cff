"""Ingest one raw dataset: pipeline + dataset card -> configuration, discovery, the store's builder, the summary."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path


from ..config import MANIFESTS_DIR, load_pipeline, load_yaml
from ..store.builder import BuildResult, build_dataset
from ..store.dataset import open_dataset
from . import REGISTRY
from .gnm import read_splits, splits_digest

CARD_FIELDS = ("robot", "environment", "camera", "metric_waypoint_spacing")


def load_card(name: str) -> dict:
    """The parts of ``manifests/<name>.yaml`` that travel with every trajectory."""
    path = MANIFESTS_DIR / f"{name}.yaml"
    if not path.is_file():
        return {}
    c = load_yaml(path)
    out = {k: c[k] for k in CARD_FIELDS if k in c}
    out["card"] = name
    return out


def ingest_config(kind: str, pipeline: str | None = None, overrides: dict | None = None, name: str | None = None) -> dict:
    if kind not in REGISTRY:
        raise ValueError(f"unknown source kind {kind!r} (known: {', '.join(sorted(REGISTRY))})")
    cfg = load_pipeline(pipeline or REGISTRY[kind][2], overrides)
    if name:
        cfg["dataset"] = name
    card_name = cfg.get("card") if isinstance(cfg.get("card"), str) else None
    card = load_card(card_name) if card_name else dict(cfg.get("card") or {})
    by_name = (load_yaml(MANIFESTS_DIR / f"{card_name}.yaml").get("metric_waypoint_spacing_by_name") or {}
               if card_name and (MANIFESTS_DIR / f"{card_name}.yaml").is_file() else {})
    if name and name in by_name:
        card["metric_waypoint_spacing"] = by_name[name]
    cfg["card"] = card
    cfg.setdefault("source_kind", kind)
    return cfg


@dataclass
class IngestResult:
    build: BuildResult
    measured_spacing_m: float | None
    hand_spacing_m: float | None
    steps: int
    warnings: list = field(default_factory=list)  # (source, warning) recorded on the written trajectories

    @property
    def exit_code(self) -> int:
        return self.build.exit_code

    def spacing_line(self) -> str:
        if self.measured_spacing_m is None:
            return "measured spacing: not available (no trajectory written)"
        hand = "not recorded" if self.hand_spacing_m is None else f"{self.hand_spacing_m:g} m"
        return (f"measured spacing {self.measured_spacing_m:.4f} m between kept frames (mean of {self.steps} steps); "
                f"community's hand-typed metric_waypoint_spacing: {hand}")


def recorded_warnings(root: str | Path) -> list[tuple[str, str]]:
    """Warnings the readers recorded on trajectories (e.g. most steps backwards) of the complete dataset
    ``root``, one per source."""
    from ..store.finalize import pose_warnings

    return pose_warnings(open_dataset(root, any_version=True).all_poses())


def measured_spacing(root: str | Path) -> tuple[float | None, int]:
    """Mean step length between consecutive kept frames over the whole dataset (from trajectories.parquet)."""
    ds = open_dataset(root, any_version=True)
    if not ds.has_trajectories:
        return None, 0
    t = ds.trajectories()
    if not len(t):
        return None, 0
    steps = int((t["frames"] - 1).clip(lower=0).sum())
    return (float(t["length_m"].sum() / steps) if steps else None), steps


def ingest(kind: str, src: str | Path, out: str | Path, *, pipeline: str | None = None, overrides: dict | None = None,
           name: str | None = None, splits: str | Path | None = None, workers: int = 1, num_shards: int = 1,
           shard_index: int = 0, executor: str = "local", force: bool = False) -> IngestResult:
    discover, read, _ = REGISTRY.get(kind, (None, None, None))
    if discover is None:
        raise ValueError(f"unknown source kind {kind!r} (known: {', '.join(sorted(REGISTRY))})")
    from .validate import OPTIONAL_KEYS, unknown_keys, validate_ingest_config
    from ..store.layout import check_name

    if name is not None:
        check_name(name, "--name")
    if overrides:
        unknown_keys(overrides, load_pipeline(pipeline or REGISTRY[kind][2]), OPTIONAL_KEYS, "pipeline")
    cfg = ingest_config(kind, pipeline, overrides, name)
    validate_ingest_config(cfg)  # before any source is read: a bad value is a usage error, nothing written
    out_p, src_p = Path(out).resolve(), Path(src).resolve()
    if out_p == src_p or src_p in out_p.parents:
        raise ValueError(f"--out {out} is the source folder {src} or lies inside the source: the dataset's own "
                         f"files would mix with the sources (and --force would delete data the next run reads). "
                         f"Write the dataset outside SRC")
    if force and out_p in src_p.parents:
        raise ValueError(f"--out {out} holds the source {src}: --force would delete the sources. Write the "
                         f"dataset outside SRC")
    root, sources = discover(src, cfg, exclude=[out_p])
    if read is REGISTRY["gnm"][1]:
        split_of: dict[str, str] = {}
        if splits is not None:
            split_of = read_splits(splits, str(cfg.get("dataset")))
            cfg["splits"] = {"dir": str(Path(splits).resolve()), "sha256": splits_digest(split_of),
                             "listed": len(split_of)}
        sources = [dataclasses.replace(s, params={**s.params, "root": str(root),
                                                  "split": split_of.get(s.key.rsplit("/", 1)[-1], "")})
                   for s in sources]
    elif splits is not None:
        raise ValueError("--splits applies to GNM-layout sources only")
    notes: list[tuple[str, str]] = []
    if splits is not None:
        folders = {s.key.rsplit("/", 1)[-1] for s in sources}
        unmatched = sorted(set(split_of) - folders)
        if unmatched:
            cfg["splits"]["unmatched"] = len(unmatched)
            notes.append(("--splits", f"{len(unmatched)} of {len(split_of)} names in traj_names.txt match no "
                                      f"trajectory folder under {src} (e.g. {', '.join(unmatched[:5])}); check that "
                                      f"--splits and SRC belong to the same dataset"))
    result = build_dataset(out, str(cfg.get("dataset") or kind), sources, read, cfg, workers=workers, force=force,
                           num_shards=num_shards, shard_index=shard_index, executor=executor, input_root=str(root))
    spacing, steps = measured_spacing(out) if result.complete else (None, 0)
    hand = cfg.get("card", {}).get("metric_waypoint_spacing")
    if not result.complete:
        recorded = []
    else:  # read from the poses the build just finalized with, else from the dataset
        recorded = result.warnings if result.warnings is not None else recorded_warnings(out)
    warnings = notes + recorded
    return IngestResult(result, spacing, None if hand is None else float(hand), steps, warnings)
