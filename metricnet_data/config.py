"""YAML configuration files: pipelines (how to read a source) and training recipes. Parsed with safe_load only."""

from __future__ import annotations

import copy
import os
from pathlib import Path

import yaml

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


class _NotBase60:
    """A YAML 1.1 int/float resolver that leaves out base 60: ``4:3`` is the text "4:3", as YAML 1.2 reads it."""

    def __init__(self, regexp):
        self.regexp = regexp

    def match(self, value: str):
        return None if ":" in value else self.regexp.match(value)


class ConfigLoader(yaml.SafeLoader):
    """``safe_load`` for configuration: the same safe constructors, without YAML 1.1's base-60 numbers (an unquoted
    crop ratio 4:3 would otherwise load as 243)."""


ConfigLoader.yaml_implicit_resolvers = {
    first: [(tag, _NotBase60(rx) if tag in ("tag:yaml.org,2002:int", "tag:yaml.org,2002:float") else rx)
            for tag, rx in resolvers]
    for first, resolvers in yaml.SafeLoader.yaml_implicit_resolvers.items()}


def loads(text: str):
    """A YAML document from configuration text (``--set`` values, pipeline and recipe files)."""
    try:
        return yaml.load(text, Loader=ConfigLoader)  # a SafeLoader subclass: no object construction
    except RecursionError:  # PyYAML composes recursively: a crafted [[[[...]]]] must not become a traceback
        raise yaml.YAMLError("nested too deeply") from None


def load_yaml(path: str | Path) -> dict:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such configuration file")
    try:
        data = loads(path.read_text()) or {}
    except yaml.YAMLError as e:
        raise ValueError(f"{path}: not valid YAML ({e})") from e
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a mapping at the top level")
    return data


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
