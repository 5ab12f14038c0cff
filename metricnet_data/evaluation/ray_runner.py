"""``eval sim --executor ray``: the (episode, seed) units of ``runner.run_benchmark`` as Ray tasks (run by
``metricnet_data.executor``).

The driver reads every episode once (its Episode record, its scene rebuilt from the spec, its topomap images at
the observation size) and loads every model once (policies, MetricNet runs, the depth model), and puts each into
the object store a single time; tasks receive references. A Ray worker is a long-lived process: it builds an
episode's world (renderer, navigable grid) the first time it meets the episode and keeps its last two, and it
fetches a model the first time a task needs it. Each task runs every condition on its (episode, seed), exactly
the code of the local runner, so ``results.csv`` is the same; results are sorted the same way.
"""

from __future__ import annotations

from .conditions import ORACLES, Condition, EpisodeResult, LoopConfig
from .closed_loop import run_units

_WORLDS: dict = {}


def _policy_keys(conditions: list[Condition]) -> list[tuple[str, str]]:
    keys = []
    for c in conditions:
        if c.policy not in ORACLES:
            keys.append(("policy", c.policy))
        if c.scale.startswith("scalenet:"):
            keys.append(("scale", c.scale.split(":", 1)[1]))
    return sorted(set(keys))


def _load_model(key: tuple[str, str]):
    from ..models import load_metricnet, load_policy

    return load_policy(key[1]) if key[0] == "policy" else load_metricnet(key[1])


def _world(episode_box, render_size, keep: int = 2):
    import ray

    ref = episode_box[0]
    key = (ref.hex(), render_size)
    hit = _WORLDS.get(key)
    if hit is None:
        from .sim_world import SimWorld

        ep, scene, topomap = ray.get(ref)
        world = SimWorld(ep, render_size=render_size, scene=scene)  # the episode's own robot radius
        if len(_WORLDS) >= keep:
            _WORLDS.clear()
        hit = _WORLDS[key] = (ep, world, topomap)
    return hit


def run_unit_remote(task: tuple, conditions: list[Condition], cfg: LoopConfig, render_size,
                    model_boxes: dict, depth_box: list | None) -> list[EpisodeResult]:
    """A group of (episode, seed) units on a Ray worker: the local runner's ``run_units`` with the inputs from the
    object store; ``task`` is (the units, a box holding the reference to each unit's episode)."""
    import ray
    import torch

    from .conditions import MODEL_CACHE

    group, episode_boxes = task
    torch.set_num_threads(1)
    for key, box in model_boxes.items():
        if key not in MODEL_CACHE:
            MODEL_CACHE[key] = ray.get(box[0])
    keep = max(2, len({u.episode_id for u in group}))
    placed = [(u, *_world(b, render_size, keep)) for u, b in zip(group, episode_boxes)]
    dm = ray.get(depth_box[0]) if depth_box else None
    return run_units(placed, conditions, cfg, dm)


def ray_tasks(root, groups: list, conditions: list[Condition], cfg: LoopConfig, render_size,
              depth_weights: str | None = None) -> tuple:
    """(task function, tasks, shared arguments) of the unit ``groups`` for ``executor.run_tasks(..., executor="ray")``:
    every episode (its record, its scene rebuilt, its topomap at the observation size) and every model are put
    into the object store once; each task carries its units and their episodes' references."""
    from ..executor import connect
    from ..sim.camera import Camera
    from ..sim.scenes import load_scene
    from ..store.layout import DatasetError
    from .episodes import load_episodes
    from .sim_world import observation_size

    ray = connect()
    episode_ids = list(dict.fromkeys(u.episode_id for g in groups for u in g))
    episodes = {e.episode_id: e for e in load_episodes(root, ids=episode_ids, scene_dir=cfg.scene_dir, rejected=[])}
    boxes = {}
    for eid in episode_ids:
        ep = episodes[eid]
        try:
            scene = load_scene(ep.scene)
        except (FileNotFoundError, ValueError) as e:
            raise DatasetError(f"episode {eid}: cannot rebuild its scene ({e})") from e
        cam = Camera.from_dict(ep.camera) if ep.camera else Camera()
        size = observation_size(cam, render_size) or (cam.width, cam.height)
        boxes[eid] = [ray.put((ep, scene, ep.images(size=size)))]  # once per episode, for all its seeds
    models = {key: [ray.put(_load_model(key))] for key in _policy_keys(conditions)}  # once per model
    depth_box = None
    if cfg.depth_source == "model" and any(c.guidance != "none" for c in conditions):
        from ..models.encoders.depth import DepthModel

        depth_box = [ray.put(DepthModel(depth_weights))]
    tasks = [(g, [boxes[u.episode_id] for u in g]) for g in groups]
    return run_unit_remote, tasks, (conditions, cfg, render_size, models, depth_box)
