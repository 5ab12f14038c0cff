"""Camera models for the simulator: pinhole, equidistant fisheye and double sphere.

Conventions (every part of ``sim/`` and the evaluation follow them):

* **Camera frame** (``rays``, ``project``, ``unproject``): OpenCV optical frame, x right, y down, z along the
  optical axis. Pixel (u, v) = (column, row); pixel centres are at integer coordinates (u = 0 is the centre of the
  first column).
* **Robot frame**: x forward, y left, z up, origin on the floor under the robot centre. The camera sits at
  (0, 0, ``height_m``) and looks along robot +x; ``pitch`` rotates it about robot +y, positive tilts the optical
  axis down. ``robot_from_camera()`` is the rotation taking camera-frame vectors to robot-frame vectors and
  ``camera_to_robot(points)`` the full transform (adds the height).
* **Depth**: *range*, the Euclidean distance from the camera centre along the ray, in metres, for every model
  (so depth x ray = the 3-D point). 0 marks "no measurement" (pixel outside the field of view or no surface hit).
  ``range_to_zdepth`` converts to z-depth for pinhole consumers.
* **Field of view**: rays more than ``max_fov_deg / 2`` away from the optical axis are invalid (default 180 deg,
  so a fisheye never looks backwards); ``rays()`` returns them with a False mask.

Models (normalised coordinates mx = (u - cx) / fx, my = (v - cy) / fy, r = |(mx, my)|):

* ``pinhole``: (mx, my) = (x / z, y / z).
* ``equidistant``: r = theta (angle to the optical axis).
* ``double_sphere`` (Usenko, Demmel, Cremers 2018; Habitat's ``FisheyeSensorDoubleSphereSpec``): parameters xi and
  alpha; xi = 0 and alpha = 0 is the pinhole, alpha = 0 the unified camera model.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np

from ..core.checks import is_real

MODELS = ("pinhole", "equidistant", "double_sphere")
DEPTH_CONVENTION = "range"  # recorded with every synthetic dataset

# the paper's released code: focal ~ N(364.8, 20) px at 640x480
REFERENCE_SIZE = (640, 480)


MAX_SIDE = 8192  # pixels: a crafted camera of 10^6 pixels a side would allocate gigabytes per frame


@dataclass
class Camera:
    model: str = "double_sphere"
    width: int = 224
    height: int = 224
    fx: float = 127.7
    fy: float = 170.2
    cx: float = 111.5
    cy: float = 111.5
    xi: float = 0.0
    alpha: float = 0.0
    height_m: float = 0.5  # optical centre above the floor
    pitch: float = 0.0  # radians about robot +y, positive looks down
    max_fov_deg: float = 180.0
    extra: dict = field(default_factory=dict)  # free-form notes (e.g. how it was sampled); JSON-safe

    def __post_init__(self):
        if self.model not in MODELS:
            raise ValueError(f"unknown camera model {self.model!r} (one of {', '.join(MODELS)})")
        for k in ("width", "height"):
            v = getattr(self, k)
            if not is_real(v):
                raise ValueError(f"camera {k} must be a number of pixels, got {v!r}")
        self.width, self.height = int(self.width), int(self.height)
        if self.width < 1 or self.height < 1:
            raise ValueError(f"camera size must be positive, got {self.width}x{self.height}")
        if max(self.width, self.height) > MAX_SIDE:
            raise ValueError(f"camera size {self.width}x{self.height}: at most {MAX_SIDE} pixels a side")
        for k in ("fx", "fy", "cx", "cy", "xi", "alpha", "height_m", "pitch", "max_fov_deg"):
            v = getattr(self, k)
            if not is_real(v):
                raise ValueError(f"camera {k} must be a finite number, got {v!r}")
            setattr(self, k, float(v))
        if self.fx <= 0 or self.fy <= 0:
            raise ValueError(f"focal lengths must be positive, got fx={self.fx}, fy={self.fy}")
        if not (0.0 <= self.alpha < 1.0):
            raise ValueError(f"double-sphere alpha must be in [0, 1), got {self.alpha}")
        if self.xi < 0:
            raise ValueError(f"double-sphere xi must be >= 0, got {self.xi}")

    # ------------------------------------------------------------------ (de)serialisation
    def to_dict(self) -> dict:
        """JSON-safe dict: the ``camera`` attribute of stored trajectories."""
        d = asdict(self)
        d["depth"] = DEPTH_CONVENTION
        d["frame"] = "opencv; robot x forward y left z up; pitch positive down"
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "Camera":
        known = {k: d[k] for k in cls.__dataclass_fields__ if k in d}
        return cls(**known)

    @classmethod
    def pinhole_fov(cls, width: int, height: int, hfov_deg: float, **kw) -> "Camera":
        f = (width / 2.0) / math.tan(math.radians(hfov_deg) / 2.0)
        return cls(model="pinhole", width=width, height=height, fx=f, fy=f,
                   cx=(width - 1) / 2.0, cy=(height - 1) / 2.0, **kw)

    @classmethod
    def fisheye_180(cls, width: int, height: int, model: str = "double_sphere", **kw) -> "Camera":
        """A fisheye whose image width spans exactly 180 degrees (corners outside the circle are invalid)."""
        half = width / 2.0
        if model == "equidistant":
            f = half / (math.pi / 2.0)
            return cls(model=model, width=width, height=height, fx=f, fy=f,
                       cx=(width - 1) / 2.0, cy=(height - 1) / 2.0, **kw)
        if model != "double_sphere":
            raise ValueError(f"a 180-degree fisheye needs model equidistant or double_sphere, not {model!r}")
        # xi = 1, alpha = 0: theta = 2 atan(r), so r = 1 at 90 degrees
        return cls(model=model, width=width, height=height, fx=half, fy=half,
                   cx=(width - 1) / 2.0, cy=(height - 1) / 2.0, xi=1.0, alpha=0.0, **kw)

    # ------------------------------------------------------------------ geometry
    @property
    def cos_half_fov(self) -> float:
        return math.cos(math.radians(min(self.max_fov_deg, 359.9)) / 2.0)

    def pixel_grid(self) -> tuple[np.ndarray, np.ndarray]:
        v, u = np.mgrid[0 : self.height, 0 : self.width].astype(np.float64)
        return u, v

    def rays_at(self, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Unit ray directions (..., 3) in the camera frame for pixel coordinates u, v (any shape), and a valid mask."""
        u = np.asarray(u, dtype=np.float64)
        v = np.asarray(v, dtype=np.float64)
        mx = (u - self.cx) / self.fx
        my = (v - self.cy) / self.fy
        r2 = mx * mx + my * my
        valid = np.ones(mx.shape, dtype=bool)
        if self.model == "pinhole":
            d = np.stack([mx, my, np.ones_like(mx)], axis=-1)
        elif self.model == "equidistant":
            theta = np.sqrt(r2)
            s = np.where(theta > 1e-12, np.sin(theta) / np.maximum(theta, 1e-12), 1.0)
            d = np.stack([mx * s, my * s, np.cos(theta)], axis=-1)
            valid &= theta < math.pi  # beyond pi the mapping folds over
        else:
            a, xi = self.alpha, self.xi
            if a > 0.5:
                valid &= r2 <= 1.0 / (2.0 * a - 1.0)
            rad = np.clip(1.0 - (2.0 * a - 1.0) * r2, 0.0, None)
            mz = (1.0 - a * a * r2) / (a * np.sqrt(rad) + 1.0 - a)
            disc = mz * mz + (1.0 - xi * xi) * r2
            valid &= disc >= 0
            k = (mz * xi + np.sqrt(np.clip(disc, 0.0, None))) / (mz * mz + r2)
            d = np.stack([k * mx, k * my, k * mz - xi], axis=-1)
        n = np.linalg.norm(d, axis=-1, keepdims=True)
        d = d / np.where(n > 0, n, 1.0)
        valid &= d[..., 2] >= self.cos_half_fov - 1e-9
        valid &= np.isfinite(d).all(axis=-1)
        d[~valid] = 0.0
        return d, valid

    def rays(self) -> tuple[np.ndarray, np.ndarray]:
        """Unit ray directions (H, W, 3) in the camera frame for every pixel centre, and the (H, W) valid mask."""
        u, v = self.pixel_grid()
        return self.rays_at(u, v)

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Camera-frame points (..., 3) -> pixel coordinates (..., 2) (u, v) and a mask of those in the field of view."""
        p = np.asarray(points, dtype=np.float64)
        x, y, z = p[..., 0], p[..., 1], p[..., 2]
        d1 = np.sqrt(x * x + y * y + z * z)
        with np.errstate(divide="ignore", invalid="ignore"):
            valid = (d1 > 0) & (z >= self.cos_half_fov * d1 - 1e-9)
            if self.model == "pinhole":
                valid &= z > 0
                den = z
                mx, my = x / den, y / den
            elif self.model == "equidistant":
                rxy = np.sqrt(x * x + y * y)
                theta = np.arctan2(rxy, z)
                s = np.where(rxy > 1e-12, theta / np.maximum(rxy, 1e-12), 1.0 / np.where(z > 0, z, 1.0))
                mx, my = x * s, y * s
            else:
                a, xi = self.alpha, self.xi
                zs = xi * d1 + z
                d2 = np.sqrt(x * x + y * y + zs * zs)
                den = a * d2 + (1.0 - a) * zs
                w1 = a / (1.0 - a) if a <= 0.5 else (1.0 - a) / a
                w2 = (w1 + xi) / math.sqrt(2.0 * w1 * xi + xi * xi + 1.0)
                valid &= (z > -w2 * d1) & (den > 0)
                mx, my = x / den, y / den
        uv = np.stack([self.fx * mx + self.cx, self.fy * my + self.cy], axis=-1)
        valid &= np.isfinite(uv).all(axis=-1)
        uv[~valid] = np.nan
        return uv, valid

    def unproject(self, pixels: np.ndarray, depth: np.ndarray, kind: str = DEPTH_CONVENTION) -> np.ndarray:
        """Pixels (..., 2) (u, v) and depth (...) -> camera-frame points (..., 3).

        ``kind="range"`` (default, what the renderer stores): distance along the ray. ``kind="z"``: z-depth.
        Invalid pixels or depth <= 0 give NaN points.
        """
        px = np.asarray(pixels, dtype=np.float64)
        dep = np.asarray(depth, dtype=np.float64)
        d, valid = self.rays_at(px[..., 0], px[..., 1])
        if kind == "range":
            scale = dep
        elif kind == "z":
            with np.errstate(divide="ignore", invalid="ignore"):
                scale = dep / d[..., 2]
            valid &= d[..., 2] > 0
        else:
            raise ValueError(f"depth kind must be 'range' or 'z', got {kind!r}")
        valid &= dep > 0
        pts = d * scale[..., None]
        pts[~valid] = np.nan
        return pts

    def depth_to_points(self, depth: np.ndarray, kind: str = DEPTH_CONVENTION) -> np.ndarray:
        """A whole (H, W) depth image -> (H, W, 3) camera-frame points (NaN where invalid)."""
        u, v = self.pixel_grid()
        return self.unproject(np.stack([u, v], axis=-1), depth, kind)

    def robot_from_camera(self) -> np.ndarray:
        """3x3 rotation: camera-frame (OpenCV) vectors -> robot-frame (x fwd, y left, z up) vectors."""
        base = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # columns: cam x, y, z in robot
        c, s = math.cos(self.pitch), math.sin(self.pitch)
        ry = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])  # about +y, positive takes x towards -z
        return ry @ base

    def camera_to_robot(self, points: np.ndarray) -> np.ndarray:
        """Camera-frame points (..., 3) -> robot-frame points (z above the floor)."""
        p = np.asarray(points, dtype=np.float64) @ self.robot_from_camera().T
        p[..., 2] += self.height_m
        return p

    def robot_to_camera(self, points: np.ndarray) -> np.ndarray:
        p = np.asarray(points, dtype=np.float64).copy()
        p[..., 2] -= self.height_m
        return p @ self.robot_from_camera()

    def range_to_zdepth(self, depth: np.ndarray) -> np.ndarray:
        d, valid = self.rays()
        return np.where(valid, np.asarray(depth, dtype=np.float64) * d[..., 2], 0.0)

    def horizontal_fov_deg(self) -> float:
        """Angle between the rays through the left and right edges of the middle row (within max_fov)."""
        cy = self.cy
        d, ok = self.rays_at(np.array([-0.5, self.width - 0.5]), np.array([cy, cy]))
        if not ok.all():
            return float(self.max_fov_deg)
        return float(math.degrees(math.acos(np.clip(np.dot(d[0], d[1]), -1.0, 1.0))))


def sample_camera(rng: np.random.Generator, cfg: dict | None = None, width: int | None = None,
                  height: int | None = None) -> Camera:
    """Draw one camera from the pipeline's ``camera`` distributions (the paper's defaults).

    cfg keys (all optional): ``model`` (double_sphere | equidistant | pinhole), ``xi`` [lo, hi] uniform,
    ``alpha`` (fixed), ``focal_mean`` / ``focal_std`` (px at ``reference_size``, scaled to the output size,
    i.e. the images are rendered as if a 640x480 frame were resized), ``height_m`` [lo, hi] uniform,
    ``pitch_deg`` [lo, hi] uniform, ``max_fov_deg``, ``image_size`` [w, h] (used when width/height are not given). Pinhole and equidistant use the same focal draw.
    The draw order is fixed so the same generator state always gives the same camera.
    """
    cfg = dict(cfg or {})
    size = cfg.get("image_size", [224, 224])
    width = int(size[0] if width is None else width)
    height = int(size[1] if height is None else height)
    model = cfg.get("model", "double_sphere")
    ref_w, ref_h = cfg.get("reference_size", REFERENCE_SIZE)
    xi_lo, xi_hi = cfg.get("xi", [0.0, 1.0])
    h_lo, h_hi = cfg.get("height_m", [0.25, 1.0])
    p_lo, p_hi = cfg.get("pitch_deg", [0.0, 0.0])
    f_mean = float(cfg.get("focal_mean", 364.8))
    f_std = float(cfg.get("focal_std", 20.0))
    # fixed draw order: xi, focal, height, pitch
    xi = float(rng.uniform(xi_lo, xi_hi))
    f_ref = float(rng.normal(f_mean, f_std))
    h = float(rng.uniform(h_lo, h_hi))
    pitch = math.radians(float(rng.uniform(p_lo, p_hi)))
    f_ref = max(f_ref, 1e-3)
    common = dict(width=width, height=height, cx=(width - 1) / 2.0, cy=(height - 1) / 2.0, height_m=h, pitch=pitch,
                  max_fov_deg=float(cfg.get("max_fov_deg", 180.0)))
    # square pixels: the reference camera scaled uniformly (by width), so an image of another aspect than the
    # reference's shows more or less of the scene instead of a squashed view (no squash-then-crop downstream)
    fx = fy = f_ref * width / ref_w
    if model in ("pinhole", "equidistant"):
        return Camera(model=model, fx=fx, fy=fy, **common)
    if model != "double_sphere":
        raise ValueError(f"camera.model must be one of {', '.join(MODELS)}, got {model!r}")
    alpha = float(cfg.get("alpha", 0.0))
    return Camera(model="double_sphere", fx=fx, fy=fy, xi=xi, alpha=alpha, **common)
