"""Benchmark episodes (format v1) -> the MetricNet authors' Habitat benchmark layout (``benchmark.py`` reads it).

Layout written (``sources/habitat_episodes.py`` documents it and reads it back)::

    <out>/<scene>/scene_config.yaml     {glb_path: <absolute path Habitat loads>, num_agents: <n>}
    <out>/<scene>/<NNNN>/config.npz     positions (N, 3) float64, quaternions (N, 4) float64 (x, y, z, w), info
    <out>/<scene>/<NNNN>/<i>.png        the topomap images (RGB, lossless from the stored JPEG)
    <out>/<scene>/<NNNN>/<i>.jpg        the stored JPEG itself (ignored by their code; kept by ``import episodes``)

Frames: Habitat's world (y-up, the agent looking along -z), from ours by ``sim.habitat_frame.to_habitat`` at the
episode's floor height; rotations turn about +y by yaw - pi/2. This is right when Habitat stages the scene as
``glb_path`` says: a z-up mesh (MP3D / HM3D scans, spec ``up: z``) is referenced directly, since Habitat loads a
bare .glb z-up; a y-up mesh (``up: y``, e.g. a procedural scene, written here with ``sim.scenes.export_glb``) is
referenced through a stage config ``<scene>.stage_config.json`` (``up`` [0, 1, 0], ``front`` [0, 0, -1]) that
keeps it unrotated, which habitat-sim accepts as ``scene_id``.

``info`` carries their keys (image_width, image_height, camera_height, fisheye_xi, fisheye_alpha, focal_length,
max_distance_between_images_in_topomap) plus ours (principal_point_offset, focal_length_y, pitch, max_fov_deg,
camera_model, metricnet_episode_id, metricnet_robot_radius_m: the radius the episode was planned for, so
``import episodes`` scores it with the same disc), which their benchmark ignores. Their benchmark renders 640x480 with the
principal point at [H/2, W/2] and fx = fy; an episode whose camera differs is still written (its frames and
poses are right) and counted in ``not_reproducible`` with the reason.
"""

from __future__ import annotations

import io
import json
import shutil
import zipfile
from pathlib import Path

import numpy as np

from ..sources.habitat_episodes import RADIUS_INFO
from ..store.layout import DatasetError
from .sim_world import episode_robot_radius

ZIP_DATE = (1980, 1, 1, 0, 0, 0)  # fixed member times: the same episodes give the same bytes
THEIR_SIZE = (640, 480)  # what their HabitatEnvMultiAgent renders (its defaults; benchmark.py passes no size)


def _write_npz(path: Path, arrays: dict) -> None:
    """An .npz numpy.load reads, with fixed member times and order (np.savez stamps the current time)."""
    from numpy.lib import format as npf

    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_STORED) as zf:
        for name, arr in arrays.items():
            zi = zipfile.ZipInfo(f"{name}.npy", date_time=ZIP_DATE)
            zi.external_attr = 0o644 << 16
            with zf.open(zi, "w", force_zip64=True) as f:
                npf.write_array(f, np.asanyarray(arr), allow_pickle=True)
    _atomic(path, buf.getvalue())


def _atomic(path: Path, data: bytes) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(data)
    tmp.replace(path)


def _safe(name: str) -> str:
    s = "".join(ch if ch.isalnum() or ch in "-_." else "_" for ch in name).strip(".")
    return s or "scene"


def scene_name(spec: dict) -> str:
    """A folder name for a scene: the mesh's folder (MP3D / HM3D layout) or ``procedural-<seed>``."""
    if spec.get("kind") == "procedural":
        return _safe(f"procedural-{int(spec['seed'])}")
    p = Path(str(spec.get("path", "scene")))
    stem = p.name.split(".")[0]
    return _safe(p.parent.name if p.parent.name and p.parent.name != "." else stem)


def habitat_info(camera, spacing: float, episode_id: str) -> tuple[dict, list[str]]:
    """Their ``info`` dict for our camera, and why their benchmark would not reproduce it exactly (may be empty)."""
    from ..sim.habitat_frame import habitat_principal_point

    if camera.model == "equidistant":
        raise ValueError("an equidistant camera has no double-sphere equivalent, and their benchmark renders only "
                         "Habitat's double-sphere fisheye")
    xi, alpha = (0.0, 0.0) if camera.model == "pinhole" else (camera.xi, camera.alpha)
    ppo = habitat_principal_point(camera.cx, camera.cy, camera.height)
    info = {
        "image_width": int(camera.width), "image_height": int(camera.height),
        "camera_height": float(camera.height_m), "fisheye_xi": float(xi), "fisheye_alpha": float(alpha),
        "focal_length": float(camera.fx), "max_distance_between_images_in_topomap": float(spacing),
        "principal_point_offset": [float(v) for v in ppo], "focal_length_y": float(camera.fy),
        "pitch": float(camera.pitch), "max_fov_deg": float(camera.max_fov_deg), "camera_model": camera.model,
        "metricnet_episode_id": str(episode_id),
    }
    why = []
    if (camera.width, camera.height) != THEIR_SIZE:
        why.append(f"{camera.width}x{camera.height} frames (their benchmark renders 640x480)")
    if max(abs(ppo[0] - camera.height / 2.0), abs(ppo[1] - camera.width / 2.0)) > 1e-6:
        why.append("principal point (theirs: [H/2, W/2])")
    if abs(camera.fy - camera.fx) > 1e-9:
        why.append("fx != fy")
    if abs(camera.pitch) > 1e-12:
        why.append("pitch")
    if camera.max_fov_deg < 359.0:
        why.append(f"a {camera.max_fov_deg:g} deg field-of-view cut (Habitat's fisheye has none)")
    return info, why


def _scene_file(spec: dict, folder: Path, name: str) -> str:
    """The path their scene_config.yaml names (absolute): the mesh itself (z-up), or a stage config (y-up)."""
    from ..sim.gltf import export_glb
    from ..sim.scenes import load_scene

    if spec.get("kind") == "procedural":
        mesh = folder / f"{name}.glb"
        export_glb(load_scene(spec), mesh)
        up = "y"
    else:
        mesh = Path(spec["path"]).resolve()
        up = spec.get("up", "y")
    if up == "z":
        return str(mesh.resolve())
    cfgp = folder / f"{name}.stage_config.json"
    _atomic(cfgp, (json.dumps({"render_asset": str(mesh.resolve()), "up": [0.0, 1.0, 0.0],
                               "front": [0.0, 0.0, -1.0]}, indent=1) + "\n").encode())
    return str(cfgp.resolve())


def _episode_files(ep, folder: Path, info: dict) -> None:
    import cv2

    from ..core.jpeg import decode
    from ..sim.habitat_frame import habitat_quaternion, to_habitat
    from ..store.shard_reader import ShardReader

    folder.mkdir(parents=True, exist_ok=True)
    level = float(ep.attrs.get("level_z", ep.attrs.get("floor_z", 0.0)) or 0.0)
    xyz = np.c_[ep.positions, np.full(len(ep.positions), level)]
    rd = ShardReader(ep.root)
    for i, jpg in enumerate(rd.jpegs(ep.shard, ep.episode_id, range(ep.num_nodes))):
        bgr = decode(jpg, cv2.IMREAD_COLOR)
        if bgr is None:
            raise ValueError(f"topomap image {i} does not decode")
        ok, png = cv2.imencode(".png", bgr, [int(cv2.IMWRITE_PNG_COMPRESSION), 6])
        if not ok:  # pragma: no cover - cv2 failure
            raise ValueError(f"topomap image {i} cannot be written as PNG")
        _atomic(folder / f"{i}.png", png.tobytes())
        _atomic(folder / f"{i}.jpg", bytes(jpg))
    info_arr = np.empty((), dtype=object)
    info_arr[()] = info
    _write_npz(folder / "config.npz", {"positions": to_habitat(xyz), "quaternions": habitat_quaternion(ep.yaw),
                                       "info": info_arr})


def export_episodes(dataset: str | Path, out: str | Path, scene_dir: str | Path | None = None,
                    force: bool = False) -> dict:
    """Write every benchmark episode of ``dataset`` in their layout under ``out``.

    Returns {"scenes", "episodes", "rejected": [reasons], "not_reproducible": {episode: reasons}, "out"}."""
    import yaml

    from ..sim.camera import Camera
    from .episodes import EpisodeRejected, load_episodes

    out = Path(out)
    if out.exists() and not out.is_dir():
        raise DatasetError(f"--out {out} is a file; choose a folder")
    if out.is_dir() and any(out.iterdir()):
        if not force:
            raise DatasetError(f"--out {out} is not empty; pass --force to replace the scenes exported there, or "
                               "choose another folder")
        for p in out.iterdir():  # only scene folders an export wrote (never a link, never anything else)
            if p.is_dir() and not p.is_symlink() and (p / "scene_config.yaml").is_file():
                shutil.rmtree(p)
    rejected: list = []
    eps = load_episodes(dataset, scene_dir=scene_dir, rejected=rejected)
    reasons = [str(r) for r in rejected]
    groups: dict[str, list] = {}
    for ep in eps:
        groups.setdefault(json.dumps(ep.scene, sort_keys=True), []).append(ep)
    names: dict[str, str] = {}
    used: set = set()
    for k in sorted(groups):
        base = scene_name(json.loads(k))
        name, j = base, 1
        while name in used:
            j += 1
            name = f"{base}-{j}"
        used.add(name)
        names[k] = name
    out.mkdir(parents=True, exist_ok=True)
    written, not_repro = 0, {}
    for k in sorted(groups, key=lambda k: names[k]):
        name = names[k]
        folder = out / name
        folder.mkdir(parents=True, exist_ok=True)
        try:
            glb_path = _scene_file(json.loads(k), folder, name)
        except (FileNotFoundError, ValueError) as e:
            for ep in groups[k]:
                reasons.append(f"episode {ep.episode_id!r}: its scene cannot be written ({e})")
            shutil.rmtree(folder)
            continue
        n = 0
        for ep in sorted(groups[k], key=lambda e: e.episode_id):
            try:
                cam = Camera.from_dict(ep.camera)
                info, why = habitat_info(cam, ep.attrs.get("spacing_m", ep.spacing), ep.episode_id)
                info[RADIUS_INFO] = episode_robot_radius(ep.attrs)
                _episode_files(ep, folder / f"{n:04d}", info)
            except (ValueError, TypeError, DatasetError, EpisodeRejected) as e:
                shutil.rmtree(folder / f"{n:04d}", ignore_errors=True)
                reasons.append(f"{ep.root}: episode {ep.episode_id!r}: {e}")
                continue
            if why:
                not_repro[ep.episode_id] = why
            n += 1
        if n == 0:
            shutil.rmtree(folder)
            continue
        _atomic(folder / "scene_config.yaml", yaml.safe_dump({"glb_path": glb_path, "num_agents": n},
                                                             sort_keys=True).encode())
        written += n
    if written == 0:
        raise DatasetError(f"{dataset}: no episode could be exported" + (f" ({reasons[0]})" if reasons else ""))
    return {"out": str(out), "scenes": sum(1 for p in out.iterdir() if (p / "scene_config.yaml").is_file()),
            "episodes": written, "rejected": reasons, "not_reproducible": not_repro}

