"""CPU ray-casting renderer (Embree, as shipped with embreex): one ray per pixel, exact for every camera model.

``Renderer(scene).render_batch(poses, camera)`` renders many robot poses in one call; rays of several frames go to
Embree together, and frames are spread over threads (Embree releases the GIL). Rays are cast 16 at a time,
each packet a 4 x 4 block of pixels (``tile_order``), through Embree's packet traversal (``embree_packet.py``, a
compiled loop) where it loads, else one at a time through embreex's ``run``: the same hits either way
(``ray_kernel`` selects). Colours are the scene's face
colours lit by two fixed directional lights plus ambient (precomputed per face, so shading is one table lookup).
Depth is *range* along each ray in metres (see ``camera.py``); 0 where there is no measurement.

Textured scenes (``Scene.textured``: UVs, materials or vertex colours) are rendered *unlit*, as Habitat does
(photographic textures carry their own lighting): each hit's colour comes from ``texture.TextureSampler`` at
the hit's barycentric coordinates, with a mip level from the ray footprint (range x pixel angle / |cos
incidence|), so distant floors do not alias. Hits are shaded by a compiled numba kernel (``texture_kernel.py``,
GIL released, colours written straight into the frame), byte-identical to the numpy sampler, which is used
where numba is unavailable (``texture_kernel="numpy"`` selects it). Untextured scenes keep the lit flat shading
above.

Anti-aliasing (``antialias=True``): pixels on a visible edge (R+G+B differs from a 4-neighbour's by more than
``_AA_THRESHOLD``) get two more rays at sub-pixel offsets (-0.3, -0.3) and (+0.3, +0.3), averaged with the centre
sample; typically ~10% of the pixels, so it costs about a third more, not 3x. Depth always comes from the
pixel-centre ray. On textured scenes the sub-rays sample the textures too.

Per-frame work outside Embree and the texture kernel is compiled too (``render_kernel.py``): the scatter of the
hits into pixels, and anti-aliasing's edge detection, sub-ray gathers and averaging, integer arithmetic and copies
with the bytes of the numpy passes kept for where numba is unavailable. A camera's rays, pixel angles and
sub-pixel rays are computed once per camera geometry (model, size, intrinsics, pitch, field of view) and reused.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from .camera import Camera
from .scene_mesh import Scene
from .texture import TextureSampler, compiled_kernel, footprint_log2, pixel_angles

BACKGROUND = (0, 0, 0)
_FRAME_RAYS = 1 << 16  # rays sent to Embree per call (several small frames are grouped to reach it)
_TILE = 4  # pixels a side of the block of rays cast as one 16-ray packet
_AA_PIXELS = 1 << 20  # pixels per compiled anti-aliasing pass (its buffers: about 62 bytes a pixel)
_AA_THRESHOLD = 48  # difference of R+G+B (0..765) between neighbours that marks a visible edge
_NO_PA = np.zeros(1, np.float32)
_BG = np.array(BACKGROUND, np.uint8)


def tile_order(valid: np.ndarray, tile: int = _TILE) -> np.ndarray:
    """Flat indices of the True pixels of the (H, W) mask ``valid``, ordered tile by tile (``tile`` x ``tile``
    blocks in row-major order, row-major within a block). A packet of 16 consecutive rays then spans a 4 x 4
    block of nearby directions instead of a 16 x 1 strip of a row, so its rays traverse the same BVH nodes;
    which hit each ray finds does not depend on the order."""
    h, w = valid.shape
    yy, xx = np.nonzero(valid)
    order = np.lexsort((xx % tile, yy % tile, xx // tile, yy // tile))
    return (yy[order] * w + xx[order]).astype(np.int64)


def shade_faces(scene: Scene, ambient: float = 0.38) -> np.ndarray:
    """(F + 1, 3) uint8: lit colour per face and the background in the last row (index -1 = miss)."""
    n = scene.face_normals()
    l1 = np.array([0.35, 0.25, 0.9])
    l1 /= np.linalg.norm(l1)
    l2 = np.array([-0.8, 0.55, 0.2])
    l2 /= np.linalg.norm(l2)
    k = ambient + (1.0 - ambient) * (0.62 * np.abs(n @ l1) + 0.38 * np.abs(n @ l2))
    lit = np.clip(scene.face_colors.astype(np.float64) * k[:, None], 0, 255)
    return np.concatenate([np.rint(lit).astype(np.uint8), np.array([BACKGROUND], np.uint8)])


_GEOMETRY = ("fx", "fy", "cx", "cy", "xi", "alpha", "pitch", "max_fov_deg")


def _geometry_key(camera: Camera) -> tuple:
    """What a camera's rays depend on (not its height or notes), exactly (floats by their hex form: -0.0 and 0.0
    differ)."""
    return (camera.model, camera.width, camera.height) + tuple(float(getattr(camera, k)).hex() for k in _GEOMETRY)


class _CameraRays:
    """A camera's rays, computed once: robot-frame directions of the valid pixels in tile order and their flat
    pixel indices, the pixels outside the field of view (``invalid``); on demand the per-pixel angles (mip
    selection), tiled for k frames, and the S sub-pixel rays of anti-aliasing with their valid mask."""

    def __init__(self, camera: Camera):
        self.camera = camera
        d, valid = camera.rays()
        self.idx = tile_order(valid)
        self.dirs = (d.reshape(-1, 3)[self.idx] @ camera.robot_from_camera().T).astype(np.float32)
        P, idx = len(self.idx), self.idx
        self.identity = P == camera.width * camera.height and (P == 0 or (bool(idx[-1] == P - 1)
                                                                         and bool((np.diff(idx) == 1).all())))
        self.invalid = np.setdiff1d(np.arange(camera.width * camera.height, dtype=np.int64), self.idx)
        self._pa = None
        self._pat = None
        self._sub = None

    def pixel_angles(self) -> np.ndarray:
        """(H*W,) float32 angular size of every pixel (radians)."""
        if self._pa is None:
            u, v = self.camera.pixel_grid()
            self._pa = pixel_angles(self.camera, u, v).reshape(-1)
        return self._pa

    def tiled_pixel_angles(self, k: int) -> np.ndarray:
        """(k * P,) float32 pixel angles of the valid pixels of k frames."""
        if self._pat is None or len(self._pat) < k * len(self.idx):
            self._pat = np.tile(self.pixel_angles()[self.idx], max(k, 1))
        return self._pat[:k * len(self.idx)]

    def sub_rays(self) -> tuple[np.ndarray, np.ndarray]:
        """(H*W, S, 3) float32 robot-frame directions of S sub-pixel rays per pixel, and their (H*W, S) valid
        mask."""
        if self._sub is None:
            u, v = self.camera.pixel_grid()
            offs = np.array([[-0.3, -0.3], [0.3, 0.3]])
            d, ok = self.camera.rays_at(u.reshape(-1, 1) + offs[None, :, 0], v.reshape(-1, 1) + offs[None, :, 1])
            self._sub = ((d @ self.camera.robot_from_camera().T).astype(np.float32), ok)
        return self._sub


class Renderer:
    """Renders RGB and range depth of ``scene`` from robot poses (x, y, yaw) with a ``Camera``."""

    def __init__(self, scene: Scene, *, antialias: bool = False, threads: int | None = None, ambient: float = 0.38,
                 mip: str = "trilinear", texture_kernel: str = "auto", ray_kernel: str = "auto"):
        """``mip``: how textured scenes pick texture detail, "trilinear" (two mip levels blended) or "nearest"
        (the nearest level, bilinear within it; faster). ``texture_kernel``: how textured hits are shaded,
        "numba" (the compiled kernel of ``texture_kernel.py``), "numpy" (the vectorised reference sampler, the
        same bytes, slower) or "auto" (numba where it is importable and compiles, else numpy). ``ray_kernel``:
        how rays are cast, "packet" (16 at a time, ``embree_packet.py``), "embreex" (one at a time through
        embreex's ``run``; the same hits, slower) or "auto" (packets where they load, else embreex)."""
        if texture_kernel not in ("auto", "numba", "numpy"):
            raise ValueError(f"texture_kernel must be 'auto', 'numba' or 'numpy', got {texture_kernel!r}")
        if ray_kernel not in ("auto", "packet", "embreex"):
            raise ValueError(f"ray_kernel must be 'auto', 'packet' or 'embreex', got {ray_kernel!r}")
        self.scene = scene
        self.antialias = bool(antialias)
        self.threads = max(1, int(threads if threads else (os.cpu_count() or 1)))
        self.origin = np.floor(scene.bounds.mean(axis=0))  # float32 precision around the scene centre
        verts = (scene.vertices - self.origin).astype(np.float32)
        faces = np.ascontiguousarray(scene.faces, dtype=np.int32)
        self._packets = None
        self._embree = None
        if ray_kernel != "embreex":
            from .embree_packet import PacketScene, available

            ok, why = available()
            if ok:
                self._packets = PacketScene(verts, faces)
            elif ray_kernel == "packet":
                raise RuntimeError(f"ray_kernel='packet' but packet casting is unavailable ({why})")
        if self._packets is None:
            from embreex import rtcore_scene
            from embreex.mesh_construction import TriangleMesh

            self._embree = rtcore_scene.EmbreeScene()
            self._mesh = TriangleMesh(scene=self._embree, vertices=verts, indices=faces)
        self.ray_kernel = "packet" if self._packets is not None else "embreex"
        self.lut = shade_faces(scene, ambient)
        self.lum = self.lut.sum(axis=1, dtype=np.int16)  # brightness per face (edge detection)
        self.sampler = TextureSampler(scene, mip=mip) if scene.textured else None
        self._kernel = None
        if self.sampler is not None and texture_kernel != "numpy":
            self._kernel = compiled_kernel()
            if self._kernel is not None:
                from .texture_kernel import footprint_into

                self._footprint = footprint_into
            if self._kernel is None and texture_kernel == "numba":
                raise RuntimeError("texture_kernel='numba' but the compiled kernel is unavailable (is numba "
                                   "installed?)")
        self._ray_cache: dict[tuple, _CameraRays] = {}
        self._rk = _render_kernels()
        self._pool = ThreadPoolExecutor(self.threads) if self.threads > 1 else None

    def close(self):
        if self._pool is not None:
            self._pool.shutdown()
            self._pool = None

    def _intersect(self, origins: np.ndarray, directions: np.ndarray, per_origin: int = 1) -> dict:
        """Closest hits of float32 rays ``directions`` (N, 3) from ``origins[i // per_origin]`` (scene frame):
        primID (-1 = miss), tfar (1e37 = miss), u, v, Ng, by packets or embreex (the same values)."""
        if self._packets is not None:
            return self._packets.intersect(origins, directions, per_origin)
        o = np.asarray(origins, dtype=np.float32)
        if per_origin > 1:
            o = np.repeat(o, per_origin, axis=0)[:len(directions)]
        return self._embree.run(np.ascontiguousarray(o), np.ascontiguousarray(directions, dtype=np.float32),
                                output=1)

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass

    # ------------------------------------------------------------------ rays
    def _rays(self, camera: Camera) -> "_CameraRays":
        """The cached ray geometry of ``camera`` (directions, pixel order, pixel angles, sub-pixel rays)."""
        key = _geometry_key(camera)
        hit = self._ray_cache.get(key)
        if hit is None:
            if len(self._ray_cache) >= 32:
                self._ray_cache.clear()
            hit = self._ray_cache[key] = _CameraRays(camera)
        return hit

    def _shade_hits(self, res: dict, d: np.ndarray, pa: np.ndarray) -> np.ndarray:
        """(N, 3) uint8 unlit texture colours of Embree results ``res`` (output=1) for rays ``d`` (N, 3) with
        pixel angles ``pa`` (N,); background where a ray missed."""
        prim = np.asarray(res["primID"])
        hit = np.flatnonzero(prim >= 0)
        if len(hit) == 0:
            out = np.empty((len(prim), 3), np.uint8)
            out[:] = BACKGROUND
            return out
        every = len(hit) == len(prim)  # indoors most rays hit: skip the gathers

        def sel(a):
            return a if every else a[hit]

        ng = sel(np.asarray(res["Ng"], dtype=np.float32))
        cos = np.einsum("ij,ij->i", sel(d), ng) / np.sqrt(np.maximum(np.einsum("ij,ij->i", ng, ng), np.float32(1e-30)))
        lod = footprint_log2(sel(np.asarray(res["tfar"], dtype=np.float32)), sel(pa), cos)
        col = self.sampler.shade(sel(prim), sel(np.asarray(res["u"])), sel(np.asarray(res["v"])), lod)
        if every:
            return col
        out = np.empty((len(prim), 3), np.uint8)
        out[:] = BACKGROUND
        out[hit] = col
        return out

    def _shade_rays(self, res: dict, d: np.ndarray, pa: np.ndarray, out: np.ndarray, idx=None, hw: int = 0):
        """Unlit texture colours of Embree results ``res`` (output=1) for rays ``d`` (N, 3) with pixel angles
        ``pa`` (N,), written into ``out`` ((R, 3) uint8) at ray i's row, or with ``idx`` at pixel idx[i % P] of
        frame i // P (``hw`` rows per frame); background where a ray missed. The compiled kernel where there
        is one, else ``_shade_hits``: the same bytes."""
        if self._kernel is None:
            col = self._shade_hits(res, d, pa)
            if idx is None:
                out[:len(col)] = col
            else:
                P = len(idx)
                o3 = out.reshape(-1, hw, 3)
                o3[:len(col) // P, idx] = col.reshape(-1, P, 3)
            return
        c = np.ascontiguousarray
        f32 = np.float32
        lod = np.empty(len(d), f32)  # the footprint's log2 argument (compiled, numpy's float32 arithmetic), then log2
        self._footprint(c(d, dtype=f32), c(res["Ng"], dtype=f32), c(res["tfar"], dtype=f32), c(pa, dtype=f32), lod)
        np.log2(lod, out=lod)
        self.sampler.shade_into(out, res["primID"], res["u"], res["v"], lod, BACKGROUND, idx=idx, hw=hw)

    def cast(self, origins: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World-frame rays (N, 3) -> (face index or -1, range in metres; inf for a miss). Directions must be unit."""
        o = np.ascontiguousarray(np.asarray(origins, dtype=np.float64) - self.origin, dtype=np.float32)
        d = np.ascontiguousarray(directions, dtype=np.float32)
        res = self._intersect(o, d)
        prim = np.asarray(res["primID"], dtype=np.int64)
        dist = np.where(prim >= 0, np.asarray(res["tfar"], dtype=np.float64), np.inf)
        return prim, dist

    # ------------------------------------------------------------------ rendering
    def render(self, x: float, y: float, yaw: float, camera: Camera, floor_z: float = 0.0):
        """One frame: (rgb uint8 (H, W, 3), depth float32 (H, W) range in metres, 0 = none)."""
        rgb, depth = self.render_batch(np.array([[x, y, yaw]], dtype=np.float64), camera, floor_z=floor_z)
        return rgb[0], depth[0]

    def render_batch(self, poses, camera: Camera, floor_z=0.0):
        """Poses (N, 3) of (x, y, yaw) -> rgb (N, H, W, 3) uint8 and depth (N, H, W) float32 (range, metres).

        ``floor_z``: floor height under each pose (scalar or (N,)), the camera is ``camera.height_m`` above it.
        """
        poses = np.asarray(poses, dtype=np.float64).reshape(-1, 3)
        n = len(poses)
        fz = np.broadcast_to(np.asarray(floor_z, dtype=np.float64), (n,))
        H, W = camera.height, camera.width
        rgb = np.empty((n, H * W, 3), np.uint8)  # every pixel is written (misses and invalid rays: background, 0)
        depth = np.empty((n, H * W), np.float32)
        if n == 0:
            return rgb.reshape(n, H, W, 3), depth.reshape(n, H, W)
        rays = self._rays(camera)
        per_call = max(1, _FRAME_RAYS // max(1, len(rays.idx)))
        groups = [list(range(i, min(n, i + per_call))) for i in range(0, n, per_call)]
        if self.sampler is not None:  # what the workers read, built here once
            rays.tiled_pixel_angles(min(n, per_call))
        if self.antialias:
            rays.sub_rays()
            if self.sampler is not None:
                rays.pixel_angles()

        def work(frames):
            self._render_frames(frames, poses, fz, camera, rays, rgb, depth)

        if self._pool is None or len(groups) == 1:
            for g in groups:
                work(g)
        else:
            list(self._pool.map(work, groups))
        return rgb.reshape(n, H, W, 3), depth.reshape(n, H, W)

    def _render_frames(self, frames, poses, fz, camera, rays, rgb, depth):
        dirs, idx = rays.dirs, rays.idx
        P = len(idx)
        f0, f1 = frames[0], frames[-1] + 1  # groups are contiguous
        k = f1 - f0
        c, s = np.cos(poses[f0:f1, 2]), np.sin(poses[f0:f1, 2])
        rt = np.zeros((k, 3, 3), np.float32)  # transposed yaw rotations: row vectors times rt
        rt[:, 0, 0], rt[:, 0, 1], rt[:, 1, 0], rt[:, 1, 1], rt[:, 2, 2] = c, s, -s, c, 1.0
        d_all = np.matmul(dirs[None], rt)
        org = np.stack([poses[f0:f1, 0], poses[f0:f1, 1], fz[f0:f1] + camera.height_m], 1) - self.origin
        res = self._intersect(org.astype(np.float32), d_all.reshape(-1, 3), per_origin=P)
        prim = np.asarray(res["primID"]).reshape(k, P)
        tfar = np.asarray(res["tfar"], dtype=np.float32).reshape(k, P)
        identity = rays.identity and P == rgb.shape[1]
        if self._rk is not None:
            pf = np.empty((k, rgb.shape[1]), np.int32)
            self._rk.scatter_hits(np.asarray(prim, dtype=np.int32), tfar, idx, rays.invalid, pf, depth[f0:f1],
                                  rgb[f0:f1], _BG, self.sampler is not None)
        elif identity:
            pf = prim
            depth[f0:f1] = tfar
        else:  # scatter the 4-byte face ids once, then gather colours for whole frames (cheaper than RGB scatter)
            pf = np.full((k, rgb.shape[1]), -1, np.int32)
            pf[:, idx] = prim
            depth[f0:f1, idx] = tfar
        if self._rk is None:
            np.copyto(depth[f0:f1], np.float32(0.0), where=pf < 0)
        if self.sampler is None:
            for j in range(k):
                np.take(self.lut, pf[j], axis=0, out=rgb[f0 + j])  # index -1 (miss / outside the FOV) = background
        else:
            if not identity and self._rk is None:
                rgb[f0:f1] = BACKGROUND
            self._shade_rays(res, d_all.reshape(-1, 3), rays.tiled_pixel_angles(k),
                             rgb[f0:f1].reshape(-1, 3), idx=None if identity else idx, hw=rgb.shape[1])
        if self.antialias:
            if self._rk is not None:
                self._antialias(f0, f1, rt, org, camera, rays, rgb, pf)
            else:
                lum = self.lum[pf] if self.sampler is None else rgb[f0:f1].sum(axis=2, dtype=np.int16)
                self._antialias_numpy(f0, f1, rt, org, camera, rays, rgb, lum)

    def _antialias(self, f0, f1, rt, org, camera, rays, rgb, pf):
        """Re-cast pixels on a visible edge (brightness differs from a 4-neighbour's) with 2 more sub-pixel rays:
        edge detection, the sub-rays' gathers and the averaging compiled (``render_kernel``), the bytes of
        ``_antialias_numpy``. Frames go through in chunks of at most ``_AA_PIXELS`` pixels: the edge buffers are
        sized for every pixel of a chunk (a camera with few valid pixels puts many frames in one call)."""
        per = max(1, _AA_PIXELS // (camera.height * camera.width))
        for j in range(0, f1 - f0, per):
            j1 = min(f1 - f0, j + per)
            self._antialias_chunk(f0 + j, f0 + j1, rt[j:j1], org[j:j1], camera, rays, rgb, pf[j:j1])

    def _antialias_chunk(self, f0, f1, rt, org, camera, rays, rgb, pf):
        H, W = camera.height, camera.width
        k = f1 - f0
        sub, ok = rays.sub_rays()
        ns = sub.shape[1]
        flat = rgb[f0:f1]
        textured = self.sampler is not None
        pa = rays.pixel_angles() if textured else _NO_PA
        cap = k * H * W
        fr = np.empty(cap, np.int64)
        pix = np.empty(cap, np.int64)
        d = np.empty((cap, ns, 3), np.float32)
        okd = np.empty((cap, ns), np.bool_)
        pad = np.empty((cap, ns), np.float32)
        o = np.empty((cap, 3), np.float32)
        pf = np.ascontiguousarray(pf, dtype=np.int32)
        E = self._rk.edge_rays(flat, self.lum, pf, textured, H, W, _AA_THRESHOLD, sub, ok, pa, org.astype(np.float32),
                               fr, pix, d, okd, pad, o)
        if E == 0:
            return
        fr, pix, d, okd, pad, o = fr[:E], pix[:E], d[:E], okd[:E], pad[:E], o[:E]
        if k == 1:
            d = d @ rt[0]
        else:
            bounds = np.searchsorted(fr, np.arange(k + 1))
            for j in range(k):
                a, b = bounds[j], bounds[j + 1]
                if b > a:
                    d[a:b] = d[a:b] @ rt[j]
        res = self._intersect(o, d.reshape(-1, 3), per_origin=ns)
        res["primID"] = np.where(okd.reshape(-1), np.asarray(res["primID"]), -1)
        if textured:
            col = np.empty((E * ns, 3), np.uint8)
            self._shade_rays(res, d.reshape(-1, 3), pad.reshape(-1), col)
        else:  # the lit face colours; -1 (a miss, or a sub-ray outside the field of view) is the background row
            col = self.lut[res["primID"]]
        self._rk.average_into(flat, fr, pix, col.reshape(E, ns, 3))

    def _antialias_numpy(self, f0, f1, rt, org, camera, rays, rgb, lum):
        """``_antialias`` in numpy (where numba is unavailable): the same bytes."""
        H, W = camera.height, camera.width
        lum = lum.reshape(-1, H, W)
        dh = np.abs(lum[:, :, 1:] - lum[:, :, :-1]) > _AA_THRESHOLD
        dv = np.abs(lum[:, 1:] - lum[:, :-1]) > _AA_THRESHOLD
        edge = np.zeros(lum.shape, bool)
        edge[:, :, 1:] |= dh
        edge[:, :, :-1] |= dh
        edge[:, 1:] |= dv
        edge[:, :-1] |= dv
        fr, pix = np.nonzero(edge.reshape(len(lum), -1))
        if len(fr) == 0:
            return
        sub, ok = rays.sub_rays()
        d = sub[pix]  # (E, 4, 3)
        bounds = np.searchsorted(fr, np.arange(len(lum) + 1))
        for j in range(len(lum)):
            a, b = bounds[j], bounds[j + 1]
            if b > a:
                d[a:b] = d[a:b] @ rt[j]
        ns = d.shape[1]
        o = org.astype(np.float32)[fr]
        flat = rgb[f0:f1]
        if self.sampler is None:
            p = np.asarray(self._intersect(o, d.reshape(-1, 3), per_origin=ns)["primID"]).reshape(-1, ns)
            p = np.where(ok[pix], p, -1)
            col = self.lut[p].sum(axis=1, dtype=np.uint16) + flat[fr, pix]
        else:
            d = d.reshape(-1, 3)
            res = self._intersect(o, d, per_origin=ns)
            res["primID"] = np.where(ok[pix].reshape(-1), np.asarray(res["primID"]), -1)
            pa = np.repeat(rays.pixel_angles()[pix], ns)
            sub = np.empty((len(d), 3), np.uint8)
            self._shade_rays(res, d, pa, sub)
            sub = sub.reshape(-1, ns, 3)
            col = sub.sum(axis=1, dtype=np.uint16) + flat[fr, pix]
        flat[fr, pix] = ((col + (ns + 1) // 2) // (ns + 1)).astype(np.uint8)


_RENDER_KERNELS: list = []


def _render_kernels():
    """The compiled pixel scatter and anti-aliasing passes (``render_kernel``), compiled or loaded from numba's
    cache on first use; None where numba is unavailable or compiling fails (the numpy passes then run, the same
    bytes)."""
    if not _RENDER_KERNELS:
        k = None
        if os.environ.get("METRICNET_TEXTURE_KERNEL", "").strip().lower() != "numpy":
            try:
                from . import render_kernel

                render_kernel.warm()
                k = render_kernel
            except Exception:  # no numba, a broken LLVM: the numpy passes
                k = None
        _RENDER_KERNELS.append(k)
    return _RENDER_KERNELS[0]
