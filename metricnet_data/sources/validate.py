"""Check a whole ingest configuration before any source is read: a bad value is one usage error (exit 2, nothing
written), never a rejection blamed on every source. Also: dataset names, and ``--set`` keys nobody reads."""

from __future__ import annotations

import difflib

from ..store.layout import check_name

# keys a reader understands beyond those its pipeline file lists (free-form maps end with "*")
OPTIONAL_KEYS = {
    "dataset", "name", "card", "card.*", "rate_hz", "source_kind", "splits", "splits.*", "execution", "execution.*",
    "keys", "keys.image", "keys.position", "keys.yaw", "collision_keys", "extras",
    "images", "images.crop", "images.resize", "images.quality", "images.decode_check",
    "motion", "motion.reversals", "motion.stops", "motion.stop_eps_m", "motion.max_step_m", "motion.max_speed_mps",
    "motion.max_gap_s", "motion.min_frames", "motion.backward_warn_fraction",
    "labels", "labels.horizon", "labels.context", "labels.strides", "labels.min_phi", "labels.seed",
    "labels.test_fraction", "store", "store.sources_per_shard", "store.check_jpeg",
    "bag", "bag.image_topics", "bag.odom_topics", "bag.time_source", "bag.yaw_offset", "bag.max_odom_gap_s",
    "bag.max_speed_mps", "bag.robot_by_topic", "bag.robot_by_topic.*",
}


def _paths(d: dict, prefix: str = "") -> list[str]:
    out = []
    for k, v in (d or {}).items():
        p = f"{prefix}{k}"
        out.append(p)
        if isinstance(v, dict):
            out.extend(_paths(v, p + "."))
    return out


def unknown_keys(overrides: dict, base: dict, optional: set[str] | frozenset = frozenset(),
                 what: str = "pipeline") -> None:
    """ValueError naming every ``--set`` key that neither ``base`` nor ``optional`` knows, with a did-you-mean."""
    known = set(_paths(base)) | set(optional)
    bad = []
    for p in _paths(overrides):
        parts = p.split(".")
        if any(".".join(parts[:i]) + ".*" in known for i in range(1, len(parts))):
            continue  # inside a free-form map
        if p in known:
            continue
        # a key whose parent is a known non-mapping value (e.g. labels.strides.x) is reported as itself
        bad.append(p)
    # report only the outermost unknown keys
    bad = [p for p in bad if not any(p.startswith(q + ".") for q in bad)]
    if bad:
        msgs = []
        for p in bad:
            close = difflib.get_close_matches(p, sorted(k for k in known if not k.endswith("*")), n=1, cutoff=0.6)
            msgs.append(f"{p!r}" + (f" (did you mean {close[0]!r}?)" if close else ""))
        raise ValueError(f"unknown --set key{'s' if len(bad) > 1 else ''} for the {what}: {', '.join(msgs)}")


def _number(cfg: dict, path: str, lo: float | None = None, strict: bool = False, allow_none: bool = True,
            integer: bool = False):
    node = cfg
    parts = path.split(".")
    for p in parts[:-1]:
        node = node.get(p) or {}
        if not isinstance(node, dict):
            raise ValueError(f"{'.'.join(parts[:-1])} must be a mapping (got {node!r})")
    if parts[-1] not in node:
        return
    v = node[parts[-1]]
    if v is None and allow_none:
        return
    ok = (isinstance(v, (int, float)) and not isinstance(v, bool)
          and (not integer or isinstance(v, int) or float(v).is_integer()))  # a huge int never goes through float
    if ok and lo is not None:
        ok = v > lo if strict else v >= lo
    if not ok:
        kind = "an integer" if integer else "a number"
        bound = "" if lo is None else f" {'>' if strict else '>='} {lo:g}"
        raise ValueError(f"{path} must be {kind}{bound} (got {v!r})")


def validate_ingest_config(cfg: dict) -> None:
    """Every value a reader will use, checked now; ValueError naming the key, the value and what is expected."""
    from ..store.segments import LabelConfig
    from .jpeg import FramePolicy, parse_aspect
    from .motion import MotionConfig

    if not isinstance(cfg, dict):
        raise ValueError("the pipeline must be a mapping")
    from ..core.settings import check_free

    check_free("pipeline", cfg)  # every number finite, every size and count within its bound (core.settings)
    _number(cfg, "rate_hz", 0.0)
    images = cfg.get("images") or {}
    if not isinstance(images, dict):
        raise ValueError(f"images must be a mapping (got {images!r})")
    parse_aspect(images.get("crop"))  # ValueError naming images.crop (null, "4:3" or a ratio in 0.1..10)
    size = images.get("resize")
    if size is not None and not (isinstance(size, (list, tuple)) and len(size) == 2
                                 and all(isinstance(x, int) and not isinstance(x, bool) and x > 0 for x in size)):
        raise ValueError(f"images.resize must be null or [width, height] in positive pixels (got {size!r})")
    _number(cfg, "images.quality", 1, integer=True)
    if not isinstance(images.get("decode_check", False), bool):
        raise ValueError(f"images.decode_check must be true or false (got {images['decode_check']!r})")
    FramePolicy(images)  # quality range
    motion = cfg.get("motion") or {}
    if not isinstance(motion, dict):
        raise ValueError(f"motion must be a mapping (got {motion!r})")
    MotionConfig.from_dict(motion)
    for k in ("max_step_m", "max_speed_mps", "max_gap_s"):
        _number(cfg, f"motion.{k}", 0.0, strict=True)
    _number(cfg, "motion.stop_eps_m", 0.0)
    _number(cfg, "motion.min_frames", 1, integer=True, allow_none=False)
    _number(cfg, "motion.backward_warn_fraction", 0.0)
    labels = cfg.get("labels") or {}
    if not isinstance(labels, dict):
        raise ValueError(f"labels must be a mapping (got {labels!r})")
    for k in ("horizon", "context", "seed"):
        _number(cfg, f"labels.{k}", 0 if k == "seed" else 1, integer=True, allow_none=False)
    _number(cfg, "labels.min_phi", 0.0, allow_none=False)
    _number(cfg, "labels.test_fraction", 0.0, allow_none=False)
    if float(labels.get("test_fraction", 0) or 0) > 1:
        raise ValueError(f"labels.test_fraction must be in [0, 1] (got {labels['test_fraction']!r})")
    try:
        LabelConfig.from_dict(labels)
    except (TypeError, ValueError) as e:
        raise ValueError(f"labels: {e}") from None
    _number(cfg, "store.sources_per_shard", 1, integer=True, allow_none=False)
    bag = cfg.get("bag")
    if bag is not None:
        if not isinstance(bag, dict):
            raise ValueError(f"bag must be a mapping (got {bag!r})")
        _number(cfg, "bag.max_odom_gap_s", 0.0, strict=True)
        _number(cfg, "bag.max_speed_mps", 0.0, strict=True)
        if bag.get("time_source", "header") not in ("header", "receive"):
            raise ValueError(f"bag.time_source must be header or receive (got {bag.get('time_source')!r})")
    for k in ("collision_keys", "extras"):
        v = cfg.get(k)
        if v is not None and not (isinstance(v, list) and all(isinstance(x, str) for x in v)):
            raise ValueError(f"{k} must be a list of HDF5 dataset paths (got {v!r})")
    if cfg.get("dataset") is not None:
        check_name(cfg["dataset"])
