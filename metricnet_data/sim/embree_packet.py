"""Packet ray casting: Embree's 16-wide ``rtcIntersect16`` called from a compiled (numba) loop.

embreex binds only ``rtcIntersect1`` (one ray per call, through a Python-level ``run``). The library it ships
also exports the packet entry points; this module loads that same library, builds the scene the way embreex
does (one triangle geometry, 16-byte vertex stride, ``RTC_SCENE_FLAG_ROBUST``, default build quality) and casts
rays 16 at a time from a numba kernel that releases the GIL. Each ray is intersected with the same triangle test
on the same BVH, so every hit (primitive id, distance, barycentrics, geometric normal) is bit-identical to
embreex's ``run(..., output=1)``; rays that miss keep ``tfar = 1e37`` and primitive id -1, as there.

Where the library or numba cannot be loaded, ``available()`` says why and the renderer casts with embreex.
"""

from __future__ import annotations

import ctypes
import glob
import os
import threading

import numpy as np

_GEOMETRY_TRIANGLE = 0
_BUFFER_INDEX, _BUFFER_VERTEX = 0, 1
_FORMAT_UINT3, _FORMAT_FLOAT3 = 0x5003, 0x9003
_SCENE_FLAG_ROBUST = 1 << 2
MISS_TFAR = np.float32(1e37)  # embreex's initial tfar, kept by rays that hit nothing

_STATE: dict = {}
_LOCK = threading.Lock()


def _library_path() -> str | None:
    """The Embree library shipped with embreex (the one its extension modules link against)."""
    import embreex

    here = os.path.dirname(os.path.abspath(embreex.__file__))
    for pattern in ("../embreex.libs/libembree4*", ".dylibs/libembree4*", "libembree4*", "../embreex.libs/embree4*.dll",
                    "embree4*.dll"):
        found = sorted(glob.glob(os.path.join(here, pattern)))
        if found:
            return found[0]
    return None


def _load() -> dict:
    state: dict = {"lib": None, "kernel": None, "reason": None}
    if os.environ.get("METRICNET_RAY_KERNEL", "").strip().lower() == "embreex":
        state["reason"] = "METRICNET_RAY_KERNEL=embreex"
        return state
    try:
        path = _library_path()
        if path is None:
            state["reason"] = "embreex's Embree library not found"
            return state
        lib = ctypes.CDLL(path)
        vp, u32, sz, i32 = ctypes.c_void_p, ctypes.c_uint, ctypes.c_size_t, ctypes.c_int
        for name, res, args in (("rtcNewDevice", vp, [ctypes.c_char_p]), ("rtcReleaseDevice", None, [vp]),
                                ("rtcNewScene", vp, [vp]), ("rtcReleaseScene", None, [vp]),
                                ("rtcSetSceneFlags", None, [vp, i32]), ("rtcCommitScene", None, [vp]),
                                ("rtcNewGeometry", vp, [vp, i32]),
                                ("rtcSetNewGeometryBuffer", vp, [vp, i32, u32, i32, sz, sz]),
                                ("rtcCommitGeometry", None, [vp]), ("rtcAttachGeometry", u32, [vp, vp]),
                                ("rtcReleaseGeometry", None, [vp]), ("rtcGetDeviceError", i32, [vp])):
            fn = getattr(lib, name)
            fn.restype, fn.argtypes = res, args
        getattr(lib, "rtcIntersect16")
        from llvmlite import binding

        binding.load_library_permanently(path)  # lets the compiled kernel link rtcIntersect16 by name
        from . import embree_packet_kernel

        embree_packet_kernel.warm()
        state["lib"], state["kernel"] = lib, embree_packet_kernel
    except Exception as e:  # no numba, an unreadable library: embreex casts instead
        state["reason"] = f"{type(e).__name__}: {e}"
    return state


def _state() -> dict:
    with _LOCK:
        if not _STATE:
            _STATE.update(_load())
    return _STATE


def available() -> tuple[bool, str | None]:
    """(True, None) when packet casting works here, else (False, the reason)."""
    s = _state()
    return s["kernel"] is not None, s["reason"]


class PacketScene:
    """A committed Embree scene of one triangle mesh, cast by ``intersect`` 16 rays per call."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray):
        s = _state()
        if s["kernel"] is None:
            raise RuntimeError(f"packet ray casting unavailable ({s['reason']})")
        lib = s["lib"]
        self._lib, self._kernel = lib, s["kernel"]
        v = np.asarray(vertices, dtype=np.float32).reshape(-1, 3)
        f = np.asarray(faces, dtype=np.int32).reshape(-1, 3)
        self._device = lib.rtcNewDevice(None)
        if not self._device:
            raise RuntimeError("Embree device creation failed")
        self._scene = lib.rtcNewScene(self._device)
        lib.rtcSetSceneFlags(self._scene, _SCENE_FLAG_ROBUST)
        geom = lib.rtcNewGeometry(self._device, _GEOMETRY_TRIANGLE)
        vb = lib.rtcSetNewGeometryBuffer(geom, _BUFFER_VERTEX, 0, _FORMAT_FLOAT3, 16, len(v))
        ib = lib.rtcSetNewGeometryBuffer(geom, _BUFFER_INDEX, 0, _FORMAT_UINT3, 12, len(f))
        if (len(v) and not vb) or (len(f) and not ib):
            lib.rtcReleaseGeometry(geom)
            self.close()
            raise MemoryError("Embree could not allocate the mesh buffers")
        if len(v):
            va = np.ctypeslib.as_array(ctypes.cast(vb, ctypes.POINTER(ctypes.c_float)), (len(v), 4))
            va[:, :3] = v
            va[:, 3] = 0.0
        if len(f):
            np.ctypeslib.as_array(ctypes.cast(ib, ctypes.POINTER(ctypes.c_int32)), (len(f), 3))[:] = f
        lib.rtcCommitGeometry(geom)
        lib.rtcAttachGeometry(self._scene, geom)
        lib.rtcReleaseGeometry(geom)
        lib.rtcCommitScene(self._scene)
        err = lib.rtcGetDeviceError(self._device)
        if err:
            self.close()
            raise RuntimeError(f"Embree scene build failed (error {err})")

    def intersect(self, origins: np.ndarray, directions: np.ndarray, per_origin: int = 1) -> dict:
        """Closest hits of rays ``directions`` (N, 3) float32; ray i starts at ``origins[i // per_origin]``
        ((ceil(N / per_origin), 3) float32). The dict embreex's ``run(..., output=1)`` returns, less geomID:
        primID (N,) int32 (-1 = miss), tfar (N,) float32 (1e37 = miss), u, v (N,) float32, Ng (N, 3) float32."""
        d = np.ascontiguousarray(directions, dtype=np.float32).reshape(-1, 3)
        o = np.ascontiguousarray(origins, dtype=np.float32).reshape(-1, 3)
        n = len(d)
        per = max(1, int(per_origin))
        if len(o) * per < n:
            raise ValueError("fewer origins than rays need")
        prim = np.empty(n, np.int32)
        tfar = np.empty(n, np.float32)
        u = np.empty(n, np.float32)
        v = np.empty(n, np.float32)
        ng = np.empty((n, 3), np.float32)
        if n:
            self._kernel.intersect16(int(self._scene), o, d, per, prim, tfar, u, v, ng)
        return {"primID": prim, "tfar": tfar, "u": u, "v": v, "Ng": ng}

    def close(self):
        lib = getattr(self, "_lib", None)
        if lib is None:
            return
        if getattr(self, "_scene", None):
            lib.rtcReleaseScene(self._scene)
            self._scene = None
        if getattr(self, "_device", None):
            lib.rtcReleaseDevice(self._device)
            self._device = None

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass


__all__ = ["PacketScene", "available", "MISS_TFAR"]
