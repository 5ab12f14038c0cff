"""The compiled texture kernel (sim/texture_kernel.py) gives the numpy sampler's bytes: frames of textured scenes
(pinhole and fisheye, anti-aliasing, both mip modes, 1 and 2 threads) and direct samples over every wrap mode,
texture transforms, factors, vertex colours and untextured faces; it stays inside the atlas on non-finite UVs;
rendering falls back to numpy without numba."""

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from sim_textured import checker, gradient, textured_room

from metricnet_data.sim.camera import Camera
from metricnet_data.sim.render import Renderer
from metricnet_data.sim.scene_mesh import CLAMP_TO_EDGE, MIRRORED_REPEAT, REPEAT, Material, Scene
from metricnet_data.sim.texture import TextureSampler, compiled_kernel

pytest.importorskip("numba")
ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def kernel():
    k = compiled_kernel()
    assert k is not None, "numba is installed but the texture kernel did not compile"
    return k


@pytest.mark.parametrize("camera", ["pinhole", "fisheye"])
@pytest.mark.parametrize("mip", ["trilinear", "nearest"])
def test_frames_match_the_numpy_sampler(kernel, camera, mip):
    s = textured_room()  # checker floor, gradient walls with a factor, an untextured box
    cam = (Camera.pinhole_fov(48, 40, 90.0, height_m=0.5) if camera == "pinhole"
           else Camera.fisheye_180(48, 48, height_m=0.5))
    poses = np.array([[-3, -2, 0.5], [0, 0, 2.0], [2, -3, -1.0], [-1, 3, 4.0], [3.5, 3.5, 3.9]], float)
    for aa in (False, True):
        ref, dref = Renderer(s, threads=1, antialias=aa, mip=mip, texture_kernel="numpy").render_batch(poses, cam)
        for threads in (1, 2):
            r = Renderer(s, threads=threads, antialias=aa, mip=mip, texture_kernel="numba")
            assert r._kernel is kernel
            rgb, depth = r.render_batch(poses, cam)
            assert np.array_equal(rgb, ref), f"aa={aa} threads={threads}: {np.abs(rgb.astype(int) - ref).max()}"
            assert np.array_equal(depth, dref)


def _mixed_scene(rng, wraps, vertex_colors=True):
    """Faces with materials of the given (wrap_s, wrap_t), transforms and factors, one with a flat material, one
    without a material; random UVs spanning several repeats (and negative), random vertex colours."""
    mats = []
    for k, (ws, wt) in enumerate(wraps):
        img = rng.integers(0, 256, (int(rng.integers(1, 40)), int(rng.integers(1, 40)), 3), dtype=np.uint8)
        tr = Material.texture_transform(offset=(0.3 * k, -0.2), scale=(1.0 + 0.5 * k, 0.75),
                                        rotation=0.4 * k) if k % 2 else np.eye(3)
        mats.append(Material(img, wrap_s=ws, wrap_t=wt, uv_transform=tr,
                             factor=(1.0, 1.0, 1.0, 1.0) if k == 0 else (0.9, 0.55, 0.3, 1.0)))
    mats.append(Material(None, factor=(0.2, 0.6, 0.9, 1.0)))
    F = 4 * len(wraps) + 2
    v = rng.uniform(-3, 3, (3 * F, 3))
    fm = np.r_[np.repeat(np.arange(len(wraps)), 4), len(wraps), -1].astype(np.int32)
    vc = rng.integers(0, 256, (F, 3, 3), dtype=np.uint8) if vertex_colors else None
    return Scene(v, np.arange(3 * F).reshape(F, 3), rng.integers(0, 256, (F, 3), dtype=np.uint8),
                 face_uv=rng.uniform(-3.5, 3.5, (F, 3, 2)).astype(np.float32), face_material=fm, materials=mats,
                 face_vertex_colors=vc)


def _compare(scene, rng, n=100_000):
    """shade_into == shade on n random hits (and misses), both mip modes; float differences that move a colour
    across a rounding boundary show up at this sample size."""
    F = scene.num_faces
    prim = rng.integers(-1, F, n).astype(np.int32)  # -1: misses
    bu = rng.uniform(0, 1, n).astype(np.float32)
    bv = (rng.uniform(0, 1, n) * (1 - bu)).astype(np.float32)
    for mip in ("trilinear", "nearest"):
        smp = TextureSampler(scene, mip=mip)
        lod = rng.uniform(-12, 8, n).astype(np.float32)
        tie = np.arange(0, n, 5)  # mip levels exactly half-way (nearest rounds half to even)
        fl = smp.face_lod[np.maximum(prim[tie], 0)]
        lod[tie] = rng.integers(0, 3, len(tie)).astype(np.float32) + np.float32(0.5) - fl
        assert (np.modf(lod[tie] + fl)[0] == 0.5).mean() > 0.5
        hit = prim >= 0
        ref = np.zeros((n, 3), np.uint8)
        ref[:] = (7, 8, 9)
        ref[hit] = smp.shade(prim[hit], bu[hit], bv[hit], lod[hit])
        out = np.full((n, 3), 99, np.uint8)
        smp.shade_into(out, prim, bu, bv, lod, background=(7, 8, 9))
        bad = np.flatnonzero(np.any(out != ref, axis=1))
        assert len(bad) == 0, f"{mip}: {len(bad)} hits differ, e.g. face {prim[bad[:3]]}: {out[bad[:3]]} {ref[bad[:3]]}"


@pytest.mark.parametrize("wraps", [
    [(REPEAT, REPEAT)] * 3,  # REPEAT only: UVs wrapped in float first
    [(CLAMP_TO_EDGE, CLAMP_TO_EDGE)] * 2,
    [(MIRRORED_REPEAT, MIRRORED_REPEAT)] * 2,
    [(REPEAT, CLAMP_TO_EDGE), (MIRRORED_REPEAT, REPEAT), (CLAMP_TO_EDGE, MIRRORED_REPEAT)],  # per material
])
def test_samples_match_the_numpy_sampler(kernel, wraps):
    rng = np.random.default_rng(len(wraps) + wraps[0][0])
    _compare(_mixed_scene(rng, wraps), rng)
    _compare(_mixed_scene(rng, wraps, vertex_colors=False), rng)


def test_vertex_colours_only_and_large_uvs(kernel):
    rng = np.random.default_rng(5)
    s = _mixed_scene(rng, [(MIRRORED_REPEAT, CLAMP_TO_EDGE)] * 2)
    s.face_uv *= 3000.0  # texel coordinates far from the first repeat
    _compare(s, rng)
    v = rng.uniform(-1, 1, (30, 3))
    vc_only = Scene(v, np.arange(30).reshape(10, 3), rng.integers(0, 256, (10, 3), dtype=np.uint8),
                    face_vertex_colors=rng.integers(0, 256, (10, 3, 3), dtype=np.uint8))
    _compare(vc_only, rng)


def test_frames_map_rays_to_pixels(kernel):
    """Rays of whole frames go to their pixels (idx) and misses to the background."""
    s = Scene(np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], float), np.array([[0, 1, 2]]),
              np.array([[10, 20, 30]], np.uint8), face_uv=np.zeros((1, 3, 2), np.float32),
              face_material=np.zeros(1, np.int32), materials=[Material(gradient(8))])
    smp = TextureSampler(s)
    idx = np.array([5, 0, 3])
    prim = np.array([0, -1, 0, -1, 0, 0], np.int32)
    out = np.full((12, 3), 1, np.uint8)
    z = np.zeros(6, np.float32)
    smp.shade_into(out, prim, z, z, z - 40, background=(4, 5, 6), idx=idx, hw=6)
    texel = smp.shade(np.array([0]), z[:1], z[:1], z[:1] - 40)[0]
    # ray i -> row (i // 3) * 6 + idx[i % 3]: rays 0, 2, 4, 5 hit (rows 5, 3, 6, 9), rays 1, 3 miss (rows 0, 11)
    assert (out[[5, 3, 6, 9]] == texel).all() and (out[[0, 11]] == (4, 5, 6)).all()
    assert (out[[1, 2, 4, 7, 8, 10]] == 1).all()  # rows outside idx untouched
    with pytest.raises(ValueError):
        smp.shade_into(out[:5], prim, z, z, z, idx=idx, hw=6)


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
def test_non_finite_uvs_stay_inside_the_texture(kernel):
    """Crafted UVs (inf, NaN, 1e30): texel reads stay inside the atlas; each hit gets a blend of the texture's
    colours, or black where the UV (hence the blend weight) is NaN."""
    img = checker(2, 2)
    uv = np.array([[[np.inf, 0], [1, 1], [0, 1]], [[np.nan, 0.5], [0, 0], [1, 0]], [[1e30, -1e30], [0, 0], [1, 0]],
                   [[-np.inf, np.nan], [0, 0], [1, 0]]], np.float32)
    for mode in (REPEAT, CLAMP_TO_EDGE, MIRRORED_REPEAT):
        s = Scene(np.tile([[0, 0, 0], [1, 0, 0], [0, 1, 0]], (4, 1)).astype(float), np.arange(12).reshape(4, 3),
                  np.zeros((4, 3), np.uint8), face_uv=uv, face_material=np.zeros(4, np.int32),
                  materials=[Material(img, wrap_s=mode, wrap_t=mode)])
        smp = TextureSampler(s)
        out = np.zeros((400, 3), np.uint8)
        rng = np.random.default_rng(0)
        smp.shade_into(out, rng.integers(0, 4, 400).astype(np.int32), rng.uniform(0, 0.5, 400),
                       rng.uniform(0, 0.5, 400), rng.uniform(-20, 5, 400))
        ok = (out == 0).all(axis=1) | ((out >= 30) & (out <= 230)).all(axis=1)  # checker colours 30 and 230
        assert ok.all() and (out > 0).any()


def test_numpy_fallback_without_numba():
    """Without numba (not importable) or with METRICNET_TEXTURE_KERNEL=numpy, textured scenes render with the
    numpy sampler, the same bytes."""
    code = (
        "import sys; sys.path.insert(0, 'tests')\n"
        "import numpy as np\n"
        "from sim_textured import textured_room\n"
        "from metricnet_data.sim.camera import Camera\n"
        "from metricnet_data.sim.render import Renderer\n"
        "r = Renderer(textured_room(), threads=1, antialias=True)\n"
        "assert r._kernel is None and r._rk is None\n"
        "rgb, _ = r.render(-3.0, -2.0, 0.5, Camera.pinhole_fov(32, 24, 90.0, height_m=0.5))\n"
        "sys.stdout.write(rgb.tobytes().hex())\n")
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    blocked = subprocess.run([sys.executable, "-c", "import sys; sys.modules['numba'] = None\n" + code],
                             cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)
    assert blocked.returncode == 0, blocked.stderr
    off = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=dict(env, METRICNET_TEXTURE_KERNEL="numpy"),
                         capture_output=True, text=True, timeout=120)
    assert off.returncode == 0, off.stderr
    rgb, _ = Renderer(textured_room(), threads=1, antialias=True, texture_kernel="numba").render(
        -3.0, -2.0, 0.5, Camera.pinhole_fov(32, 24, 90.0, height_m=0.5))
    assert blocked.stdout == off.stdout == rgb.tobytes().hex()
    with pytest.raises(ValueError, match="texture_kernel"):
        Renderer(textured_room(), texture_kernel="fast")
