"""Compiled (numba) passes of the renderer: the scatter of a frame's ray hits into its pixels, and anti-aliasing's
edge detection with the gathers of the sub-pixel rays and the averaging of the sub-samples into the frame.

``scatter_hits`` writes face ids and range depth of the rays cast in tile order into their pixels, in one pass.

``edge_rays`` finds the pixels on a visible edge (brightness R+G+B, or the lit face colour's, differs from a
4-neighbour's by more than the threshold) in the order ``np.nonzero`` gives them (frame by frame, row-major) and
gathers, per edge pixel, its sub-ray directions, their valid flags and its pixel angle, in one pass without
temporary arrays. ``average_into`` writes each edge pixel's rounded mean of the centre sample and its sub-samples.
All of it is integer arithmetic and copies, so the frames are the bytes of the numpy passes they replace
(in ``Renderer._render_frames`` and ``Renderer._antialias_numpy``, used where numba is unavailable).
"""

from __future__ import annotations

import numpy as np

from .jit import compiled, inlined


@inlined
def _lum_at(rgb, face_lum, pf, textured, f, p):
    if textured:
        return np.int32(rgb[f, p, 0]) + np.int32(rgb[f, p, 1]) + np.int32(rgb[f, p, 2])
    q = pf[f, p]
    if q < 0:
        q = face_lum.shape[0] - 1  # index -1: the background row
    return np.int32(face_lum[q])


@compiled
def edge_rays(rgb, face_lum, pf, textured, H, W, threshold, sub, ok, pa, org, out_fr, out_pix, out_d, out_ok,
              out_pa, out_org):
    """Edge pixels of frames rgb (k, H*W, 3) uint8 (``textured``) or of face ids pf (k, H*W) through
    face_lum (F + 1,) (untextured): their frame (out_fr) and pixel (out_pix), their S sub-ray directions
    sub[pix] (out_d (., S, 3)), valid flags ok[pix] (out_ok (., S)), pixel angle pa[pix] repeated S times
    (out_pa (., S)) and the frame's ray origin org[frame] (out_org (., 3)). The out arrays hold at least k*H*W
    rows; returns the number of edge pixels."""
    k = pf.shape[0]
    S = sub.shape[1]
    lum = np.empty(H * W, np.int32)
    n = 0
    for f in range(k):
        for p in range(H * W):
            lum[p] = _lum_at(rgb, face_lum, pf, textured, f, p)
        for y in range(H):
            for x in range(W):
                p = y * W + x
                c = lum[p]
                e = False
                if x > 0 and abs(c - lum[p - 1]) > threshold:
                    e = True
                elif x + 1 < W and abs(c - lum[p + 1]) > threshold:
                    e = True
                elif y > 0 and abs(c - lum[p - W]) > threshold:
                    e = True
                elif y + 1 < H and abs(c - lum[p + W]) > threshold:
                    e = True
                if e:
                    out_fr[n] = f
                    out_pix[n] = p
                    for s in range(S):
                        out_d[n, s, 0] = sub[p, s, 0]
                        out_d[n, s, 1] = sub[p, s, 1]
                        out_d[n, s, 2] = sub[p, s, 2]
                        out_ok[n, s] = ok[p, s]
                        out_pa[n, s] = pa[p]
                    out_org[n, 0] = org[f, 0]
                    out_org[n, 1] = org[f, 1]
                    out_org[n, 2] = org[f, 2]
                    n += 1
    return n


@compiled
def average_into(rgb, fr, pix, samples):
    """rgb[fr[e], pix[e]] = the rounded mean of itself and samples[e, 0..S-1] (uint8 (E, S, 3)), per channel:
    (sum + (S + 1) // 2) // (S + 1)."""
    E = fr.shape[0]
    S = samples.shape[1]
    half = (S + 1) // 2
    for e in range(E):
        f = fr[e]
        p = pix[e]
        for c in range(3):
            t = np.int32(rgb[f, p, c])
            for s in range(S):
                t += np.int32(samples[e, s, c])
            rgb[f, p, c] = np.uint8((t + half) // (S + 1))


@compiled
def scatter_hits(prim, tfar, idx, invalid, pf, depth, rgb, bg, fill_rgb):
    """Rays of k frames (prim, tfar (k, P), ray j of a frame at pixel idx[j]) into face ids pf (k, H*W) (-1 =
    none) and range depth (k, H*W) (0 where a ray missed); the pixels ``invalid`` (outside the field of view)
    get -1 and 0, and with ``fill_rgb`` the background colour bg in rgb (k, H*W, 3)."""
    k, P = prim.shape
    for f in range(k):
        for j in range(P):
            p = idx[j]
            q = prim[f, j]
            pf[f, p] = q
            depth[f, p] = tfar[f, j] if q >= 0 else np.float32(0.0)
        for p in invalid:
            pf[f, p] = -1
            depth[f, p] = np.float32(0.0)
            if fill_rgb:
                rgb[f, p, 0] = bg[0]
                rgb[f, p, 1] = bg[1]
                rgb[f, p, 2] = bg[2]


def warm():
    """Compile (or load) for the argument types the renderer passes."""
    u8, f32, i64 = np.uint8, np.float32, np.int64
    rgb = np.zeros((1, 4, 3), u8)
    pf = np.full((1, 4), -1, np.int32)
    lum = np.zeros(2, np.int16)
    sub = np.zeros((4, 2, 3), f32)
    ok = np.ones((4, 2), np.bool_)
    pa = np.zeros(4, f32)
    fr, pix = np.zeros(4, i64), np.zeros(4, i64)
    od, ook, opa = np.zeros((4, 2, 3), f32), np.zeros((4, 2), np.bool_), np.zeros((4, 2), f32)
    for textured in (True, False):
        edge_rays(rgb, lum, pf, textured, 2, 2, 48, sub, ok, pa, np.zeros((1, 3), f32), fr, pix, od, ook, opa,
                  np.zeros((4, 3), f32))
    average_into(rgb, fr[:0], pix[:0], np.zeros((0, 2, 3), u8))
    scatter_hits(np.zeros((1, 2), np.int32), np.zeros((1, 2), f32), np.arange(2), np.arange(2, 4), pf,
                 np.zeros((1, 4), f32), rgb, np.zeros(3, u8), True)


__all__ = ["edge_rays", "average_into", "scatter_hits", "warm"]
