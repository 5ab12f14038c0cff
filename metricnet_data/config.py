"""YAML configuration files: pipelines (how to read a source) and training recipes. Parsed with safe_load only."""

from __future__ import annotations

import copy
import os
from pathlib import Path

PROJECT_ROOT = Path(__file__).resolve().parents[1]
PIPELINES_DIR = PROJECT_ROOT / "pipelines"
TRAIN_DIR = PROJECT_ROOT / "train"
MANIFESTS_DIR = PROJECT_ROOT / "manifests"


def deep_merge(base: dict, over: dict) -> dict:
    out = copy.deepcopy(base)
    for k, v in (over or {}).items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = deep_merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


def loads(text: str):
    """A YAML document from configuration text (``--set`` values, pipeline and recipe files): safe constructors
    only, no aliases, no tags, no base-60 numbers (``core.untrusted.yaml_loads``)."""
    from .core.untrusted import yaml_loads

    return yaml_loads(text)


def load_yaml(path: str | Path) -> dict:
    """A configuration file: a YAML mapping read through ``core.untrusted.yaml_file`` (a regular file, bounded,
    no aliases or tags); ``ValueError`` / ``FileNotFoundError`` naming the file."""
    from .core.untrusted import yaml_file

    path = Path(path)
    if path.is_dir():
        raise FileNotFoundError(f"{path}: a folder, not a configuration file")
    return yaml_file(path)


def _resolve(name_or_path: str | Path, folder: Path, kind: str) -> Path:
    """A bare name (no '/', no .yaml suffix) is a built-in file of ``folder`` first, so a folder ``./recon`` in the
    current directory never hides the built-in ``recon``; anything path-like (``./x.yaml``, ``dir/x``) is a file."""
    p = Path(name_or_path)
    text = str(name_or_path)
    bare = "/" not in text and os.sep not in text and p.suffix not in (".yaml", ".yml")
    cand = folder / f"{name_or_path}.yaml"
    if bare and cand.is_file():
        return cand
    if p.suffix in (".yaml", ".yml") or p.is_file():
        return p
    if p.exists():
        raise FileNotFoundError(f"{p}: a folder, not a {kind} file (built-in {kind}s: "
                                f"{', '.join(sorted(x.stem for x in folder.glob('*.yaml')))})")
    if cand.is_file():
        return cand
    known = ", ".join(sorted(x.stem for x in folder.glob("*.yaml"))) if folder.is_dir() else "none"
    raise FileNotFoundError(f"no {kind} named {name_or_path!r} (looked for {cand}; known: {known})")


def load_pipeline(name_or_path: str | Path, overrides: dict | None = None) -> dict:
    """A pipeline file from ``pipelines/`` by name, or a path; ``overrides`` deep-merged on top."""
    return deep_merge(load_yaml(_resolve(name_or_path, PIPELINES_DIR, "pipeline")), overrides or {})


def load_recipe(name_or_path: str | Path, overrides: dict | None = None) -> dict:
    """A training recipe from ``train/`` by name, or a path."""
    return deep_merge(load_yaml(_resolve(name_or_path, TRAIN_DIR, "training recipe")), overrides or {})
