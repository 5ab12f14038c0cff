"""Our ray caster against an independent rasteriser (pyrender on OSMesa), unlit, same pose and intrinsics.

Skips when pyrender or OSMesa is missing (``make test`` installs them where it can)."""

import numpy as np
import pytest
from sim_textured import textured_room

from metricnet_data.sim import reference
from metricnet_data.sim.camera import Camera
from metricnet_data.sim.render import Renderer

_why = reference.available()
pytestmark = pytest.mark.skipif(_why is not None, reason=f"pyrender reference renderer unavailable ({_why})")


@pytest.fixture(scope="module")
def room():
    s = textured_room(size=14.0)
    return s, reference.pyrender_scene(s), Camera.pinhole_fov(160, 120, 90.0, height_m=0.6, pitch=0.15)


@pytest.mark.parametrize("pose", [(-3.0, -2.0, 0.5), (3.5, 3.5, -2.4), (0.0, -4.0, 1.2)])
def test_textured_room_matches_pyrender(room, pose):
    s, ps, cam = room
    ours, depth = Renderer(s, threads=1).render(*pose, cam)
    ref, ref_depth = reference.render(s, cam, *pose, ps=ps)
    m = reference.compare(ours, depth, ref, ref_depth)
    assert m["psnr"] > 35 and m["ssim"] > 0.98, m
    assert m["depth_median_m"] < 1e-4 and m["depth_p99_m"] < 2e-3 and m["depth_agree"] > 0.99, m


def test_the_comparison_detects_a_wrong_texture_convention(room):
    """The same check fails when our texture is mirrored (v up instead of down): the test has teeth."""
    s, ps, cam = room
    ref, ref_depth = reference.render(s, cam, -3.0, -2.0, 0.5, ps=ps)
    flipped = textured_room(size=14.0)
    flipped.face_uv[..., 1] = 1.0 - flipped.face_uv[..., 1]
    ours, depth = Renderer(flipped, threads=1).render(-3.0, -2.0, 0.5, cam)
    m = reference.compare(ours, depth, ref, ref_depth)
    assert m["ssim"] < 0.9 or m["psnr"] < 25, m
