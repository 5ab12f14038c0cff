"""Seeded train/test split by *group*: a synthetic scene, or a real recording (all pieces of one source file).

No group is ever on both sides, so a test figure is always measured on scenes / recordings the model never saw.
A group's split depends only on (seed, dataset, group): adding or removing other groups never moves it, and
anyone with the same seed reproduces it exactly. One exception keeps small datasets usable: when a dataset has
at least two groups, a positive test fraction and no group falls under it, its lowest-scoring group is put in
test (so a test split is never silently empty), and one group always stays in train; a dataset of one group is
all train (the loaders say there is no test split).
"""

from __future__ import annotations

import hashlib
from typing import Iterable, Mapping

SPLIT_RULE = ("per group (a scene or a recording: the trajectory attribute 'group', else its 'source'): test iff "
              "sha256(f'{seed}:{dataset}:{group}') / 2**64 < test_fraction; a dataset with >= 2 groups keeps at least "
              "one group on each side (lowest score to test, highest to train); a single group is train")


def split_score(group: str, dataset: str, seed: int) -> float:
    h = hashlib.sha256(f"{seed}:{dataset}:{group}".encode()).digest()
    return int.from_bytes(h[:8], "big") / 2.0**64


def assign_split(group: str, dataset: str, seed: int, test_fraction: float) -> str:
    """The split of one group, by its score alone (see :func:`assign_group_splits` for the small-data rule)."""
    return "test" if split_score(group, dataset, seed) < test_fraction else "train"


def assign_group_splits(groups: Iterable[tuple[str, str]], seed: int, test_fraction: float,
                        fixed: Mapping[tuple[str, str], str] | None = None) -> dict[tuple[str, str], str]:
    """{(dataset, group): 'train' | 'test'} for every (dataset, group); ``fixed`` splits (from the source) win."""
    fixed = dict(fixed or {})
    if not 0.0 <= float(test_fraction) < 1.0:
        raise ValueError(f"test_fraction must be in [0, 1), got {test_fraction}")
    by_ds: dict[str, list[str]] = {}
    for ds, g in sorted(set(groups)):
        by_ds.setdefault(ds, []).append(g)
    out: dict[tuple[str, str], str] = {}
    for ds, gs in by_ds.items():
        free = [g for g in gs if (ds, g) not in fixed]
        for g in gs:
            out[(ds, g)] = fixed.get((ds, g)) or assign_split(g, ds, seed, test_fraction)
        if test_fraction > 0 and len(free) >= 2 and len(free) == len(gs):  # this dataset's splits are all drawn
            if not any(out[(ds, g)] == "test" for g in free):
                out[(ds, min(free, key=lambda g: (split_score(g, ds, seed), g)))] = "test"
            if all(out[(ds, g)] == "test" for g in free):  # and never all test: keep the highest-scoring in train
                out[(ds, max(free, key=lambda g: (split_score(g, ds, seed), g)))] = "train"
        elif len(gs) == 1 and not fixed.get((ds, gs[0])):
            out[(ds, gs[0])] = "train"  # one group cannot be split: train (the loaders say there is no test)
    return out
