"""Seeded train/test split by trajectory id.

Each trajectory's split depends only on (seed, dataset, traj_id): adding or removing other trajectories never
moves it, and anyone with the same seed reproduces it exactly.
"""

from __future__ import annotations

import hashlib

SPLIT_RULE = "test iff sha256(f'{seed}:{dataset}:{traj_id}') / 2**64 < test_fraction"


def split_score(traj_id: str, dataset: str, seed: int) -> float:
    h = hashlib.sha256(f"{seed}:{dataset}:{traj_id}".encode()).digest()
    return int.from_bytes(h[:8], "big") / 2.0**64


def assign_split(traj_id: str, dataset: str, seed: int, test_fraction: float) -> str:
    return "test" if split_score(traj_id, dataset, seed) < test_fraction else "train"
