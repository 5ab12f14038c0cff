"""The MetricNet authors' Habitat benchmark episodes (their ``generate_benchmark_data.py`` / ``benchmark.py``).

Layout (one folder per scene, one per episode, i.e. per "agent")::

    <dir>/<scene>/scene_config.yaml      {glb_path: <the scene's .glb>, num_agents: <n>}
    <dir>/<scene>/<NNNN>/config.npz      positions (N, 3) float, quaternions (N, 4) float, info (optional)
    <dir>/<scene>/<NNNN>/0.png ... (N-1).png   the topomap images, RGB (640x480 in the released generator)

``NNNN`` is the episode index 0000 .. num_agents - 1 (4 digits). In ``config.npz``:

* ``positions``: the topomap nodes in Habitat's world frame (y-up, metres; nodes 0.25 m apart along a navmesh
  shortest path), at the navmesh (floor) height: the agent's origin, the camera ``camera_height`` above it;
* ``quaternions``: the agent rotation at each node, (x, y, z, w), a turn about +y facing along the path;
* ``info``: a dict saved as a 0-d object array (a pickle): ``image_width``, ``image_height``, ``camera_height``
  (m), ``fisheye_xi``, ``fisheye_alpha``, ``focal_length`` (px, fx = fy) and
  ``max_distance_between_images_in_topomap`` (m). Without it their evaluator uses camera height 0.5 m, xi 1.0,
  alpha 0.0, focal 364.8 px, and so does this reader. Their sensor is ``FisheyeSensorDoubleSphereSpec`` with
  ``principal_point_offset`` = [H / 2, W / 2] (resolution [H, W] halved, in Habitat's (x, y) order), so the
  principal point is (cx, cy) = (H/2 - 0.5, H/2 - 0.5) in our pixel convention; ``info`` may carry
  ``principal_point_offset`` (and ``focal_length_y``, ``pitch``, ``max_fov_deg``, ``camera_model``) to say
  otherwise: ``export episodes`` writes them, their benchmark ignores them.

Everything is read as untrusted: ``config.npz`` through ``numpy.load(allow_pickle=False)`` with every member's
declared shape checked against its size first, and ``info`` (the one pickled member) through the project's
restricted unpickler (plain data only, nothing run); ``scene_config.yaml`` with a safe loader; no link is followed
out of the input folder, files are size-capped, and the scene file is looked up only inside ``--scenes``.

Each episode becomes one benchmark episode of format v1 (``evaluation/episodes.py``): frames as JPEG (the
format holds JPEG only: a PNG is re-encoded at ``jpeg_quality``, unless an ``N.jpg`` beside it decodes to
exactly the PNG's pixels, which ``export episodes`` writes, and then those bytes are kept), poses in our frame
(``sim.habitat_frame``), the camera, and the scene spec ``{"kind": "mesh", "path": <relative to --scenes>,
"up": ...}`` (``up`` z for a bare .glb, as Habitat stages it; a stage config's own ``up`` otherwise).
"""

from __future__ import annotations

import io
import json
import math
import os
import re
import struct
import zipfile
from pathlib import Path, PurePosixPath

import numpy as np

from ..core.trajectory import SourceError, Trajectory
from ..store.source_files import Source, is_regular, open_regular
from .discovery import REFUSED, check_refused, safe_id

SCENE_CONFIG = "scene_config.yaml"
CONFIG_NPZ = "config.npz"
FORMAT = "metricnet-habitat-benchmark"

MAX_NODES = 100_000  # topomap nodes per episode
MAX_AGENTS = 100_000  # episodes per scene
MAX_COORD_M = 1e5
MAX_NPZ_BYTES = 64 << 20
MAX_PNG_BYTES = 64 << 20
MAX_TEXT_BYTES = 1 << 20  # scene_config.yaml, a stage config
MAX_HEIGHT_RANGE_M = 0.25  # an episode spans one floor (their generator keeps paths within 0.05 m)
MAX_TILT_DEG = 5.0  # their agents only turn about the vertical
PNG_NAME = re.compile(r"^\d+\.png$")
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"

# their evaluator's defaults for an episode without ``info`` (benchmark/evaluator.py)
DEFAULT_INFO = {"camera_height": 0.5, "fisheye_xi": 1.0, "fisheye_alpha": 0.0, "focal_length": 364.8,
                "max_distance_between_images_in_topomap": 0.25}
# their environment recomputes the navmesh for an agent of this radius and keeps the agent's centre on it
# (habitat-sim's step filter): the robot their episodes are planned for and scored with
NAVMESH_AGENT_RADIUS_M = 0.3
RADIUS_INFO = "metricnet_robot_radius_m"  # ``export episodes`` records ours here (their benchmark ignores it)
SPEED_MPS = 0.5  # time stamps: arc length / speed, as synth writes them


# ---------------------------------------------------------------------------------------------- small readers
def _inside(path: Path, root: Path) -> bool:
    try:
        return path.resolve(strict=True).is_relative_to(root)
    except (OSError, RuntimeError):  # missing, or a symbolic link loop
        return False


def read_capped(path: Path, cap: int, what: str, key: str) -> bytes:
    """The bytes of a regular file of at most ``cap`` bytes, else SourceError naming it."""
    try:
        with open_regular(path) as fh:
            size = os.fstat(fh.fileno()).st_size
            if size > cap:
                raise SourceError(key, f"{path.name} is {size:,} bytes; refusing {what} over {cap:,} bytes")
            return fh.read(cap + 1)[:cap]
    except OSError as e:
        raise SourceError(key, f"{path.name} cannot be read ({e.strerror or e})") from None


def _text(path: Path, key: str) -> str:
    try:
        return read_capped(path, MAX_TEXT_BYTES, "a configuration file", key).decode("utf-8")
    except UnicodeDecodeError:
        raise SourceError(key, f"{path.name} is not UTF-8 text") from None


def read_scene_config(path: Path, key: str) -> tuple[str, int]:
    """(glb_path, num_agents) of a ``scene_config.yaml``."""
    import yaml

    from ..config import loads

    try:
        data = loads(_text(path, key))
    except yaml.YAMLError as e:
        raise SourceError(key, f"{path.name} is not valid YAML ({e})") from None
    if not isinstance(data, dict):
        raise SourceError(key, f"{path.name} must be a mapping with glb_path and num_agents")
    glb, n = data.get("glb_path"), data.get("num_agents")
    if not isinstance(glb, str) or not glb.strip() or len(glb) > 4096 or "\x00" in glb:
        raise SourceError(key, f"{path.name}: glb_path must be a path (text), got {glb!r:.80}")
    if isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= MAX_AGENTS:
        raise SourceError(key, f"{path.name}: num_agents must be an integer in 1..{MAX_AGENTS}, got {n!r:.40}")
    return glb.strip(), n


def _first_inside(cands: list[Path], root: Path) -> Path | None:
    for c in cands:
        if _inside(c, root) and is_regular(c.resolve()):
            return c.resolve()
    return None


def _suffix_candidates(p: PurePosixPath, base: Path, scene: str) -> list[Path]:
    parts = [x for x in p.parts if x not in ("/", "", ".")]
    cands = [base / Path(*parts[k:]) for k in range(len(parts)) if ".." not in parts[k:]]
    if parts:
        cands.append(base / scene / parts[-1])
    # their generator names every scene <scene>/<name>.basis.glb (HM3D); a Matterport3D copy has <name>.glb
    cands += [c.with_name(c.name[: -len(".basis.glb")] + ".glb") for c in cands if c.name.endswith(".basis.glb")]
    return cands


def resolve_scene_file(glb_path: str, scene: str, scene_dir: Path, default_up: str, key: str) -> tuple[str, str]:
    """(mesh path relative to ``scene_dir``, up axis) for a ``glb_path``, looked up only inside ``scene_dir``.

    A relative glb_path is taken under ``scene_dir``; an absolute one (the generating machine's path) is used if it
    lies inside, else its trailing parts are tried under ``scene_dir`` (``<scene>/<file>.glb``, then ``<file>``).
    A stage config (``.json``) is read for its ``render_asset`` and ``up``; a bare mesh gets ``default_up``."""
    root = scene_dir.resolve()
    p = PurePosixPath(glb_path.replace("\\", "/"))
    cands = [Path(str(p))] if p.is_absolute() else []
    cands += _suffix_candidates(p, root, scene)
    found = _first_inside(cands, root)
    if found is None:
        raise SourceError(key, f"{SCENE_CONFIG}: its scene file {glb_path!r} was not found inside --scenes {root} "
                               f"(looked for {', '.join(str(c) for c in cands[:4])}); pass the folder that holds "
                               f"the scenes, e.g. the one with <scene>/<scene>.glb")
    if found.suffix.lower() != ".json":
        return found.relative_to(root).as_posix(), default_up
    try:
        cfg = json.loads(_text(found, key))
    except (json.JSONDecodeError, RecursionError) as e:
        raise SourceError(key, f"{found.name}: not a readable stage config ({e})") from None
    asset = cfg.get("render_asset") if isinstance(cfg, dict) else None
    if not isinstance(asset, str) or not asset:
        raise SourceError(key, f"{found.name}: a stage config needs render_asset (the mesh file)")
    up_vec = cfg.get("up", [0.0, 1.0, 0.0])
    ups = {(0.0, 1.0, 0.0): "y", (0.0, 0.0, 1.0): "z"}
    try:
        up = ups.get(tuple(float(v) for v in up_vec))
    except (TypeError, ValueError):
        up = None
    if up is None:
        raise SourceError(key, f"{found.name}: up {up_vec!r:.60} is neither [0, 1, 0] nor [0, 0, 1]")
    ap = PurePosixPath(asset.replace("\\", "/"))
    acands = [Path(str(ap))] if ap.is_absolute() else [found.parent / Path(str(ap))]
    acands += _suffix_candidates(ap, root, scene)
    mesh = _first_inside(acands, root)
    if mesh is None:
        raise SourceError(key, f"{found.name}: its render_asset {asset!r} was not found inside --scenes {root}")
    return mesh.relative_to(root).as_posix(), up


# ---------------------------------------------------------------------------------------------- config.npz
def _member_header(zf: zipfile.ZipFile, name: str, key: str):
    """(shape, dtype, the member's data after the header) with the declared size checked against the member's."""
    from numpy.lib import format as npf

    try:
        info = zf.getinfo(name)
    except KeyError:
        raise SourceError(key, f"{CONFIG_NPZ} has no {name}") from None
    if info.file_size > MAX_NPZ_BYTES:
        raise SourceError(key, f"{CONFIG_NPZ}: {name} declares {info.file_size:,} bytes; refused")
    try:
        with zf.open(info) as f:
            version = npf.read_magic(f)
            if version == (1, 0):
                shape, _fortran, dtype = npf.read_array_header_1_0(f)
            elif version == (2, 0):
                shape, _fortran, dtype = npf.read_array_header_2_0(f)
            else:
                raise ValueError(f"unsupported .npy version {version}")
            rest = f.read(MAX_NPZ_BYTES + 1)
    except (ValueError, OSError, EOFError, zipfile.BadZipFile, SyntaxError) as e:
        raise SourceError(key, f"{CONFIG_NPZ}: {name} is not a readable array ({e})") from None
    return shape, dtype, rest


def _numeric(npz, name: str, ncols: int, key: str) -> np.ndarray:
    shape, dtype, rest = _member_header(npz.zip, name + ".npy", key)
    if dtype.hasobject or dtype.kind not in "fiu":
        raise SourceError(key, f"{CONFIG_NPZ}: {name} has dtype {dtype}; expected floating-point numbers")
    if len(shape) != 2 or shape[1] != ncols or not 2 <= shape[0] <= MAX_NODES:
        raise SourceError(key, f"{CONFIG_NPZ}: {name} has shape {shape}; expected (N, {ncols}) with 2 <= N <= "
                               f"{MAX_NODES:,}")
    if shape[0] * shape[1] * dtype.itemsize > len(rest):
        raise SourceError(key, f"{CONFIG_NPZ}: {name} declares shape {shape} but holds {len(rest):,} bytes "
                               f"(truncated or crafted)")
    try:
        arr = np.asarray(npz[name], dtype=np.float64)
    except (ValueError, OSError, EOFError, zipfile.BadZipFile) as e:
        raise SourceError(key, f"{CONFIG_NPZ}: {name} cannot be read ({e})") from None
    if not np.isfinite(arr).all() or (np.abs(arr) > MAX_COORD_M).any():
        raise SourceError(key, f"{CONFIG_NPZ}: {name} holds non-finite or implausibly large values")
    return arr


def _plain_value(v, depth: int = 0):
    """A number, text, or a short list of them (nothing nested deeper: a settings dict needs no more)."""
    if depth > 1:
        raise ValueError("nested lists")
    if isinstance(v, np.generic):
        v = v.item()
    if v is None or isinstance(v, (bool, int, float, str)):
        if isinstance(v, str) and len(v) > 4096:
            raise ValueError("a text value over 4096 characters")
        return v
    if isinstance(v, np.ndarray) and not v.dtype.hasobject and v.size <= 64:
        return [_plain_value(x, depth + 1) for x in v.reshape(-1)]
    if isinstance(v, (list, tuple)) and len(v) <= 64:
        return [_plain_value(x, depth + 1) for x in v]
    raise ValueError(f"a value of type {type(v).__name__}")


def _info(npz, key: str) -> dict:
    from .gnm import PlainDataUnpickler, TooLarge, UnsafePickle

    shape, dtype, rest = _member_header(npz.zip, "info.npy", key)
    if not dtype.hasobject or shape != ():
        raise SourceError(key, f"{CONFIG_NPZ}: info has dtype {dtype} and shape {shape}; expected the dict "
                               f"np.savez stores (a 0-d object array)")
    try:
        obj = PlainDataUnpickler(io.BytesIO(rest), budget=8 * len(rest) + 4096).load()
    except UnsafePickle as e:
        raise SourceError(key, f"{CONFIG_NPZ}: info refers to {e}, which is not plain data; refused without "
                               f"running it (the file may be malicious)") from None
    except (TooLarge, MemoryError) as e:
        raise SourceError(key, f"{CONFIG_NPZ}: info declares more data than it holds ({e}); refused") from None
    except Exception as e:  # a truncated or garbled pickle
        raise SourceError(key, f"{CONFIG_NPZ}: info is not a readable pickle ({type(e).__name__}: {e})") from None
    if isinstance(obj, np.ndarray) and obj.shape == () and obj.dtype.hasobject:
        obj = obj.item()
    if not isinstance(obj, dict) or len(obj) > 256:
        raise SourceError(key, f"{CONFIG_NPZ}: info must be a dict of settings, got {type(obj).__name__}")
    out = {}
    for k, v in obj.items():
        if not isinstance(k, str):
            raise SourceError(key, f"{CONFIG_NPZ}: info has a key of type {type(k).__name__}")
        try:
            out[k] = _plain_value(v)
        except ValueError as e:
            raise SourceError(key, f"{CONFIG_NPZ}: info[{k!r:.40}]: {e}") from None
    return out


def read_config_npz(path: Path, key: str) -> tuple[np.ndarray, np.ndarray, dict | None]:
    """(positions (N, 3), quaternions (N, 4) x y z w, info or None) of one episode's ``config.npz``."""
    data = read_capped(path, MAX_NPZ_BYTES, "config.npz files", key)
    try:
        npz = np.load(io.BytesIO(data), allow_pickle=False)
    except (ValueError, OSError, EOFError, zipfile.BadZipFile) as e:
        raise SourceError(key, f"{CONFIG_NPZ} is not a readable .npz ({e})") from None
    if not isinstance(npz, np.lib.npyio.NpzFile):
        raise SourceError(key, f"{CONFIG_NPZ} is a single array, not an .npz archive of positions and quaternions")
    with npz:
        for name in ("positions", "quaternions"):
            if name not in npz.files:
                raise SourceError(key, f"{CONFIG_NPZ} has no {name!r} (it holds {', '.join(npz.files[:8]) or 'nothing'})")
        pos = _numeric(npz, "positions", 3, key)
        quat = _numeric(npz, "quaternions", 4, key)
        info = _info(npz, key) if "info" in npz.files else None
    if len(pos) != len(quat):
        raise SourceError(key, f"{CONFIG_NPZ}: {len(pos)} positions but {len(quat)} quaternions")
    return pos, quat, info


# ---------------------------------------------------------------------------------------------- images
def png_size(b: bytes) -> tuple[int, int] | None:
    """(width, height) from a PNG's IHDR chunk, or None when the bytes are not a PNG."""
    if len(b) < 24 or not b.startswith(PNG_SIGNATURE) or b[12:16] != b"IHDR":
        return None
    return struct.unpack(">II", b[16:24])


def frame_names(folder: Path, count: int, key: str) -> tuple[int, int]:
    """Check that the folder holds exactly ``0.png .. (count-1).png``; the (width, height) of ``0.png``."""
    from ..sim.camera import MAX_SIDE

    try:
        names = sorted((n for n in os.listdir(folder) if PNG_NAME.match(n)), key=lambda n: int(n[:-4]))
    except OSError as e:
        raise SourceError(key, f"cannot list the topomap images ({e.strerror or e})") from None
    idx = [int(n[:-4]) for n in names]
    if not idx:
        raise SourceError(key, "no topomap images (0.png, 1.png, ...)")
    if idx != list(range(len(idx))):
        first = next(i for i, j in enumerate(idx) if i != j)
        raise SourceError(key, f"the topomap images must be 0.png .. {len(idx) - 1}.png, one each; index {first} "
                               f"is missing or doubled")
    if len(idx) != count:
        raise SourceError(key, f"{len(idx)} topomap images but {count} positions in {CONFIG_NPZ}")
    first = folder / "0.png"
    if not is_regular(first):
        raise SourceError(key, "0.png is a link or not a regular file; refused")
    try:
        with open_regular(first) as fh:
            wh = png_size(fh.read(24))
    except OSError as e:
        raise SourceError(key, f"0.png cannot be read ({e.strerror or e})") from None
    if wh is None:
        raise SourceError(key, "0.png is not a PNG image")
    if not (1 <= wh[0] <= MAX_SIDE and 1 <= wh[1] <= MAX_SIDE):
        raise SourceError(key, f"0.png is {wh[0]}x{wh[1]}; at most {MAX_SIDE} pixels a side")
    return wh


def iter_frames(folder: Path, count: int, size: tuple[int, int], quality: int, key: str):
    """The JPEG frames of ``0.png .. (count-1).png``, one at a time (the store consumes them as it writes), each
    checked: a regular file, a PNG of ``size``, decodable. An ``N.jpg`` beside ``N.png`` that decodes to exactly
    its pixels is kept as it is (what ``export episodes`` writes), else the PNG is encoded at ``quality``."""
    import cv2

    from ..core.jpeg import decode
    from ..sim.recording import encode_jpeg

    for i in range(count):
        p = folder / f"{i}.png"
        if not is_regular(p):
            raise SourceError(key, f"{p.name} is a link or not a regular file; refused")
        b = read_capped(p, MAX_PNG_BYTES, "images", key)
        wh = png_size(b)
        if wh is None:
            raise SourceError(key, f"{p.name} is not a PNG image")
        if wh != size:
            raise SourceError(key, f"{p.name} is {wh[0]}x{wh[1]}, 0.png {size[0]}x{size[1]}: one camera per episode")
        bgr = decode(b, cv2.IMREAD_COLOR)
        if bgr is None or bgr.shape[:2] != (wh[1], wh[0]):
            raise SourceError(key, f"{p.name} does not decode (truncated or corrupt)")
        side = folder / f"{i}.jpg"
        if is_regular(side):
            cand = read_capped(side, MAX_PNG_BYTES, "images", key)
            same = decode(cand, cv2.IMREAD_COLOR)
            if same is not None and same.shape == bgr.shape and np.array_equal(same, bgr):
                yield cand
                continue
        yield encode_jpeg(np.ascontiguousarray(bgr[..., ::-1]), quality)


# ---------------------------------------------------------------------------------------------- the camera
def _real(info: dict, name: str, key: str, lo: float = -math.inf, hi: float = math.inf) -> float:
    v = info.get(name)
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or not lo <= v <= hi:
        raise SourceError(key, f"{CONFIG_NPZ}: info[{name!r}] = {v!r:.40} must be a number in [{lo:g}, {hi:g}]")
    return float(v)


def camera_from_info(info: dict | None, size: tuple[int, int], key: str) -> dict:
    """Our camera (a ``Camera.to_dict()``) for their sensor: the double-sphere fisheye their benchmark builds."""
    from ..sim.camera import Camera
    from ..sim.habitat_frame import principal_point_from_habitat

    w, h = size
    given = info is not None
    info = dict(DEFAULT_INFO, **(info or {}))
    if given:
        for k in ("image_width", "image_height"):
            if k in info:
                v = _real(info, k, key, 1, 1 << 20)
                if int(v) != (w if k == "image_width" else h):
                    raise SourceError(key, f"{CONFIG_NPZ}: info says {k} {int(v)} but the topomap images are {w}x{h}")
    f = _real(info, "focal_length", key, 1e-3, 1e7)
    fy = _real(info, "focal_length_y", key, 1e-3, 1e7) if "focal_length_y" in info else f
    ppo = info.get("principal_point_offset", [h / 2.0, w / 2.0])  # their code: resolution [H, W] halved
    if not isinstance(ppo, list) or len(ppo) != 2:
        raise SourceError(key, f"{CONFIG_NPZ}: info['principal_point_offset'] must be two numbers")
    ppo = [_real({"p": v}, "p", key, -1e7, 1e7) for v in ppo]
    cx, cy = principal_point_from_habitat(ppo, h)
    model = info.get("camera_model", "double_sphere")
    xi = _real(info, "fisheye_xi", key, 0.0, 1e3)
    alpha = _real(info, "fisheye_alpha", key, 0.0, 1.0)
    if model not in ("double_sphere", "pinhole") or (model == "pinhole" and (xi or alpha)):
        raise SourceError(key, f"{CONFIG_NPZ}: info['camera_model'] {model!r:.40}: double_sphere, or pinhole "
                               f"with xi = alpha = 0")
    extra = {"source": "Habitat FisheyeSensorDoubleSphereSpec (MetricNet benchmark episode)"}
    try:
        cam = Camera(model=model, width=w, height=h, fx=f, fy=fy, cx=cx, cy=cy, xi=xi, alpha=alpha,
                     height_m=_real(info, "camera_height", key, 0.0, 100.0),
                     pitch=_real(info, "pitch", key, -math.pi / 2, math.pi / 2) if "pitch" in info else 0.0,
                     # Habitat's fisheye masks no ray (only the model's own image boundary): no field-of-view cut
                     max_fov_deg=_real(info, "max_fov_deg", key, 1.0, 360.0) if "max_fov_deg" in info else 360.0,
                     extra=extra)
    except ValueError as e:
        raise SourceError(key, f"{CONFIG_NPZ}: info gives an invalid camera ({e})") from None
    return cam.to_dict()


# ---------------------------------------------------------------------------------------------- discovery
def discover_episodes(src: str | Path, scene_dir: str | Path, scene_up: str = "z") -> tuple[Path, list[Source]]:
    """(input root, one Source per episode) of a benchmark folder; a bad scene or a missing episode folder is a
    Source refused with its reason (the summary names it and the exit status is 3)."""
    root = Path(src)
    if not root.is_dir():
        raise FileNotFoundError(f"{root}: no such benchmark folder (the --output_dir of generate_benchmark_data.py)")
    sdir = Path(scene_dir)
    if not sdir.is_dir():
        raise FileNotFoundError(f"{sdir}: no such scene folder (pass --scenes with the folder holding the .glb scenes)")
    if scene_up not in ("y", "z"):
        raise ValueError(f"--scene-up must be y or z, got {scene_up!r}")
    root = root.resolve()
    sources: list[Source] = []
    scenes = 0
    for sub in sorted(root.iterdir(), key=lambda p: p.name):
        key = sub.name
        if not sub.is_dir() and not sub.is_symlink():
            continue
        if sub.is_symlink() and not _inside(sub, root):
            if (sub / SCENE_CONFIG).exists():
                sources.append(Source(key=key, params={REFUSED: f"symbolic link to {os.readlink(sub)}, outside "
                                                                f"{root}; not followed"}))
            continue
        if not sub.is_dir() or not (sub / SCENE_CONFIG).exists():
            continue  # their evaluator too only takes folders holding scene_config.yaml
        scenes += 1
        try:
            cfgp = sub / SCENE_CONFIG
            if not _inside(cfgp, root):
                raise SourceError(key, f"{SCENE_CONFIG} is a link out of {root}; not followed")
            glb, n = read_scene_config(cfgp, key)
            mesh, up = resolve_scene_file(glb, sub.name, sdir, scene_up, key)
        except SourceError as e:
            sources.append(Source(key=key, params={REFUSED: e.reason}))
            continue
        for i in range(n):
            ekey = f"{key}/{i:04d}"
            ep = sub / f"{i:04d}"
            if not ep.is_dir():
                sources.append(Source(key=ekey, params={REFUSED: f"no episode folder {i:04d} ({SCENE_CONFIG} lists "
                                                                 f"num_agents: {n})"}))
            elif ep.is_symlink() and not _inside(ep, root):
                sources.append(Source(key=ekey, params={REFUSED: f"symbolic link to {os.readlink(ep)}, outside "
                                                                 f"{root}; not followed"}))
            else:
                sources.append(Source(key=ekey, path=str(ep.resolve()), params={
                    "scene": key, "agent": i, "glb_path": glb, "mesh": mesh, "up": up}))
    if not scenes:
        raise FileNotFoundError(f"{root}: no scene folder holding {SCENE_CONFIG} (expected <dir>/<scene>/"
                                f"{SCENE_CONFIG} and <dir>/<scene>/0000/{CONFIG_NPZ})")
    return root, sources


# ---------------------------------------------------------------------------------------------- reading
def read_episode(source: Source, cfg: dict):
    """The ``read_fn`` for ``build_dataset``: one episode folder -> one benchmark-episode Trajectory."""
    from ..sim.habitat_frame import from_habitat, yaw_from_habitat_quaternion
    from ..sim.navgrid import BENCHMARK_NAV, NAV_BOUNDS

    check_refused(source)
    key = source.key
    folder = Path(source.path)
    npz = folder / CONFIG_NPZ
    if not is_regular(npz):
        raise SourceError(key, f"no {CONFIG_NPZ} (or it is a link or not a regular file)")
    pos_h, quat, info = read_config_npz(npz, key)
    norms = np.linalg.norm(quat, axis=1)
    if (np.abs(norms - 1.0) > 1e-3).any():
        i = int(np.argmax(np.abs(norms - 1.0)))
        raise SourceError(key, f"{CONFIG_NPZ}: quaternion {i} has norm {norms[i]:.4f}; expected unit quaternions "
                               f"(x, y, z, w)")
    yaw, tilt = yaw_from_habitat_quaternion(quat)
    if (tilt > math.radians(MAX_TILT_DEG)).any():
        i = int(np.argmax(tilt))
        raise SourceError(key, f"{CONFIG_NPZ}: quaternion {i} tilts the agent {math.degrees(tilt[i]):.1f} deg off "
                               f"the vertical; benchmark agents only turn about Habitat's +y")
    xyz = from_habitat(pos_h)
    zr = float(xyz[:, 2].max() - xyz[:, 2].min())
    if zr > MAX_HEIGHT_RANGE_M:
        raise SourceError(key, f"{CONFIG_NPZ}: the nodes span {zr:.2f} m of height; an episode runs on one floor "
                               f"(at most {MAX_HEIGHT_RANGE_M} m)")
    size = frame_names(folder, len(xyz), key)
    frames = iter_frames(folder, len(xyz), size, int(cfg.get("jpeg_quality", 95)), key)
    camera = camera_from_info(info, size, key)
    spacing = _real(dict(DEFAULT_INFO, **(info or {})), "max_distance_between_images_in_topomap", key, 1e-3, 100.0)
    xy = xyz[:, :2].copy()
    level = float(xyz[0, 2])
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
    if arc[-1] <= 0:
        raise SourceError(key, f"{CONFIG_NPZ}: every node is at the same place")
    spec = {"kind": "mesh", "path": source.params["mesh"], "up": source.params["up"]}
    start = [float(xy[0, 0]), float(xy[0, 1]), float(yaw[0])]
    goal = [float(xy[-1, 0]), float(xy[-1, 1]), float(yaw[-1])]
    radius = NAVMESH_AGENT_RADIUS_M
    if info is not None and RADIUS_INFO in info:
        radius = _real(info, RADIUS_INFO, key, *NAV_BOUNDS["robot_radius_m"])
    nav = dict(BENCHMARK_NAV, robot_radius_m=radius)
    attrs = {
        "scene": spec,
        "purpose": "benchmark",
        "backend": "habitat",
        "spacing_m": spacing,
        "floor_z": level,
        "path_length_m": round(float(arc[-1]), 6),
        "start": start,
        "goal": goal,
        "episode": {"scene": spec, "start": start, "goal": goal, "floor_z": level, "camera": camera,
                    "robot_radius_m": radius, "nav": nav, "topomap_spacing_m": spacing, "path_length_m": round(float(arc[-1]), 6),
                    "backend": "habitat"},
        "imported": {"format": FORMAT, "scene": source.params["scene"], "agent": int(source.params["agent"]),
                     "glb_path": source.params["glb_path"], "info": info is not None,
                     "frame": "ours (x, y, z) = Habitat (x, -z, y); yaw = Habitat angle about +y + pi/2"},
    }
    if info is not None and "metricnet_episode_id" in info:
        attrs["imported"]["episode_id"] = str(info["metricnet_episode_id"])
    yield Trajectory(
        traj_id=safe_id(f"{source.params['scene']}_{int(source.params['agent']):04d}"),
        dataset=cfg.get("dataset", "habitat-benchmark"),
        source=key,
        images=frames,
        position=xy,
        yaw=yaw,
        time=arc / SPEED_MPS,
        camera=camera,
        robot="habitat-benchmark-agent",
        environment="sim",
        rate_hz=SPEED_MPS / spacing if spacing > 0 else 0.0,
        attrs=attrs,
    )


def import_cfg(scene_dir: str | Path, scene_up: str, jpeg_quality: int, name: str) -> dict:
    """The configuration recorded with an imported dataset (what the reader depends on, and the labels)."""
    from ..config import load_pipeline

    if not 1 <= int(jpeg_quality) <= 100:
        raise ValueError(f"--jpeg-quality must be in 1..100, got {jpeg_quality}")
    return {"dataset": name, "purpose": "benchmark", "importer": FORMAT, "scene_dir": str(Path(scene_dir).resolve()),
            "scene_up": scene_up, "jpeg_quality": int(jpeg_quality),
            "labels": load_pipeline("synth")["labels"], "store": {"sources_per_shard": 20}}


def import_episodes(src, scene_dir, out, *, scene_up: str = "z", jpeg_quality: int = 95,
                    name: str = "habitat-benchmark", workers: int = 1, force: bool = False):
    """Convert a benchmark folder into a benchmark-episode dataset; the store's BuildResult (exit code 0 or 3)."""
    from ..store.builder import build_dataset

    root, sources = discover_episodes(src, scene_dir, scene_up)
    cfg = import_cfg(scene_dir, scene_up, jpeg_quality, name)
    return build_dataset(out, name, sources, read_episode, cfg, workers=workers, force=force,
                         input_root=str(root))

