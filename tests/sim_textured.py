"""Textured test scenes and a hand-made glb writer (for crafted, also hostile, glTF files)."""

from __future__ import annotations

import json
import struct

import numpy as np

from metricnet_data.sim.scene_mesh import Material, MeshBuilder


def checker(cells: int = 8, px: int = 16, a=(230, 230, 230), b=(30, 30, 30)) -> np.ndarray:
    """(cells * px)^2 RGB checkerboard; cell (0, 0) (top-left) has colour a."""
    i = (np.indices((cells * px, cells * px)) // px).sum(0) % 2
    return np.where(i[..., None] == 0, np.array(a, np.uint8), np.array(b, np.uint8)).astype(np.uint8)


def gradient(n: int = 64) -> np.ndarray:
    yy, xx = np.mgrid[0:n, 0:n] * (255 // (n - 1))
    return np.stack([xx, yy, 255 - xx], -1).astype(np.uint8)


def textured_room(size: float = 10.0, height: float = 3.0, box: bool = True):
    """A size x size room centred on the origin: checker floor (one repeat per 2 m), gradient walls facing
    inwards (one image per wall, upright seen from inside, factor (1, 0.8, 0.8)), a flat red box at (1..2, 1..2)."""
    b = MeshBuilder()
    fl = b.material(Material(checker(8, 16)))
    wl = b.material(Material(gradient(64), factor=(1.0, 0.8, 0.8, 1.0)))
    h = size / 2
    b.textured_quad([-h, h, 0], [size, 0, 0], [0, -size, 0], fl, tile_m=2.0)
    for o, e in (([h, h, height], [0, -size, 0]), ([-h, -h, height], [0, size, 0]),  # seen from inside
                 ([h, -h, height], [-size, 0, 0]), ([-h, h, height], [size, 0, 0])):
        b.textured_quad(o, e, [0, 0, -height], wl, tile_m=(size, height))
    if box:
        b.box([1, 1, 0], [2, 2, 1], (200, 50, 50))
    return b.scene({"kind": "test"}, "room")


def glb(doc: dict, binary: bytes = b"") -> bytes:
    """A .glb container around ``doc`` (JSON) and ``binary`` (BIN chunk), no checks."""
    js = json.dumps(doc).encode()
    js += b" " * (-len(js) % 4)
    binary = binary + b"\0" * (-len(binary) % 4)
    chunks = struct.pack("<I4s", len(js), b"JSON") + js
    if binary:
        chunks += struct.pack("<I4s", len(binary), b"BIN\0") + binary
    return struct.pack("<4sII", b"glTF", 2, 12 + len(chunks)) + chunks


def quad_doc(image: bytes | None = None, uv=None, colors=None, material: dict | None = None,
             sampler: dict | None = None, extra_images: list | None = None) -> tuple[dict, bytes]:
    """A 1 x 1 quad (two triangles, y-up, in the x-y plane of glTF) with optional UVs, COLOR_0 and a material
    whose base colour texture is ``image`` (PNG/KTX2 bytes in the BIN chunk)."""
    pos = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], np.float32)
    idx = np.array([0, 1, 2, 0, 2, 3], np.uint16)
    blob = bytearray()
    views, accs = [], []

    def view(data: bytes) -> int:
        while len(blob) % 4:
            blob.append(0)
        views.append({"buffer": 0, "byteOffset": len(blob), "byteLength": len(data)})
        blob.extend(data)
        return len(views) - 1

    def acc(arr, ctype, typ, **kw):
        accs.append({"bufferView": view(np.ascontiguousarray(arr).tobytes()), "componentType": ctype,
                     "count": len(arr), "type": typ, **kw})
        return len(accs) - 1

    attrs = {"POSITION": acc(pos, 5126, "VEC3", min=[0, 0, 0], max=[1, 1, 0])}
    if uv is not None:
        attrs["TEXCOORD_0"] = acc(np.asarray(uv, np.float32), 5126, "VEC2")
    if colors is not None:
        attrs["COLOR_0"] = acc(np.asarray(colors, np.uint8), 5121, "VEC4", normalized=True)
    prim = {"attributes": attrs, "indices": acc(idx, 5123, "SCALAR")}
    doc = {"asset": {"version": "2.0"}, "scene": 0, "scenes": [{"nodes": [0]}], "nodes": [{"mesh": 0}],
           "meshes": [{"primitives": [prim]}], "accessors": accs, "bufferViews": views, "buffers": [{}]}
    if material is not None or image is not None:
        mat = dict(material or {})
        if image is not None:
            doc["images"] = [{"bufferView": view(image), "mimeType": "image/png"}] + list(extra_images or [])
            doc["textures"] = [{"source": 0, **({"sampler": 0} if sampler else {})}]
            if sampler:
                doc["samplers"] = [sampler]
            mat.setdefault("pbrMetallicRoughness", {}).setdefault("baseColorTexture", {"index": 0})
        doc["materials"] = [mat]
        prim["material"] = 0
    while len(blob) % 4:
        blob.append(0)
    doc["buffers"][0]["byteLength"] = len(blob)
    return doc, bytes(blob)


def png(img: np.ndarray) -> bytes:
    import cv2

    return cv2.imencode(".png", np.ascontiguousarray(img[..., ::-1]))[1].tobytes()
