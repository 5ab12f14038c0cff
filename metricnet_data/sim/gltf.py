"""glTF binary (.glb) in and out. glTF is y-up (Habitat's convention too), a ``Scene`` z-up: ``load_glb``
maps (x, y, z) = (x_gl, -z_gl, y_gl), ``export_glb`` the inverse, so procedural scenes round-trip."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np

from .scene_mesh import Scene


# z-up <-> y-up (glTF / Habitat)
ZUP_FROM_YUP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


def export_glb(scene: Scene, path: str | Path | None = None) -> bytes:
    """Write the scene as a y-up .glb (one vertex colour per corner, faces unshared). Returns the bytes."""
    import trimesh

    v = scene.vertices[scene.faces].reshape(-1, 3) @ ZUP_FROM_YUP  # z-up -> y-up (inverse = transpose)
    f = np.arange(len(v)).reshape(-1, 3)
    vc = np.concatenate([np.repeat(scene.face_colors, 3, axis=0), np.full((len(v), 1), 255, np.uint8)], 1)
    mesh = trimesh.Trimesh(v.astype(np.float32), f, vertex_colors=vc, process=False)
    data = trimesh.Scene(mesh).export(file_type="glb")
    if path is not None:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_bytes(data)
        tmp.replace(path)
    return data


def face_colors_of(mesh, path: str) -> np.ndarray:
    """One RGB colour per face from whatever visual the mesh carries; untextured grey with a warning otherwise."""
    n = len(mesh.faces)
    vis = mesh.visual
    kind = getattr(vis, "kind", None)
    try:
        if kind == "face":
            return np.asarray(vis.face_colors)[:, :3].astype(np.uint8)
        if kind == "vertex":
            vc = np.asarray(vis.vertex_colors)[:, :3].astype(np.float64)
            return np.rint(vc[mesh.faces].mean(axis=1)).astype(np.uint8)
        if kind == "texture":
            mat = vis.material
            img = getattr(mat, "baseColorTexture", None) or getattr(mat, "image", None)
            uv = getattr(vis, "uv", None)
            if img is not None and uv is not None and len(uv) == len(mesh.vertices):
                arr = np.asarray(img.convert("RGB"))
                fuv = np.asarray(uv, dtype=np.float64)[mesh.faces].mean(axis=1) % 1.0
                h, w = arr.shape[:2]
                px = np.clip((fuv[:, 0] * w).astype(int), 0, w - 1)
                py = np.clip(((1.0 - fuv[:, 1]) * h).astype(int), 0, h - 1)
                return arr[py, px].astype(np.uint8)
            base = getattr(mat, "baseColorFactor", None)
            if base is None:
                base = getattr(mat, "main_color", None)
            warnings.warn(f"{path}: texture could not be decoded (basis-compressed or missing); "
                          f"using the material's plain colour", stacklevel=3)
            if base is not None:
                col = np.asarray(base, dtype=np.float64).reshape(-1)[:3]
                if col.max() <= 1.0:
                    col = col * 255.0
                return np.tile(np.clip(col, 0, 255).astype(np.uint8), (n, 1))
    except Exception as e:  # an odd visual must not stop the scene from loading
        warnings.warn(f"{path}: could not read colours ({type(e).__name__}: {e}); using grey", stacklevel=3)
    return np.full((n, 3), 160, np.uint8)


def load_glb(path: Path, up: str = "y") -> Scene:
    import trimesh

    if not path.is_file():
        raise FileNotFoundError(f"{path}: scene file not found")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # trimesh's own chatter about unknown extensions
            loaded = trimesh.load(str(path), force="scene", process=False)
    except Exception as e:
        raise ValueError(f"{path}: not a readable mesh ({type(e).__name__}: {e})") from e
    verts, faces, cols = [], [], []
    n = 0
    for node in loaded.graph.nodes_geometry:
        transform, gname = loaded.graph[node]
        g = loaded.geometry[gname]
        if not hasattr(g, "faces") or len(g.faces) == 0:
            continue
        v = np.asarray(g.vertices, dtype=np.float64)
        v = v @ transform[:3, :3].T + transform[:3, 3]
        verts.append(v)
        faces.append(np.asarray(g.faces, dtype=np.int64) + n)
        cols.append(face_colors_of(g, str(path)))
        n += len(v)
    if not faces:
        raise ValueError(f"{path}: the file holds no triangles")
    v = np.concatenate(verts)
    if up == "y":
        v = v @ ZUP_FROM_YUP.T
    elif up != "z":
        raise ValueError(f"up axis must be 'y' or 'z', got {up!r}")
    return Scene(v, np.concatenate(faces), np.concatenate(cols),
                 spec={"kind": "mesh", "path": str(path.resolve()), "up": up}, name=path.stem.split(".")[0])
