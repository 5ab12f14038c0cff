"""Per-hit colours of a textured ``Scene``: UV interpolation, KHR_texture_transform, wrap modes, mip-mapped
bilinear (trilinear) sampling of base-colour textures, baseColorFactor and vertex colours, all vectorised.

``TextureSampler(scene).shade(prim, bu, bv, lod)`` gives (N, 3) uint8 colours of N ray hits from Embree's
primitive ids and barycentrics (hit = (1 - bu - bv) * v0 + bu * v1 + bv * v2) and ``lod``, log2 of each ray's
footprint in metres on the surface (``footprint_log2``: range * pixel angle / |cos incidence|). The mip level
is that footprint in texels of the face's material (log2 footprint + the face's log2 texels per metre), as GPUs
choose it from screen-space UV derivatives; levels are blended linearly (``mip="trilinear"``) or the nearest is
taken (``mip="nearest"``).

Colours are unlit display values: ``factor * texture * vertex colour / 255`` (each where the face has it).

Memory: every material's mip chain lives in one packed uint32 (RGBX) array, 4/3 of the level-0 texels;
``MAX_ATLAS_TEXELS`` bounds it (materials are halved, largest first, until the chain fits, with a warning).
"""

from __future__ import annotations

import warnings

import numpy as np

from .scene_mesh import CLAMP_TO_EDGE, REPEAT, Scene

MAX_ATLAS_TEXELS = 1 << 28  # 256 M texels of mip chains (1 GiB as RGBX)


def _mip_chain(img: np.ndarray) -> list[np.ndarray]:
    """Level 0 and its 2x2-box-filtered halvings down to 1x1, each (h, w, 3) uint8."""
    import cv2

    lv = [np.ascontiguousarray(img[..., :3])]
    while lv[-1].shape[0] > 1 or lv[-1].shape[1] > 1:
        h, w = lv[-1].shape[:2]
        nh, nw = max(1, h // 2), max(1, w // 2)
        nxt = cv2.resize(lv[-1], (nw, nh), interpolation=cv2.INTER_AREA)
        lv.append(np.ascontiguousarray(nxt.reshape(nh, nw, 3)))
    return lv


def _pack(img: np.ndarray) -> np.ndarray:
    """(h, w, 3) uint8 -> (h * w,) uint32 with bytes R, G, B, 0 (little-endian view order)."""
    out = np.zeros((img.shape[0] * img.shape[1], 4), np.uint8)
    out[:, :3] = img.reshape(-1, 3)
    return out.view(np.uint32).reshape(-1)


def _wrap(i: np.ndarray, n: np.ndarray, mode: np.ndarray | int) -> np.ndarray:
    """Integer texel coordinates i wrapped into [0, n) by glTF wrap mode (scalar or per element)."""
    if np.isscalar(mode):
        if mode == REPEAT:
            return np.mod(i, n)
        if mode == CLAMP_TO_EDGE:
            return np.clip(i, 0, n - 1)
        m = np.mod(i, 2 * n)
        return np.where(m < n, m, 2 * n - 1 - m)
    r = np.mod(i, n)
    c = np.clip(i, 0, n - 1)
    m = np.mod(i, 2 * n)
    m = np.where(m < n, m, 2 * n - 1 - m)
    return np.where(mode == REPEAT, r, np.where(mode == CLAMP_TO_EDGE, c, m))


class TextureSampler:
    """Colours of ray hits on a textured Scene (see the module docstring)."""

    def __init__(self, scene: Scene, mip: str = "trilinear"):
        if mip not in ("trilinear", "nearest"):
            raise ValueError(f"mip must be 'trilinear' or 'nearest', got {mip!r}")
        self.mip = mip
        F = scene.num_faces
        mats = list(scene.materials)
        fm = scene.face_material if scene.face_material is not None else np.full(F, -1, np.int32)
        images = [m.image for m in mats]
        images = self._fit(images)
        # per-face constant colour (faces without a texture) and the textured flag
        has_img = np.array([img is not None for img in images] + [False])  # index -1 -> False
        factor = np.array([m.factor[:3] for m in mats] + [(1.0, 1.0, 1.0)], np.float32)
        self.face_tex = has_img[fm]
        const = scene.face_colors.astype(np.float32)
        if scene.face_vertex_colors is not None:
            const[fm < 0] = 255.0  # faces without a material show their vertex colours
        with_mat = fm >= 0
        const[with_mat & ~self.face_tex] = 255.0 * factor[fm[with_mat & ~self.face_tex]]
        self.face_const = const
        self.face_mat = fm.astype(np.int32)
        self.factor = factor  # (M + 1, 3); row -1 = no material
        self.vcol = None if scene.face_vertex_colors is None else scene.face_vertex_colors
        self.any_tex = bool(self.face_tex.any())
        self.all_tex = bool(self.face_tex.all())
        self.unit_factor = bool(np.all(factor == 1.0))
        if not self.any_tex:
            return
        # UVs with each material's texture transform applied (affine maps commute with barycentric interpolation)
        uv = scene.face_uv.astype(np.float64)
        for k, m in enumerate(mats):
            if images[k] is None or np.array_equal(m.uv_transform, np.eye(3)):
                continue
            sel = fm == k
            t = m.uv_transform
            uv[sel] = np.einsum("fcj,kj->fck", uv[sel], t[:2, :2]) + t[:2, 2]
        self.uv = uv.astype(np.float32)
        # mip chains packed into one atlas; tables (M, L) of offset, width, height per level
        built: dict[int, list] = {}  # one chain per distinct image (materials may share one)
        for img in images:
            if img is not None and id(img) not in built:
                built[id(img)] = _mip_chain(img)
        chains = [None if img is None else built[id(img)] for img in images]
        L = max(len(c) for c in chains if c is not None) + 1  # + 1: trilinear reads level l + 1 of the last (1x1)
        M = len(mats)
        self.levels = np.array([len(c) - 1 if c else 0 for c in chains], np.int32)
        self.levels_f = self.levels.astype(np.float32)
        off = np.zeros((M, L), np.int64)
        wt = np.ones((M, L), np.int32)
        ht = np.ones((M, L), np.int32)
        parts, pos, placed = [], 0, {}
        for k, c in enumerate(chains):
            if c is None:
                continue
            if id(c) not in placed:  # the first material with this image lays its chain out
                starts = []
                for lvl in c:
                    parts.append(_pack(lvl))
                    starts.append(pos)
                    pos += lvl.shape[0] * lvl.shape[1]
                placed[id(c)] = starts
            starts = placed[id(c)]
            for li in range(L):
                j = min(li, len(c) - 1)
                off[k, li] = starts[j]
                ht[k, li], wt[k, li] = c[j].shape[:2]
        self.atlas = np.concatenate(parts)
        if len(self.atlas) >= 1 << 31:
            raise ValueError("textures too large to index")
        self.L = L
        self.off = off.reshape(-1).astype(np.int32)
        self.wt = wt.reshape(-1)
        self.ht = ht.reshape(-1)
        self.wrap_s = np.array([m.wrap_s for m in mats], np.int32)
        self.wrap_t = np.array([m.wrap_t for m in mats], np.int32)
        used = has_img[:-1]
        self.repeat_only = bool(np.all(self.wrap_s[used] == REPEAT) and np.all(self.wrap_t[used] == REPEAT))
        self.uniform_wrap = (len(set(self.wrap_s[has_img[:-1]])) == 1 and len(set(self.wrap_t[has_img[:-1]])) == 1)
        # log2 texels per metre at level 0, per face (0 for untextured faces)
        tri = scene.vertices[scene.faces]
        wa = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
        d1, d2 = uv[:, 1] - uv[:, 0], uv[:, 2] - uv[:, 0]
        ua = 0.5 * np.abs(d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0])
        k = np.where(self.face_tex, fm, 0)
        texels = ua * wt[k, 0].astype(np.float64) * ht[k, 0]
        with np.errstate(divide="ignore", invalid="ignore"):
            dens = 0.5 * np.log2(texels / wa)
        self.face_lod = np.where(np.isfinite(dens), dens, -30.0).astype(np.float32)

    @staticmethod
    def _fit(images: list) -> list:
        """Halve the largest textures until all mip chains fit in MAX_ATLAS_TEXELS."""
        import cv2

        images = list(images)

        def total():
            distinct = {id(img): img for img in images if img is not None}.values()
            return sum(img.shape[0] * img.shape[1] * 4 // 3 + 1 for img in distinct)

        if total() <= MAX_ATLAS_TEXELS:
            return images
        warnings.warn(f"textures need {total()} texels with mip-maps, more than {MAX_ATLAS_TEXELS}; "
                      f"rendering the largest at reduced resolution", stacklevel=3)
        while total() > MAX_ATLAS_TEXELS:
            k = max((i for i, img in enumerate(images) if img is not None),
                    key=lambda i: images[i].shape[0] * images[i].shape[1])
            h, w = images[k].shape[:2]
            if h * w <= 1:
                break
            images[k] = cv2.resize(images[k][..., :3], (max(1, w // 2), max(1, h // 2)),
                                   interpolation=cv2.INTER_AREA).reshape(max(1, h // 2), max(1, w // 2), 3)
        return images

    # ------------------------------------------------------------------ sampling
    def _bilinear(self, m, lv, u, v):
        """(n, 4) float32 colours (RGB and a zero channel) at mip level lv (int32 (n,)) of materials m (int32)."""
        k = m * np.int32(self.L) + lv
        w, h, off = self.wt[k], self.ht[k], self.off[k]
        x = u * w - np.float32(0.5)
        y = v * h - np.float32(0.5)
        x0 = np.floor(x)
        y0 = np.floor(y)
        fx = (x - x0)[:, None]
        fy = (y - y0)[:, None]
        x0 = x0.astype(np.int32)
        y0 = y0.astype(np.int32)
        x1 = x0 + 1
        y1 = y0 + 1
        if self.repeat_only:  # u, v already in [0, 1): x0 in [-1, w - 1], x1 in [0, w]
            xa = np.where(x0 < 0, x0 + w, x0)
            xb = np.where(x1 >= w, x1 - w, x1)
            ya = np.where(y0 < 0, y0 + h, y0) * w + off
            yb = np.where(y1 >= h, y1 - h, y1) * w + off
        else:
            if self.uniform_wrap:
                ws, wt_ = int(self.wrap_s[m[0]]), int(self.wrap_t[m[0]])
            else:
                ws, wt_ = self.wrap_s[m], self.wrap_t[m]
            xa, xb = _wrap(x0, w, ws), _wrap(x1, w, ws)
            ya, yb = _wrap(y0, h, wt_) * w + off, _wrap(y1, h, wt_) * w + off
        at = self.atlas

        def get(i):
            return at[i].view(np.uint8).reshape(-1, 4).astype(np.float32)

        a = get(ya + xa)
        a += (get(ya + xb) - a) * fx
        b = get(yb + xa)
        b += (get(yb + xb) - b) * fx
        a += (b - a) * fy
        return a

    def shade(self, prim: np.ndarray, bu: np.ndarray, bv: np.ndarray, lod: np.ndarray) -> np.ndarray:
        """(N, 3) uint8 colours of hits on faces ``prim`` (all >= 0) at barycentrics bu, bv; ``lod``: log2 of
        the ray footprint in metres (see ``footprint_log2``)."""
        prim = np.asarray(prim, dtype=np.int32)
        bu = np.asarray(bu, dtype=np.float32)
        bv = np.asarray(bv, dtype=np.float32)
        lod = np.asarray(lod, dtype=np.float32)
        col = None
        if self.any_tex:
            if self.all_tex:
                t, f, a, b, ld = None, prim, bu, bv, lod
            else:
                t = np.flatnonzero(self.face_tex[prim])
                f, a, b, ld = prim[t], bu[t], bv[t], lod[t]
            if len(f):
                uv = self.uv[f]  # (n, 3, 2)
                w0 = 1.0 - a - b
                u = w0 * uv[:, 0, 0] + a * uv[:, 1, 0] + b * uv[:, 2, 0]
                v = w0 * uv[:, 0, 1] + a * uv[:, 1, 1] + b * uv[:, 2, 1]
                if self.repeat_only:  # wrap in float first: exact for any UV magnitude, cheaper texel wrapping
                    u -= np.floor(u)
                    v -= np.floor(v)
                m = self.face_mat[f]
                lvl = np.clip(ld + self.face_lod[f], np.float32(0.0), self.levels_f[m])
                if self.mip == "nearest":
                    c = self._bilinear(m, np.rint(lvl).astype(np.int32), u, v)
                else:
                    l0 = np.floor(lvl)
                    fl = (lvl - l0)[:, None]
                    l0 = l0.astype(np.int32)
                    c = self._bilinear(m, l0, u, v)
                    c += (self._bilinear(m, l0 + 1, u, v) - c) * fl  # level L + 1 of the last level is itself
                c = c[:, :3]
                if not self.unit_factor:
                    c *= self.factor[m]
                if t is None:
                    col = c
                else:
                    col = self.face_const[prim]
                    col[t] = c
        if col is None:
            col = self.face_const[prim]
        if self.vcol is not None:
            vc = self.vcol[prim].astype(np.float32)  # (N, 3, 3)
            w0 = (1.0 - bu - bv)[:, None]
            col *= (w0 * vc[:, 0] + bu[:, None] * vc[:, 1] + bv[:, None] * vc[:, 2]) * np.float32(1.0 / 255.0)
        col += np.float32(0.5)
        np.clip(col, 0, 255, out=col)
        return col.astype(np.uint8)


def footprint_log2(dist: np.ndarray, pixel_angle: np.ndarray, cos_incidence: np.ndarray) -> np.ndarray:
    """log2 of a ray's footprint on the surface in metres: range * pixel angle / max(|cos incidence|, 1/64)."""
    c = np.maximum(np.abs(cos_incidence), np.float32(1.0 / 64.0))
    with np.errstate(divide="ignore"):
        return np.log2(np.maximum(dist * pixel_angle / c, np.float32(1e-30))).astype(np.float32)


def pixel_angles(camera, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Angular size in radians of the pixel at (u, v): the larger angle between the rays half a pixel to either
    side along u and along v (the isotropic footprint GPUs use for mip selection)."""
    def ang(du, dv):
        a, oka = camera.rays_at(u - du, v - dv)
        b, okb = camera.rays_at(u + du, v + dv)
        c = np.clip(np.sum(a * b, axis=-1), -1.0, 1.0)
        return np.where(oka & okb, np.arccos(c), np.nan)

    au, av = ang(0.5, 0.0), ang(0.0, 0.5)
    out = np.fmax(au, av)
    fallback = 1.0 / max(camera.fx, camera.fy, 1e-9)
    return np.where(np.isfinite(out), out, fallback).astype(np.float32)


__all__ = ["TextureSampler", "footprint_log2", "pixel_angles", "MAX_ATLAS_TEXELS"]
