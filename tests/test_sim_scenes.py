import numpy as np
import pytest
import trimesh

from metricnet_data.sim.gltf import export_glb
from metricnet_data.sim.scenes import find_scene_files, load_scene
from metricnet_data.sim.procedural import generate_scene


def test_procedural_scene_is_seeded_and_varied():
    v1 = {"generator": "rooms-v1"}
    a, b, c = generate_scene(3, **v1), generate_scene(3, **v1), generate_scene(4, **v1)
    assert a.digest() == b.digest()
    assert a.digest() != c.digest()
    assert a.spec["kind"] == "procedural" and a.spec["seed"] == 3
    assert load_scene(a.spec).digest() == a.digest()  # the spec re-creates it
    assert 500 < a.num_faces < 50000  # small enough for fast ray casting
    lo, hi = a.bounds
    assert lo[2] == pytest.approx(0.0, abs=1e-6) and 2.3 < hi[2] < 3.1
    assert len(np.unique(a.face_colors, axis=0)) > 30  # textured floors and walls, varied furniture


def test_glb_round_trip_and_y_up(tmp_path):
    s = generate_scene(1, generator="rooms-v1")  # untextured: the file holds all of it
    p = tmp_path / "scene" / "scene.glb"
    data = export_glb(s, p)
    assert p.read_bytes() == data == export_glb(generate_scene(1, generator="rooms-v1"))  # deterministic bytes
    back = load_scene(p)
    assert back.digest() == s.digest()
    assert back.spec == {"kind": "mesh", "path": str(p.resolve()), "up": "y"}
    # the file itself is y-up: its second axis spans the wall height
    raw = trimesh.load(str(p), force="mesh", process=False)
    ext = raw.bounds[1] - raw.bounds[0]
    assert ext[1] == pytest.approx(s.bounds[1][2] - s.bounds[0][2], abs=1e-4)


def test_dataset_layouts(tmp_path):
    s = generate_scene(2)
    export_glb(s, tmp_path / "mp3d" / "17DRP5sb8fy" / "17DRP5sb8fy.glb")
    export_glb(s, tmp_path / "mp3d" / "zsNo4HB9uLZ" / "zsNo4HB9uLZ.glb")
    (tmp_path / "mp3d" / "empty").mkdir()
    export_glb(s, tmp_path / "hm3d" / "00800-TEEsavR23oF" / "TEEsavR23oF.basis.glb")
    mp = find_scene_files("mp3d", tmp_path / "mp3d")
    assert [k for k, _ in mp] == ["17DRP5sb8fy/17DRP5sb8fy.glb", "zsNo4HB9uLZ/zsNo4HB9uLZ.glb"]
    hm = find_scene_files("hm3d", tmp_path / "hm3d")
    assert hm[0][0] == "00800-TEEsavR23oF/TEEsavR23oF.basis.glb" and hm[0][1].name == "TEEsavR23oF.basis.glb"
    with pytest.raises(FileNotFoundError, match="layout"):
        find_scene_files("hm3d", tmp_path / "mp3d" / "empty")
    with pytest.raises(FileNotFoundError, match="scene directory"):
        find_scene_files("mp3d", tmp_path / "nope")


def test_materials_without_a_texture_give_their_plain_colour(tmp_path):
    box = trimesh.creation.box((2.0, 3.0, 1.0))
    mat = trimesh.visual.material.PBRMaterial(baseColorFactor=[200, 100, 50, 255])
    box.visual = trimesh.visual.TextureVisuals(uv=np.zeros((len(box.vertices), 2)), material=mat)
    p = tmp_path / "tex.glb"
    p.write_bytes(trimesh.Scene(box).export(file_type="glb"))
    s = load_scene(p)
    assert (s.face_colors == [200, 100, 50]).all()
    assert not s.textured  # flat colours only: lit like any untextured scene


def test_unreadable_scene_names_the_file(tmp_path):
    p = tmp_path / "bad.glb"
    p.write_bytes(b"not a gltf file at all")
    with pytest.raises(ValueError, match="bad.glb"):
        load_scene(p)
    with pytest.raises(FileNotFoundError, match="missing.glb"):
        load_scene(tmp_path / "missing.glb")


def test_export_procedural_layouts(tmp_path):
    from metricnet_data.sim.scenes import export_procedural

    paths = export_procedural(tmp_path / "hm", 2, seed=1, layout="hm3d", generator="rooms-v1")
    found = find_scene_files("hm3d", tmp_path / "hm")
    assert [p for _, p in found] == paths
    # z-up like HM3D: the file's coordinates are the scene's own
    assert load_scene(paths[1], up="z").digest() == generate_scene(100001, generator="rooms-v1").digest()
    (p2,) = export_procedural(tmp_path / "mp", 1, seed=1)  # the default generator
    s2, back2 = generate_scene(100000), load_scene(p2, up="z")
    assert back2.textured and back2.num_faces == s2.num_faces

    def triangles(sc):  # the set of triangles, whatever order the file groups them in
        t = np.round(sc.vertices[sc.faces].reshape(-1, 9), 4)
        return t[np.lexsort(t.T[::-1])]

    np.testing.assert_array_equal(triangles(back2), triangles(s2))


def test_rooms_v1_scenes_stay_byte_for_byte():
    """Old datasets name rooms-v1 scenes by seed: their geometry and colours never change (digests pinned)."""
    assert generate_scene(0, generator="rooms-v1").digest() == "598582b2be6f920c"
    assert generate_scene(7, generator="rooms-v1").digest() == "0146e8919f219211"
    # a spec without a generator was written when rooms-v1 was the only one
    assert load_scene({"kind": "procedural", "seed": 7}).digest() == "0146e8919f219211"


def test_rooms_v2_is_the_default_textured_and_deterministic():
    from metricnet_data.sim.procedural import DEFAULT_GENERATOR

    s = generate_scene(5)
    assert DEFAULT_GENERATOR == "rooms-v2" and s.spec["generator"] == "rooms-v2" and s.textured
    assert s.digest() == generate_scene(5).digest() == load_scene(s.spec).digest()
    assert s.digest() != generate_scene(6).digest()
    # rooms-v2 datasets name their scenes by seed too: pinned, so a change to the generator cannot pass unseen
    assert [generate_scene(k).digest() for k in (0, 1)] == ["da56acf807ab2312", "98371ceb4175b3ff"]
    imgs = [m.image for m in s.materials if m.image is not None]
    assert len(imgs) >= 8 and all(im.shape[0] <= 128 and im.shape[1] <= 128 for im in imgs)
    assert all((a.image is None) == (b.image is None) and (a.image is None or np.array_equal(a.image, b.image))
               for a, b in zip(s.materials, generate_scene(5).materials))
    # every face of the floors, walls and ceilings carries a textured material
    n = s.face_normals()
    floor = (n[:, 2] > 0.99) & (np.abs(s.vertices[s.faces][:, :, 2]).max(axis=1) < 1e-6)
    assert floor.any() and (s.face_material[floor] >= 0).all()
    # UVs in metres: along a floor face, one texture repeat covers a real size (0.2 m to 3 m here)
    tri = s.vertices[s.faces[floor]]
    uv = s.face_uv[floor].astype(np.float64)
    metres = np.linalg.norm(tri[:, 1] - tri[:, 0], axis=1) / np.linalg.norm(uv[:, 1] - uv[:, 0], axis=1)
    assert 0.2 < metres.min() and metres.max() < 3.0
    # furniture of several shapes at a low camera's heights: round parts (cylinders) and table/seat tops
    assert (np.abs(n[:, 2]) < 0.1).any() and ((np.abs(n[:, 0]) > 0.2) & (np.abs(n[:, 1]) > 0.2)).any()
    tops = (n[:, 2] > 0.99) & (s.vertices[s.faces][:, 0, 2] > 0.3) & (s.vertices[s.faces][:, 0, 2] < 1.0)
    assert tops.sum() >= 4


def test_rooms_v2_parameters_are_bounded_and_vary_per_scene():
    from metricnet_data.sim.procedural import check_params

    p = check_params({"texture_px": 64, "door_width_m": [0.8, 0.9]}, "rooms-v2")
    assert p["texture_px"] == 64 and p["door_width_m"] == [0.8, 0.9]
    for bad in ({"texture_px": 100000}, {"texture_px": 1.5}, {"furniture_per_room": [1, 10**6]}, {"tile_m": 0.5}):
        with pytest.raises(ValueError, match="procedural scene param"):
            check_params(bad, "rooms-v2")
    with pytest.raises(ValueError, match="rooms-v3"):
        check_params({}, "rooms-v3")
    with pytest.raises(ValueError, match="not available"):
        load_scene({"kind": "procedural", "seed": 1, "generator": "rooms-v3"})
    s = generate_scene(3, {"texture_px": 32})
    assert max(m.image.shape[0] for m in s.materials if m.image is not None) == 32
    heights = {round(float(generate_scene(k).bounds[1][2]), 2) for k in range(4)}
    assert len(heights) == 4  # wall heights (and the other proportions) are drawn per scene


def test_a_door_as_wide_as_its_wall_allows_is_placed():
    """A door width capped to its wall left an empty range for the door's position, which floating-point rounding
    made negative: rooms-v2 raised "high - low < 0" for this scene (a scene of the demo's policy data)."""
    from metricnet_data.sim.procedural import generate_scene
    from metricnet_data.sim.recording import scene_seed

    s = generate_scene(scene_seed(1, "procedural/scene-0029"), None)
    assert s.textured and len(s.faces) > 1000
