"""The renderer's bytes are pinned: digests of textured (rooms-v2) and lit (rooms-v1) anti-aliased frames from
several poses through a sampled double-sphere fisheye, a 180-degree fisheye and a pitched pinhole, one frame per
call and in batches, on 1 and 2 threads; the compiled scatter and anti-aliasing passes give the numpy passes'
bytes, and the compiled mip footprint numpy's mip levels."""

import hashlib

import numpy as np
import pytest

from metricnet_data.sim.camera import Camera, sample_camera
from metricnet_data.sim.procedural import generate_scene
from metricnet_data.sim.render import Renderer

POSES = np.array([[7.98, 3.38, 1.68], [1.73, 1.23, 1.54], [15.23, 7.13, 3.14], [8.15, 5.75, 2.36],
                  [12.06, 3.94, -0.53]])
CAMERAS = {
    "ds-sampled": sample_camera(np.random.default_rng(5), None, 64, 48),
    "fisheye180": Camera.fisheye_180(48, 48, height_m=0.5),
    "pinhole-pitched": Camera.pinhole_fov(48, 40, 80.0, height_m=0.6, pitch=0.15),
}
# sha256 of rgb then depth bytes of render_batch(POSES, camera)
DIGESTS = {
    ("rooms-v2", "trilinear", "ds-sampled"):
        "3a9ab6a8e4052fea08f42d8363bb1b304b04f5d21fd28b735338e3965e7989c3",
    ("rooms-v2", "trilinear", "fisheye180"):
        "978166b53e9078f2e8af3a4f31fc58defc391286ebe90610d7ad4ad0b01d71f4",
    ("rooms-v2", "trilinear", "pinhole-pitched"):
        "431970823ec2a71a67cdc406682798941b0a57a424a9e6ce3e93570676aac281",
    ("rooms-v2", "nearest", "ds-sampled"):
        "584bbecdb5c9661f745f14ec10b6dc049868b00c04eaba5a2066c73778c0b5f0",
    ("rooms-v1", "trilinear", "ds-sampled"):
        "61f2cba09a5619c974256ab6009edf5a6706de0c536b5fe6550b063c781c7cdc",
    ("rooms-v1", "trilinear", "pinhole-pitched"):
        "48f373f45d7cfec9301ad641b22a366f72377f587ca3e817d8b503a5038558aa",
}


def _digest(rgb, depth) -> str:
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(rgb).tobytes())
    h.update(np.ascontiguousarray(depth).tobytes())
    return h.hexdigest()


@pytest.fixture(scope="module")
def scenes():
    return {g: generate_scene(3, generator=g) for g in ("rooms-v2", "rooms-v1")}


@pytest.mark.parametrize("key", list(DIGESTS), ids=["-".join(k) for k in DIGESTS])
def test_antialiased_frames_are_pinned(scenes, key):
    gen, mip, cam_name = key
    cam = CAMERAS[cam_name]
    one = Renderer(scenes[gen], antialias=True, threads=1, mip=mip)
    rgb, depth = one.render_batch(POSES, cam)
    assert _digest(rgb, depth) == DIGESTS[key]
    two = Renderer(scenes[gen], antialias=True, threads=2, mip=mip)
    frames = [two.render_batch(p[None], cam) for p in POSES]
    assert _digest(np.concatenate([f[0] for f in frames]), np.concatenate([f[1] for f in frames])) == DIGESTS[key]


@pytest.mark.parametrize("gen", ["rooms-v2", "rooms-v1"])
def test_compiled_passes_give_the_numpy_bytes(scenes, gen):
    cam = CAMERAS["ds-sampled"]
    fast = Renderer(scenes[gen], antialias=True, threads=1)
    assert fast._rk is not None, "numba is installed but the render kernels did not compile"
    ref = Renderer(scenes[gen], antialias=True, threads=1)
    ref._rk = None  # the numpy passes
    for poses in (POSES, POSES[2:3]):
        a, b = fast.render_batch(poses, cam), ref.render_batch(poses, cam)
        assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])


def test_antialiasing_in_chunks_of_frames_gives_the_same_bytes(scenes, monkeypatch):
    """The compiled anti-aliasing pass bounds its buffers by taking a call's frames a few at a time: the frames
    are the pinned ones, whatever the chunk."""
    import metricnet_data.sim.render as render

    key = ("rooms-v2", "trilinear", "ds-sampled")
    cam = CAMERAS[key[2]]
    seen = []
    chunk = render.Renderer._antialias_chunk
    monkeypatch.setattr(render.Renderer, "_antialias_chunk", lambda self, f0, f1, *a: seen.append(f1 - f0) or
                        chunk(self, f0, f1, *a))
    monkeypatch.setattr(render, "_AA_PIXELS", 2 * cam.height * cam.width)
    rgb, depth = Renderer(scenes[key[0]], antialias=True, threads=1).render_batch(POSES, cam)
    assert seen == [2, 2, 1]
    assert _digest(rgb, depth) == DIGESTS[key]


def test_compiled_footprint_gives_numpy_mip_levels(scenes):
    """The mip selection's log2 footprint computed by ``texture_kernel.footprint_into`` equals numpy's einsum /
    ``footprint_log2`` on every ray of frames (hits and misses)."""
    from metricnet_data.sim.texture import footprint_log2
    from metricnet_data.sim.texture_kernel import footprint_into

    r = Renderer(scenes["rooms-v2"], threads=1)
    for cam in CAMERAS.values():
        rays = r._rays(cam)
        for x, y, yaw in POSES:
            c, s = np.cos(yaw), np.sin(yaw)
            rt = np.array([[c, s, 0], [-s, c, 0], [0, 0, 1]], np.float32)
            d = rays.dirs @ rt
            org = (np.array([[x, y, cam.height_m]]) - r.origin).astype(np.float32)
            res = r._intersect(org, d, per_origin=len(d))
            pa = rays.tiled_pixel_angles(1)
            ng, tfar = res["Ng"], res["tfar"]
            with np.errstate(all="ignore"):
                cos = np.einsum("ij,ij->i", d, ng) / np.sqrt(np.maximum(np.einsum("ij,ij->i", ng, ng),
                                                                        np.float32(1e-30)))
                ref = footprint_log2(tfar, pa, cos)
            got = np.empty(len(d), np.float32)
            footprint_into(d, ng, tfar, pa, got)
            assert np.array_equal(np.log2(got), ref, equal_nan=True)
    rng = np.random.default_rng(0)  # oblique normals and ranges of every magnitude, a few degenerate normals
    d = rng.normal(size=(200_000, 3)).astype(np.float32)
    ng = (rng.normal(size=(200_000, 3)) * 10.0 ** rng.uniform(-3, 3, (200_000, 1))).astype(np.float32)
    ng[::97] = 0.0
    tfar = (10.0 ** rng.uniform(-2, 2, 200_000)).astype(np.float32)
    pa = rng.uniform(1e-3, 5e-2, 200_000).astype(np.float32)
    with np.errstate(all="ignore"):
        cos = np.einsum("ij,ij->i", d, ng) / np.sqrt(np.maximum(np.einsum("ij,ij->i", ng, ng), np.float32(1e-30)))
        ref = footprint_log2(tfar, pa, cos)
    got = np.empty(len(d), np.float32)
    footprint_into(d, ng, tfar, pa, got)
    assert np.array_equal(np.log2(got), ref, equal_nan=True)
