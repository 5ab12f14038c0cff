"""MetricNav: metric-scale guidance of a diffusion/flow navigation policy (``specs/method.md``).

Pipeline on the current frame: metric depth (the renderer's depth, or Depth-Anything-V2 metric from local
weights) -> back projection through the episode's real camera model -> RANSAC ground plane -> obstacle points
below 3 m -> a smoothed, truncated signed distance field on a 0.04 m grid over x 0..8 m, y -3..3 m (positive in
free space, negative inside obstacles) -> differentiable collision cost (bilinear ``grid_sample``) over every
waypoint and its left/right boundary points, plus a goal cost 1 - cos(waypoint N, goal direction). The goal
direction comes from K samples by spherical k-means; guidance runs in the last denoising steps through the
policy's ``guidance`` callback; the final sample maximises gamma * goal score + (1 - gamma) * collision score.
``variant="metricnav-no-goal"`` drops the goal terms (an ablation; it is *not* NaviDiffusor).

NaviDiffusor (Zeng et al., ICRA 2025), the paper's third baseline, is at the end of this module
(``NaviDiffusorConfig``, ``navidiffusor_cost_map``, ``make_navidiffusor_guidance``): an unmodified NoMaD sampled
once, guided away from obstacles from denoising timestep k <= 6 on, with its own obstacle-only cost map and a
fixed scale of 0.4 inside the cost (not MetricNet). See ``docs/benchmark.md``.

Every function below works on robot-frame coordinates: x forward, y left, z up (metres, z = 0 on the floor).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import torch
import torch.nn.functional as F
from scipy import ndimage


@dataclass(frozen=True)
class MetricNavConfig:
    num_samples: int = 40  # K
    clusters: int = 3  # spherical k-means k
    goal_waypoint: int = 5  # 0-based index of waypoint N (the spec's and the released code's 5; --goal-waypoint)
    alpha: float = 0.5  # goal cost weight
    beta: float = 0.01  # collision cost weight
    mu: float = 0.1  # guidance step size
    gamma: float = 0.5  # final choice: goal vs collision score
    guided_steps: int = 2  # guidance in the last steps only (k < 2)
    boundary: float = 0.15  # +- metres along the path normal for the left/right boundary points
    resolution: float = 0.04
    x_range: tuple[float, float] = (0.0, 8.0)
    y_range: tuple[float, float] = (-3.0, 3.0)
    ransac_threshold: float = 0.2
    ransac_iterations: int = 100
    max_obstacle_height: float = 3.0
    truncation: float = 1.0  # metres: the SDF saturates beyond this distance from an obstacle
    smoothing: float = 1.5  # Gaussian sigma in cells
    max_depth: float = 20.0
    variant: str = "metricnav"  # or "metricnav-no-goal": collision guidance only, choice by collision score


# ---------------------------------------------------------------------------------------------------------
# Point cloud and ground plane


@dataclass
class Plane:
    normal: np.ndarray  # unit, pointing up (n_z > 0)
    offset: float  # n . p + offset = 0 on the plane

    def distance(self, points: np.ndarray) -> np.ndarray:
        return points @ self.normal + self.offset


def fit_ground_plane(
    points: np.ndarray,
    threshold: float = 0.2,
    iterations: int = 100,
    seed: int = 0,
    max_tilt_deg: float = 30.0,
) -> tuple[Plane | None, np.ndarray]:
    """RANSAC plane among roughly horizontal candidates; returns (plane, inlier mask).

    Only planes within ``max_tilt_deg`` of horizontal are considered, so a large wall cannot win. Among
    candidates with similar support the lower one is preferred (ties broken by inlier count). Returns
    ``(None, all False)`` when no horizontal plane exists.
    """
    pts = np.asarray(points, dtype=np.float64)
    n = len(pts)
    none = np.zeros(n, dtype=bool)
    if n < 3:
        return None, none
    rng = np.random.default_rng(seed)
    cos_tilt = math.cos(math.radians(max_tilt_deg))
    idx = rng.integers(0, n, size=(iterations, 3))
    a, b, c = pts[idx[:, 0]], pts[idx[:, 1]], pts[idx[:, 2]]
    cross = np.cross(b - a, c - a)  # the candidate planes through three points each, in draw order
    normals, offsets = [], []
    for m in range(len(idx)):
        ln = float(np.linalg.norm(cross[m]))
        if ln < 1e-9:
            continue
        nrm = cross[m] / ln
        if nrm[2] < 0:
            nrm = -nrm
        if nrm[2] < cos_tilt:
            continue
        normals.append(nrm)
        offsets.append(-float(nrm @ a[m]))
    if not normals:
        return None, none
    counts = _support(pts, np.stack(normals, axis=1), np.asarray(offsets), threshold)
    first = int(np.argmax(counts))  # the first candidate with the most inliers
    if counts[first] <= 0:
        return None, none
    best = Plane(normals[first], offsets[first])
    # refine by least squares on the inliers (z = a x + b y + c)
    inl = np.abs(best.distance(pts)) < threshold
    if inl.sum() >= 3:
        A = np.c_[pts[inl, 0], pts[inl, 1], np.ones(int(inl.sum()))]
        coef, *_ = np.linalg.lstsq(A, pts[inl, 2], rcond=None)
        nrm = np.array([-coef[0], -coef[1], 1.0])
        ln = float(np.linalg.norm(nrm))
        if nrm[2] / ln >= cos_tilt:
            best = Plane(nrm / ln, -coef[2] / ln)
            inl = np.abs(best.distance(pts)) < threshold
    return best, inl


_SUPPORT_CELLS = 1 << 21  # point-plane distances held at once by the support count (16 MB of float64)


def _support(pts: np.ndarray, normals: np.ndarray, offsets: np.ndarray, threshold: float) -> np.ndarray:
    """Inlier count (M,) of each candidate plane (normals (3, M), offsets (M,)) among pts (N, 3): one matrix
    product per block of points instead of one pass over the points per candidate."""
    counts = np.zeros(normals.shape[1], dtype=np.int64)
    rows = max(1, _SUPPORT_CELLS // normals.shape[1])
    for lo in range(0, len(pts), rows):
        d = pts[lo:lo + rows] @ normals
        d += offsets
        np.abs(d, out=d)
        counts += (d < threshold).sum(axis=0)
    return counts


def obstacle_points(points: np.ndarray, cfg: MetricNavConfig, seed: int = 0) -> np.ndarray:
    """Points that are neither ground (RANSAC inliers) nor above ``max_obstacle_height``: (M, 2) x, y."""
    pts = np.asarray(points, dtype=np.float64)
    pts = pts[np.isfinite(pts).all(axis=1)]
    if len(pts) == 0:
        return np.zeros((0, 2))
    plane, inl = fit_ground_plane(pts, cfg.ransac_threshold, cfg.ransac_iterations, seed)
    h = plane.distance(pts) if plane is not None else pts[:, 2]
    keep = (~inl) & (h < cfg.max_obstacle_height) & (h > -cfg.ransac_threshold)
    return pts[keep, :2]


# ---------------------------------------------------------------------------------------------------------
# Cost map


@dataclass
class CostMap:
    """Signed distance (metres) on a grid: rows along robot x, columns along robot y (cell centres)."""

    sdf: np.ndarray  # (Nx, Ny) float32, > 0 free, < 0 inside obstacles
    x0: float
    y0: float
    resolution: float
    _tensor: torch.Tensor | None = field(default=None, repr=False)

    @property
    def shape(self) -> tuple[int, int]:
        return self.sdf.shape

    def tensor(self) -> torch.Tensor:
        if self._tensor is None:
            self._tensor = torch.from_numpy(np.ascontiguousarray(self.sdf, dtype=np.float32))[None, None]
        return self._tensor

    def cell(self, x: float, y: float) -> tuple[int, int]:
        return int(round((x - self.x0) / self.resolution)), int(round((y - self.y0) / self.resolution))

    @property
    def geometry(self) -> tuple:
        """What a lookup's arithmetic depends on besides the values: origin, cell size, shape."""
        return (self.x0, self.y0, self.resolution) + tuple(self.shape)

    def sample(self, xy: torch.Tensor) -> torch.Tensor:
        """Bilinear SDF at metric points xy (..., 2) (differentiable); border values outside the map."""
        return sample_maps([self], xy[None])[0]


_STACKED: list = []  # [(the maps, their tensors stacked)]: the maps of the runs guided at the last steps


def _stacked(maps: list[CostMap]) -> torch.Tensor:
    """(G, 1, Nx, Ny): the maps' tensors in one batch, kept while the same maps are asked for (every guided
    denoising step of one batched sampling asks for the same ones)."""
    if len(maps) == 1:
        return maps[0].tensor()
    if _STACKED and len(_STACKED[0][0]) == len(maps) and all(a is b for a, b in zip(_STACKED[0][0], maps)):
        return _STACKED[0][1]
    out = torch.cat([m.tensor() for m in maps])
    _STACKED[:] = [(list(maps), out)]
    return out


def sample_maps(maps: list[CostMap], xy: torch.Tensor) -> torch.Tensor:
    """``CostMap.sample`` for G maps of one geometry at once: xy (G, ..., 2), map g read at xy[g]; one
    ``grid_sample`` call (bilinear, border values outside the map, differentiable in xy)."""
    geo = maps[0].geometry
    if any(m.geometry != geo for m in maps[1:]):
        raise ValueError("sample_maps: the maps differ in origin, cell size or shape")
    if xy.shape[0] != len(maps):
        raise ValueError(f"sample_maps: {len(maps)} maps for {xy.shape[0]} point sets")
    x0, y0, res, nx, ny = geo
    shp = xy.shape[:-1]
    flat = xy.reshape(len(maps), -1, 1, 2).to(torch.float32)
    # grid_sample's (u, v) index (width = columns = y, height = rows = x) in [-1, 1], align_corners=True
    u = (flat[..., 1] - y0) / (res * max(ny - 1, 1)) * 2.0 - 1.0
    v = (flat[..., 0] - x0) / (res * max(nx - 1, 1)) * 2.0 - 1.0
    grid = torch.stack([u, v], dim=-1)
    out = F.grid_sample(_stacked(maps), grid, mode="bilinear", padding_mode="border", align_corners=True)
    return out.reshape(shp)


def cost_map_from_obstacles(obstacles_xy: np.ndarray, cfg: MetricNavConfig) -> CostMap:
    """Rasterise obstacle points and build a smoothed, truncated SDF (free > 0, obstacle < 0)."""
    res = cfg.resolution
    x0, x1 = cfg.x_range
    y0, y1 = cfg.y_range
    nx = int(round((x1 - x0) / res)) + 1
    ny = int(round((y1 - y0) / res)) + 1
    occ = np.zeros((nx, ny), dtype=bool)
    pts = np.asarray(obstacles_xy, dtype=np.float64).reshape(-1, 2)
    if len(pts):
        i = np.round((pts[:, 0] - x0) / res).astype(np.int64)
        j = np.round((pts[:, 1] - y0) / res).astype(np.int64)
        ok = (i >= 0) & (i < nx) & (j >= 0) & (j < ny)
        occ[i[ok], j[ok]] = True
    if occ.any():
        outside = ndimage.distance_transform_edt(~occ) * res
        inside = ndimage.distance_transform_edt(occ) * res
        # half a cell either side of the boundary so the zero crossing sits on the obstacle's edge
        sdf = np.where(occ, -(inside - 0.5 * res), outside - 0.5 * res)
    else:
        sdf = np.full((nx, ny), cfg.truncation, dtype=np.float64)
    sdf = np.clip(sdf, -cfg.truncation, cfg.truncation)
    if cfg.smoothing > 0:
        sdf = ndimage.gaussian_filter(sdf, cfg.smoothing, mode="nearest")
        # smoothing must not flip any cell's sign: occupied cells stay negative, free cells positive
        eps = 0.05 * res
        sdf = np.where(occ, np.minimum(sdf, -eps), np.maximum(sdf, eps))
    return CostMap(sdf.astype(np.float32), x0, y0, res)


def cost_map_from_points(points_robot: np.ndarray, cfg: MetricNavConfig, seed: int = 0) -> CostMap:
    return cost_map_from_obstacles(obstacle_points(points_robot, cfg, seed), cfg)


# ---------------------------------------------------------------------------------------------------------
# Costs on metric waypoints (torch, differentiable)


def boundary_points(wp: torch.Tensor, half_width: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Left and right points at +-half_width along the path normal of each waypoint (..., H, 2)."""
    origin = torch.zeros_like(wp[..., :1, :])
    full = torch.cat([origin, wp], dim=-2)
    tangent = full[..., 1:, :] - full[..., :-1, :]
    tangent = tangent / (tangent.norm(dim=-1, keepdim=True) + 1e-6)
    normal = torch.stack([-tangent[..., 1], tangent[..., 0]], dim=-1)  # left of the heading
    return wp + half_width * normal, wp - half_width * normal


def _summed_cost(maps: list[CostMap], wp: torch.Tensor, half_width: float, middle: bool) -> torch.Tensor:
    """(G K,): the maps' values summed over every waypoint of wp (G K, H, 2) and its left/right boundary points,
    rows g K .. (g + 1) K - 1 read on map g; the three point sets stacked [wp, left, right] or (``middle``)
    [left, wp, right]."""
    G = len(maps)
    H = wp.shape[-2]
    left, right = boundary_points(wp, half_width)
    pts = torch.stack([left, wp, right] if middle else [wp, left, right], dim=1)  # (G K, 3, H, 2)
    return sample_maps(maps, pts.reshape(G, -1, 2)).reshape(-1, 3, H).sum(dim=(1, 2))


def collision_cost(wp: torch.Tensor, cmap: CostMap, cfg: MetricNavConfig) -> torch.Tensor:
    """F_coll (K,): sum over waypoints and boundary points of the cost -SDF (high near and in obstacles)."""
    return -_summed_cost([cmap], wp, cfg.boundary, middle=False)


def goal_cost(wp: torch.Tensor, goal_dir: torch.Tensor, cfg: MetricNavConfig) -> torch.Tensor:
    """F_goal (K,) = 1 - cos(waypoint N, goal direction): waypoints (K, H, 2), one direction (2,) or one a row
    (K, 2)."""
    v = wp[:, cfg.goal_waypoint]
    g = goal_dir.to(v.dtype).reshape(-1, 2)
    cos = (v * g).sum(-1) / (v.norm(dim=-1) * g.norm(dim=-1) + 1e-6)
    return 1.0 - cos


# ---------------------------------------------------------------------------------------------------------
# Goal direction: spherical k-means on the directions of waypoint N


def spherical_kmeans(
    directions: np.ndarray, k: int = 3, iterations: int = 20, seed: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """Cluster unit vectors by cosine similarity; returns (centres (k, D), labels (N,)).

    Deterministic: farthest-point initialisation starting at the sample nearest the mean direction (the seed
    only breaks exact ties).
    """
    x = np.asarray(directions, dtype=np.float64)
    x = x / np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-12)
    n = len(x)
    k = max(1, min(k, n))
    mean = x.mean(axis=0)
    first = int(np.argmax(x @ mean)) if np.linalg.norm(mean) > 1e-9 else int(np.random.default_rng(seed).integers(n))
    centres = [x[first]]
    for _ in range(1, k):
        sim = np.max(np.stack([x @ c for c in centres]), axis=0)
        centres.append(x[int(np.argmin(sim))])
    c = np.stack(centres)
    labels = np.zeros(n, dtype=np.int64)
    for _ in range(iterations):
        new = np.argmax(x @ c.T, axis=1)
        for j in range(k):
            m = x[new == j]
            if len(m):
                s = m.sum(axis=0)
                ln = np.linalg.norm(s)
                if ln > 1e-12:
                    c[j] = s / ln
        if np.array_equal(new, labels) and _ > 0:
            break
        labels = new
    labels = np.argmax(x @ c.T, axis=1)
    return c, labels


def goal_direction(waypoints: np.ndarray, cfg: MetricNavConfig, seed: int = 0) -> np.ndarray:
    """Unit direction (2,) of the member closest to the centre of the largest cluster of waypoint-N headings."""
    v = np.asarray(waypoints, dtype=np.float64)[:, cfg.goal_waypoint]
    norms = np.linalg.norm(v, axis=1)
    ok = norms > 1e-9
    if not ok.any():
        return np.array([1.0, 0.0])
    d = v[ok] / norms[ok, None]
    centres, labels = spherical_kmeans(d, cfg.clusters, seed=seed)
    counts = np.bincount(labels, minlength=len(centres))
    big = int(np.argmax(counts))
    members = np.flatnonzero(labels == big)
    best = members[int(np.argmax(d[members] @ centres[big]))]
    return d[best]


# ---------------------------------------------------------------------------------------------------------
# Guidance callback and final selection


class BatchGuidance:
    """A guidance callback, ``guidance(waypoints (K, 8, 2), step_index, num_steps)`` (``models.io.handles``),
    whose calls for several runs at one denoising step can be made at once: ``guide_batch(guidances, waypoints,
    step_index, num_steps)``, one autograd graph over the runs that share the settings and the number of samples,
    each run keeping its own cost map and parameters. A run's correction is the one its own call gives it (the
    same arithmetic row by row). ``models.nomad.model.NoMaD`` calls ``guide_batch`` once per class a step."""

    def __call__(self, wp: torch.Tensor, step_index: int, num_steps: int) -> torch.Tensor | None:
        return self.guide_batch([self], [wp], step_index, num_steps)[0]

    def active(self, step_index: int, num_steps: int) -> bool:
        raise NotImplementedError

    def group_key(self, wp: torch.Tensor) -> tuple:
        """Runs with equal keys are guided in one graph."""
        raise NotImplementedError

    @classmethod
    def _guide_group(cls, guidances: list, wp: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    @classmethod
    def guide_batch(cls, guidances: list, wps: list, step_index: int, num_steps: int) -> list:
        """One correction (K_r, H, 2) or None a run: ``guidances[r]`` on ``wps[r]`` at this step."""
        out: list = [None] * len(guidances)
        groups: dict = {}
        for r, (g, wp) in enumerate(zip(guidances, wps)):
            if g.active(step_index, num_steps):
                groups.setdefault(g.group_key(wp), []).append(r)
        for rs in groups.values():
            with torch.enable_grad():
                # on the CPU, where the cost maps are, whatever device the policy samples on
                wp = torch.stack([wps[r].detach().to("cpu", torch.float32) for r in rs])  # (G, K, H, 2)
                corr = type(guidances[rs[0]])._guide_group([guidances[r] for r in rs], wp)
            for r, c in zip(rs, corr):
                out[r] = c.to(wps[r].device, wps[r].dtype)
        return out


class MetricNavGuidance(BatchGuidance):
    """MetricNav's guidance (``make_guidance``): one run's cost map, goal direction, scale phi and settings."""

    def __init__(self, cmap: CostMap, goal_dir: np.ndarray | None, phi: float, cfg: MetricNavConfig):
        self.cmap, self.cfg = cmap, cfg
        self.goal = None if goal_dir is None else torch.as_tensor(np.asarray(goal_dir, dtype=np.float32))
        # "metricnav-no-goal": no goal term
        self.use_goal = self.goal is not None and cfg.variant == "metricnav" and cfg.alpha > 0
        self.phi = max(float(phi), 1e-6)

    def active(self, step_index: int, num_steps: int) -> bool:
        return step_index >= num_steps - self.cfg.guided_steps

    def group_key(self, wp: torch.Tensor) -> tuple:
        return (self.cfg, self.use_goal, tuple(wp.shape), self.cmap.geometry)

    @classmethod
    def _guide_group(cls, guidances: list, wp: torch.Tensor) -> torch.Tensor:
        g0 = guidances[0]
        cfg = g0.cfg
        G, K, H = wp.shape[:3]
        phi = torch.tensor([g.phi for g in guidances], dtype=torch.float32).repeat_interleave(K)[:, None, None]
        metric = (wp.reshape(G * K, H, 2) * phi).clone().requires_grad_(True)  # every run's rows, one leaf
        total = cfg.beta * (-_summed_cost([g.cmap for g in guidances], metric, cfg.boundary, middle=False)).sum()
        if g0.use_goal:
            goal = torch.stack([g.goal for g in guidances]).repeat_interleave(K, dim=0)  # (G K, 2)
            total = total + cfg.alpha * goal_cost(metric, goal, cfg).sum()
        (grad,) = torch.autograd.grad(total, metric)
        return (cfg.mu * grad / phi).reshape(G, K, H, 2)


def make_guidance(cmap: CostMap, goal_dir: np.ndarray | None, phi: float, cfg: MetricNavConfig) -> MetricNavGuidance:
    """The ``guidance(waypoints (K, 8, 2) normalised, step_index, num_steps)`` callback of a policy.

    In the last ``cfg.guided_steps`` steps (None before) it takes the gradient step of the paper on the metric
    (unnormalised) waypoints ``A = phi * A~``: ``A <- A - mu * grad_A(alpha F_goal + beta F_coll)``, and returns
    it in the policy's normalised units, ``mu * grad_A / phi``, which the policy subtracts from its clean estimate
    (``models.io.handles`` convention: the returned tensor is subtracted). Several runs' callbacks are evaluated
    in one graph by ``MetricNavGuidance.guide_batch``.
    """
    return MetricNavGuidance(cmap, goal_dir, phi, cfg)


def _minmax(x: np.ndarray) -> np.ndarray:
    lo, hi = float(np.min(x)), float(np.max(x))
    if hi - lo < 1e-12:
        return np.zeros_like(x)
    return (x - lo) / (hi - lo)


def select(
    metric_wp: np.ndarray, cmap: CostMap, goal_dir: np.ndarray | None, cfg: MetricNavConfig
) -> tuple[int, dict]:
    """Index of the sample with the best gamma * goal score + (1 - gamma) * collision score (min-max normed)."""
    wp = torch.as_tensor(np.asarray(metric_wp, dtype=np.float32))
    with torch.no_grad():
        coll_score = (-collision_cost(wp, cmap, cfg)).numpy().astype(np.float64)
        if goal_dir is not None and cfg.variant == "metricnav":
            goal_score = (1.0 - goal_cost(wp, torch.as_tensor(goal_dir, dtype=torch.float32), cfg)).numpy()
            total = cfg.gamma * _minmax(goal_score.astype(np.float64)) + (1 - cfg.gamma) * _minmax(coll_score)
        else:
            goal_score = np.zeros(len(wp))
            total = _minmax(coll_score)
    best = int(np.argmax(total))
    return best, {"goal_score": goal_score, "collision_score": coll_score, "total": total}


# ---------------------------------------------------------------------------------------------------------
# Depth -> robot-frame points


_RAYS: dict = {}  # (camera geometry, image size, stride) -> the sampled pixels' rays; a few cameras at most


def _pixel_rays(camera, h: int, w: int, stride: int) -> tuple[np.ndarray, np.ndarray]:
    """Unit camera-frame rays (P, 3) and their valid mask (P,) of the pixels ``points_from_depth`` samples
    (rows 0, stride, ..; columns likewise; row-major), computed once per camera geometry."""
    key = (camera.model, camera.width, camera.height, camera.fx, camera.fy, camera.cx, camera.cy, camera.xi,
           camera.alpha, camera.max_fov_deg, h, w, stride)
    hit = _RAYS.get(key)
    if hit is None:
        vs, us = np.mgrid[0:h:stride, 0:w:stride]
        rays, valid = camera.rays_at(us.reshape(-1).astype(np.float64), vs.reshape(-1).astype(np.float64))
        if len(_RAYS) >= 4:
            _RAYS.clear()
        hit = _RAYS[key] = (rays, valid)
    return hit


def points_from_depth(
    depth: np.ndarray, camera, stride: int = 1, max_depth: float = 20.0, kind: str = "range"
) -> np.ndarray:
    """Back-project a depth image through the camera model into robot-frame points (N, 3), z up from the floor.

    Uses ``sim.camera.Camera``: its rays (``rays_at``: pixel centres at integer coordinates, fisheye models
    exact; computed once per camera geometry and image size) times the depth, as ``unproject`` does, then
    ``camera_to_robot`` (mounting height and pitch). ``kind`` is ``"range"`` (the renderer's depth: distance
    along the ray) or ``"z"`` (z-depth, e.g. a pinhole-trained depth network's output).
    """
    if kind not in ("range", "z"):
        raise ValueError(f"depth kind must be 'range' or 'z', got {kind!r}")
    d = np.asarray(depth, dtype=np.float64)
    h, w = d.shape[:2]
    dd = d[0:h:stride, 0:w:stride].reshape(-1)
    rays, valid = _pixel_rays(camera, h, w, stride)
    with np.errstate(invalid="ignore"):
        ok = np.isfinite(dd) & (dd > 0) & (dd < max_depth) & valid
    if kind == "z":
        ok &= rays[:, 2] > 0
    if not ok.any():
        return np.zeros((0, 3))
    r, dep = rays[ok], dd[ok]
    pc = r * (dep if kind == "range" else dep / r[:, 2])[:, None]
    pc = pc[np.isfinite(pc).all(axis=1)]
    return np.asarray(camera.camera_to_robot(pc), dtype=np.float64)


# ---------------------------------------------------------------------------------------------------------
# NaviDiffusor (the baseline as its authors released it, adapted to this project's guidance callback)


@dataclass(frozen=True)
class NaviDiffusorConfig:
    """NaviDiffusor's deployment settings (its released navigation script and cost-map configuration)."""

    num_samples: int = 1  # one trajectory, no selection
    from_timestep: int = 6  # guidance on every denoising step whose timestep k <= 6 (k counts down to 0)
    scale: float = 0.4  # fixed metres per normalised unit inside the cost (not MetricNet)
    weight: float = 0.003  # collision-cost weight (the gradient is taken on weight * summed cost)
    robot_width: float = 0.6  # left/right points at +-robot_width / 2 along the path normal
    resolution: float = 0.04
    x_range: tuple[float, float] = (0.0, 8.0)
    y_range: tuple[float, float] = (-3.0, 3.0)
    sigma_expand: float = 3.0  # cells: obstacle dilation (Gaussian) before thresholding
    obstacle_threshold: float = 0.01
    sigma_smooth: float = 3.0  # cells: smoothing of the final cost
    ransac_threshold: float = 0.2
    ransac_iterations: int = 100
    max_obstacle_height: float = 3.0
    max_depth: float = 20.0

    def guided(self, step_index: int, num_steps: int) -> bool:
        """Whether denoising step ``step_index`` (0 = noisiest) of ``num_steps`` is guided: timestep k <= 6."""
        return (num_steps - 1 - int(step_index)) <= self.from_timestep


def navidiffusor_cost_map(points_robot: np.ndarray, cfg: NaviDiffusorConfig, seed: int = 0) -> CostMap:
    """NaviDiffusor's obstacle-only cost on the MetricNav grid (``CostMap.sdf`` holds the *cost* here).

    Cells near obstacle points (Gaussian dilation, then a threshold) are obstacles; the cost is 0 in free space and ``log(d + e)`` inside obstacles, d the distance in cells to the nearest free cell,
    then Gaussian-smoothed: unlike MetricNav's signed field it has no gradient in open free space, only near and
    inside obstacles (the difference the paper points out).
    """
    pts = np.asarray(points_robot, dtype=np.float64)
    pts = pts[np.isfinite(pts).all(axis=1)] if len(pts) else np.zeros((0, 3))
    res = cfg.resolution
    x0, x1 = cfg.x_range
    y0, y1 = cfg.y_range
    nx = int(round((x1 - x0) / res)) + 1
    ny = int(round((y1 - y0) / res)) + 1

    def raster(xy: np.ndarray) -> np.ndarray:
        grid = np.zeros((nx, ny), dtype=np.float64)
        if len(xy):
            i = np.round((xy[:, 0] - x0) / res).astype(np.int64)
            j = np.round((xy[:, 1] - y0) / res).astype(np.int64)
            ok = (i >= 0) & (i < nx) & (j >= 0) & (j < ny)
            grid[i[ok], j[ok]] = 1.0
        return grid

    obstacles = obstacle_points(pts, cfg, seed) if len(pts) else np.zeros((0, 2))
    blocked = ndimage.gaussian_filter(raster(obstacles), cfg.sigma_expand) > cfg.obstacle_threshold
    d = ndimage.distance_transform_edt(blocked)
    cost = np.where(d > 0, np.log(d + math.e), 0.0)
    cost = ndimage.gaussian_filter(cost, cfg.sigma_smooth)
    return CostMap(cost.astype(np.float32), x0, y0, res)


def navidiffusor_cost(wp_metric: torch.Tensor, cmap: CostMap, cfg: NaviDiffusorConfig) -> torch.Tensor:
    """(K,) weight * summed cost over every waypoint and its left/right points (+-robot_width / 2)."""
    return cfg.weight * _summed_cost([cmap], wp_metric, cfg.robot_width / 2.0, middle=True)


class NaviDiffusorGuidance(BatchGuidance):
    """NaviDiffusor's guidance (``make_navidiffusor_guidance``): one run's cost map and settings."""

    def __init__(self, cmap: CostMap, cfg: NaviDiffusorConfig):
        self.cmap, self.cfg = cmap, cfg

    def active(self, step_index: int, num_steps: int) -> bool:
        return self.cfg.guided(step_index, num_steps)

    def group_key(self, wp: torch.Tensor) -> tuple:
        return (self.cfg, tuple(wp.shape), self.cmap.geometry)

    @classmethod
    def _guide_group(cls, guidances: list, wp: torch.Tensor) -> torch.Tensor:
        cfg = guidances[0].cfg
        G, K, H = wp.shape[:3]
        x = wp.reshape(G * K, H, 2).clone().requires_grad_(True)  # every run's rows, one leaf
        total = (cfg.weight * _summed_cost([g.cmap for g in guidances], x * cfg.scale, cfg.robot_width / 2.0,
                                           middle=True)).sum()
        (grad,) = torch.autograd.grad(total, x)
        ramp = torch.linspace(0.0, 1.0, H, dtype=grad.dtype)[None, :, None]
        return (ramp * grad).reshape(G, K, H, 2)


def make_navidiffusor_guidance(cmap: CostMap, cfg: NaviDiffusorConfig) -> NaviDiffusorGuidance:
    """NaviDiffusor's ``guidance(waypoints, step_index, num_steps)`` callback.

    On the steps with timestep k <= ``from_timestep`` it returns the gradient of ``navidiffusor_cost`` on the
    waypoints at the fixed scale, ``d cost(scale * A~) / d A~``, ramped along the horizon by linspace(0, 1, H) as
    the released code does (the first waypoint is not moved, the last the most). The released code subtracts it
    from the noisy action deltas; our policies take the correction on the clean waypoint estimate
    (``models.io.handles``), the one adaptation. Several runs' callbacks are evaluated in one graph by
    ``NaviDiffusorGuidance.guide_batch``.
    """
    return NaviDiffusorGuidance(cmap, cfg)
