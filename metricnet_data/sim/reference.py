"""An independent rasteriser for checking the ray caster: the same ``Scene`` drawn by pyrender (OpenGL, here
through OSMesa), unlit (``RenderFlags.FLAT``), with the same pinhole intrinsics and pose.

Optional: needs ``pyrender``, ``pyopengl>=3.1.7`` and the OSMesa library (``apt-get install libosmesa6``), with
``PYOPENGL_PLATFORM=osmesa`` (set here unless already set). ``available()`` says whether it can run;
``compare(scene, camera, pose)`` renders both and returns PSNR / SSIM / depth figures.

Conventions bridged: pyrender reads texture v upwards (glTF's v points down), its cameras look along -z with y
up, and its pixel centres are at half-integers (ours at integers, so cx, cy shift by 0.5); it gives z-depth,
we give range. Faces without a texture are drawn with their flat colour as the base colour factor.
"""

from __future__ import annotations

import math
import os

import numpy as np

from .camera import Camera
from .scene_mesh import Scene


def _import():
    os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")
    import pyrender

    return pyrender


def available() -> str | None:
    """None when pyrender can render offscreen here, else the reason it cannot."""
    try:
        pyrender = _import()
        r = pyrender.OffscreenRenderer(8, 8)
        r.delete()
    except Exception as e:  # ImportError, a missing OSMesa, a GL platform mismatch
        return f"{type(e).__name__}: {e}"
    return None


def pyrender_scene(scene: Scene):
    """The Scene as a pyrender.Scene (one primitive per textured material, per flat colour otherwise)."""
    pyrender = _import()
    ps = pyrender.Scene(bg_color=[0.0, 0.0, 0.0, 0.0], ambient_light=[1.0, 1.0, 1.0])
    F = scene.num_faces
    fm = scene.face_material if scene.face_material is not None else np.full(F, -1, np.int32)
    for k in np.unique(fm):
        sel = np.flatnonzero(fm == k)
        m = scene.materials[k] if k >= 0 else None
        if m is not None and m.image is not None:
            t = m.uv_transform
            uv = scene.face_uv[sel].reshape(-1, 2).astype(np.float64) @ t[:2, :2].T + t[:2, 2]
            tex = pyrender.Texture(source=np.ascontiguousarray(m.image[..., :3]), source_channels="RGB",
                                   sampler=pyrender.Sampler(wrapS=m.wrap_s, wrapT=m.wrap_t))
            mat = pyrender.MetallicRoughnessMaterial(baseColorTexture=tex, baseColorFactor=list(m.factor),
                                                     doubleSided=True)
            pos = scene.vertices[scene.faces[sel]].reshape(-1, 3)
            ps.add(pyrender.Mesh([pyrender.Primitive(positions=pos, texcoord_0=np.c_[uv[:, 0], 1.0 - uv[:, 1]],
                                                     material=mat)]))
            continue
        cols = scene.face_colors[sel]
        for c in np.unique(cols, axis=0):
            ss = sel[(cols == c).all(axis=1)]
            mat = pyrender.MetallicRoughnessMaterial(baseColorFactor=[*(c / 255.0), 1.0], doubleSided=True)
            pos = scene.vertices[scene.faces[ss]].reshape(-1, 3)
            ps.add(pyrender.Mesh([pyrender.Primitive(positions=pos, material=mat)]))
    return ps


def render(scene: Scene, camera: Camera, x: float, y: float, yaw: float, floor_z: float = 0.0, ps=None):
    """pyrender's (rgb uint8 (H, W, 3), range depth float32 (H, W), 0 = none) at a robot pose (pinhole only)."""
    if camera.model != "pinhole":
        raise ValueError("the reference rasteriser draws pinhole cameras only")
    pyrender = _import()
    ps = ps if ps is not None else pyrender_scene(scene)
    c, s = math.cos(yaw), math.sin(yaw)
    rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ camera.robot_from_camera() @ np.diag([1.0, -1.0, -1.0])
    pose = np.eye(4)
    pose[:3, :3] = rot
    pose[:3, 3] = [x, y, floor_z + camera.height_m]
    cam = pyrender.IntrinsicsCamera(camera.fx, camera.fy, camera.cx + 0.5, camera.cy + 0.5, znear=0.02, zfar=1000.0)
    node = ps.add(cam, pose=pose)
    r = pyrender.OffscreenRenderer(camera.width, camera.height)
    try:
        rgb, z = r.render(ps, flags=pyrender.RenderFlags.FLAT)
    finally:
        r.delete()
        ps.remove_node(node)
    d, ok = camera.rays()
    rng = np.where(ok & (z > 0), z / np.where(d[..., 2] > 0, d[..., 2], 1.0), 0.0).astype(np.float32)
    return np.ascontiguousarray(rgb[..., :3]), rng


def compare(ours: np.ndarray, ours_depth: np.ndarray, ref: np.ndarray, ref_depth: np.ndarray) -> dict:
    """PSNR (dB, RGB), SSIM (grey), median and 99th-percentile |range difference| (m) where both see a surface."""
    import cv2
    from skimage.metrics import peak_signal_noise_ratio, structural_similarity

    ga = cv2.cvtColor(ours, cv2.COLOR_RGB2GRAY)
    gb = cv2.cvtColor(ref, cv2.COLOR_RGB2GRAY)
    both = (ours_depth > 0) & (ref_depth > 0)
    dd = np.abs(ours_depth[both] - ref_depth[both]) if both.any() else np.array([np.inf])
    return {"psnr": float(peak_signal_noise_ratio(ref, ours, data_range=255)),
            "ssim": float(structural_similarity(ga, gb, data_range=255)),
            "depth_median_m": float(np.median(dd)), "depth_p99_m": float(np.percentile(dd, 99)),
            "depth_agree": float(both.sum() / max(1, ((ours_depth > 0) | (ref_depth > 0)).sum()))}
