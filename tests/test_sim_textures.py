"""Textured scenes: the data model, glTF textures in and out, texture-sampled rendering, hostile glTF files."""

import math
import warnings

import numpy as np
import pytest
from sim_textured import checker, glb, gradient, png, quad_doc, textured_room

from metricnet_data.sim.camera import Camera
from metricnet_data.sim.render import Renderer
from metricnet_data.sim.scene_mesh import CLAMP_TO_EDGE, MIRRORED_REPEAT, REPEAT, Material, MeshBuilder, Scene
from metricnet_data.sim.gltf import export_glb
from metricnet_data.sim.procedural import generate_scene
from metricnet_data.sim.scenes import load_scene
from metricnet_data.sim.texture import TextureSampler


def _world_rays(cam: Camera, x, y, yaw, floor_z=0.0):
    d, ok = cam.rays()
    c, s = math.cos(yaw), math.sin(yaw)
    rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    dw = d @ cam.robot_from_camera().T @ rz.T
    return np.array([x, y, floor_z + cam.height_m]), dw, ok


# ---------------------------------------------------------------------- data model
def test_untextured_scenes_are_unchanged():
    s = generate_scene(3, generator="rooms-v1")  # the flat-coloured generator
    assert not s.textured and s.face_uv is None and s.materials == []
    b = MeshBuilder()
    b.box([0, 0, 0], [1, 1, 1], (10, 20, 30))
    v, f, c = b.build()
    assert b.scene().digest() == Scene(v, f, c).digest()
    assert Renderer(b.scene()).sampler is None  # lit flat shading


def test_textured_digest_covers_textures():
    a, b = textured_room(), textured_room()
    assert a.textured and a.digest() == b.digest()
    b.materials[0].image[0, 0] = 0
    assert a.digest() != b.digest()
    c = textured_room()
    c.face_uv[0, 0, 0] += 0.5
    assert a.digest() != c.digest()


def test_scene_rejects_inconsistent_texture_arrays():
    s = textured_room()
    with pytest.raises(ValueError, match="face_uv"):
        Scene(s.vertices, s.faces, s.face_colors, face_uv=s.face_uv[:-1], face_material=s.face_material,
              materials=s.materials)
    with pytest.raises(ValueError, match="face_material"):
        Scene(s.vertices, s.faces, s.face_colors, face_uv=s.face_uv, face_material=s.face_material + 5,
              materials=s.materials)
    with pytest.raises(ValueError, match="wrap"):
        Material(wrap_s=1234)


def test_builder_quads_face_outwards_with_metre_uvs():
    b = MeshBuilder()
    m = b.material(Material(checker(2, 2)))
    b.textured_box([0, 0, 0], [1, 2, 3], m, tile_m=0.5)
    s = b.scene()
    centre = s.vertices[s.faces].mean(axis=1) - [0.5, 1.0, 1.5]
    assert ((centre * s.face_normals()).sum(axis=1) > 0).all()  # every face points out of the box
    # a 2 m x 3 m side at 0.5 m per repeat spans 4 x 6 repeats
    span = s.face_uv.max(axis=1) - s.face_uv.min(axis=1)
    assert {tuple(np.round(x, 3)) for x in span} == {(2.0, 6.0), (4.0, 6.0), (2.0, 4.0)}
    assert (s.face_colors == np.round(checker(2, 2).reshape(-1, 3).mean(0))).all()  # the texture's mean


# ---------------------------------------------------------------------- rendering
def test_checker_wall_matches_the_analytic_colours():
    """Every pixel looking at the wall x = 5 (a gradient, one image over 10 m x 3 m) has the colour of the
    texel its ray hits; the checker floor likewise, away from cell edges."""
    s = textured_room(box=False)
    cam = Camera.pinhole_fov(96, 96, 90.0, height_m=1.2)
    rgb, depth = Renderer(s, threads=1).render(0.0, 0.0, 0.0, cam)
    o, d, ok = _world_rays(cam, 0.0, 0.0, 0.0)
    # wall x = 5 facing -x: image top-left at (5, 5, 3), u along -y (10 m), v down (3 m); factor (1, .8, .8)
    t = (5.0 - o[0]) / np.where(d[..., 0] > 1e-9, d[..., 0], np.nan)
    p = o + t[..., None] * d
    wall = ok & (np.abs(p[..., 1]) < 4.9) & (p[..., 2] > 0.05) & (p[..., 2] < 2.95)
    u, v = (5.0 - p[..., 1]) / 10.0, (3.0 - p[..., 2]) / 3.0
    g = gradient(64).astype(np.float64)
    x, y = u * 64 - 0.5, v * 64 - 0.5  # bilinear between texel centres (magnified: level 0)
    x0, y0 = np.clip(np.floor(x).astype(int), 0, 62), np.clip(np.floor(y).astype(int), 0, 62)
    fx, fy = (x - x0)[..., None], (y - y0)[..., None]
    want = ((g[y0, x0] * (1 - fx) + g[y0, x0 + 1] * fx) * (1 - fy) + (g[y0 + 1, x0] * (1 - fx) + g[y0 + 1, x0 + 1] * fx) * fy)
    want = want * [1.0, 0.8, 0.8]
    assert wall.sum() > 2000
    err = np.abs(rgb[wall].astype(np.float64) - want[wall])
    assert err.max() <= 2.0, err.max()
    assert np.allclose(depth[wall], t[wall], atol=2e-3)
    # floor z = 0: checker 8 x 8 cells per 2 m, cell (0, 0) light at the image's top-left = (-5, 5)
    tf = -o[2] / np.where(d[..., 2] < -1e-9, d[..., 2], np.nan)
    q = o + tf[..., None] * d
    cu, cv = (q[..., 0] + 5.0) / 2.0 * 8, (5.0 - q[..., 1]) / 2.0 * 8
    far = np.abs(cu - np.rint(cu)) > 0.25
    far &= np.abs(cv - np.rint(cv)) > 0.25
    floor = ok & np.isfinite(tf) & (tf < 3.0) & far
    cu, cv = np.nan_to_num(cu), np.nan_to_num(cv)
    light = (np.floor(cu).astype(int) + np.floor(cv).astype(int)) % 2 == 0
    assert floor.sum() > 500
    want_f = np.where(light[..., None], 230.0, 30.0)
    assert np.abs(rgb[floor].astype(np.float64) - want_f[floor]).max() <= 8.0  # JPEG-level


def test_far_checker_renders_near_its_mean_colour():
    """A floor of 2-texel checks seen at a grazing angle: mip-mapping gives the mean grey, level 0 aliases."""
    b = MeshBuilder()
    m = b.material(Material(checker(32, 2, (255, 255, 255), (0, 0, 0))))
    b.textured_quad([-40, 40, 0], [80, 0, 0], [0, -80, 0], m, tile_m=0.4)
    s = b.scene()
    cam = Camera.pinhole_fov(96, 96, 90.0, height_m=1.0)
    rgb, depth = Renderer(s, threads=1).render(0.0, 0.0, 0.0, cam)
    band = (depth > 8.0) & (depth < 30.0)
    assert band.sum() > 300
    vals = rgb[band].astype(np.float64)
    assert abs(vals.mean() - 127.5) < 12 and vals.std() < 20
    r0 = Renderer(s, threads=1)
    r0.sampler.face_lod[:] = -30.0  # always level 0: what rendering without mip selection gives
    raw, _ = r0.render(0.0, 0.0, 0.0, cam)
    assert raw[band].astype(np.float64).std() > 60  # aliasing


def test_nearest_mip_is_close_to_trilinear():
    s = textured_room()
    cam = Camera.pinhole_fov(64, 64, 90.0, height_m=0.5)
    a, _ = Renderer(s, threads=1).render(-3.0, -2.0, 0.5, cam)
    b, _ = Renderer(s, threads=1, mip="nearest").render(-3.0, -2.0, 0.5, cam)
    assert np.abs(a.astype(int) - b).mean() < 6


def test_fisheye_and_antialias_sample_textures():
    s = textured_room()
    cam = Camera.fisheye_180(64, 64, height_m=0.5)
    a, da = Renderer(s, threads=1).render(-3.0, -2.0, 0.5, cam)
    b, db = Renderer(s, threads=1, antialias=True).render(-3.0, -2.0, 0.5, cam)
    _, ok = cam.rays()
    assert (a[~ok] == 0).all() and (da[~ok] == 0).all() and (a[da > 0].sum(axis=1) > 0).all()
    assert (da > 0).mean() > 0.4
    assert np.array_equal(da, db)  # depth from the centre ray
    changed = np.any(a != b, axis=-1)
    assert 0.01 < changed.mean() < 0.5  # edge pixels re-sampled (checker edges are edges too)
    # the re-sampled pixels lie between the light and dark checker colours, not background
    assert b[changed].sum(axis=1).min() > 0


def test_antialias_sub_rays_sample_the_texture_not_the_face_colour():
    """Grey textured floor, white textured box, face colours black: every anti-aliased pixel stays between grey and
    white (sub-rays that used the flat face colours would pull edge pixels towards black)."""
    b = MeshBuilder()
    grey = b.material(Material(np.full((4, 4, 3), 128, np.uint8)))
    white = b.material(Material(np.full((4, 4, 3), 255, np.uint8)))
    b.textured_quad([-20, 20, 0], [40, 0, 0], [0, -40, 0], grey, tile_m=1.0)
    b.textured_box([0.8, -0.3, 0], [1.4, 0.3, 0.4], white, tile_m=0.5)
    s = b.scene()
    s.face_colors[:] = 0
    cam = Camera.pinhole_fov(64, 64, 60.0, height_m=0.5, pitch=0.8)
    flat, depth = Renderer(s, threads=1).render(0.0, 0.0, 0.0, cam)
    aa, _ = Renderer(s, threads=1, antialias=True).render(0.0, 0.0, 0.0, cam)
    assert (depth > 0).all() and (flat == 255).any() and (flat == 128).any()
    changed = np.any(aa != flat, axis=-1)
    assert changed.sum() > 10
    assert aa.min() >= 127 and aa[changed].min() > 128  # blends of grey and white only


def test_per_material_wrap_modes():
    """Two materials with different wrap modes in one scene (the per-hit wrap path)."""
    strip = np.array([[[255, 0, 0], [0, 255, 0], [0, 0, 255], [255, 255, 255]]], np.uint8)
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], float)
    uv = np.asarray([[0, 0.5], [2, 0.5], [0, 0.5]], np.float32)
    mats = [Material(strip, wrap_s=m, wrap_t=m) for m in (REPEAT, CLAMP_TO_EDGE, MIRRORED_REPEAT)]
    s = Scene(np.concatenate([v, v + 2, v + 4]), np.arange(9).reshape(3, 3), np.zeros((3, 3), np.uint8),
              face_uv=np.stack([uv] * 3), face_material=np.arange(3, dtype=np.int32), materials=mats)
    smp = TextureSampler(s)
    assert not smp.uniform_wrap
    col = smp.shade(np.arange(3), np.full(3, 0.6875), np.zeros(3), np.full(3, -60.0))
    assert [tuple(c) for c in col] == [tuple(strip[0, 1]), tuple(strip[0, 3]), tuple(strip[0, 2])]


def test_batch_and_threads_give_the_same_bytes():
    s = textured_room()
    cam = Camera.pinhole_fov(48, 40, 90.0, height_m=0.5)
    poses = np.array([[-3, -2, 0.5], [0, 0, 2.0], [2, -3, -1.0], [-1, 3, 4.0]], float)
    a, da = Renderer(s, threads=1, antialias=True).render_batch(poses, cam)
    b, db = Renderer(s, threads=2, antialias=True).render_batch(poses, cam)
    assert np.array_equal(a, b) and np.array_equal(da, db)
    one, _ = Renderer(s, threads=1, antialias=True).render(*poses[2], cam)
    assert np.array_equal(one, a[2])


def _one_face_sampler(img, uv, **mat):
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], float)
    s = Scene(v, np.array([[0, 1, 2]]), np.zeros((1, 3), np.uint8), face_uv=np.asarray(uv, np.float32)[None],
              face_material=np.zeros(1, np.int32), materials=[Material(img, **mat)])
    return TextureSampler(s)


def _at(sampler, bu, bv):
    return sampler.shade(np.array([0]), np.array([bu]), np.array([bv]), np.array([-60.0]))[0]


@pytest.mark.parametrize("mode,texel", [(REPEAT, 1), (CLAMP_TO_EDGE, 3), (MIRRORED_REPEAT, 2)])
def test_wrap_modes(mode, texel):
    strip = np.array([[[255, 0, 0], [0, 255, 0], [0, 0, 255], [255, 255, 255]]], np.uint8)  # 4 x 1
    # corner UVs (0, .5), (2, .5), (0, .5): bu = 0.6875 gives u = 1.375, the centre of texel 5 = 1 | 3 | 2
    smp = _one_face_sampler(strip, [[0, 0.5], [2, 0.5], [0, 0.5]], wrap_s=mode, wrap_t=mode)
    assert tuple(_at(smp, 0.6875, 0.0)) == tuple(strip[0, texel])


def test_texture_transform_and_factor():
    strip = np.array([[[255, 0, 0], [0, 255, 0], [0, 0, 255], [255, 255, 255]]], np.uint8)
    uv = [[0.125, 0.5], [0.125, 0.5], [0.125, 0.5]]  # texel 0 without a transform
    assert tuple(_at(_one_face_sampler(strip, uv), 0.3, 0.3)) == (255, 0, 0)
    shift = Material.texture_transform(offset=(0.25, 0.0))  # texel 1
    assert tuple(_at(_one_face_sampler(strip, uv, uv_transform=shift), 0.3, 0.3)) == (0, 255, 0)
    half = Material.texture_transform(scale=(2.0, 1.0))  # u 0.25: between texels 0 and 1
    assert tuple(_at(_one_face_sampler(strip, uv, uv_transform=half), 0.3, 0.3)) == (128, 128, 0)
    # rotation by 90 degrees maps (u, v) -> (v, -u): u' = 0.5 -> texel 2 (boundary 1/2: exact centre of 0.5?)
    rot = Material.texture_transform(rotation=math.pi / 2)
    np.testing.assert_allclose(rot[:2, :2] @ [0.125, 0.5], [0.5, -0.125], atol=1e-12)
    assert tuple(_at(_one_face_sampler(strip, uv, factor=(0.5, 1.0, 1.0, 1.0)), 0.3, 0.3)) == (128, 0, 0)


def test_vertex_colours_interpolate():
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], float)
    vc = np.array([[[255, 0, 0], [0, 255, 0], [0, 0, 255]]], np.uint8)
    s = Scene(v, np.array([[0, 1, 2]]), np.full((1, 3), 85, np.uint8), face_vertex_colors=vc)
    smp = TextureSampler(s)
    assert tuple(_at(smp, 0.0, 0.0)) == (255, 0, 0) and tuple(_at(smp, 0.0, 1.0)) == (0, 0, 255)
    assert tuple(_at(smp, 0.25, 0.25)) == (128, 64, 64)


# ---------------------------------------------------------------------- glTF in and out
def test_textured_round_trip_renders_the_same(tmp_path):
    s = textured_room()
    cam = Camera.pinhole_fov(64, 64, 90.0, height_m=0.5)
    a, da = Renderer(s, threads=1).render(-3.0, -2.0, 0.5, cam)
    p = tmp_path / "room" / "room.glb"
    data = export_glb(s, p)
    assert data == export_glb(textured_room())  # deterministic bytes
    back = load_scene(p)
    assert back.textured and back.num_faces == s.num_faces and len(back.materials) == 2
    assert [m.image.shape for m in back.materials] == [(128, 128, 3), (64, 64, 3)]
    b, db = Renderer(back, threads=1).render(-3.0, -2.0, 0.5, cam)
    assert np.array_equal(a, b) and np.allclose(da, db, atol=1e-5)
    assert np.array_equal(load_scene(data).face_colors, back.face_colors)  # the bytes path too


def test_ktx2_basis_textures_round_trip(tmp_path):
    import json
    import struct

    s = textured_room()
    data = export_glb(s, ktx2=True)
    n = struct.unpack("<I", data[12:16])[0]
    doc = json.loads(data[20: 20 + n])
    assert doc["extensionsRequired"] == ["KHR_texture_basisu"]
    assert all("KHR_texture_basisu" in t["extensions"] and "source" not in t for t in doc["textures"])
    back = load_scene(data)
    cam = Camera.pinhole_fov(64, 64, 90.0, height_m=0.5)
    a, _ = Renderer(s, threads=1).render(-3.0, -2.0, 0.5, cam)
    b, _ = Renderer(back, threads=1).render(-3.0, -2.0, 0.5, cam)
    assert np.abs(a.astype(int) - b).max() <= 6  # UASTC: near-lossless


def test_gltf_materials_samplers_transform_and_colours(tmp_path):
    strip = np.array([[[255, 0, 0], [0, 255, 0], [0, 0, 255], [255, 255, 255]]], np.uint8)
    uv = [[0.125, 0.5]] * 4
    tt = {"offset": [0.25, 0.0], "rotation": 0.0, "scale": [1.0, 1.0]}
    mat = {"pbrMetallicRoughness": {"baseColorFactor": [0.5, 1, 1, 1],
                                    "baseColorTexture": {"index": 0, "extensions": {"KHR_texture_transform": tt}}}}
    doc, blob = quad_doc(png(strip), uv=uv, material=mat, sampler={"wrapS": 33648, "wrapT": 33071})
    s = load_scene(glb(doc, blob))
    m = s.materials[0]
    assert (m.wrap_s, m.wrap_t) == (MIRRORED_REPEAT, CLAMP_TO_EDGE) and m.factor == (0.5, 1.0, 1.0, 1.0)
    np.testing.assert_allclose(m.uv_transform, Material.texture_transform((0.25, 0.0)))
    assert (s.face_colors == [0, 255, 0]).all()  # texel 1 (offset), factor 0.5 on red only
    col = TextureSampler(s).shade(np.array([0, 1]), np.array([0.2, 0.2]), np.array([0.2, 0.2]), np.array([-60.0] * 2))
    assert (col == [0, 255, 0]).all()
    # a second primitive with another material and vertex colours: several materials per mesh
    doc2, blob2 = quad_doc(colors=[[255, 0, 0, 255], [0, 255, 0, 255], [0, 0, 255, 255], [255, 255, 255, 255]])
    prim2 = dict(doc2["meshes"][0]["primitives"][0])
    k = len(doc["accessors"])
    shift = len(doc["bufferViews"])
    for a in doc2["accessors"]:
        a["bufferView"] += shift
    for bv in doc2["bufferViews"]:
        bv["byteOffset"] += len(blob)
    prim2["attributes"] = {key: v + k for key, v in prim2["attributes"].items()}
    prim2["indices"] += k
    doc["accessors"] += doc2["accessors"]
    doc["bufferViews"] += doc2["bufferViews"]
    doc["buffers"][0]["byteLength"] = len(blob) + len(blob2)
    doc["meshes"][0]["primitives"].append(prim2)
    s2 = load_scene(glb(doc, blob + blob2))
    assert s2.num_faces == 4 and list(s2.face_material) == [0, 0, -1, -1]
    assert s2.face_vertex_colors is not None and tuple(s2.face_vertex_colors[2, 0]) == (255, 0, 0)
    assert tuple(s2.face_vertex_colors[0, 0]) == (255, 255, 255)  # the textured primitive has none


def test_gltf_node_transforms(tmp_path):
    doc, blob = quad_doc()
    doc["nodes"] = [{"children": [1], "translation": [10, 0, 0]}, {"mesh": 0, "scale": [2, 2, 2]}]
    s = load_scene(glb(doc, blob), up="z")
    lo, hi = s.bounds
    np.testing.assert_allclose(lo, [10, 0, 0]) and np.testing.assert_allclose(hi, [12, 2, 0])
    assert not s.textured and (s.face_colors == 160).all()  # no material, no colours: grey


# ---------------------------------------------------------------------- hostile files
def _write(tmp_path, doc, blob, name="bad.glb"):
    p = tmp_path / name
    p.write_bytes(glb(doc, blob))
    return p


@pytest.mark.parametrize("breakage,match", [
    (lambda d: d["accessors"][0].update(count=10 ** 6), "accessor 0"),
    (lambda d: d["accessors"][0].update(byteOffset=-4), "byteOffset"),
    (lambda d: d["bufferViews"][0].update(byteOffset=1 << 40), "bufferView 0"),
    (lambda d: d["accessors"][1].update(bufferView=99), "bufferViews index 99"),
    (lambda d: d["accessors"][0].update(componentType=5125), "componentType"),
    (lambda d: d["buffers"][0].update(byteLength=1 << 30), "byteLength"),
    (lambda d: d["nodes"][0].update(children=[0]), "node 0 appears twice"),
    (lambda d: d["nodes"][0].update(matrix=[1, 2]), "transform"),
])
def test_malformed_accessors_are_named_errors(tmp_path, breakage, match):
    doc, blob = quad_doc()
    breakage(doc)
    p = _write(tmp_path, doc, blob)
    with pytest.raises(ValueError, match=match) as e:
        load_scene(p)
    assert str(p) in str(e.value)


def test_index_past_the_vertices_and_truncated_container(tmp_path):
    doc, blob = quad_doc()
    idx = np.array([0, 1, 7, 0, 2, 3], np.uint16).tobytes()
    off = doc["bufferViews"][1]["byteOffset"]
    blob = blob[:off] + idx + blob[off + len(idx):]
    with pytest.raises(ValueError, match="index points past"):
        load_scene(_write(tmp_path, doc, blob))
    data = glb(*quad_doc())
    p = tmp_path / "cut.glb"
    p.write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match="cut.glb"):
        load_scene(p)


def test_huge_or_broken_textures_are_named_skips(tmp_path):
    import struct
    import zlib

    # a PNG whose header declares 100000 x 100000 pixels
    ihdr = struct.pack(">IIBBBBB", 100000, 100000, 8, 2, 0, 0, 0)
    huge = b"\x89PNG\r\n\x1a\n" + struct.pack(">I", 13) + b"IHDR" + ihdr + struct.pack(">I", zlib.crc32(b"IHDR" + ihdr))
    for image, why in ((huge, "more than"), (b"\x89PNG not really", "could not be decoded"),
                       (b"\xabKTX 20\xbb\r\n\x1a\n" + b"\0" * 64, "could not be decoded")):
        doc, blob = quad_doc(image, uv=[[0, 0]] * 4, material={"pbrMetallicRoughness": {"baseColorFactor": [1, 0.5, 0, 1]}})
        p = _write(tmp_path, doc, blob)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            s = load_scene(p)
        assert any(why in str(w.message) and str(p) in str(w.message) for w in caught), [str(w.message) for w in caught]
        assert not s.textured and (s.face_colors == [255, 128, 0]).all()  # the material's plain colour


def test_image_outside_the_bin_chunk_is_an_error(tmp_path):
    doc, blob = quad_doc(png(checker(2, 2)), uv=[[0, 0]] * 4)
    doc["bufferViews"].append({"buffer": 0, "byteOffset": len(blob) - 8, "byteLength": 4096})
    doc["images"][0]["bufferView"] = len(doc["bufferViews"]) - 1
    with pytest.raises(ValueError, match="outside its buffer"):
        load_scene(_write(tmp_path, doc, blob))


def test_uris_outside_the_folder_are_not_read(tmp_path):
    secret = tmp_path / "secret.png"
    secret.write_bytes(png(checker(2, 2)))
    scene_dir = tmp_path / "scenes" / "a"
    scene_dir.mkdir(parents=True)
    (scene_dir / "link.png").symlink_to(secret)
    for uri in ("../../secret.png", str(secret), "link.png", "file:///etc/passwd"):
        doc, blob = quad_doc(png(checker(2, 2)), uv=[[0, 0]] * 4)
        doc["images"] = [{"uri": uri}]
        p = _write(scene_dir, doc, blob, "a.glb")
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            s = load_scene(p)
        assert any("not read" in str(w.message) for w in caught), uri
        assert not s.textured
    # an external buffer outside the folder is an error, not a read
    doc, blob = quad_doc()
    doc["buffers"] = [{"uri": "../../secret.png", "byteLength": len(blob)}]
    with pytest.raises(ValueError, match="cannot be read"):
        load_scene(_write(scene_dir, doc, b"", "b.glb"))
    # inside the folder is fine
    (scene_dir / "tex.png").write_bytes(png(checker(2, 2)))
    doc, blob = quad_doc(png(checker(2, 2)), uv=[[0, 0]] * 4)
    doc["images"] = [{"uri": "tex.png"}]
    assert load_scene(_write(scene_dir, doc, blob, "c.glb")).textured


def test_mutated_gltf_files_fail_cleanly():
    """Seeded random edits of a valid textured file: each loads (and renders) or is a ValueError, nothing else."""
    import copy
    import random

    base, blob = quad_doc(png(checker(2, 2)), uv=[[0, 0], [1, 0], [1, 1], [0, 1]], colors=[[255, 0, 0, 255]] * 4,
                          material={"pbrMetallicRoughness": {"baseColorFactor": [1, 1, 1, 1]}}, sampler={"wrapS": 10497})
    vals = [None, -1, 0, 1, 2, 7, 1 << 40, 3.5, float("nan"), "x", [], [0], {}, True, [1, 2, 3], "../x"]

    def paths(o, pre=()):
        items = o.items() if isinstance(o, dict) else enumerate(o) if isinstance(o, list) else ()
        for k, v in items:
            yield pre + (k,)
            yield from paths(v, pre + (k,))

    every = list(paths(base))
    rng = random.Random(7)
    cam = Camera.pinhole_fov(12, 12, 90.0, height_m=0.5)
    loaded = 0
    for _ in range(250):
        d = copy.deepcopy(base)
        for _ in range(rng.randint(1, 3)):
            p = rng.choice(every)
            o = d
            try:
                for k in p[:-1]:
                    o = o[k]
                o[p[-1]] = rng.choice(vals)
            except (KeyError, IndexError, TypeError):
                pass
        b = bytearray(blob)
        if rng.random() < 0.2:
            for _ in range(5):
                b[rng.randrange(len(b))] = rng.randrange(256)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            try:
                s = load_scene(glb(d, bytes(b)))
            except ValueError:
                continue
            Renderer(s, threads=1, antialias=True).render(0.5, -2.0, 1.57, cam)
            loaded += 1
    assert 10 < loaded < 240  # some edits are harmless, most break the file


def test_texcoord_set_and_strips(tmp_path):
    """A material's texCoord picks TEXCOORD_1; a triangle strip (mode 5) gives the same two faces."""
    strip = np.array([[[255, 0, 0], [0, 255, 0], [0, 0, 255], [255, 255, 255]]], np.uint8)
    mat = {"pbrMetallicRoughness": {"baseColorTexture": {"index": 0, "texCoord": 1}}}
    doc, blob = quad_doc(png(strip), uv=[[0.125, 0.5]] * 4, material=mat)
    uv1 = np.full((4, 2), [0.625, 0.5], np.float32).tobytes()
    doc["bufferViews"].append({"buffer": 0, "byteOffset": len(blob), "byteLength": len(uv1)})
    doc["accessors"].append({"bufferView": len(doc["bufferViews"]) - 1, "componentType": 5126, "count": 4,
                             "type": "VEC2"})
    doc["meshes"][0]["primitives"][0]["attributes"]["TEXCOORD_1"] = len(doc["accessors"]) - 1
    doc["buffers"][0]["byteLength"] = len(blob) + len(uv1)
    s = load_scene(glb(doc, blob + uv1))
    assert s.materials[0].texcoord == 1 and (s.face_colors == [0, 0, 255]).all()  # texel 2, from TEXCOORD_1
    doc, blob = quad_doc()
    idx = np.array([0, 1, 3, 2], np.uint16).tobytes()
    off = doc["bufferViews"][1]["byteOffset"]
    blob = blob[:off] + idx + b"\0" * 4 + blob[off + 8:]
    doc["accessors"][1]["count"] = 4
    doc["meshes"][0]["primitives"][0]["mode"] = 5
    s = load_scene(glb(doc, blob), up="z")
    assert s.num_faces == 2 and (s.face_normals()[:, 2] > 0.99).all()  # both counter-clockwise from +z
