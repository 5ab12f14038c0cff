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

import numpy as np

from .jit import compiled, inlined
from .scene_mesh import CLAMP_TO_EDGE, REPEAT

_INT_MIN = -2147483648


@inlined
def to_i32(x):
    """float64 -> int32 as numpy's astype does on x86: out of range and NaN give INT_MIN."""
    if x >= -2147483648.0 and x < 2147483648.0:
        return np.int64(x)
    return np.int64(_INT_MIN)


@inlined
def _mod(i, n):
    """i mod n in [0, n) (floor division as numpy's np.mod), without a division for i in [-n, 2n)."""
    if i >= 0:
        if i < n:
            return i
        if i < 2 * n:
            return i - n
    elif i >= -n:
        return i + n
    return i % n


@inlined
def wrap(i, n, mode):
    if mode == REPEAT:
        return _mod(i, n)
    if mode == CLAMP_TO_EDGE:
        return min(max(i, 0), n - 1)
    m = _mod(i, 2 * n)
    return m if m < n else 2 * n - 1 - m


@inlined
def texels(w, h, o, ws, wt_, u, v):
    """Atlas indices of the 2 x 2 texels around (u, v) in the w x h level at offset o (wrapped, clamped into the
    level) and the bilinear weights fx, fy, as numpy computes them (float64: float32 UV times the int size)."""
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
    return ya + xa, ya + xb, yb + xa, yb + xb, fx, fy


@inlined
def lerp2(t00, t01, t10, t11, s, fx, fy):
    """One channel (the byte at bit s) of four RGBX texels blended as numpy does: differences in float32, the
    float64 weight products added in float64, each result rounded to float32."""
    a = np.float32((t00 >> s) & np.uint32(255))
    a = np.float32(np.float64(a) + np.float64(np.float32(np.float32((t01 >> s) & np.uint32(255)) - a)) * fx)
    b = np.float32((t10 >> s) & np.uint32(255))
    b = np.float32(np.float64(b) + np.float64(np.float32(np.float32((t11 >> s) & np.uint32(255)) - b)) * fx)
    return np.float32(np.float64(a) + np.float64(np.float32(b - a)) * fy)


@compiled
def shade_into(out, idx, P, HW, bg, prim, bu, bv, lod,
               face_tex, face_const, face_mat, uv, face_lod, levels_f, factor, vcol, has_vcol,
               atlas, off, wt, ht, L, wrap_s, wrap_t, repeat_only, nearest):
    """Colour hits i = 0..N-1 into out[dst] (uint8 (R, 3)); dst = i if P == 0, else pixel idx[i % P] of frame
    i // P (HW pixels per frame). Misses (prim < 0) get the background colour bg."""
    n = prim.shape[0]
    one = np.float32(1.0)
    for i in range(n):
        if P == 0:
            d = i
        else:
            fr = i // P
            d = fr * HW + idx[i - fr * P]
        f = prim[i]
        if f < 0:
            out[d, 0] = bg[0]
            out[d, 1] = bg[1]
            out[d, 2] = bg[2]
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
                k = m * L + np.int64(np.rint(lv))
            else:
                l0 = np.floor(lv)
                fl = lv - l0
                k = m * L + np.int64(l0)
            i00, i01, i10, i11, fx, fy = texels(np.int64(wt[k]), np.int64(ht[k]), np.int64(off[k]), ws, wtm, u, v)
            t00, t01, t10, t11 = atlas[i00], atlas[i01], atlas[i10], atlas[i11]
            r = lerp2(t00, t01, t10, t11, np.uint32(0), fx, fy)
            g = lerp2(t00, t01, t10, t11, np.uint32(8), fx, fy)
            bl = lerp2(t00, t01, t10, t11, np.uint32(16), fx, fy)
            if not nearest:  # the next level, blended by the fraction of the level
                k += 1
                i00, i01, i10, i11, fx, fy = texels(np.int64(wt[k]), np.int64(ht[k]), np.int64(off[k]), ws, wtm,
                                                    u, v)
                t00, t01, t10, t11 = atlas[i00], atlas[i01], atlas[i10], atlas[i11]
                r = r + (lerp2(t00, t01, t10, t11, np.uint32(0), fx, fy) - r) * fl
                g = g + (lerp2(t00, t01, t10, t11, np.uint32(8), fx, fy) - g) * fl
                bl = bl + (lerp2(t00, t01, t10, t11, np.uint32(16), fx, fy) - bl) * fl
            r = r * factor[m, 0]
            g = g * factor[m, 1]
            bl = bl * factor[m, 2]
        else:
            r = face_const[f, 0]
            g = face_const[f, 1]
            bl = face_const[f, 2]
        if has_vcol:
            r = r * vmix(vcol, f, 0, w0, a, b)
            g = g * vmix(vcol, f, 1, w0, a, b)
            bl = bl * vmix(vcol, f, 2, w0, a, b)
        out[d, 0] = to_u8(r)
        out[d, 1] = to_u8(g)
        out[d, 2] = to_u8(bl)


@inlined
def vmix(vcol, f, c, w0, a, b):
    """Channel c of face f's vertex colours at barycentrics (w0, a, b), / 255, in float32 as numpy sums it."""
    return ((w0 * np.float32(vcol[f, 0, c]) + a * np.float32(vcol[f, 1, c])) + b * np.float32(vcol[f, 2, c])) \
        * np.float32(1.0 / 255.0)


@inlined
def to_u8(x):
    """float32 colour -> uint8: + 0.5, clipped to [0, 255], truncated (NaN -> 0)."""
    x = x + np.float32(0.5)
    if x > np.float32(255.0):
        x = np.float32(255.0)
    if not (x >= np.float32(0.0)):
        x = np.float32(0.0)
    return np.uint8(x)


@inlined
def _maximum(x, y):
    """np.maximum of two float32 scalars (NaN propagates)."""
    if x != x:
        return x
    if y != y:
        return y
    return x if x >= y else y


@compiled
def footprint_into(d, ng, tfar, pa, out):
    """The argument of ``footprint_log2``'s log2 for rays d (N, 3) with hit normals ng (N, 3), ranges tfar and
    pixel angles pa: max(tfar * pa / max(|cos incidence|, 1/64), 1e-30), cos incidence = d . ng / |ng|, all in
    float32 with numpy's order of operations (``np.einsum("ij,ij->i")`` sums the three products left to
    right)."""
    tiny = np.float32(1e-30)
    graze = np.float32(1.0 / 64.0)
    for i in range(d.shape[0]):
        n0, n1, n2 = ng[i, 0], ng[i, 1], ng[i, 2]
        dn = (d[i, 0] * n0 + d[i, 1] * n1) + d[i, 2] * n2
        nn = _maximum((n0 * n0 + n1 * n1) + n2 * n2, tiny)
        c = _maximum(np.abs(dn / np.sqrt(nn)), graze)
        out[i] = _maximum(tfar[i] * pa[i] / c, tiny)


def without_cache():
    """Stop using numba's on-disk cache for this module's functions (after a cache file failed to load): they
    compile in memory from here on."""
    from numba.core.caching import NullCache

    for fn in (to_i32, _mod, wrap, texels, lerp2, vmix, to_u8, shade_into, _maximum, footprint_into):
        fn._cache = NullCache()


def warm():
    """Compile (or load) for the argument types the sampler passes, on a one-face scene."""
    f32, i32 = np.float32, np.int32
    out = np.zeros((1, 3), np.uint8)
    shade_into(out, np.zeros(1, np.int64), 0, 1, np.zeros(3, np.uint8), np.zeros(1, i32), np.zeros(1, f32),
               np.zeros(1, f32), np.zeros(1, f32), np.ones(1, np.bool_), np.zeros((1, 3), f32), np.zeros(1, i32),
               np.zeros((1, 3, 2), f32), np.zeros(1, f32), np.zeros(1, f32), np.ones((2, 3), f32),
               np.zeros((1, 3, 3), np.uint8), False, np.zeros(2, np.uint32), np.zeros(2, i32), np.ones(2, i32),
               np.ones(2, i32), 2, np.full(1, REPEAT, i32), np.full(1, REPEAT, i32), True, False)
    footprint_into(np.zeros((1, 3), f32), np.zeros((1, 3), f32), np.zeros(1, f32), np.zeros(1, f32),
                   np.zeros(1, f32))


__all__ = ["shade_into", "footprint_into", "warm", "without_cache"]
