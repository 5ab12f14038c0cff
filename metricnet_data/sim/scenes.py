"""Indoor scenes: a seeded procedural generator and a loader for .glb files (procedural, Matterport3D, HM3D).

This module is the front door (``load_scene``, ``find_scene_files``, ``export_procedural``); the scene type is in
``scene_mesh``, the generator in ``procedural``, glTF reading and writing in ``gltf``.

Every ``Scene`` is z-up in metres (x, y on the floor, z up), with one RGB colour per triangle and optionally
textures (UVs, materials, vertex colours; see ``scene_mesh``). A .glb file's up
axis is given when it is loaded: ``up="y"`` (the glTF convention) maps (x, y, z) = (x_gl, -z_gl, y_gl), ``up="z"``
(raw Matterport3D and HM3D scans, which habitat-sim also loads as z-up) keeps the file's coordinates.
``export_scene`` writes either; ``export_procedural`` writes z-up files in the MP3D / HM3D layouts, so procedural
scenes round-trip through the same loader, with the same default ``scene_up``, as real scans.

``Scene.spec`` re-creates the scene anywhere: ``{"kind": "procedural", "seed": s, "generator": ..., "params": {...}}``
or ``{"kind": "mesh", "path": "/abs/file.glb", "up": "y"}``; ``load_scene(spec)`` accepts either.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from .gltf import ZUP_FROM_YUP, export_glb, load_glb, load_glb_bytes
from .procedural import DEFAULT_GENERATOR, GENERATORS, SPEC_GENERATOR, generate_scene
from .scene_mesh import Scene


def export_scene(scene: Scene, path: str | Path | None = None, up: str = "y", ktx2: bool = False) -> bytes:
    """Write ``scene`` as a .glb whose up axis is ``up``: "y" (the glTF convention, ``export_glb``) or "z" (the
    Matterport3D / HM3D convention: the file's coordinates are the scene's own). Returns the bytes."""
    if up == "y":
        return export_glb(scene, path, ktx2=ktx2)
    if up != "z":
        raise ValueError(f"up axis must be 'y' or 'z', got {up!r}")
    # export_glb maps z-up to y-up with ZUP_FROM_YUP's inverse; handing it the scene pre-rotated the other way
    # writes the scene's own coordinates
    return export_glb(dataclasses.replace(scene, vertices=scene.vertices @ ZUP_FROM_YUP.T), path, ktx2=ktx2)


def export_procedural(out_dir: str | Path, count: int, seed: int = 0, params: dict | None = None,
                      layout: str = "mp3d", up: str = "z", generator: str | None = None) -> list[Path]:
    """Write ``count`` procedural scenes as .glb files in a dataset layout (for ``--scenes mp3d`` / habitat).

    mp3d: ``<out>/proc-NNNN/proc-NNNN.glb``; hm3d: ``<out>/NNNNN-procNNNN/procNNNN.basis.glb`` (textured
    scenes get KTX2 / Basis Universal textures there, as HM3D has; PNG in mp3d). Scene i uses seed
    ``seed * 100000 + i`` of ``generator`` (default ``DEFAULT_GENERATOR``). The files are z-up like the real
    datasets' (``up="y"`` writes the glTF convention instead), so ``synth --scenes mp3d`` and ``--scenes hm3d``
    load them with their default ``scene_up``.
    """
    out = Path(out_dir)
    paths = []
    for i in range(int(count)):
        s = generate_scene(int(seed) * 100000 + i, params, generator or DEFAULT_GENERATOR)
        if layout == "mp3d":
            p = out / f"proc-{i:04d}" / f"proc-{i:04d}.glb"
        elif layout == "hm3d":
            p = out / f"{i:05d}-proc{i:04d}" / f"proc{i:04d}.basis.glb"
        else:
            raise ValueError(f"layout must be mp3d or hm3d, got {layout!r}")
        export_scene(s, p, up, ktx2=layout == "hm3d")
        paths.append(p)
    return paths


def load_scene(path_or_spec, up: str = "y") -> Scene:
    """A Scene from a .glb path, a glb byte string, or a spec dict (procedural or mesh)."""
    if isinstance(path_or_spec, dict):
        spec = path_or_spec
        if spec.get("kind") == "procedural":
            gen = spec.get("generator", SPEC_GENERATOR)
            if gen not in GENERATORS:
                raise ValueError(f"scene generator {gen!r} is not available (this version has {', '.join(GENERATORS)})")
            return generate_scene(int(spec["seed"]), spec.get("params"), gen)
        if spec.get("kind") == "mesh":
            return load_glb(Path(spec["path"]), spec.get("up", "y"))
        raise ValueError(f"unknown scene spec kind {spec.get('kind')!r} (procedural or mesh)")
    if isinstance(path_or_spec, (bytes, bytearray)):
        return load_glb_bytes(bytes(path_or_spec), up)
    return load_glb(Path(path_or_spec), up)


def find_scene_files(kind: str, scene_dir: str | Path) -> list[tuple[str, Path]]:
    """(key, path) of every scene under ``scene_dir`` in the dataset's layout, sorted; key = path relative to it.

    mp3d: ``<scene>/<scene>.glb``; hm3d: ``<id>-<scene>/<scene>.basis.glb`` (also accepts ``<scene>.glb`` there).
    """
    root = Path(scene_dir)
    if not root.is_dir():
        raise FileNotFoundError(f"{root}: scene directory not found (pass --scene-dir with the {kind} scenes)")
    out = []
    for sub in sorted(p for p in root.iterdir() if p.is_dir()):
        if kind == "mp3d":
            cand = [sub / f"{sub.name}.glb"]
        elif kind == "hm3d":
            name = sub.name.split("-", 1)[1] if "-" in sub.name else sub.name
            cand = [sub / f"{name}.basis.glb", sub / f"{name}.glb"]
        else:
            raise ValueError(f"unknown scene dataset {kind!r} (mp3d or hm3d)")
        for c in cand:
            if c.is_file():
                out.append((c.relative_to(root).as_posix(), c))
                break
    if not out:
        layout = "<scene>/<scene>.glb" if kind == "mp3d" else "<id>-<scene>/<scene>.basis.glb"
        raise FileNotFoundError(f"{root}: no {kind} scenes found (expected the layout {layout})")
    return out
