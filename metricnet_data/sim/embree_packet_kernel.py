"""The compiled loop of ``embree_packet``: rays 16 at a time through ``rtcIntersect16`` (GIL released).

Imported only after ``embree_packet`` has made the Embree library's symbols visible to numba's linker
(``llvmlite.binding.load_library_permanently``); the kernel names ``rtcIntersect16`` as an external function,
so numba's on-disk cache holds no addresses and a new process links it again when it loads the cache.

``RTCRayHit16`` is 16 lanes of each field, structure of arrays, 64-byte aligned: the ray (org_x, org_y, org_z,
tnear, dir_x, dir_y, dir_z, time, tfar, mask, id, flags) then the hit (Ng_x, Ng_y, Ng_z, u, v, primID, geomID,
instID, instPrimID); in 32-bit words the ray fields start at 16 k and the hit at 192.
"""

from __future__ import annotations

import numpy as np
from numba import types

from .jit import compiled

_rtc_intersect16 = types.ExternalFunction("rtcIntersect16", types.void(types.intp, types.intp, types.intp,
                                                                        types.intp))
_INVALID = np.uint32(0xFFFFFFFF)
_HIT = 192  # first word of the hit
_VALID = 512  # first word of the 16 lane-valid flags (-1 active, 0 inactive), after the ray-hit record


@compiled
def intersect16(scene, org, d, per, prim, tfar, u, v, ng):
    """Rays d[i] from org[i // per]: closest hits into prim (-1 = miss), tfar (1e37 = miss), u, v, ng
    (zero for a miss)."""
    raw = np.zeros(_VALID + 16 + 16, np.uint32)  # + 16 words of slack to align the record to 64 bytes
    a = raw.ctypes.data
    w = raw[((64 - a % 64) % 64) // 4:]
    f = w.view(np.float32)
    valid = w[_VALID:_VALID + 16].view(np.int32)
    rec = w.ctypes.data
    vp = valid.ctypes.data
    n = d.shape[0]
    for s in range(0, n, 16):
        m = min(16, n - s)
        for j in range(16):
            if j < m:
                i = s + j
                o = i // per
                f[j] = org[o, 0]
                f[16 + j] = org[o, 1]
                f[32 + j] = org[o, 2]
                f[48 + j] = 0.0
                f[64 + j] = d[i, 0]
                f[80 + j] = d[i, 1]
                f[96 + j] = d[i, 2]
                f[112 + j] = 0.0
                f[128 + j] = np.float32(1e37)
                w[144 + j] = _INVALID
                w[160 + j] = 0
                w[176 + j] = 0
                w[_HIT + 80 + j] = _INVALID
                w[_HIT + 96 + j] = _INVALID
                w[_HIT + 112 + j] = _INVALID
                valid[j] = -1
            else:
                valid[j] = 0
        _rtc_intersect16(vp, scene, rec, 0)
        for j in range(m):
            i = s + j
            tfar[i] = f[128 + j]
            p = w[_HIT + 80 + j]
            if p == _INVALID:
                prim[i] = -1
                u[i] = 0.0
                v[i] = 0.0
                ng[i, 0] = 0.0
                ng[i, 1] = 0.0
                ng[i, 2] = 0.0
            else:
                prim[i] = np.int32(p)
                ng[i, 0] = f[_HIT + j]
                ng[i, 1] = f[_HIT + 16 + j]
                ng[i, 2] = f[_HIT + 32 + j]
                u[i] = f[_HIT + 48 + j]
                v[i] = f[_HIT + 64 + j]


def warm():
    """Compile (or load) for the argument types ``PacketScene.intersect`` passes (no rays: nothing is called)."""
    f32 = np.float32
    intersect16(0, np.zeros((1, 3), f32), np.zeros((0, 3), f32), 1, np.zeros(0, np.int32), np.zeros(0, f32),
                np.zeros(0, f32), np.zeros(0, f32), np.zeros((0, 3), f32))


__all__ = ["intersect16", "warm"]
