"""``import episodes`` / ``export episodes``: the MetricNet authors' Habitat benchmark layout in and out.

The "their layout" fixtures are written the way their ``generate_benchmark_data.py`` writes it: np.savez of
lists of positions (Habitat frame) and (x, y, z, w) quaternions with the heading formula of their
``collect_topomap``, an ``info`` dict, N.png images and a scene_config.yaml whose glb_path is the generating
machine's absolute path; the scene is a z-up .glb as Matterport3D ships them.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np
import pytest
import yaml
from typer.testing import CliRunner

SIZE = 32


def _cli(*args):
    from metricnet_data.cli.main import app

    return CliRunner().invoke(app, [str(a) for a in args])


@pytest.fixture(scope="module")
def bench(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("eio") / "bench"
    res = _cli("synth", "--scenes", "procedural", "--purpose", "benchmark", "--trajectories", 2, "--per-scene", 1,
               "--image-size", f"{SIZE}x{SIZE}", "--seed", 0, "--out", out)
    assert res.exit_code == 0, res.output
    return out


def _zup_glb(scene, path: Path) -> None:
    """The scene as a z-up .glb with its textures (Matterport3D's convention: the file's coordinates are the
    scene's z-up ones)."""
    from metricnet_data.sim.scenes import export_scene

    path.parent.mkdir(parents=True, exist_ok=True)
    export_scene(scene, path, up="z")


def _their_headings(p_h: np.ndarray) -> np.ndarray:
    """collect_topomap's angle about +y: atan2(-dx, -dz) of the step into each node (node 0: the step out of it)."""
    out = []
    for i in range(len(p_h)):
        a, b = (p_h[0], p_h[1]) if i == 0 else (p_h[i - 1], p_h[i])
        out.append(math.atan2(-b[0] + a[0], -b[2] + a[2]))
    return np.array(out)


def _their_episode(folder: Path, xy: np.ndarray, z: float, frames_rgb: list, info: dict | None) -> None:
    """One episode as their generator writes it (positions from a z-up scene staged by Habitat: (x, z, -y))."""
    import cv2

    folder.mkdir(parents=True, exist_ok=True)
    p_h = np.stack([xy[:, 0], np.full(len(xy), z), -xy[:, 1]], 1)
    ang = _their_headings(p_h)
    quats = [np.array([0.0, math.sin(a / 2), 0.0, math.cos(a / 2)]) for a in ang]  # magnum rotation about +y
    cfg = {"positions": [p for p in p_h], "quaternions": quats}
    if info is not None:
        cfg["info"] = info
    np.savez(folder / "config.npz", **cfg)
    for i, rgb in enumerate(frames_rgb):
        cv2.imwrite(str(folder / f"{i}.png"), np.ascontiguousarray(rgb[..., ::-1]))


def _info(cam: dict, spacing: float = 0.25) -> dict:
    return {"image_width": cam["width"], "image_height": cam["height"], "camera_height": cam["height_m"],
            "fisheye_xi": cam["xi"], "fisheye_alpha": cam["alpha"], "focal_length": cam["fx"],
            "max_distance_between_images_in_topomap": spacing}


@pytest.fixture(scope="module")
def theirs(bench, tmp_path_factory):
    """Their layout made from the synth episodes: (benchmark dir, scenes dir, [(episode, scene name)])."""
    from metricnet_data.evaluation.episodes import load_episodes
    from metricnet_data.sim.scenes import load_scene

    base = tmp_path_factory.mktemp("theirs")
    bdir, sdir = base / "benchmark", base / "scenes"
    made = []
    for k, ep in enumerate(load_episodes(bench)):
        name = f"{k:05d}-scene{k}"
        _zup_glb(load_scene(ep.scene), sdir / name / f"scene{k}.basis.glb")
        (bdir / name).mkdir(parents=True)
        (bdir / name / "scene_config.yaml").write_text(yaml.safe_dump(
            {"glb_path": f"/data/hm3d-0.2/hm3d/val/{name}/scene{k}.basis.glb", "num_agents": 1}))
        _their_episode(bdir / name / "0000", ep.positions, float(ep.attrs["floor_z"]), ep.images(),
                       _info(ep.camera))
        made.append((ep, name))
    return bdir, sdir, made


# ---------------------------------------------------------------------------------------------- the frame
def test_habitat_frame_conversions():
    from metricnet_data.sim.habitat_frame import (
        from_habitat, habitat_principal_point, habitat_quaternion, principal_point_from_habitat, to_habitat,
        yaw_from_habitat_quaternion,
    )

    # a proper rotation, and the inverse of itself
    m = np.stack([to_habitat(e) for e in np.eye(3)], 1)
    assert np.allclose(m.T @ m, np.eye(3)) and np.isclose(np.linalg.det(m), 1.0)
    p = np.array([[1.5, -2.0, 0.3], [0.0, 4.0, -1.0]])
    assert np.allclose(from_habitat(to_habitat(p)), p)
    # Habitat's up (+y) is our up (+z); its forward (-z) is our +x when the agent is unrotated... turned by -pi/2
    assert np.allclose(from_habitat([0.0, 1.0, 0.0]), [0.0, 0.0, 1.0])
    # their generator's heading for steps in every direction == the direction of the step in our frame
    for th in np.linspace(-math.pi, math.pi, 13)[:-1]:
        step_ours = np.array([math.cos(th), math.sin(th), 0.0])
        p_h = np.stack([np.zeros(3), to_habitat(step_ours)])
        a = _their_headings(p_h)[1]
        q = np.array([0.0, math.sin(a / 2), 0.0, math.cos(a / 2)])
        yaw, tilt = yaw_from_habitat_quaternion(q)
        assert abs(math.remainder(float(yaw) - th, 2 * math.pi)) < 1e-12 and float(tilt) < 1e-7
    yaws = np.linspace(-3.0, 3.0, 7)
    back, tilt = yaw_from_habitat_quaternion(habitat_quaternion(yaws))
    assert np.allclose(back, yaws) and np.allclose(tilt, 0.0, atol=1e-7)
    # a roll of 30 degrees about the forward axis shows as tilt
    r = math.radians(30) / 2
    _, t = yaw_from_habitat_quaternion(np.array([0.0, 0.0, math.sin(r), math.cos(r)]))
    assert abs(math.degrees(float(t)) - 30.0) < 1e-9
    # their principal_point_offset [H/2, W/2] is the centred principal point for a square image
    assert principal_point_from_habitat([16.0, 16.0], 32) == (15.5, 15.5)
    assert principal_point_from_habitat(habitat_principal_point(10.25, 7.75, 24), 24) == (10.25, 7.75)
    assert principal_point_from_habitat([240.0, 320.0], 480) == (239.5, 159.5)  # their 640x480 sensor


# ---------------------------------------------------------------------------------------------- import
def test_import_their_layout_runs_in_eval_sim(theirs, tmp_path):
    import cv2

    from metricnet_data.evaluation.episodes import load_episodes
    from metricnet_data.evaluation.sim_world import ObservationSpec, SimWorld, episode_robot_radius
    from metricnet_data.sim.camera import Camera
    from metricnet_data.sources.habitat_episodes import NAVMESH_AGENT_RADIUS_M

    bdir, sdir, made = theirs
    out = tmp_path / "imported"
    res = _cli("import", "episodes", bdir, "--scenes", sdir, "--out", out)
    assert res.exit_code == 0, res.output
    eps = load_episodes(out, scene_dir=sdir)
    assert [e.episode_id for e in eps] == [f"{name}_0000" for _, name in made]
    for (src, name), ep in zip(made, eps):
        # their episodes are planned on a navmesh for a 0.3 m agent, and scored with that disc
        assert episode_robot_radius(ep.attrs) == NAVMESH_AGENT_RADIUS_M == 0.3
        assert ep.scene["up"] == "z" and ep.scene["path"] == str((sdir / name / f"{name.split('-')[1]}.basis.glb"))
        assert np.abs(ep.positions - src.positions).max() < 1e-9
        d = np.diff(src.positions, axis=0)
        heading = np.arctan2(d[:, 1], d[:, 0])
        heading = np.r_[heading[0], heading]
        assert np.abs(np.angle(np.exp(1j * (ep.yaw - heading)))).max() < 1e-9
        assert abs(ep.attrs["floor_z"] - src.attrs["floor_z"]) < 1e-9
        cam, scam = Camera.from_dict(ep.camera), Camera.from_dict(src.camera)
        for k in ("width", "height", "fx", "fy", "cx", "cy", "xi", "alpha", "height_m"):
            assert abs(getattr(cam, k) - getattr(scam, k)) < 1e-9, k
        assert cam.max_fov_deg == 360.0  # Habitat's fisheye masks nothing
        # the frames: re-encoded PNGs; rendering the imported pose and camera in the imported (z-up) scene gives
        # the stored frame back (a wrong axis, heading or principal point would not)
        png = cv2.imread(str(bdir / name / "0000" / "0.png"))[..., ::-1]
        stored = ep.images()
        assert len(stored) == ep.num_nodes and np.abs(stored[0].astype(int) - png).mean() < 3.0
        if ep is not eps[0]:
            continue
        world = SimWorld(ep, render_size=ObservationSpec(size=None, antialias=True, jpeg_quality=0))
        assert world.robot_radius == 0.3
        rgb, _ = world.render(*ep.positions[0], ep.yaw[0])
        _, valid = scam.rays()  # synth cut the view at 180 degrees
        err = np.abs(rgb.astype(int) - png)[valid].mean()
        assert err < 8.0  # JPEG q90 and edge anti-aliasing: about 3-5 grey levels at this size
        wrong, _ = world.render(*ep.positions[0], ep.yaw[0] + math.pi / 2)
        assert np.abs(wrong.astype(int) - png)[valid].mean() > 3 * err
    rep = tmp_path / "eval"
    res = _cli("eval", "sim", "--episodes", out, "--scene-dir", sdir, "--seeds", 1, "--max-steps", 3,
               "--render-size", 16, "--trajectory-plots", 0, "--limit", 1, "--out", rep)
    assert res.exit_code == 0, res.output
    import pandas as pd

    df = pd.read_csv(rep / "results.csv")
    assert len(df) == 1 and df["episode"].tolist() == [eps[0].episode_id]


def test_import_without_info_and_mp3d_names(theirs, tmp_path):
    import shutil

    from metricnet_data.evaluation.episodes import load_episodes

    bdir, sdir, made = theirs
    src = tmp_path / "b"
    name = made[0][1]
    shutil.copytree(bdir / name, src / name)
    npz = src / name / "0000" / "config.npz"
    d = np.load(npz)  # positions and quaternions only: allow_pickle=False reads them
    np.savez(npz, positions=d["positions"], quaternions=d["quaternions"])
    # the scene as a Matterport3D copy names it (<scene>/<name>.glb, not the .basis.glb scene_config.yaml says)
    mp3d = tmp_path / "mp3d"
    k = name.split("-")[1]
    (mp3d / name).mkdir(parents=True)
    shutil.copy(sdir / name / f"{k}.basis.glb", mp3d / name / f"{k}.glb")
    res = _cli("import", "episodes", src, "--scenes", mp3d, "--out", tmp_path / "ds")
    assert res.exit_code == 0, res.output
    ep = load_episodes(tmp_path / "ds", scene_dir=mp3d)[0]
    assert ep.scene["path"] == str(mp3d / name / f"{k}.glb")
    cam = ep.camera
    assert (cam["height_m"], cam["xi"], cam["alpha"], cam["fx"]) == (0.5, 1.0, 0.0, 364.8)
    assert (cam["width"], cam["height"]) == (SIZE, SIZE)


# ---------------------------------------------------------------------------------------------- round trip
def test_export_import_round_trip(bench, tmp_path):
    import cv2

    from metricnet_data.core.robot import ROBOT_RADIUS_M
    from metricnet_data.evaluation.episodes import load_episodes
    from metricnet_data.evaluation.sim_world import episode_robot_radius
    from metricnet_data.sim.camera import Camera
    from metricnet_data.sim.scenes import load_scene
    from metricnet_data.store.shard_reader import ShardReader

    exp = tmp_path / "exp"
    res = _cli("export", "episodes", bench, "--out", exp)
    assert res.exit_code == 0, res.output
    orig = {e.episode_id: e for e in load_episodes(bench)}
    scenes = sorted(p for p in exp.iterdir() if (p / "scene_config.yaml").is_file())
    assert len(scenes) == len(orig)
    for s in scenes:  # what their evaluator reads
        sc = yaml.safe_load((s / "scene_config.yaml").read_text())
        assert sc["num_agents"] == 1 and Path(sc["glb_path"]).is_file()
        stage = yaml.safe_load(Path(sc["glb_path"]).read_text())  # JSON is YAML
        assert stage["up"] == [0.0, 1.0, 0.0] and Path(stage["render_asset"]).is_file()
        c = np.load(s / "0000" / "config.npz", allow_pickle=True)
        assert c["positions"].shape[1] == 3 and c["quaternions"].shape[1] == 4
        info = c["info"].item()
        assert {"camera_height", "fisheye_xi", "fisheye_alpha", "focal_length"} <= set(info)
        pngs = sorted((s / "0000").glob("*.png"), key=lambda p: int(p.stem))
        assert len(pngs) == len(c["positions"]) and cv2.imread(str(pngs[0])).shape == (SIZE, SIZE, 3)
    # deterministic: a second export writes the same episode files
    exp2 = tmp_path / "exp2"
    assert _cli("export", "episodes", bench, "--out", exp2).exit_code == 0
    for s in scenes:
        for f in sorted((s / "0000").iterdir()):
            assert f.read_bytes() == (exp2 / s.name / "0000" / f.name).read_bytes(), f
    back = tmp_path / "back"
    res = _cli("import", "episodes", exp, "--scenes", exp, "--out", back)
    assert res.exit_code == 0, res.output
    got = load_episodes(back, scene_dir=exp)
    assert len(got) == len(orig)
    for ep in got:
        o = orig[ep.attrs["imported"]["episode_id"]]
        assert np.abs(ep.positions - o.positions).max() < 1e-9
        assert episode_robot_radius(ep.attrs) == episode_robot_radius(o.attrs) == ROBOT_RADIUS_M  # it comes back
        assert np.abs(np.angle(np.exp(1j * (ep.yaw - o.yaw)))).max() < 1e-9
        assert abs(ep.attrs["floor_z"] - o.attrs["floor_z"]) < 1e-9
        a, b = Camera.from_dict(ep.camera), Camera.from_dict(o.camera)
        for k in ("model", "width", "height", "fx", "fy", "cx", "cy", "xi", "alpha", "height_m", "pitch",
                  "max_fov_deg"):
            va, vb = getattr(a, k), getattr(b, k)
            assert (va == vb) if isinstance(va, str) else abs(va - vb) < 1e-9, k
        ja = list(ShardReader(back).jpegs(ep.shard, ep.episode_id, range(ep.num_nodes)))
        jb = list(ShardReader(bench).jpegs(o.shard, o.episode_id, range(o.num_nodes)))
        assert ja == jb  # the very same frames
        assert ep.scene["up"] == "y" and _same_surfaces(load_scene(ep.scene), load_scene(o.scene))


def _same_surfaces(a, b) -> bool:
    """The same textured triangles, whatever their order (a .glb holds one primitive per material, so the faces come
    back grouped by material): corners, UVs and each face's texture image, to float32 precision."""
    import hashlib

    def table(s):
        corners = s.vertices[s.faces].reshape(len(s.faces), 9)
        order = np.lexsort(np.round(corners, 4).T[::-1])
        img = [hashlib.sha256(m.image.tobytes()).hexdigest() if m.image is not None else "" for m in s.materials]
        mats = [img[m] if m >= 0 else "" for m in s.face_material] if s.face_material is not None else [""] * len(s.faces)
        uv = s.face_uv.reshape(len(s.faces), 6) if s.face_uv is not None else np.zeros((len(s.faces), 6))
        return corners[order], uv[order], [mats[i] for i in order]

    (ca, ua, ma), (cb, ub, mb) = table(a), table(b)
    return (len(ca) == len(cb) and np.allclose(ca, cb, atol=1e-5) and np.allclose(ua, ub, atol=1e-5) and ma == mb)


# ---------------------------------------------------------------------------------------------- hostile input
def _bad_npz_header(path: Path) -> None:
    """positions declaring 90,000 rows in 48 bytes (a memory bomb within the node limit)."""
    import zipfile

    hdr = "{'descr': '<f8', 'fortran_order': False, 'shape': (90000, 3), }"
    hdr = hdr + " " * (63 - len(hdr) % 64) + "\n"
    npy = b"\x93NUMPY\x01\x00" + len(hdr).to_bytes(2, "little") + hdr.encode() + b"\x00" * 48
    with zipfile.ZipFile(path, "w") as zf:
        zf.writestr("positions.npy", npy)
        zf.writestr("quaternions.npy", npy)


class _Boom:
    def __init__(self, flag):
        self.flag = flag

    def __reduce__(self):
        return (os.mkdir, (str(self.flag),))


def test_hostile_episodes_rejected_by_name_rest_converted(theirs, tmp_path):
    import shutil

    from metricnet_data.evaluation.episodes import load_episodes

    bdir, sdir, made = theirs
    name = made[0][1]
    good = bdir / name / "0000"
    root = tmp_path / "b"
    sc = root / name
    n_bad = 10
    sc.mkdir(parents=True)
    (sc / "scene_config.yaml").write_text(yaml.safe_dump({"glb_path": f"/elsewhere/{name}/scene0.basis.glb",
                                                          "num_agents": 2 + n_bad}))
    for i in range(1 + n_bad):
        shutil.copytree(good, sc / f"{i:04d}")
    # 0000 stays good; 0001..0010: one defect each; 0011 (listed by num_agents) has no folder
    np.savez(sc / "0001" / "config.npz", positions=np.array([{"a": 1}] * 3, dtype=object),
             quaternions=np.zeros((3, 4)))
    c = dict(np.load(good / "config.npz", allow_pickle=True))
    flag = tmp_path / "pwned"
    with open(sc / "0002" / "config.npz", "wb") as fh:  # info holding a pickle that would run os.mkdir
        np.savez(fh, positions=c["positions"], quaternions=c["quaternions"], info=np.array(_Boom(flag), dtype=object))
    _bad_npz_header(sc / "0003" / "config.npz")
    outside = tmp_path / "outside.png"
    shutil.copy(good / "0.png", outside)
    (sc / "0004" / "0.png").unlink()
    (sc / "0004" / "0.png").symlink_to(outside)  # a link out of the input folder
    (sc / "0005" / "3.png").unlink()  # a gap
    np.savez(sc / "0006" / "config.npz", positions=c["positions"], quaternions=c["quaternions"] * 2.0,
             info=c["info"])  # not unit quaternions
    bad_info = dict(c["info"].item(), focal_length=float("nan"))
    np.savez(sc / "0007" / "config.npz", positions=c["positions"], quaternions=c["quaternions"], info=bad_info)
    (sc / "0008" / "0.png").write_bytes(b"\x89PNG\r\n\x1a\n" + b"\x00" * 40)  # truncated PNG
    five = (sc / "0010" / "5.png").read_bytes()
    (sc / "0010" / "5.png").write_bytes(five[: len(five) // 3])  # a later frame truncated: found mid-stream
    shutil.rmtree(sc / "0009")
    (sc / "0009").symlink_to(tmp_path / "elsewhere", target_is_directory=True)  # an episode folder linked out
    (tmp_path / "elsewhere").mkdir()
    # whole scenes: a glb_path escaping --scenes, and YAML with a Python tag
    for bad, text in (("bad-escape", yaml.safe_dump({"glb_path": "../../../../etc/passwd", "num_agents": 1})),
                      ("bad-yaml", "glb_path: !!python/object/apply:os.system ['true']\nnum_agents: 1\n")):
        (root / bad).mkdir()
        (root / bad / "scene_config.yaml").write_text(text)
        shutil.copytree(good, root / bad / "0000")
    out = tmp_path / "ds"
    res = _cli("import", "episodes", root, "--scenes", sdir, "--out", out)
    assert res.exit_code == 3, res.output
    from metricnet_data.store.summary import dataset_stats

    text = " ".join(f"{r['source']}: {r['reason']}" for r in dataset_stats(out)["rejected"])
    expect = {
        "0001": "dtype object", "0002": "not plain data", "0003": "declares shape", "0004": "link",
        "0005": "index 3", "0006": "norm", "0007": "focal_length", "0008": "not a PNG",
        "0009": "symbolic link", "0010": "5.png does not decode", "0011": "no episode folder", "bad-escape": "not found inside --scenes",
        "bad-yaml": "not valid YAML",
    }
    for key, why in expect.items():
        assert key in text and why in text, (key, why, text)
    assert not flag.exists()  # the pickle was refused, never run
    eps = load_episodes(out, scene_dir=sdir)
    assert [e.episode_id for e in eps] == [f"{name}_0000"]


def test_import_refuses_a_benchmark_without_scenes(tmp_path):
    (tmp_path / "b" / "x").mkdir(parents=True)
    (tmp_path / "s").mkdir()
    res = _cli("import", "episodes", tmp_path / "b", "--scenes", tmp_path / "s", "--out", tmp_path / "o")
    assert res.exit_code == 2 and "scene_config.yaml" in res.output


def test_export_camera_fidelity():
    from metricnet_data.evaluation.episodes_export import habitat_info
    from metricnet_data.sim.camera import Camera

    with pytest.raises(ValueError, match="equidistant"):
        habitat_info(Camera(model="equidistant"), 0.25, "e")
    theirs = Camera(model="double_sphere", width=640, height=480, fx=364.8, fy=364.8, cx=239.5, cy=159.5, xi=0.5,
                    max_fov_deg=360.0)  # their sensor: principal_point_offset [H/2, W/2]
    info, why = habitat_info(theirs, 0.25, "e")
    assert why == [] and info["principal_point_offset"] == [240.0, 320.0]

