"""Synthetic trajectories: scenes -> navigable grids -> shortest paths -> rendered frames -> format v1.

``synthesize(...)`` is what ``metricnet-data synth`` calls. Every scene is one ``Source`` processed by the store's
``build_dataset`` (workers, resume and byte-for-byte determinism come from it); ``read_scene`` is the
module-level reader it runs in worker processes.

Purposes: ``scalenet`` (frames every 0.10 m, MetricNet data), ``policy`` (every 0.25 m) and ``benchmark``
(evaluation episodes: topomap images every 0.25 m along plain geodesic shortest paths of at least 7.5 m for the
bare robot radius, ``navgrid.BENCHMARK_NAV``; attribute ``episode`` holds the scene spec, start pose, goal, camera
and navigation settings needed to re-create it). Training data keep the pipeline's ``nav.path_cost``
(``clearance`` by default: paths prefer room to the walls; see ``docs/benchmark.md``).

Randomness: trajectory k of scene s draws from ``default_rng([seed, scene_seed, k])`` only, so results depend on
neither the worker count nor on which other trajectories failed.
"""

from __future__ import annotations

import copy
import math
import os
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..config import load_pipeline
from ..core.trajectory import SourceError
from .navgrid import BENCHMARK_NAV, PATH_COSTS, PathError, build_navgrids, check_floor, plan_episode
from .recording import camera_for, scene_seed, trajectory_record

PURPOSES = ("scalenet", "policy", "benchmark")
SCENE_KINDS = ("procedural", "mp3d", "hm3d")
SCENE_UP = {"mp3d": "z", "hm3d": "z"}
"""The up axis of each layout's .glb files when the pipeline's ``scene_up`` is null: raw Matterport3D and HM3D
scans are z-up (habitat-sim loads a bare .glb as z-up too), and ``scenes.export_procedural`` writes them so."""


def scene_up_for(scenes: str, value) -> str | None:
    """The ``scene_up`` a dataset of ``scenes`` uses: ``value`` ('y' or 'z') or, when null, the layout's default."""
    if value is None or value == "":
        return SCENE_UP.get(scenes)
    if value not in ("y", "z"):
        raise ValueError(f"scene_up must be y or z (or null: the layout's default), got {value!r}")
    return str(value)
BACKENDS = ("embree", "habitat")
# ---------------------------------------------------------------------------------------------- configuration
def default_name(scenes: str, purpose: str) -> str:
    """The dataset name when neither --name nor the pipeline's ``dataset`` gives one: what the data are, e.g.
    ``sim-procedural-scalenet``, ``sim-procedural-policy``, ``sim-mp3d-benchmark``. Datasets of different scenes
    or purposes never share a name, so their exports (``export gnm``) and data_config.yaml keys never collide."""
    return f"sim-{scenes}-{purpose}"


MAX_SYNTH_SIZE = 4096  # pixels per side of a rendered frame
# keys a synth pipeline may set beyond those pipelines/synth.yaml lists (free-form maps end with "*")
SYNTH_OPTIONAL_KEYS = {"dataset", "procedural.*", "purposes.*", "execution", "execution.*", "card", "card.*",
                       "labels.*", "store.*", "render.threads", "trajectories", "per_scene", "nav.seed"}


def resolve_config(pipeline: str | Path | None = None, overrides: dict | None = None, *, purpose: str = "scalenet",
                   spacing: float | None = None, image_size: tuple[int, int] | None = None,
                   backend: str = "embree", seed: int = 0) -> dict:
    """The pipeline file plus command-line choices, as the one dict recorded in the manifest."""
    if purpose not in PURPOSES:
        raise ValueError(f"--purpose must be one of {', '.join(PURPOSES)}, got {purpose!r}")
    if backend not in BACKENDS:
        raise ValueError(f"--backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
    if overrides:  # a --set key nobody reads is a typo: refused with a did-you-mean
        from ..sources.validate import unknown_keys

        unknown_keys(overrides, load_pipeline(pipeline or "synth"), SYNTH_OPTIONAL_KEYS, "synth pipeline")
    cfg = load_pipeline(pipeline or "synth", overrides)
    from ..core.settings import check_free

    check_free("pipeline", cfg)  # finite numbers, every size and count within its bound
    cfg = copy.deepcopy(cfg)
    cfg["purpose"] = purpose
    cfg["backend"] = backend
    cfg["seed"] = int(seed)
    pur = cfg.get("purposes", {}).get(purpose, {})
    cfg["spacing_m"] = float(spacing if spacing is not None else pur.get("spacing_m", 0.25))
    if cfg["spacing_m"] <= 0:
        raise ValueError(f"--spacing must be positive, got {cfg['spacing_m']}")
    if image_size is not None:
        cfg["image_size"] = [int(image_size[0]), int(image_size[1])]
    size = cfg.get("image_size", [224, 224])
    if not (isinstance(size, (list, tuple)) and len(size) == 2
            and all(isinstance(v, int) and not isinstance(v, bool) for v in size)):
        raise ValueError(f"image_size must be [width, height] in whole pixels, got {size!r}")
    w, h = size
    if not (8 <= w <= MAX_SYNTH_SIZE and 8 <= h <= MAX_SYNTH_SIZE):
        raise ValueError(f"image size must be 8x8 to {MAX_SYNTH_SIZE}x{MAX_SYNTH_SIZE}, got {w}x{h}")
    cfg["image_size"] = [int(w), int(h)]
    nav = dict(cfg.get("nav", {}))
    if purpose == "benchmark":  # plain geodesic shortest paths for the bare robot radius (docs/benchmark.md)
        nav.update(BENCHMARK_NAV)
    nav.update(pur.get("nav", {}))
    if nav.get("path_cost", "clearance") not in PATH_COSTS:
        raise ValueError(f"nav.path_cost must be one of {', '.join(PATH_COSTS)}, got {nav.get('path_cost')!r} "
                         f"(--set nav.path_cost=geodesic, clearance or mixed)")
    cfg["nav"] = nav
    return cfg


# ---------------------------------------------------------------------------------------------- sources
def procedural_sources(trajectories: int, per_scene: int, seed: int, params: dict | None = None,
                       generator: str | None = None):
    from ..store.source_files import Source
    from .procedural import DEFAULT_GENERATOR, check_params

    if trajectories < 1 or per_scene < 1:
        raise ValueError("--trajectories and --per-scene must be at least 1")
    generator = generator or DEFAULT_GENERATOR
    check_params(params, generator)  # an unknown generator or a bad parameter: a usage error, before any work
    n_scenes = math.ceil(trajectories / per_scene)
    out = []
    for i in range(n_scenes):
        key = f"procedural/scene-{i:04d}"
        count = min(per_scene, trajectories - i * per_scene)
        spec = {"kind": "procedural", "seed": scene_seed(seed, key), "generator": generator,
                "params": dict(params or {})}
        out.append(Source(key=key, params={"scene": spec, "trajectories": count, "index": i}))
    return out


def mesh_sources(kind: str, scene_dir: str | Path, trajectories: int | None, per_scene: int):
    from ..store.source_files import Source
    from .scenes import find_scene_files

    found = find_scene_files(kind, scene_dir)
    if trajectories is not None:
        n = math.ceil(trajectories / per_scene)
        found = found[:n]
    total = trajectories if trajectories is not None else per_scene * len(found)
    out = []
    for i, (key, path) in enumerate(found):
        count = min(per_scene, total - i * per_scene)
        if count < 1:
            break
        out.append(Source(key=key, path=str(path), params={"trajectories": count, "index": i, "kind": kind}))
    return out


# ---------------------------------------------------------------------------------------------- the reader
@dataclass
class _SceneContext:
    scene: object
    renderer: object
    grids: list
    spec: dict


def _open_scene(source, cfg) -> _SceneContext:
    from .render import Renderer
    from .scenes import load_scene

    where = source.path or source.key
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            if source.path:
                scene = load_scene(source.path, up=cfg.get("scene_up") or "z")
            else:
                spec = dict(source.params["scene"])
                spec.setdefault("params", {})
                scene = load_scene(spec)
        notes = [str(w.message) for w in caught]
    except (FileNotFoundError, ValueError) as e:
        raise SourceError(where, str(e)) from e
    if notes:
        scene.spec["warnings"] = sorted(set(notes))
    threads = int(os.environ.get("METRICNET_RENDER_THREADS", "0")) or None
    renderer = Renderer(scene, antialias=bool(cfg.get("render", {}).get("antialias", True)), threads=threads)
    up = f"scene_up {cfg.get('scene_up')}" if source.path else "procedural scenes are z-up"
    grids = [g for g in build_navgrids(scene, cfg.get("nav"), renderer) if g.free_area_m2 >= 2.0]
    if not grids:
        raise SourceError(where, f"no navigable floor found (no up-facing surface with room for a 0.17 m robot; "
                                 f"{up}); check the scene's up axis (--set scene_up=y or z) and scale (metres)")
    return _SceneContext(scene, renderer, _real_floors(where, up, grids, renderer), scene.spec)


def _real_floors(where, up: str, grids: list, renderer) -> list:
    """The levels that look like floors (``navgrid.check_floor``), or SourceError naming ``scene_up`` when the scene
    has no ground floor among them: with the wrong up axis the "floors" are walls or the outside of the building,
    and paths on them would be views along a wall of a house lying on its side."""
    checks = [check_floor(g, renderer) for g in grids]
    kept = [g for g, c in zip(grids, checks) if c.problem is None]
    if not any(c.ground for c in checks):
        worst = "; ".join(c.describe() + (f": {c.problem}" if c.problem else ": a slab over other surfaces, not "
                                          "the lowest surface under the camera") for c in checks[:3])
        raise SourceError(where, f"no floor level looks like a floor with {up} (a ground floor needs a ceiling, "
                                 f"walls around and nothing under it): {worst}; check the scene's up axis "
                                 f"(--set scene_up=y or z; MP3D/HM3D scans are z-up, glTF exports y-up)")
    return kept


def preload_renderer() -> None:
    """Import the rendering and planning stack and load its compiled kernels (packet ray casting, texture
    shading, obstacle distances) in this process: worker processes forked from it start with them loaded, instead of each one
    importing the modules and loading the kernels from numba's cache again (or, on a fresh install, each
    compiling them)."""
    import cv2  # noqa: F401  (JPEG encoding)
    from scipy import ndimage  # noqa: F401
    from scipy.spatial import cKDTree  # noqa: F401
    from skimage.graph import MCP_Geometric  # noqa: F401

    from . import navgrid, render, scenes  # noqa: F401
    from .embree_packet import available
    from .texture import compiled_kernel

    available()
    compiled_kernel()
    try:
        from .clearance_kernel import available as clearance_available
    except ImportError:  # no numba: grids use the k-d tree
        return
    clearance_available()


def read_scene(source, cfg: dict):
    """The ``read_fn`` for ``build_dataset``: every trajectory of one scene (a Source)."""
    if cfg.get("backend", "embree") == "habitat":
        from .habitat_backend import read_scene_habitat

        yield from read_scene_habitat(source, cfg)
        return
    ctx = _open_scene(source, cfg)
    yield from one_ahead(_trajectories(source, cfg, ctx, backend="embree"))


def one_ahead(items):
    """The items of the iterator ``items`` in order, each produced on a background thread while the caller
    consumes the one before: the next trajectory renders while the store writes this one (HDF5, compression,
    checks), so the cores do not wait on the writer. The iterator's exceptions are raised here, in order; when
    the caller stops early, the thread stops after the item it is producing."""
    import queue
    import threading

    q: queue.Queue = queue.Queue(maxsize=1)
    stop = threading.Event()
    done = object()

    def put(item) -> bool:
        while not stop.is_set():
            try:
                q.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def produce():
        try:
            for item in items:
                if not put((True, item)):
                    return
            put((True, done))
        except BaseException as e:  # handed to the consumer, raised there
            put((False, e))
        finally:
            close = getattr(items, "close", None)
            if close is not None:
                close()

    t = threading.Thread(target=produce, name="synth-ahead", daemon=True)
    t.start()
    try:
        while True:
            ok, item = q.get()
            if not ok:
                raise item
            if item is done:
                return
            yield item
    finally:
        stop.set()
        t.join()


def _trajectories(source, cfg, ctx, backend: str):
    n = int(source.params.get("trajectories", cfg.get("per_scene", 20)))
    seed = int(cfg.get("seed", 0))
    sseed = scene_seed(seed, source.key)
    made, failures = 0, []
    areas = np.array([g.free_area_m2 for g in ctx.grids])
    for k in range(n):
        rng = np.random.default_rng([seed, sseed, k])
        camera = camera_for(rng, cfg)
        grid = ctx.grids[int(rng.choice(len(ctx.grids), p=areas / areas.sum()))]
        try:
            ep = plan_episode(grid, rng, cfg["spacing_m"], tries=int(cfg.get("plan_tries", 10)))
        except PathError as e:
            failures.append(str(e))
            continue
        made += 1
        yield trajectory_record(source, cfg, k, camera, ep, ctx.renderer, ctx.spec, backend=backend,
                                 grid_cfg=grid.cfg)
    if made == 0:
        raise SourceError(source.path or source.key, f"no trajectory could be planned ({n} tried; "
                                                      f"last reason: {failures[-1] if failures else 'none'})")


# ---------------------------------------------------------------------------------------------- entry point
def synthesize(out: str | Path, *, scenes: str = "procedural", scene_dir: str | Path | None = None,
               purpose: str = "scalenet", trajectories: int | None = None, per_scene: int = 20,
               spacing: float | None = None, backend: str = "embree", seed: int = 0, workers: int = 1,
               image_size: tuple[int, int] | None = None, pipeline: str | Path | None = None,
               overrides: dict | None = None, force: bool = False, name: str | None = None,
               num_shards: int = 1, shard_index: int = 0, executor: str = "local", generator: str | None = None):
    """Generate a synthetic dataset (format v1). Returns the store's BuildResult (``.exit_code`` 0 or 3)."""
    from ..store.builder import build_dataset

    if scenes not in SCENE_KINDS:
        raise ValueError(f"--scenes must be one of {', '.join(SCENE_KINDS)}, got {scenes!r}")
    if workers < 1:
        raise ValueError("--workers must be at least 1")
    cfg = resolve_config(pipeline, overrides, purpose=purpose, spacing=spacing, image_size=image_size,
                         backend=backend, seed=seed)
    if backend == "habitat":
        from .habitat_backend import require_habitat

        require_habitat()
    cfg["dataset"] = name or cfg.get("dataset") or default_name(scenes, purpose)
    cfg["scenes"] = scenes
    cfg["scene_up"] = scene_up_for(scenes, cfg.get("scene_up"))
    if generator is not None:
        cfg["generator"] = generator
    if scenes == "procedural":
        from .procedural import DEFAULT_GENERATOR, GENERATORS

        cfg["generator"] = cfg.get("generator") or DEFAULT_GENERATOR
        if cfg["generator"] not in GENERATORS:
            raise ValueError(f"--generator must be one of {', '.join(GENERATORS)}, got {cfg['generator']!r}")
    cfg["per_scene"] = int(per_scene)
    if scenes == "procedural":
        if trajectories is None:
            trajectories = int(cfg.get("trajectories", per_scene))
        sources = procedural_sources(trajectories, per_scene, seed, cfg.get("procedural", {}), cfg.get("generator"))
        input_root = ""
    else:
        if scene_dir is None:
            raise ValueError(f"--scenes {scenes} needs --scene-dir DIR (the folder holding the {scenes} scenes)")
        sources = mesh_sources(scenes, scene_dir, trajectories, per_scene)
        input_root = str(Path(scene_dir).resolve())
    # renderer threads share the cores with the worker processes; they change speed, never bytes, so they stay
    # out of the configuration hash (a dataset resumes on a machine with another core count)
    render = dict(cfg.get("render", {}))
    threads = render.pop("threads", None) or max(1, (os.cpu_count() or 1) // max(1, min(workers, len(sources))))
    cfg["render"] = render
    cfg.setdefault("execution", {})["render_threads"] = int(threads)
    if backend == "embree" and executor == "local" and workers > 1 and len(sources) > 1:
        preload_renderer()
    previous = os.environ.get("METRICNET_RENDER_THREADS")
    os.environ["METRICNET_RENDER_THREADS"] = str(int(threads))  # read by read_scene in (forked) workers
    try:
        return build_dataset(out, cfg["dataset"], sources, read_scene, cfg, workers=workers, force=force,
                             num_shards=num_shards, shard_index=shard_index, executor=executor,
                             input_root=input_root)
    finally:
        if previous is None:
            os.environ.pop("METRICNET_RENDER_THREADS", None)
        else:
            os.environ["METRICNET_RENDER_THREADS"] = previous
