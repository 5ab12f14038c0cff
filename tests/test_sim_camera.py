import math

import numpy as np
import pytest

from metricnet_data.sim.camera import Camera, sample_camera


def _cams():
    return [
        Camera.pinhole_fov(40, 30, 90.0),
        Camera.fisheye_180(40, 30),
        Camera.fisheye_180(40, 30, model="equidistant"),
        Camera(model="double_sphere", width=48, height=36, fx=20, fy=22, cx=23.5, cy=17.0, xi=0.4, alpha=0.3),
        Camera(model="double_sphere", width=48, height=36, fx=30, fy=30, cx=23.5, cy=17.5, xi=0.9, alpha=0.6,
               max_fov_deg=200.0),
    ]


@pytest.mark.parametrize("cam", _cams(), ids=lambda c: f"{c.model}-{c.xi}-{c.alpha}")
def test_project_unproject_round_trip(cam):
    u, v = cam.pixel_grid()
    px = np.stack([u, v], -1)
    depth = np.random.default_rng(0).uniform(0.3, 9.0, size=u.shape)
    pts = cam.unproject(px, depth)
    ok = np.isfinite(pts).all(-1)
    assert ok.mean() > 0.5
    np.testing.assert_allclose(np.linalg.norm(pts[ok], axis=-1), depth[ok], rtol=1e-12)  # range convention
    back, vis = cam.project(pts[ok])
    assert vis.all()
    np.testing.assert_allclose(back, px[ok], atol=1e-8)


def test_double_sphere_matches_the_paper_formulas():
    cam = Camera(model="double_sphere", width=64, height=64, fx=30, fy=31, cx=32, cy=31, xi=0.7, alpha=0.4)
    x, y, z = 0.3, -0.2, 0.9
    d1 = math.sqrt(x * x + y * y + z * z)
    d2 = math.sqrt(x * x + y * y + (0.7 * d1 + z) ** 2)
    den = 0.4 * d2 + 0.6 * (0.7 * d1 + z)
    uv, ok = cam.project(np.array([x, y, z]))
    assert ok
    np.testing.assert_allclose(uv, [30 * x / den + 32, 31 * y / den + 31], rtol=1e-12)
    # xi = alpha = 0 is the pinhole
    ds = Camera(model="double_sphere", width=64, height=48, fx=40, fy=40, cx=31.5, cy=23.5)
    ph = Camera(model="pinhole", width=64, height=48, fx=40, fy=40, cx=31.5, cy=23.5)
    np.testing.assert_allclose(ds.rays()[0], ph.rays()[0], atol=1e-12)


def test_fisheye_180_fov_and_invalid_rays():
    cam = Camera.fisheye_180(64, 64)
    d, ok = cam.rays()
    assert abs(cam.horizontal_fov_deg() - 180.0) < 1e-6 or cam.horizontal_fov_deg() == 180.0
    assert not ok[0, 0] and not ok[-1, -1]  # corners outside the 180-degree circle
    assert ok[32, 0] and ok[32, -1]
    assert (d[ok][:, 2] >= -1e-9).all()
    # a 200-degree double sphere keeps backward rays only when asked
    wide = Camera(model="double_sphere", width=64, height=64, fx=14, fy=14, cx=31.5, cy=31.5, xi=1.0)
    assert (wide.rays()[0][wide.rays()[1]][:, 2] >= -1e-9).all()
    wider = Camera.from_dict({**wide.to_dict(), "max_fov_deg": 250.0})
    assert (wider.rays()[0][wider.rays()[1]][:, 2] < -0.1).any()


def test_frames_and_dict_round_trip():
    cam = Camera.pinhole_fov(32, 24, 90.0, height_m=0.6, pitch=0.1)
    r = cam.robot_from_camera()
    # optical axis: forward and pitched down
    np.testing.assert_allclose(r @ [0, 0, 1], [math.cos(0.1), 0, -math.sin(0.1)], atol=1e-12)
    np.testing.assert_allclose(Camera(pitch=0.0).robot_from_camera() @ [1, 0, 0], [0, -1, 0], atol=1e-12)  # right
    p = cam.camera_to_robot(np.array([0.0, 0.0, 0.0]))
    np.testing.assert_allclose(p, [0, 0, 0.6])
    np.testing.assert_allclose(cam.robot_to_camera(cam.camera_to_robot(np.array([0.1, 0.2, 3.0]))), [0.1, 0.2, 3.0])
    d = cam.to_dict()
    import json

    assert Camera.from_dict(json.loads(json.dumps(d))) == cam
    assert d["depth"] == "range"


def test_sample_camera_distributions():
    rng = np.random.default_rng(0)
    cams = [sample_camera(rng, None, 640, 480) for _ in range(400)]
    xi = np.array([c.xi for c in cams])
    f = np.array([c.fx for c in cams])
    h = np.array([c.height_m for c in cams])
    assert 0 <= xi.min() and xi.max() <= 1 and abs(xi.mean() - 0.5) < 0.05
    assert abs(f.mean() - 364.8) < 4 and 15 < f.std() < 25
    assert 0.25 <= h.min() and h.max() <= 1.0
    assert all(c.alpha == 0 and c.model == "double_sphere" for c in cams)
    fov = [c.horizontal_fov_deg() for c in cams[:50]]
    assert 75 < min(fov) and max(fov) < 180
    small = sample_camera(np.random.default_rng(1), None, 224, 224)
    ref = sample_camera(np.random.default_rng(1), None, 640, 480)
    # square pixels: scaled uniformly by width, so a square image is not a squashed 4:3 view
    assert small.fx == pytest.approx(ref.fx * 224 / 640) and small.fy == pytest.approx(small.fx)
    pin = sample_camera(np.random.default_rng(1), {"model": "pinhole"}, 96, 96)
    assert pin.model == "pinhole"
    with pytest.raises(ValueError, match="camera.model"):
        sample_camera(np.random.default_rng(1), {"model": "orthographic"})
