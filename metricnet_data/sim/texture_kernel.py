"""Compiled (numba) per-hit texture shading: the arithmetic of ``TextureSampler.shade`` fused into one loop.

``shade_into(...)`` colours N ray hits and writes uint8 RGB straight into a frame buffer: per hit the
barycentric UV interpolation, the wrap to [0, 1) (REPEAT-only scenes), the mip level from the ray footprint,
the wrap of texel coordinates (per material), bilinear fetches at one or two mip levels (trilinear), the
baseColorFactor and the interpolated vertex colours. Every operation is the one the numpy sampler performs,
on the same types in the same order (float32 where numpy computes in float32, float64 where numpy promotes
texel coordinates by the integer texture size), and LLVM is not allowed to contract or reorder floating-point
arithmetic (``fastmath=False``), so frames are byte-identical to the numpy path.

Beyond what the numpy path does, every texel index is clamped into its mip level and non-finite mip levels
are taken as level 0, so crafted, non-finite UVs cannot read outside the texture atlas.

The kernel releases the GIL (the renderer's threads shade frames in parallel) and is cached on disk
(``cache=True``: compiled once per installation, loaded in ~0.1 s by each new process). Where no cache
directory is writable, numba compiles in memory instead; where numba is missing or compiling fails,
``texture.compiled_kernel()`` returns None and the renderer uses the numpy sampler.
"""

from __future__ import annotations

import numba
import numpy as np

from .scene_mesh import CLAMP_TO_EDGE, REPEAT

_INT_MIN = -2147483648


def _jit(fn):
    try:
        return numba.njit(cache=True, nogil=True, fastmath=False)(fn)
    except RuntimeError:  # no writable cache location: compile in memory
        return numba.njit(cache=False, nogil=True, fastmath=False)(fn)


@_jit
def to_i32(x):
    """float64 -> int32 as numpy's astype does on x86: out of range and NaN give INT_MIN."""
    if x >= -2147483648.0 and x < 2147483648.0:
        return np.int64(x)
    return np.int64(_INT_MIN)


@_jit
def wrap(i, n, mode):
    if mode == REPEAT:
        return i % n
    if mode == CLAMP_TO_EDGE:
        return min(max(i, 0), n - 1)
    m = i % (2 * n)
    return m if m < n else 2 * n - 1 - m


@_jit
def bilinear(atlas, off, wt, ht, ws, wt_, k, u, v, rgb):
    """rgb[:] = bilinear colour (float32) at texel table entry k (material * L + level) and (u, v)."""
    w = np.int64(wt[k])
    h = np.int64(ht[k])
    o = np.int64(off[k])
    x = np.float64(u) * np.float64(w) - 0.5
    y = np.float64(v) * np.float64(h) - 0.5
    x0f = np.floor(x)
    y0f = np.floor(y)
    fx = x - x0f
    fy = y - y0f
    x0 = to_i32(x0f)
    y0 = to_i32(y0f)
    x1 = x0 + 1 if x0 < 2147483647 else np.int64(_INT_MIN)  # int32 arithmetic as in numpy
    y1 = y0 + 1 if y0 < 2147483647 else np.int64(_INT_MIN)
    xa = min(max(wrap(x0, w, ws), 0), w - 1)
    xb = min(max(wrap(x1, w, ws), 0), w - 1)
    ya = min(max(wrap(y0, h, wt_), 0), h - 1) * w + o
    yb = min(max(wrap(y1, h, wt_), 0), h - 1) * w + o
    t00 = atlas[ya + xa]
    t01 = atlas[ya + xb]
    t10 = atlas[yb + xa]
    t11 = atlas[yb + xb]
    for c in range(3):
        s = np.uint32(8 * c)
        a = np.float32((t00 >> s) & np.uint32(255))
        a = np.float32(np.float64(a) + np.float64(np.float32(np.float32((t01 >> s) & np.uint32(255)) - a)) * fx)
        b = np.float32((t10 >> s) & np.uint32(255))
        b = np.float32(np.float64(b) + np.float64(np.float32(np.float32((t11 >> s) & np.uint32(255)) - b)) * fx)
        a = np.float32(np.float64(a) + np.float64(np.float32(b - a)) * fy)
        rgb[c] = a


@_jit
def shade_into(out, idx, P, HW, bg, prim, bu, bv, lod,
               face_tex, face_const, face_mat, uv, face_lod, levels_f, factor, vcol, has_vcol,
               atlas, off, wt, ht, L, wrap_s, wrap_t, repeat_only, nearest):
    """Colour hits i = 0..N-1 into out[dst] (uint8 (R, 3)); dst = i if P == 0, else pixel idx[i % P] of frame
    i // P (HW pixels per frame). Misses (prim < 0) get the background colour bg."""
    n = prim.shape[0]
    c0 = np.empty(3, np.float32)
    c1 = np.empty(3, np.float32)
    col = np.empty(3, np.float32)
    one = np.float32(1.0)
    for i in range(n):
        if P == 0:
            d = i
        else:
            fr = i // P
            d = fr * HW + idx[i - fr * P]
        f = prim[i]
        if f < 0:
            for c in range(3):
                out[d, c] = bg[c]
            continue
        a = bu[i]
        b = bv[i]
        w0 = (one - a) - b
        if face_tex[f]:
            u = (w0 * uv[f, 0, 0] + a * uv[f, 1, 0]) + b * uv[f, 2, 0]
            v = (w0 * uv[f, 0, 1] + a * uv[f, 1, 1]) + b * uv[f, 2, 1]
            if repeat_only:
                u = u - np.floor(u)
                v = v - np.floor(v)
            m = face_mat[f]
            lv = lod[i] + face_lod[f]
            if lv < np.float32(0.0):
                lv = np.float32(0.0)
            if lv > levels_f[m]:
                lv = levels_f[m]
            if not (lv == lv):  # NaN (non-finite UVs): the numpy path fails on it; level 0 here
                lv = np.float32(0.0)
            ws = wrap_s[m]
            wtm = wrap_t[m]
            if nearest:
                bilinear(atlas, off, wt, ht, ws, wtm, m * L + np.int64(np.rint(lv)), u, v, col)
            else:
                l0 = np.floor(lv)
                fl = lv - l0
                k = m * L + np.int64(l0)
                bilinear(atlas, off, wt, ht, ws, wtm, k, u, v, c0)
                bilinear(atlas, off, wt, ht, ws, wtm, k + 1, u, v, c1)
                for c in range(3):
                    col[c] = c0[c] + (c1[c] - c0[c]) * fl
            for c in range(3):
                col[c] = col[c] * factor[m, c]
        else:
            for c in range(3):
                col[c] = face_const[f, c]
        if has_vcol:
            for c in range(3):
                s = ((w0 * np.float32(vcol[f, 0, c]) + a * np.float32(vcol[f, 1, c]))
                     + b * np.float32(vcol[f, 2, c])) * np.float32(1.0 / 255.0)
                col[c] = col[c] * s
        for c in range(3):
            x = col[c] + np.float32(0.5)
            if x > np.float32(255.0):
                x = np.float32(255.0)
            if not (x >= np.float32(0.0)):  # negative or NaN
                x = np.float32(0.0)
            out[d, c] = np.uint8(x)


def warm():
    """Compile (or load) for the argument types the sampler passes, on a one-face scene."""
    f32, i32 = np.float32, np.int32
    out = np.zeros((1, 3), np.uint8)
    shade_into(out, np.zeros(1, np.int64), 0, 1, np.zeros(3, np.uint8), np.zeros(1, i32), np.zeros(1, f32),
               np.zeros(1, f32), np.zeros(1, f32), np.ones(1, np.bool_), np.zeros((1, 3), f32), np.zeros(1, i32),
               np.zeros((1, 3, 2), f32), np.zeros(1, f32), np.zeros(1, f32), np.ones((2, 3), f32),
               np.zeros((1, 3, 3), np.uint8), False, np.zeros(2, np.uint32), np.zeros(2, i32), np.ones(2, i32),
               np.ones(2, i32), 2, np.full(1, REPEAT, i32), np.full(1, REPEAT, i32), True, False)


__all__ = ["shade_into", "warm"]
