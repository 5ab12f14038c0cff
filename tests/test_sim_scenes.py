import numpy as np
import pytest
import trimesh

from metricnet_data.sim.scenes import export_glb, find_scene_files, generate_scene, load_scene


def test_procedural_scene_is_seeded_and_varied():
    a, b, c = generate_scene(3), generate_scene(3), generate_scene(4)
    assert a.digest() == b.digest()
    assert a.digest() != c.digest()
    assert a.spec["kind"] == "procedural" and a.spec["seed"] == 3
    assert load_scene(a.spec).digest() == a.digest()  # the spec re-creates it
    assert 500 < a.num_faces < 50000  # small enough for fast ray casting
    lo, hi = a.bounds
    assert lo[2] == pytest.approx(0.0, abs=1e-6) and 2.3 < hi[2] < 3.1
    assert len(np.unique(a.face_colors, axis=0)) > 30  # textured floors and walls, varied furniture


def test_glb_round_trip_and_y_up(tmp_path):
    s = generate_scene(1)
    p = tmp_path / "scene" / "scene.glb"
    data = export_glb(s, p)
    assert p.read_bytes() == data == export_glb(generate_scene(1))  # deterministic bytes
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

    paths = export_procedural(tmp_path / "hm", 2, seed=1, layout="hm3d")
    found = find_scene_files("hm3d", tmp_path / "hm")
    assert [p for _, p in found] == paths
    assert load_scene(paths[1]).digest() == generate_scene(100001).digest()
