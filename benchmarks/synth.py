"""Throughput of the synthetic-data path: bare rendering and the whole ``synth`` pipeline.

Bare rendering: frames/s of ``Renderer.render_batch`` on a procedural scene at poses along planned paths (what
synth renders), 224x224 and 96x96, a 90-degree pinhole and a 180-degree double-sphere fisheye, one thread and
all cores, anti-aliasing off and on. Wall-clock frames/s; the machine may be shared, so the CPU-time rate
(frames per CPU-second of this process) is printed too.

Textured: the same scene with every face textured (planar UVs in metres, six 1024^2 noise textures), unlit
and trilinear mip-mapped (and nearest-mip), against the untextured scene: frames/s and the textured/untextured
ratio (stable on a shared machine), with the compiled (numba) shading kernel and with the numpy reference
sampler; and the start-up cost of the compiled kernel in a new process (compiling, then loading the cache). ``--large``: peak RSS of a 1.26 M-triangle scene with four 2048^2 textures
written to .glb, loaded and rendered.

Ray casting: frames/s with rays cast 16 at a time (Embree's packet traversal, ``sim/embree_packet.py``) against
one ray at a time (embreex's ``run``), the same frames, on the untextured (rooms-v1) and the textured (rooms-v2)
scene of seed 3, and the share of one thread's CPU time spent in the cast.

Ray order: cast-only frames/s with each 16-ray packet a 4 x 4 block of pixels (what the renderer casts) against a
16 x 1 strip of a row. Obstacle distances: the clearance of every candidate cell of a navigation grid by the
compiled bucket search against a scipy k-d tree, and whether they agree bit for bit. ``--kernels-only``: these two.

Rendering passes: frames/s of textured, anti-aliased rendering with the renderer's compiled pixel passes
(``sim/render_kernel.py``: hit scatter, edge detection, sub-ray gathers, averaging; the mip footprint) against
the same passes in numpy, the same bytes: 128x96 one frame per call and in batches, 224x224 batches.
``--render-only``: that table.

Pipeline: ``synthesize`` (navigable grid, planning, rendering with sampled cameras, JPEG, depth, HDF5 shards,
segments, manifest) of a few trajectories in one scene, as trajectories/minute and frames/s, and its ratio to
bare rendering with the same settings (sampled double-sphere cameras, anti-aliasing on, all cores), wall-clock
and per CPU-second. ``--pipeline-only``: that comparison alone.

Before rendering: CPU milliseconds per procedural scene of making it, its navigation grids and planning two
trajectories, and a grid's kept geodesic search against a new search per field. ``--grids-only``: that alone.

    python benchmarks/synth.py [--frames 200] [--trajectories 20] [--size 224] [--workdir DIR]
                               [--textured-only] [--large] [--pipeline-only] [--kernels-only] [--render-only]
                               [--grids-only]

It prints numbers; it asserts nothing.
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np


def _poses(grid, n, seed=0):
    from metricnet_data.sim.navgrid import plan_episode

    rng = np.random.default_rng(seed)
    out = []
    while sum(len(p) for p in out) < n:
        ep = plan_episode(grid, rng, 0.1)
        out.append(np.c_[ep.position, ep.yaw])
    return np.concatenate(out)[:n]


def _rate(renderer, poses, camera, repeat=1):
    renderer.render_batch(poses[:8], camera)  # warm the ray cache
    best_wall, best_cpu = 0.0, 0.0
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        renderer.render_batch(poses, camera)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        best_wall = max(best_wall, len(poses) / wall)
        best_cpu = max(best_cpu, len(poses) / max(cpu, 1e-9))
    return best_wall, best_cpu


def noise_texture(rng, n: int) -> np.ndarray:
    """An (n, n, 3) photo-like texture: a random colour modulated by brightness noise at several scales, with
    faint tile seams every eighth of the image."""
    import cv2

    g = np.zeros((n, n), np.float32)
    for s in (4, 16, 64, n):
        lo = rng.uniform(0, 1, (s, s)).astype(np.float32)
        g += cv2.resize(lo, (n, n), interpolation=cv2.INTER_CUBIC) * (1.0 / (1 + np.log2(s)))
    g = (g - g.mean()) / g.std()
    seam = (np.arange(n) % max(1, n // 8)) < max(1, n // 256)
    g[seam] -= 2.0
    g[:, seam] -= 2.0
    base = rng.uniform(70, 200, 3)
    img = base * (1.0 + 0.18 * g[..., None])
    return np.clip(img, 0, 255).astype(np.uint8)


def textured_version(scene, size: int = 1024, count: int = 6, tile_m: float = 1.0, seed: int = 0):
    """The scene with every face textured: planar UVs in metres (the face's dominant axis dropped), one of
    ``count`` size x size noise textures per face colour, so every pixel samples a texture."""
    from metricnet_data.sim.scene_mesh import Material, Scene

    rng = np.random.default_rng(seed)
    mats = [Material(noise_texture(rng, size)) for _ in range(count)]
    tri = scene.vertices[scene.faces]
    axis = np.abs(scene.face_normals()).argmax(axis=1)
    keep = np.array([[1, 2], [0, 2], [0, 1]])[axis]  # (F, 2) axes kept
    uv = np.take_along_axis(tri, np.repeat(keep[:, None, :], 3, axis=1), axis=2) / tile_m
    uv[:, :, 1] *= -1.0  # v down: image top up on walls
    key = scene.face_colors.astype(np.int64) @ [65536, 256, 1]
    fm = (np.unique(key, return_inverse=True)[1].reshape(-1) % count).astype(np.int32)
    return Scene(scene.vertices, scene.faces, scene.face_colors, spec=dict(scene.spec), name=scene.name,
                 face_uv=uv.astype(np.float32), face_material=fm, materials=mats)


def subdivide(scene, times: int):
    """Each triangle cut into 4 (midpoints), ``times`` times: the same picture from 4**times as many faces."""
    from metricnet_data.sim.scene_mesh import Scene

    tri, uv = scene.vertices[scene.faces], scene.face_uv.astype(np.float64)
    fm, fc = scene.face_material, scene.face_colors
    for _ in range(times):
        out_t, out_u = [], []
        for a in (tri, uv):
            m01, m12, m20 = (a[:, 0] + a[:, 1]) / 2, (a[:, 1] + a[:, 2]) / 2, (a[:, 2] + a[:, 0]) / 2
            parts = [np.stack(p, 1) for p in ((a[:, 0], m01, m20), (m01, a[:, 1], m12), (m20, m12, a[:, 2]),
                                               (m01, m12, m20))]
            (out_t if a is tri else out_u).append(np.concatenate(parts))
        tri, uv = out_t[0], out_u[0]
        fm, fc = np.tile(fm, 4), np.tile(fc, (4, 1))
    F = len(tri)
    return Scene(tri.reshape(-1, 3), np.arange(3 * F).reshape(-1, 3), fc, name=scene.name + f"-x{4 ** times}",
                 face_uv=uv.astype(np.float32), face_material=fm, materials=scene.materials)


def large_scene(frames: int, cores: int, workdir: Path, size: int = 224):
    """Peak memory (RSS) of a textured scan-sized scene: 1.26 M triangles, four 2048^2 textures, written to .glb
    (in a child process), loaded back and rendered."""
    import resource

    from metricnet_data.sim.camera import Camera
    from metricnet_data.sim.navgrid import build_navgrids
    from metricnet_data.sim.render import Renderer
    from metricnet_data.sim.gltf import export_glb
    from metricnet_data.sim.procedural import generate_scene
    from metricnet_data.sim.scenes import load_scene

    def rss():
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0

    base = generate_scene(3)
    grid = build_navgrids(base)[0]
    poses = _poses(grid, frames)
    path = workdir / "large" / "large.glb"

    def write():  # in a child process, so that the peak RSS below is loading and rendering alone
        export_glb(subdivide(textured_version(base, size=2048, count=4), 4), path)

    import multiprocessing

    t0 = time.perf_counter()
    child = multiprocessing.get_context("fork").Process(target=write)
    child.start()
    child.join()
    print(f"\nlarge textured scene: {path.stat().st_size / 2 ** 20:.0f} MiB .glb written in "
          f"{time.perf_counter() - t0:.1f} s; peak RSS of this process before loading {rss():.0f} MiB")
    t0 = time.perf_counter()
    scene = load_scene(path)
    print(f"loaded {scene.num_faces} triangles, {len(scene.materials)} textures "
          f"{[m.image.shape[:2] for m in scene.materials]} in {time.perf_counter() - t0:.1f} s; "
          f"peak RSS {rss():.0f} MiB")
    t0 = time.perf_counter()
    r = Renderer(scene, threads=cores)
    print(f"renderer built in {time.perf_counter() - t0:.1f} s (BVH, mip chains: {r.sampler.atlas.nbytes / 2 ** 20:.0f} "
          f"MiB); peak RSS {rss():.0f} MiB")
    cam = Camera.pinhole_fov(size, size, 90.0, height_m=0.5)
    wall, _ = _rate(r, poses, cam)
    r.close()
    print(f"{size}x{size} pinhole, {cores} threads: {wall:.1f} frames/s; peak RSS {rss():.0f} MiB")


def textured_render(scene, grid, frames: int, cores: int, size: int = 224):
    """frames/s untextured vs the same scene fully textured (six 1024^2 textures) shaded by the compiled kernel
    (numba) and by the numpy reference sampler (the same bytes), and the ratios to untextured."""
    from metricnet_data.sim.camera import Camera
    from metricnet_data.sim.render import Renderer
    from metricnet_data.sim.texture import compiled_kernel

    tex = textured_version(scene)
    poses = _poses(grid, frames)
    cams = {"pinhole90": Camera.pinhole_fov(size, size, 90.0, height_m=0.5),
            "fisheye180": Camera.fisheye_180(size, size, height_m=0.5)}
    kernels = ("numba", "numpy") if compiled_kernel() is not None else ("numpy",)
    print(f"\ntextured ({len(tex.materials)} textures 1024^2, every face) vs untextured, {size}x{size}; frames/s "
          f"wall-clock, ratios textured/untextured wall-clock and (per CPU-second)")
    print(f"{'camera':>10} {'aa':>3} {'threads':>7} {'mip':>9} {'untextured':>10} "
          + " ".join(f"{k:>9} {'ratio':>6} {'(CPU-s)':>7}" for k in kernels))
    for aa in (False, True):
        for threads in sorted({1, min(cores, 2)} | {cores}):
            for name, cam in cams.items():
                plain = Renderer(scene, threads=threads, antialias=aa)
                w0, c0 = _rate(plain, poses, cam, repeat=2)
                plain.close()
                for mip in ("trilinear", "nearest") if not aa else ("trilinear",):
                    cells = []
                    for kern in kernels:
                        r = Renderer(tex, threads=threads, antialias=aa, mip=mip, texture_kernel=kern)
                        w1, c1 = _rate(r, poses, cam, repeat=2)
                        r.close()
                        cells.append(f"{w1:9.1f} {w1 / w0:6.2f} {c1 / c0:7.2f}")
                    print(f"{name:>10} {'on' if aa else 'off':>3} {threads:>7} {mip:>9} {w0:10.1f} " + " ".join(cells))


def render_passes(scene, grid, frames: int, cores: int) -> None:
    """frames/s of textured, anti-aliased rendering with the renderer's compiled pixel passes (hit scatter, mip
    footprint, edge detection, sub-ray gathers, averaging; ``sim/render_kernel.py``) against the same passes in
    numpy (the same bytes): the demo's 128x96 sampled double-sphere camera one frame per call (the closed loop)
    and in batches (synth), and 224x224 fisheye and pinhole batches; wall-clock and per CPU-second."""
    from metricnet_data.sim.camera import Camera, sample_camera
    from metricnet_data.sim.render import Renderer

    poses = _poses(grid, frames)
    cases = [("ds 128x96", sample_camera(np.random.default_rng(5), None, 128, 96), 1),
             ("ds 128x96", sample_camera(np.random.default_rng(5), None, 128, 96), frames),
             ("fisheye180 224", Camera.fisheye_180(224, 224, height_m=0.5), frames),
             ("pinhole90 224", Camera.pinhole_fov(224, 224, 90.0, height_m=0.5), frames)]
    print(f"\nrendering passes, {scene.name or 'scene'} textured, anti-aliased, trilinear: compiled vs numpy "
          f"(the same bytes); frames/s wall-clock (per CPU-second), best of 3")
    print(f"{'camera':>15} {'per call':>8} {'threads':>7} {'numpy':>15} {'compiled':>15} {'ratio':>6} {'(CPU-s)':>7}")
    for threads in sorted({1, cores}):
        for name, cam, per in cases:
            if per == 1 and threads > 1:
                continue  # one frame per call runs on one thread
            rs = {"numpy": Renderer(scene, threads=threads, antialias=True),
                  "compiled": Renderer(scene, threads=threads, antialias=True)}
            if rs["compiled"]._rk is None:
                print("compiled passes unavailable (numba)")
                return
            rs["numpy"]._rk = None
            best = {k: (0.0, 0.0) for k in rs}
            for r in rs.values():
                r.render_batch(poses[:4], cam)
            for _ in range(3):  # interleaved: both see the same machine load
                for k, r in rs.items():
                    t0, c0 = time.perf_counter(), time.process_time()
                    for i in range(0, len(poses), per):
                        r.render_batch(poses[i:i + per], cam)
                    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
                    best[k] = (max(best[k][0], len(poses) / wall), max(best[k][1], len(poses) / max(cpu, 1e-9)))
            for r in rs.values():
                r.close()
            (w0, c0), (w1, c1) = best["numpy"], best["compiled"]
            print(f"{name:>15} {per:>8} {threads:>7} {w0:7.1f} ({c0:5.1f}) {w1:7.1f} ({c1:5.1f}) {w1 / w0:6.2f} "
                  f"{c1 / c0:7.2f}")


def kernel_startup():
    """Seconds until the compiled texture kernel is ready in a fresh (spawned) process: compiling into an empty
    numba cache, then loading from it (what each synth worker process pays)."""
    import subprocess
    import sys

    code = ("import time; t = time.perf_counter(); c = time.process_time()\n"
            "from metricnet_data.sim.texture import compiled_kernel\n"
            "k = compiled_kernel()\n"
            "print(f'{time.perf_counter() - t:.2f} {time.process_time() - c:.2f} {k is not None}')")
    cache = tempfile.mkdtemp(prefix="numba-cache-")
    env = dict(os.environ, NUMBA_CACHE_DIR=cache)
    try:
        out = []
        for _ in range(2):
            r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=600)
            out.append(r.stdout.split() or ["?", "?", r.stderr.strip()[-200:]])
    finally:
        shutil.rmtree(cache, ignore_errors=True)
    (w0, c0, ok), (w1, c1, _) = out
    print(f"\ncompiled texture kernel (available: {ok}): first use with an empty cache {w0} s wall / {c0} CPU-s "
          f"(compiling), a new process with the cache {w1} s wall / {c1} CPU-s (imports and cache load)")


def bare_render(frames: int, sizes, cores: int, seed: int = 3):
    from metricnet_data.sim.camera import Camera
    from metricnet_data.sim.navgrid import build_navgrids
    from metricnet_data.sim.render import Renderer
    from metricnet_data.sim.procedural import generate_scene

    scene = generate_scene(seed)
    grid = build_navgrids(scene)[0]
    print(f"scene procedural seed {seed}: {scene.num_faces} triangles, {grid.free_area_m2:.0f} m2 navigable; "
          f"{cores} cores")
    results = {}
    print(f"{'size':>7} {'camera':>10} {'aa':>3} {'threads':>7} {'frames/s':>9} {'per CPU-s':>9}")
    for size in sizes:
        n = frames if size >= 160 else frames * 5
        poses = _poses(grid, n)
        cams = {"pinhole90": Camera.pinhole_fov(size, size, 90.0, height_m=0.5),
                "fisheye180": Camera.fisheye_180(size, size, height_m=0.5)}
        for aa in (False, True):
            for threads in sorted({1, cores}):
                r = Renderer(scene, threads=threads, antialias=aa)
                for name, cam in cams.items():
                    wall, cpu = _rate(r, poses, cam, repeat=2)
                    results[(size, name, aa, threads)] = wall
                    print(f"{size:>3}x{size:<3} {name:>10} {'on' if aa else 'off':>3} {threads:>7} {wall:9.1f} {cpu:9.1f}")
                r.close()
    return results, scene, grid


def ray_kernels(scene, grid, frames: int, cores: int, size: int = 224):
    """frames/s with rays cast 16 at a time (Embree packets) against one at a time (embreex's run), the same
    frames; and the share of a frame's CPU time spent in the cast itself."""
    import cProfile
    import pstats

    from metricnet_data.sim.camera import Camera
    from metricnet_data.sim.embree_packet import available
    from metricnet_data.sim.render import Renderer

    ok, why = available()
    if not ok:
        print(f"\npacket casting unavailable ({why})")
        return
    poses = _poses(grid, frames)
    cams = {"pinhole90": Camera.pinhole_fov(size, size, 90.0, height_m=0.5),
            "fisheye180": Camera.fisheye_180(size, size, height_m=0.5)}
    print(f"\nray casting {size}x{size}, {scene.name or 'scene'} ({'textured' if scene.textured else 'untextured'}): "
          f"packets of 16 vs embreex one ray at a time; frames/s wall-clock (per CPU-second), ratio, cast share "
          f"of one thread's CPU time")
    print(f"{'camera':>10} {'aa':>3} {'threads':>7} {'embreex':>15} {'packet':>15} {'ratio':>6} {'(CPU-s)':>7} "
          f"{'cast share':>10}")
    for aa in (False, True):
        for threads in sorted({1, cores}):
            for name, cam in cams.items():
                rates = {}
                for kern in ("embreex", "packet"):
                    r = Renderer(scene, threads=threads, antialias=aa, ray_kernel=kern)
                    rates[kern] = _rate(r, poses, cam, repeat=2)
                    if kern == "packet" and threads == 1:
                        pr = cProfile.Profile(timer=time.process_time)
                        pr.enable()
                        r.render_batch(poses, cam)
                        pr.disable()
                        st = pstats.Stats(pr).stats
                        total = sum(v[2] for v in st.values())
                        cast = sum(v[2] for k, v in st.items() if k[2] == "intersect16")
                        share = f"{cast / max(total, 1e-9):10.2f}"
                    elif threads != 1:
                        share = f"{'':>10}"
                    r.close()
                (w0, c0), (w1, c1) = rates["embreex"], rates["packet"]
                print(f"{name:>10} {'on' if aa else 'off':>3} {threads:>7} {w0:7.1f} ({c0:5.1f}) {w1:7.1f} ({c1:5.1f}) "
                      f"{w1 / w0:6.2f} {c1 / c0:7.2f} {share}")


def ray_order(scene, grid, frames: int, size: int, repeat: int = 5) -> None:
    """Cast-only frames/s (one thread) with each 16-ray packet a 4 x 4 block of pixels (``render.tile_order``,
    what the renderer casts) against a 16 x 1 strip of a row, the same rays, interleaved, best of ``repeat``."""
    from metricnet_data.sim.camera import sample_camera
    from metricnet_data.sim.render import Renderer, tile_order

    r = Renderer(scene, threads=1)
    cam = sample_camera(np.random.default_rng(0), None, size, size)
    d, valid = cam.rays()
    rot = cam.robot_from_camera().T
    orders = {"4x4 blocks": tile_order(valid), "row strips": np.flatnonzero(valid.ravel())}
    poses = _poses(grid, frames, seed=2)
    org = (np.c_[poses[:, :2], np.full(len(poses), cam.height_m)] - r.origin).astype(np.float32)
    best = {k: np.inf for k in orders}
    per = 5
    for _ in range(repeat):
        for name, idx in orders.items():
            dirs = np.tile((d.reshape(-1, 3)[idx] @ rot).astype(np.float32), (per, 1))
            c0 = time.process_time()
            for j in range(0, len(org), per):
                r._intersect(org[j:j + per], dirs[:len(org[j:j + per]) * len(idx)], per_origin=len(idx))
            best[name] = min(best[name], time.process_time() - c0)
    r.close()
    a, b = best["4x4 blocks"], best["row strips"]
    print(f"\nray order, {size}x{size} sampled double-sphere camera, {scene.name or 'scene'}, cast only, one thread: "
          f"4x4 blocks {len(poses) / a:.0f} frames per CPU-s, row strips {len(poses) / b:.0f}; ratio {b / a:.2f}")


def obstacle_distances(seeds, repeat: int = 3) -> None:
    """Clearance of every candidate cell of a navigation grid (what ``build_navgrids`` computes): the compiled
    bucket search (``sim/clearance_kernel.py``) against a scipy k-d tree of the same points (built and queried),
    interleaved, best of ``repeat``; the results are compared bit for bit."""
    from scipy.spatial import cKDTree

    from metricnet_data.sim.clearance_kernel import Buckets, available
    from metricnet_data.sim.navgrid import build_navgrids
    from metricnet_data.sim.procedural import generate_scene

    if not available():
        print("\nobstacle distances: the compiled search is unavailable (numba)")
        return
    tb = tk = 0.0
    same = True
    cells = 0
    for seed in seeds:
        g = build_navgrids(generate_scene(seed))[0]
        cx, cy = np.nonzero(~g.occupied)
        q = np.stack([g.origin[0] + cx * g.cell, g.origin[1] + cy * g.cell], 1)
        cells += len(q)
        bb = bk = np.inf
        for _ in range(repeat):
            c0 = time.process_time()
            d1 = Buckets(g.obstacle_points, g.origin, g.cell).distances(q)
            bb = min(bb, time.process_time() - c0)
            c0 = time.process_time()
            d2 = cKDTree(g.obstacle_points).query(q)[0]
            bk = min(bk, time.process_time() - c0)
        same &= bool(np.array_equal(d1, d2))
        tb, tk = tb + bb, tk + bk
    print(f"\nobstacle distances of {cells} grid cells in {len(seeds)} procedural scenes: bucket search {tb:.2f} CPU-s, "
          f"k-d tree {tk:.2f} CPU-s, ratio {tk / tb:.2f}; identical: {same}")


def sampled_camera_render(scene, grid, size, frames, cores):
    """Bare rendering with the pipeline's settings: sampled double-sphere cameras, anti-aliasing on."""
    from metricnet_data.sim.camera import sample_camera
    from metricnet_data.sim.render import Renderer

    poses = _poses(grid, frames, seed=1)
    r = Renderer(scene, threads=cores, antialias=True)
    rng = np.random.default_rng(0)
    rates = np.array([_rate(r, poses, sample_camera(rng, None, size, size)) for _ in range(3)])
    r.close()
    return float(np.median(rates[:, 0])), float(np.median(rates[:, 1]))


def pipeline(workdir: Path, trajectories: int, size: int, workers: int):
    from metricnet_data.sim.synth import synthesize

    out = workdir / "synth-bench"
    t0 = time.perf_counter()
    res = synthesize(out, trajectories=trajectories, per_scene=trajectories, image_size=(size, size),
                     purpose="scalenet", workers=workers, force=True, seed=3)
    wall = time.perf_counter() - t0
    frames = res.manifest["totals"]["frames"] if res.manifest else 0
    return wall, frames, res.exit_code


def generate_scene_v1(seed: int):
    """The untextured (lit, flat-shaded) procedural scene of ``seed``: rooms-v1."""
    from metricnet_data.sim.procedural import generate_scene

    return generate_scene(seed, generator="rooms-v1")


def build_navgrids_first(scene):
    from metricnet_data.sim.navgrid import build_navgrids

    return build_navgrids(scene)[0]


def grids_and_plans(seeds, per_scene: int = 2, repeat: int = 3) -> None:
    """CPU time per procedural scene of what ``synth`` does before it renders (policy settings): making the scene,
    its navigation grids (down rays, sections, clearance, components) and floor checks, and planning ``per_scene``
    trajectories; then the geodesic fields that planning draws start/goal pairs from, with the grid's kept search
    against a new search per field (the same numbers, checked), interleaved, best of ``repeat``."""
    from skimage.graph import MCP_Geometric

    from metricnet_data.sim.navgrid import build_navgrids, check_floor, plan_episode
    from metricnet_data.sim.procedural import generate_scene
    from metricnet_data.sim.render import Renderer
    from metricnet_data.sim.synth import preload_renderer, resolve_config

    preload_renderer()  # the compiled kernels loaded (or compiled) before the clock starts, as synth's workers have them
    cfg = resolve_config(None, {}, purpose="policy")
    t = {"scene": 0.0, "grids": 0.0, "plans": 0.0}
    starts = []
    for seed in seeds:
        c0 = time.process_time()
        scene = generate_scene(seed)
        c1 = time.process_time()
        r = Renderer(scene, threads=1)
        grids = [g for g in build_navgrids(scene, cfg["nav"], r) if g.free_area_m2 >= 2.0]
        grids = [g for g in grids if check_floor(g, r).problem is None]
        c2 = time.process_time()
        rng = np.random.default_rng(seed)
        for _ in range(per_scene):
            plan_episode(grids[0], rng, cfg["spacing_m"])
        c3 = time.process_time()
        r.close()
        t["scene"] += c1 - c0
        t["grids"] += c2 - c1
        t["plans"] += c3 - c2
        free = np.argwhere(grids[0].free)
        starts.append((grids[0], free[np.linspace(0, len(free) - 1, 4).astype(int)]))
    n = len(seeds)
    print(f"\nbefore rendering, {n} procedural scenes (policy settings), one thread: scene {1e3 * t['scene'] / n:.0f} ms, "
          f"navigation grids and floor checks {1e3 * t['grids'] / n:.0f} ms, {per_scene} planned trajectories "
          f"{1e3 * t['plans'] / n:.0f} ms per scene")
    kept = new = np.inf
    same = True
    for _ in range(repeat):
        c0 = time.process_time()
        a = [g.geodesic_from(s) for g, ss in starts for s in ss]
        c1 = time.process_time()
        b = [MCP_Geometric(np.where(g.free, 1.0, np.inf), fully_connected=True).find_costs([tuple(s)])[0] * g.cell
             for g, ss in starts for s in ss]
        c2 = time.process_time()
        kept, new = min(kept, c1 - c0), min(new, c2 - c1)
        same &= all(np.array_equal(x, y) for x, y in zip(a, b))
    print(f"geodesic fields ({len(a)}): the grid's kept search {1e3 * kept / len(a):.1f} ms each, a new search "
          f"{1e3 * new / len(a):.1f} ms; ratio {new / kept:.2f}; identical: {same}")


def pipeline_vs_bare(scene, grid, work: Path, args, cores: int) -> None:
    """The pipeline's frames/s and its ratio to bare rendering with the same settings, wall-clock and per
    CPU-second (the CPU time of this process and its children)."""
    ref, ref_cpu = sampled_camera_render(scene, grid, args.size, args.frames, cores)
    c0 = time.process_time()
    wall, frames, code = pipeline(work, args.trajectories, args.size, 1)
    cpu = time.process_time() - c0
    fps = frames / wall
    print(f"\npipeline ({args.trajectories} trajectories, {frames} frames at {args.size}x{args.size}, "
          f"0.10 m spacing, sampled double-sphere cameras, AA on, exit {code}): {wall:.1f} s, "
          f"{args.trajectories / wall * 60:.1f} trajectories/min, {fps:.1f} frames/s ({frames / cpu:.1f} per CPU-s)")
    print(f"bare rendering with the same settings: {ref:.1f} frames/s ({ref_cpu:.1f} per CPU-s) -> pipeline at {100 * fps / ref:.0f}% of bare rendering wall-clock, "
          f"{100 * frames / cpu / ref_cpu:.0f}% per CPU-second (includes scene generation, navigable grid, "
          f"planning, JPEG, depth, shards, index)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=200, help="frames per measurement at 224 (x5 at 96)")
    ap.add_argument("--trajectories", type=int, default=20, help="trajectories in the pipeline run (one scene)")
    ap.add_argument("--size", type=int, default=224, help="image size of the pipeline run")
    ap.add_argument("--workdir", type=Path, default=None)
    ap.add_argument("--keep", action="store_true")
    ap.add_argument("--textured-only", action="store_true", help="only the textured-vs-untextured table")
    ap.add_argument("--large", action="store_true", help="also the peak memory of a 1.3 M-triangle textured scene")
    ap.add_argument("--kernels-only", action="store_true",
                    help="only the ray-order and obstacle-distance comparisons")
    ap.add_argument("--render-only", action="store_true",
                    help="only the compiled-vs-numpy rendering passes (textured, anti-aliased)")
    ap.add_argument("--pipeline-only", action="store_true",
                    help="only the pipeline and bare rendering with the pipeline's settings")
    ap.add_argument("--grids-only", action="store_true",
                    help="only the scene, navigation-grid and planning costs before rendering")
    args = ap.parse_args()
    cores = os.cpu_count() or 1
    work = args.workdir or Path(tempfile.mkdtemp(prefix="synth-bench-"))
    try:
        if args.textured_only:
            from metricnet_data.sim.navgrid import build_navgrids
            from metricnet_data.sim.procedural import generate_scene

            scene = generate_scene(3)
            kernel_startup()
            textured_render(scene, build_navgrids(scene)[0], args.frames, cores)
            if args.large:
                large_scene(args.frames, cores, work)
            return
        if args.kernels_only:
            from metricnet_data.sim.navgrid import build_navgrids
            from metricnet_data.sim.procedural import generate_scene

            scene = generate_scene(3)
            grid = build_navgrids(scene)[0]
            for size in (224, 128):
                ray_order(scene, grid, args.frames // 2, size)
            obstacle_distances((3, 4, 5))
            return
        if args.render_only:
            from metricnet_data.sim.navgrid import build_navgrids
            from metricnet_data.sim.procedural import generate_scene

            scene = generate_scene(3)
            render_passes(scene, build_navgrids(scene)[0], args.frames, cores)
            return
        if args.grids_only:
            grids_and_plans(range(3, 11))
            return
        if args.pipeline_only:
            from metricnet_data.sim.navgrid import build_navgrids
            from metricnet_data.sim.procedural import generate_scene

            scene = generate_scene(3)
            grid = build_navgrids(scene)[0]
            pipeline_vs_bare(scene, grid, work, args, cores)
            return
        results, scene, grid = bare_render(args.frames, (224, 96), cores)
        flat = generate_scene_v1(3)
        ray_kernels(flat, build_navgrids_first(flat), args.frames, cores)
        ray_kernels(scene, grid, args.frames, cores)
        for size in (224, 128):
            ray_order(scene, grid, args.frames // 2, size)
        obstacle_distances((3, 4, 5))
        render_passes(scene, grid, args.frames, cores)
        kernel_startup()
        textured_render(scene, grid, args.frames, cores)
        if args.large:
            large_scene(args.frames, cores, work)
        print()
        for size in (224, 96):
            f, p = results[(size, "fisheye180", False, cores)], results[(size, "pinhole90", False, cores)]
            print(f"{size}x{size} all cores, no AA: fisheye {f:.0f} frames/s, pinhole {p:.0f} frames/s, "
                  f"fisheye/pinhole time ratio {p / f:.2f}")
        pipeline_vs_bare(scene, grid, work, args, cores)
    finally:
        if not args.keep and args.workdir is None:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
