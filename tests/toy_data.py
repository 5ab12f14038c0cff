"""Small in-memory datasets with the loaders' item contract, for tests, smoke runs and the model benchmark.

They yield exactly what ``metricnet_data.training.datasets`` yields (same keys, dtypes and shapes), with labels a
model can learn from the pixels: in :class:`ToyScaleDataset` the image brightness encodes phi; in
:class:`ToyPolicyDataset` the current frame's colour encodes the trajectory's curvature and the goal's brightness
the temporal distance. Everything is generated from ``seed`` (the same items on every access).
"""

from __future__ import annotations

import numpy as np
import torch

from metricnet_data.core.labels import deltas, renormalise_mean_step
from metricnet_data.core.normalization import MinMax, to_unit_range


def _curve(curv: float, speed_var: float, horizon: int) -> np.ndarray:
    """Waypoints of an arc with curvature ``curv`` and a speed ripple, mean step 1."""
    k = np.arange(1, horizon + 1)
    step = 1.0 + speed_var * np.sin(k)
    heading = np.cumsum(np.full(horizon, curv))
    pts = np.cumsum(np.stack([step * np.cos(heading), step * np.sin(heading)], axis=1), axis=0)
    return renormalise_mean_step(pts)[0]


class ToyScaleDataset(torch.utils.data.Dataset):
    def __init__(self, n: int = 256, image_size: int = 64, seed: int = 0, horizon: int = 8,
                 phi_range=(0.05, 0.5), noise: float = 0.3, features: tuple[int, int, int] | None = None):
        rng = np.random.default_rng(seed)
        self.n, self.size, self.horizon, self.seed, self.noise = n, image_size, horizon, seed, noise
        self.feature_shape = features  # (C, h, w): cached-feature samples ("feat") instead of images
        self.phis = rng.uniform(*phi_range, size=n)
        self.lo, self.hi = phi_range
        self.curv = rng.uniform(-0.4, 0.4, size=n)
        self.var = rng.uniform(0.0, 0.3, size=n)

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, i: int) -> dict:
        rng = np.random.default_rng([self.seed, i])
        level = (self.phis[i] - self.lo) / (self.hi - self.lo) * 3.0 - 1.5  # brightness <-> phi
        if self.feature_shape is not None:
            f = level + self.noise * rng.standard_normal(self.feature_shape)
            x = {"feat": torch.from_numpy(f.astype(np.float16))}
        else:
            x = {"image": torch.from_numpy(
                (level + self.noise * rng.standard_normal((3, self.size, self.size))).astype(np.float32))}
        return {
            **x,
            "waypoints": torch.from_numpy(_curve(self.curv[i], self.var[i], self.horizon).astype(np.float32)),
            "phi": torch.tensor(self.phis[i], dtype=torch.float32),
            "stride": torch.tensor(1),
            "dataset_index": torch.tensor(0),
        }


class ToyPolicyDataset(torch.utils.data.Dataset):
    def __init__(self, n: int = 256, image_size: int = 32, context: int = 4, seed: int = 0, horizon: int = 8,
                 max_goal_dist: int = 20, noise: float = 0.3, features: tuple[int, int, int] | None = None):
        rng = np.random.default_rng(seed)
        self.n, self.size, self.context, self.horizon, self.seed = n, image_size, context, horizon, seed
        self.feature_shape = features  # (C, h, w): cached-feature samples ("obs_feat", "goal_feat")
        self.noise, self.max_goal_dist = noise, max_goal_dist
        self.curv = rng.uniform(-0.4, 0.4, size=n)
        self.distance = rng.integers(0, max_goal_dist + 1, size=n)
        self.waypoints = np.stack([_curve(c, 0.1, horizon) for c in self.curv])
        d = deltas(self.waypoints)
        self.action_stats = MinMax.of(d)
        self.actions = to_unit_range(d, self.action_stats)
        self.phis = rng.uniform(0.1, 0.4, size=n)

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, i: int) -> dict:
        rng = np.random.default_rng([self.seed, i])
        S, C = self.size, self.context
        c = self.curv[i] / 0.4  # in [-1, 1]
        obs = self.noise * rng.standard_normal((3 * C, S, S))
        obs[-3] += 1.5 * c  # the current frame's red channel encodes the curvature
        goal = self.noise * rng.standard_normal((3, S, S)) + (self.distance[i] / self.max_goal_dist * 3.0 - 1.5)
        dist = int(self.distance[i])
        if self.feature_shape is not None:
            Cf, h, w = self.feature_shape
            of = self.noise * rng.standard_normal((C, Cf, h, w))
            of[-1, 0] += 1.5 * c
            gf = self.noise * rng.standard_normal((Cf, h, w)) + (self.distance[i] / self.max_goal_dist * 3.0 - 1.5)
            x = {"obs_feat": torch.from_numpy(of.astype(np.float16)), "goal_feat": torch.from_numpy(gf.astype(np.float16))}
        else:
            x = {"obs": torch.from_numpy(obs.astype(np.float32)), "goal": torch.from_numpy(goal.astype(np.float32))}
        return {
            **x,
            "actions": torch.from_numpy(self.actions[i].astype(np.float32)),
            "waypoints": torch.from_numpy(self.waypoints[i].astype(np.float32)),
            "distance": torch.tensor(dist, dtype=torch.int64),
            "action_mask": torch.tensor(1.0, dtype=torch.float32),
            "phi": torch.tensor(self.phis[i], dtype=torch.float32),
        }
