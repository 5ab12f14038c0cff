import math

import numpy as np
import pytest

from metricnet_data.sim.camera import Camera
from metricnet_data.sim.render import Renderer
from sim_fixtures import analytic_range, box_room

A, B, C = 3.0, 1.0, 2.5  # a 6 m x 2 m corridor-like room


def _world_rays(cam, x, y, yaw):
    d, ok = cam.rays()
    c, s = math.cos(yaw), math.sin(yaw)
    rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    return d @ (rz @ cam.robot_from_camera()).T, ok


@pytest.mark.parametrize("cam", [
    Camera.pinhole_fov(48, 36, 90.0, height_m=0.5),
    Camera.pinhole_fov(40, 40, 60.0, height_m=0.9, pitch=0.2),
    Camera.fisheye_180(48, 48, height_m=0.4),
    Camera.fisheye_180(48, 48, model="equidistant", height_m=0.7),
    Camera(model="double_sphere", width=48, height=40, fx=20, fy=20, cx=23.5, cy=19.5, xi=0.6, alpha=0.2,
           height_m=0.3),
], ids=["pinhole90", "pinhole60-pitched", "ds180", "equidistant180", "ds-xi0.6"])
def test_depth_matches_analytic_box(cam):
    scene = box_room(A, B, C)
    r = Renderer(scene, threads=1, antialias=False)
    x, y, yaw = 0.4, -0.2, 0.3
    rgb, depth = r.render(x, y, yaw, cam)
    assert rgb.dtype == np.uint8 and rgb.shape == (cam.height, cam.width, 3)
    assert depth.dtype == np.float32 and depth.shape == (cam.height, cam.width)
    dw, ok = _world_rays(cam, x, y, yaw)
    want = analytic_range(np.array([x, y, cam.height_m]), dw, A, B, C)
    assert ok.mean() > 0.5
    np.testing.assert_allclose(depth[ok], want[ok], rtol=1e-4, atol=1e-4)
    assert (depth[~ok] == 0).all() and (rgb[~ok] == 0).all()
    # the 3-D points from the stored depth lie on the box
    pts = cam.camera_to_robot(cam.depth_to_points(depth))[ok]
    c, s = math.cos(yaw), math.sin(yaw)
    wx, wy = x + c * pts[:, 0] - s * pts[:, 1], y + s * pts[:, 0] + c * pts[:, 1]
    on_wall = np.minimum.reduce([np.abs(np.abs(wx) - A), np.abs(np.abs(wy) - B), np.abs(pts[:, 2]), np.abs(pts[:, 2] - C)])
    assert on_wall.max() < 1e-3


def test_fisheye_180_sees_both_side_walls_square_on():
    scene = box_room(20.0, 1.0, 2.5)  # a long corridor: side walls only appear at wide angles
    r = Renderer(scene, threads=1, antialias=False)
    fish = Camera.fisheye_180(64, 64, height_m=0.5)
    rgb, depth = r.render(0.0, 0.0, 0.0, fish)
    row = 32
    valid = np.flatnonzero(fish.rays()[1][row])
    left, right = rgb[row, valid[0]], rgb[row, valid[-1]]
    assert tuple(left) != tuple(right)
    # robot left (+y) wall is yellow-ish, right (-y) wall blue-ish, after lighting: compare hue ordering
    assert left[0] > left[2] and right[2] > right[0]
    assert depth[row, valid[0]] == pytest.approx(1.0, abs=0.05) and depth[row, valid[-1]] == pytest.approx(1.0, abs=0.05)
    # a 90-degree pinhole's edge rays meet the side walls at 45 degrees, never square on
    pin = Camera.pinhole_fov(64, 64, 90.0, height_m=0.5)
    _, pdepth = r.render(0.0, 0.0, 0.0, pin)
    assert pdepth[32, 0] == pytest.approx(math.sqrt(2.0), abs=0.05)


def test_batch_threads_and_antialias_are_consistent():
    scene = box_room(A, B, C)
    cam = Camera.fisheye_180(40, 40, height_m=0.5)
    poses = np.array([[0.0, 0.0, 0.0], [1.0, 0.3, 1.0], [-1.5, -0.2, -2.0], [0.5, 0.5, 3.0]])
    one = Renderer(scene, threads=1, antialias=False)
    two = Renderer(scene, threads=2, antialias=False)
    rgb1, d1 = one.render_batch(poses, cam)
    rgb2, d2 = two.render_batch(poses, cam)
    assert (rgb1 == rgb2).all() and (d1 == d2).all()
    single = np.stack([one.render(*p, cam)[0] for p in poses])
    assert (single == rgb1).all()
    aa = Renderer(scene, threads=2, antialias=True)
    rgb3, d3 = aa.render_batch(poses, cam)
    assert (d3 == d1).all()  # depth always from the centre ray
    changed = (rgb3 != rgb1).any(-1)
    assert 0 < changed.mean() < 0.3  # only edge pixels are touched
    assert (aa.render_batch(poses, cam)[0] == rgb3).all()  # deterministic
    # floor_z lifts the camera
    _, dz = one.render(0.0, 0.0, 0.0, Camera.pinhole_fov(8, 8, 20.0, height_m=0.5, pitch=math.pi / 2), floor_z=1.0)
    assert dz[4, 4] == pytest.approx(1.5, abs=1e-3)


def test_cast_reports_misses():
    r = Renderer(box_room(), threads=1)
    prim, dist = r.cast(np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 10.0]]), np.array([[1.0, 0, 0], [0, 0, 1.0]]))
    assert prim[0] >= 0 and dist[0] == pytest.approx(3.0, abs=1e-5)
    assert prim[1] == -1 and np.isinf(dist[1])


def _packets_or_skip():
    from metricnet_data.sim.embree_packet import available

    ok, why = available()
    if not ok:
        pytest.skip(f"packet ray casting unavailable: {why}")


@pytest.mark.parametrize("textured", [False, True], ids=["flat", "textured"])
def test_packet_rays_give_embreex_frames(textured):
    """16-wide packets and embreex's one-ray run: the same hits, so the same frames and depth, bit for bit."""
    _packets_or_skip()
    from sim_textured import textured_room

    scene = textured_room() if textured else box_room(A, B, C)
    poses = np.array([[0.0, 0.0, 0.0], [1.0, 0.3, 1.0], [-1.5, -0.2, -2.0], [0.5, 0.5, 3.0], [2.2, -0.5, 0.7]])
    cams = [Camera.fisheye_180(40, 36, height_m=0.5), Camera.pinhole_fov(37, 29, 90.0, height_m=0.8, pitch=0.3)]
    for aa in (False, True):
        fast = Renderer(scene, threads=2, antialias=aa, ray_kernel="packet")
        ref = Renderer(scene, threads=2, antialias=aa, ray_kernel="embreex")
        assert (fast.ray_kernel, ref.ray_kernel) == ("packet", "embreex")
        for cam in cams:
            (a, da), (b, db) = fast.render_batch(poses, cam, floor_z=0.1), ref.render_batch(poses, cam, floor_z=0.1)
            assert a.tobytes() == b.tobytes() and da.tobytes() == db.tobytes()
    # every field of every hit, for ray counts that are not a multiple of the packet width
    rng = np.random.default_rng(0)
    for n in (1, 15, 16, 17, 333):
        d = rng.normal(size=(n, 3)).astype(np.float32)
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        o = rng.uniform(-0.5, 0.5, (n, 3)).astype(np.float32) + np.float32(1.0)
        o[::7, 2] = 50.0  # above the room, looking up or down: some miss
        h, g = fast._intersect(o, d), ref._intersect(o, d)
        hit = g["primID"] >= 0
        assert np.array_equal(h["primID"], g["primID"]) and np.array_equal(h["tfar"], g["tfar"])
        for key in ("u", "v", "Ng"):
            assert np.array_equal(h[key][hit], g[key][hit])
        assert (~hit).any() or n < 7
    # one origin for several rays (how frames and anti-aliasing sub-rays are cast)
    o3 = rng.uniform(-0.5, 0.5, (4, 3)).astype(np.float32)
    d3 = rng.normal(size=(12, 3)).astype(np.float32)
    d3 /= np.linalg.norm(d3, axis=1, keepdims=True)
    assert np.array_equal(fast._intersect(o3, d3, per_origin=3)["tfar"],
                          ref._intersect(np.repeat(o3, 3, axis=0), d3)["tfar"])


def test_ray_kernel_is_checked():
    with pytest.raises(ValueError, match="ray_kernel"):
        Renderer(box_room(), ray_kernel="gpu")
    r = Renderer(box_room(), ray_kernel="embreex")
    assert r.ray_kernel == "embreex"
    prim, dist = r.cast(np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 10.0]]), np.array([[1.0, 0, 0], [0, 0, 1.0]]))
    assert prim[0] >= 0 and dist[0] == pytest.approx(3.0, abs=1e-5) and prim[1] == -1 and np.isinf(dist[1])
