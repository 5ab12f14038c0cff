"""Checkpoints shaped exactly like the authors' released files (tests/data/release_*.json), with seeded values."""

from __future__ import annotations

import json
from pathlib import Path

import torch

DATA = Path(__file__).parent / "data"


def manifest(name: str) -> dict:
    return json.loads((DATA / f"release_{name}.json").read_text())


def seeded_state(name: str, seed: int = 0) -> dict[str, torch.Tensor]:
    """Every tensor of the manifest with its shape and dtype; small random values (positive running variances)."""
    g = torch.Generator().manual_seed(seed)
    out = {}
    for k, (shape, dtype) in manifest(name)["tensors"].items():
        if dtype == "int64":
            out[k] = torch.randint(0, 1000, shape, generator=g, dtype=torch.int64)
            continue
        t = torch.randn(shape, generator=g) * 0.05
        if k.endswith("running_var"):
            t = t.abs() + 0.5
        if k.endswith("positional_encoding.pos_enc"):
            from metricnet_data.models.metricnet.model import sinusoidal_table

            t = sinusoidal_table(shape[1], shape[2])[None]  # what the original computes and saves
        out[k] = t.to(getattr(torch, dtype))
    return out


def write_released(name: str, path: Path, seed: int = 0, edit=None) -> Path:
    """torch.save of the plain state dict, as the original saves it (``edit`` may change the dict first)."""
    state = seeded_state(name, seed)
    if edit is not None:
        edit(state)
    torch.save(state, str(path))
    return path


def layout_module(tensors: dict) -> torch.nn.Module:
    """An empty module holding exactly the manifest's tensors (name -> [shape, dtype]) as buffers: what their
    model is to ``load_state_dict(strict=True)``, names, shapes and nothing else."""
    root = torch.nn.Module()
    for name, (shape, dtype) in tensors.items():
        *path, leaf = name.split(".")
        m = root
        for part in path:
            if part not in m._modules:
                m.add_module(part, torch.nn.Module())
            m = m._modules[part]
        m.register_buffer(leaf, torch.zeros(shape, dtype=getattr(torch, dtype)))
    return root


def layout_of(state: dict) -> dict:
    """A state dict's layout in the manifests' form (name -> [shape, dtype])."""
    return {k: [list(v.shape), str(v.dtype).replace("torch.", "")] for k, v in state.items()}
