"""Run a grid of conditions over episodes x seeds, in worker processes, deterministically.

The unit of work is one (episode, seed): a worker builds the episode's world once (scene, renderer, navigable
grid) and runs every condition on it, so all conditions see exactly the same episodes and seeds. Results do not
depend on the number of workers or the order in which units finish (each unit seeds its own generator from
(episode id, seed); results are sorted before writing).

Lockstep (``LoopConfig.batch_runs`` = G > 1): the units, in their canonical order (episodes as given, then
seeds), are cut into groups of G consecutive units; a worker runs a group's units x conditions together
(``closed_loop.run_lockstep``), each step one batched call of each policy over its live runs. The groups follow
from the unit list and G alone, never from the worker count, so the results are the same bytes for any
``--workers``. With G = 1 each unit runs on its own and its policy at batch 1.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .closed_loop import run_units
from .conditions import Condition, EpisodeResult, LoopConfig


@dataclass
class Unit:
    root: str
    episode_id: str
    seed: int


_WORLDS: dict = {}


def _episode_and_world(root: str, episode_id: str, cfg: LoopConfig, render_size, keep: int = 2):
    key = (root, episode_id, render_size)
    hit = _WORLDS.get(key)
    if hit is None:
        from .episodes import load_episodes
        from .sim_world import SimWorld

        if len(_WORLDS) >= keep:  # a lockstep group keeps all of its episodes' worlds
            _WORLDS.clear()
        ep = load_episodes(root, ids=[episode_id], scene_dir=cfg.scene_dir, rejected=[])[0]  # others: the CLI says
        world = SimWorld(ep, render_size=render_size)  # the episode's own robot radius
        topomap = ep.images(size=(world.camera.width, world.camera.height))
        hit = (ep, world, topomap)
        _WORLDS[key] = hit
    return hit


_DEPTH = {}


def _depth_model(weights: str | None):
    if weights not in _DEPTH:
        from ..models.encoders.depth import DepthModel

        _DEPTH[weights] = DepthModel(weights)
    return _DEPTH[weights]


def needs_depth_model(conditions: list[Condition], cfg: LoopConfig) -> bool:
    return any(c.guidance != "none" and (c.depth or cfg.depth_source) == "model" for c in conditions)


def run_group(group: list[Unit], conditions: list[Condition], cfg: LoopConfig, render_size, depth_weights=None):
    """Every condition on a group of (episode, seed) units, each episode's world built once in this process."""
    import torch

    torch.set_num_threads(1)
    keep = max(2, len({u.episode_id for u in group}))
    placed = [(u, *_episode_and_world(u.root, u.episode_id, cfg, render_size, keep)) for u in group]
    dm = _depth_model(depth_weights) if needs_depth_model(conditions, cfg) else None
    return run_units(placed, conditions, cfg, dm)


def groups(units: list[Unit], size: int) -> list[list[Unit]]:
    """Consecutive groups of ``size`` units (the last one shorter): the lockstep batches' rule."""
    g = max(1, int(size))
    return [units[i:i + g] for i in range(0, len(units), g)]


def init_worker() -> None:  # pragma: no cover - in a worker
    """Pool-worker initializer: one thread per worker (the pool holds the parallelism)."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    try:
        import torch

        torch.set_num_threads(1)
    except Exception:
        pass


def run_benchmark(
    root: Path | str,
    episode_ids: list[str],
    seeds: list[int],
    conditions: list[Condition],
    cfg: LoopConfig,
    workers: int = 1,
    render_size: tuple[int, int] | None = (96, 96),
    depth_weights: str | None = None,
    progress=None,
    failed: list | None = None,
    executor: str = "local",
) -> list[EpisodeResult]:
    """Every condition on every (episode, seed); sorted by (condition order, episode, seed).

    ``cfg.batch_runs`` > 1 runs groups of that many consecutive units in lockstep (see the module's text); when a
    unit of a group raises, each unit of that group is run again on its own, so the failure is named by its unit
    and the others complete (deterministically: which groups are split depends only on which units fail).

    ``executor``: local (this process, or ``workers`` processes) or ray (``evaluation/ray_runner.py``).
    ``failed``: a list to collect the units that raise ({episode_id, seed, reason}: a scene that cannot be rebuilt,
    say), sorted by (episode, seed), which are then left out; without it the first such error propagates."""
    from ..executor import WorkerLost, reason, run_tasks

    units = [Unit(str(root), e, int(s)) for e in episode_ids for s in seeds]

    def tasks_of(batches):
        if executor == "ray":
            from .ray_runner import ray_tasks

            return ray_tasks(root, batches, conditions, cfg, render_size, depth_weights)
        return run_group, batches, (conditions, cfg, render_size, depth_weights)

    results: list[EpisodeResult] = []
    bad: list[dict] = []
    batches = groups(units, cfg.batch_runs)
    while batches:
        retry: list[list[Unit]] = []
        fn, tasks, args = tasks_of(batches)
        for o in run_tasks(fn, tasks, args, executor=executor, workers=workers, initializer=init_worker):
            group = o.task[0] if isinstance(o.task, tuple) else o.task
            if isinstance(o.error, WorkerLost):
                raise ValueError("a worker process of the benchmark was killed (out of memory, or kill -9); the "
                                 "runs it held are lost: rerun with fewer --workers") from None
            if o.error is not None and len(group) > 1:
                retry.extend([u] for u in group)  # a group with a failing unit: each of its units again, alone
                continue
            if o.error is not None:
                if failed is None:
                    raise o.error
                why = reason(o.error) if executor == "ray" else \
                    f"{type(o.error).__name__}: {' '.join(str(o.error).split())[:600]}"
                bad.extend({"episode_id": u.episode_id, "seed": u.seed, "reason": why} for u in group)
            else:
                results.extend(o.result)
            if progress:
                progress(len(group))
        batches = sorted(retry, key=lambda g: units.index(g[0]))
    order = {c: i for i, c in enumerate(conditions)}
    results.sort(key=lambda r: (order[r.condition], r.episode_id, r.seed))
    if failed is not None:
        failed.extend(sorted(bad, key=lambda f: (f["episode_id"], f["seed"])))
    return results


def steps_per_second(results: list[EpisodeResult]) -> float:
    steps = sum(r.steps for r in results)
    secs = sum(r.seconds for r in results)
    return steps / secs if secs > 0 else float("nan")


def summarise(results: list[EpisodeResult]) -> dict:
    out: dict = {}
    for r in results:
        d = out.setdefault(r.condition.label, {"fraction": [], "distance": [], "success": [], "collided": []})
        d["fraction"].append(r.fraction)
        d["distance"].append(r.distance)
        d["success"].append(float(r.success))
        d["collided"].append(float(r.collided))
    return {k: {m: float(np.mean(v)) for m, v in d.items()} for k, d in out.items()}
