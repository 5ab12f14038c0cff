"""A tiny in-memory source for store tests: deterministic trajectories with JPEG frames."""

from __future__ import annotations

import os
import time

import cv2
import numpy as np

from metricnet_data.core.trajectory import SourceError, Trajectory
from metricnet_data.store.source_files import Source


def jpeg(value: int, w: int = 32, h: int = 24) -> bytes:
    img = np.zeros((h, w, 3), np.uint8)
    img[:, :, 0] = value % 256
    img[: h // 2, :, 1] = (value * 7) % 256
    return cv2.imencode(".jpg", img)[1].tobytes()


def toy_positions(i: int, n: int) -> tuple[np.ndarray, np.ndarray]:
    s = np.arange(n) * (0.2 + 0.05 * (i % 3))
    pos = np.stack([s, 0.5 * np.sin(s / 2.0 + i)], 1)
    d = np.diff(pos, axis=0, append=pos[-1:] + (pos[-1:] - pos[-2:-1]))
    yaw = np.arctan2(d[:, 1], d[:, 0])
    return pos, yaw


def toy_read(src: Source, cfg: dict):
    """Reader used by the store tests. ``params``: i, n, bad, sleep (seconds per source, for kill tests)."""
    p = src.params
    if p.get("sleep"):
        time.sleep(float(p["sleep"]))
    if p.get("bad"):
        raise SourceError(src.key, "corrupt on purpose")
    n = int(p.get("n", 30))
    pos, yaw = toy_positions(int(p["i"]), n)
    images = [jpeg(int(p["i"]) * 100 + k) for k in range(n)]
    if p.get("fail_midway"):
        frames = images

        def gen():
            for k, b in enumerate(frames):
                if k == n // 2:
                    raise SourceError(src.key, "truncated stream")
                yield b
        images = gen()
    yield Trajectory(traj_id=f"traj_{p['i']:03d}", dataset="toy", source=src.key, images=images, position=pos, yaw=yaw,
                     rate_hz=4.0, camera={"model": "pinhole", "width": 32, "height": 24}, robot="toybot",
                     environment="indoor", target_ok=None if not p.get("collide") else np.arange(n) < n - 5)


def toy_sources(n: int = 6, bad: tuple[int, ...] = (), sleep: float = 0.0, **extra) -> list[Source]:
    return [Source(key=f"src/{i:03d}", params={"i": i, "n": 30, "bad": i in bad, "sleep": sleep, **extra}) for i in range(n)]


TOY_CFG = {"labels": {"strides": [1, 2], "horizon": 8, "context": 4, "min_phi": 0.01}, "store": {"sources_per_shard": 2}}


def main() -> None:
    """Used by the kill -9 tests: ``python -m store_fixtures OUT SLEEP [WORKERS [KILL_AT_UNIT]]``. With
    KILL_AT_UNIT the process kills itself (SIGKILL) as it is about to write that unit's record: after the
    unit's shard is durable under its final name, before anything marks the unit done."""
    import signal
    import sys

    from metricnet_data.store import units
    from metricnet_data.store.builder import build_dataset

    out, sleep = sys.argv[1], float(sys.argv[2])
    workers = int(sys.argv[3]) if len(sys.argv) > 3 else 1
    if len(sys.argv) > 4:
        kill_at, real = f"part-{int(sys.argv[4]):05d}.json", units.atomic_write_json

        def write(path, obj, sync_dir=True):
            if os.path.basename(path) == kill_at:
                os.kill(os.getpid(), signal.SIGKILL)
            real(path, obj, sync_dir)

        units.atomic_write_json = write
    r = build_dataset(out, "toy", toy_sources(8, sleep=sleep), toy_read, TOY_CFG, workers=workers)
    os._exit(r.exit_code)


if __name__ == "__main__":
    main()


def relist_shards(root) -> None:
    """Rewrite a dataset's manifest so that it lists its shards' present bytes and sha256: a crafted dataset made
    consistent, as an attacker would make it, so that a test reaches the check behind the hash check."""
    import json
    from pathlib import Path

    from metricnet_data.store.layout import file_sha256

    man = Path(root) / "manifest.json"
    m = json.loads(man.read_text())
    for sh in m["shards"]:
        p = Path(root) / "shards" / sh["file"]
        sh.update(bytes=p.stat().st_size, sha256=file_sha256(p))
    os.chmod(man, 0o644)
    man.write_text(json.dumps(m))
