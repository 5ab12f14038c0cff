"""glTF 2.0 (.glb and .gltf) in and out. glTF is y-up (Habitat's convention too), a ``Scene`` z-up: ``load_glb``
maps (x, y, z) = (x_gl, -z_gl, y_gl), ``export_glb`` the inverse, so procedural scenes round-trip.

The reader parses the container and JSON itself (trimesh drops samplers and extensions) and treats every file
as hostile: accessors, buffer views and images are bounds-checked against their buffers (a bad one is a
``ValueError`` naming the file), external URIs are read only from the file's own folder (never through links
out of it), decoded images are capped at ``MAX_IMAGE_PIXELS`` each and ``MAX_TEXTURE_BYTES`` in all
(larger ones are halved, with a warning), and an image that cannot be decoded is a named warning (its material
falls back to its plain colour).

What it reads: every triangle primitive (modes 4, 5, 6; points and lines are skipped) of every mesh instanced
by the default scene's node tree (matrix or TRS transforms); POSITION, indices, TEXCOORD_n (float or normalised
integers), COLOR_0 (RGB/RGBA); materials' ``pbrMetallicRoughness.baseColorFactor`` and ``baseColorTexture``
(``texCoord``, ``KHR_texture_transform`` offset/rotation/scale/texCoord); samplers' wrapS/wrapT; images as PNG,
JPEG or WebP (cv2) and KTX2 / Basis Universal (``KHR_texture_basisu``, decoded with alktx2).

A file whose materials carry no decodable texture and whose vertex colours are constant over each face (what
``export_glb`` writes for untextured scenes) loads as an untextured Scene (lit flat shading, as before).
"""

from __future__ import annotations

import base64
import json
import math
import struct
import warnings
from pathlib import Path

import numpy as np

from .scene_mesh import CLAMP_TO_EDGE, REPEAT, WRAP_MODES, Material, Scene

# z-up <-> y-up (glTF / Habitat)
ZUP_FROM_YUP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])

MAX_FILE_BYTES = 4 << 30  # a .glb / .gltf / external buffer larger than this is refused
MAX_JSON_BYTES = 256 << 20
MAX_IMAGE_PIXELS = 8192 * 8192  # the package-wide cv2 decode cap (OPENCV_IO_MAX_IMAGE_PIXELS)
MAX_TEXTURE_BYTES = 1 << 30  # decoded RGB texture bytes of one scene, all images together
MAX_FACES = 1 << 26  # triangles of one scene (64 M)
MAX_NODE_DEPTH = 256

def _apply(m: np.ndarray, p: np.ndarray) -> np.ndarray:
    """p @ m.T for many small row vectors (einsum: several times faster than a BLAS call here, same values)."""
    return np.einsum("ij,kj->ik", p, m)


_COMP = {5120: "<i1", 5121: "<u1", 5122: "<i2", 5123: "<u2", 5125: "<u4", 5126: "<f4"}
_NCOMP = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT2": 4, "MAT3": 9, "MAT4": 16}
_NORM_SCALE = {5120: 127.0, 5121: 255.0, 5122: 32767.0, 5123: 65535.0}


class _Doc:
    """A parsed glTF document: its JSON, its buffers (read on demand) and where it came from."""

    def __init__(self, name: str, doc: dict, glb_bin: bytes | None, base_dir: Path | None):
        self.name = name
        self.doc = doc
        self.glb_bin = glb_bin
        self.base_dir = base_dir
        self._buffers: dict[int, bytes] = {}

    def fail(self, why: str) -> ValueError:
        return ValueError(f"{self.name}: {why}")

    def list(self, key: str) -> list:
        v = self.doc.get(key, [])
        if not isinstance(v, list):
            raise self.fail(f"'{key}' must be a list")
        return v

    def item(self, key: str, i) -> dict:
        items = self.list(key)
        if not isinstance(i, int) or isinstance(i, bool) or not 0 <= i < len(items):
            raise self.fail(f"{key} index {i!r} out of range ({len(items)} {key})")
        v = items[i]
        if not isinstance(v, dict):
            raise self.fail(f"{key}[{i}] must be an object")
        return v

    def external(self, uri: str) -> bytes | None:
        """Bytes of a data: URI or of a file inside the document's folder; None when the URI may not be read."""
        if not isinstance(uri, str):
            raise self.fail("a uri must be a string")
        if uri.startswith("data:"):
            head, _, payload = uri.partition(",")
            if len(payload) > MAX_FILE_BYTES * 4 // 3 + 4:
                raise self.fail("a data: uri is too large")
            try:
                return base64.b64decode(payload, validate=False) if head.endswith(";base64") else payload.encode()
            except ValueError as e:
                raise self.fail(f"a data: uri is not valid base64 ({e})") from e
        if self.base_dir is None:
            warnings.warn(f"{self.name}: external uri {uri!r} not read (a byte string has no folder)", stacklevel=4)
            return None
        from urllib.parse import unquote

        rel = unquote(uri)
        if "://" in rel or rel.startswith(("/", "\\")) or ":" in rel.split("/")[0]:
            warnings.warn(f"{self.name}: uri {uri!r} is not a relative path; not read", stacklevel=4)
            return None
        root = self.base_dir.resolve()
        p = (self.base_dir / rel)
        try:
            rp = p.resolve(strict=True)
        except (OSError, RuntimeError):
            warnings.warn(f"{self.name}: uri {uri!r} not found", stacklevel=4)
            return None
        if not rp.is_relative_to(root) or not rp.is_file():
            warnings.warn(f"{self.name}: uri {uri!r} points outside the file's folder; not read", stacklevel=4)
            return None
        if rp.stat().st_size > MAX_FILE_BYTES:
            raise self.fail(f"{uri!r} is larger than {MAX_FILE_BYTES} bytes")
        return rp.read_bytes()

    def buffer(self, i) -> bytes:
        if i in self._buffers:
            return self._buffers[i]
        b = self.item("buffers", i)
        uri = b.get("uri")
        if uri is None:
            if i != 0 or self.glb_bin is None:
                raise self.fail(f"buffer {i} has no uri and there is no BIN chunk")
            data = self.glb_bin
        else:
            data = self.external(uri)
            if data is None:
                raise self.fail(f"buffer {i} ({uri!r}) cannot be read")
        n = b.get("byteLength")
        if not isinstance(n, int) or n < 0 or n > len(data):
            raise self.fail(f"buffer {i} declares byteLength {n!r} but holds {len(data)} bytes")
        self._buffers[i] = data
        return data

    def view(self, i) -> tuple[bytes, int, int, int | None]:
        """(buffer bytes, start, length, byteStride) of buffer view i, checked against its buffer."""
        bv = self.item("bufferViews", i)
        buf = self.buffer(bv.get("buffer"))
        off, n, stride = bv.get("byteOffset", 0), bv.get("byteLength"), bv.get("byteStride")
        if not isinstance(off, int) or not isinstance(n, int) or off < 0 or n < 0 or off + n > len(buf):
            raise self.fail(f"bufferView {i} (offset {off!r}, length {n!r}) lies outside its buffer "
                            f"of {len(buf)} bytes")
        if stride is not None and (not isinstance(stride, int) or not 1 <= stride <= 252):
            raise self.fail(f"bufferView {i} has an invalid byteStride {stride!r}")
        return buf, off, n, stride

    def accessor(self, i, types: tuple[str, ...], comps: tuple[int, ...], what: str) -> np.ndarray:
        """Accessor i as a (count, n) array: float64 for float / normalised data, int64 for integers."""
        a = self.item("accessors", i)
        t, ct, count = a.get("type"), a.get("componentType"), a.get("count")
        if t not in types or ct not in comps:
            raise self.fail(f"accessor {i} ({what}) has type {t!r} / componentType {ct!r}; expected {types} of {comps}")
        if not isinstance(count, int) or count < 0 or count > 3 * MAX_FACES:
            raise self.fail(f"accessor {i} ({what}) has an invalid count {count!r}")
        if "sparse" in a:
            raise self.fail(f"accessor {i} ({what}) is sparse (not supported)")
        nc = _NCOMP[t]
        dt = np.dtype(_COMP[ct])
        esize = nc * dt.itemsize
        if "bufferView" not in a:
            arr = np.zeros((count, nc), dt)
        else:
            buf, vo, vn, stride = self.view(a["bufferView"])
            ao = a.get("byteOffset", 0)
            if not isinstance(ao, int) or ao < 0:
                raise self.fail(f"accessor {i} ({what}) has an invalid byteOffset {ao!r}")
            stride = stride or esize
            if stride < esize:
                raise self.fail(f"accessor {i} ({what}): byteStride {stride} is less than its element ({esize} bytes)")
            need = ao + (stride * (count - 1) + esize if count else 0)
            if need > vn:
                raise self.fail(f"accessor {i} ({what}): {count} elements from offset {ao} need {need} bytes, "
                                f"its bufferView holds {vn}")
            if (vo + ao) % dt.itemsize:
                raise self.fail(f"accessor {i} ({what}) is not aligned to its component size")
            arr = np.ndarray((count, nc), dt, buffer=buf, offset=vo + ao, strides=(stride, dt.itemsize)).copy()
        if ct == 5126:
            out = arr.astype(np.float64)
            if not np.all(np.isfinite(out)):
                raise self.fail(f"accessor {i} ({what}) holds NaN or infinite values")
            return out
        if a.get("normalized"):
            return np.maximum(arr.astype(np.float64) / _NORM_SCALE[ct], -1.0)
        return arr.astype(np.int64)


# ---------------------------------------------------------------------- containers
def _parse(data: bytes, name: str, base_dir: Path | None) -> _Doc:
    if data[:4] == b"glTF":
        if len(data) < 20:
            raise ValueError(f"{name}: truncated glb header")
        version, length = struct.unpack_from("<II", data, 4)
        if version != 2:
            raise ValueError(f"{name}: glb version {version} (only glTF 2.0 is read)")
        if length > len(data):
            raise ValueError(f"{name}: glb header declares {length} bytes, the file holds {len(data)}")
        pos, js, binc = 12, None, None
        while pos + 8 <= length:
            clen, ctype = struct.unpack_from("<II", data, pos)
            if pos + 8 + clen > length:
                raise ValueError(f"{name}: glb chunk at byte {pos} runs past the end of the file")
            chunk = data[pos + 8: pos + 8 + clen]
            if ctype == 0x4E4F534A and js is None:
                js = chunk
            elif ctype == 0x004E4942 and binc is None:
                binc = chunk
            pos += 8 + clen + (-clen % 4)
        if js is None:
            raise ValueError(f"{name}: glb has no JSON chunk")
    else:
        js, binc = data, None
    if len(js) > MAX_JSON_BYTES:
        raise ValueError(f"{name}: glTF JSON larger than {MAX_JSON_BYTES} bytes")
    try:
        doc = json.loads(js.decode("utf-8").rstrip(" \x00"))
    except (UnicodeDecodeError, ValueError, RecursionError) as e:
        raise ValueError(f"{name}: not a glTF file (JSON unreadable: {type(e).__name__})") from e
    if not isinstance(doc, dict) or not isinstance(doc.get("asset", {}), dict):
        raise ValueError(f"{name}: not a glTF document")
    return _Doc(name, doc, binc, base_dir)


# ---------------------------------------------------------------------- scene graph
def _node_matrix(doc: _Doc, node: dict, i: int) -> np.ndarray:
    try:
        if "matrix" in node:
            m = np.asarray(node["matrix"], dtype=np.float64)
            if m.shape != (16,):
                raise ValueError
            return m.reshape(4, 4).T  # column-major
        t = np.asarray(node.get("translation", [0, 0, 0]), dtype=np.float64)
        q = np.asarray(node.get("rotation", [0, 0, 0, 1]), dtype=np.float64)
        s = np.asarray(node.get("scale", [1, 1, 1]), dtype=np.float64)
        if t.shape != (3,) or q.shape != (4,) or s.shape != (3,):
            raise ValueError
    except (ValueError, TypeError) as e:
        raise doc.fail(f"node {i} has an invalid transform") from e
    x, y, z, w = q / max(np.linalg.norm(q), 1e-12)
    r = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                  [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                  [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    m = np.eye(4)
    m[:3, :3] = r * s
    m[:3, 3] = t
    if not np.all(np.isfinite(m)):
        raise doc.fail(f"node {i} has a non-finite transform")
    return m


def _mesh_instances(doc: _Doc) -> list[tuple[int, np.ndarray]]:
    """(mesh index, 4x4 world transform) of every mesh the default scene instances, in node order."""
    nodes = doc.list("nodes")
    scenes = doc.list("scenes")
    if scenes:
        si = doc.doc.get("scene", 0)
        roots = doc.item("scenes", si).get("nodes", [])
    else:  # no scene: every node that is nobody's child
        kids = {c for n in nodes if isinstance(n, dict) for c in n.get("children", []) if isinstance(c, int)}
        roots = [i for i in range(len(nodes)) if i not in kids]
    if not nodes and not scenes:
        return [(i, np.eye(4)) for i in range(len(doc.list("meshes")))]
    if not isinstance(roots, list):
        raise doc.fail("a scene's nodes must be a list")
    out, stack, seen = [], [(r, np.eye(4), 0) for r in reversed(roots)], set()
    while stack:
        i, parent, depth = stack.pop()
        if depth > MAX_NODE_DEPTH:
            raise doc.fail(f"node tree deeper than {MAX_NODE_DEPTH}")
        if i in seen:
            raise doc.fail(f"node {i!r} appears twice in the node tree (a cycle or a shared child)")
        node = doc.item("nodes", i)
        seen.add(i)
        m = parent @ _node_matrix(doc, node, i)
        if "mesh" in node:
            doc.item("meshes", node["mesh"])
            out.append((node["mesh"], m))
        kids = node.get("children", [])
        if not isinstance(kids, list):
            raise doc.fail(f"node {i} children must be a list")
        stack.extend((c, m, depth + 1) for c in reversed(kids))
    return out


# ---------------------------------------------------------------------- images and materials
def _decode_image(doc: _Doc, data: bytes, what: str) -> np.ndarray | None:
    """(H, W, 3|4) uint8 RGB(A) or None (with a warning naming the file) when it cannot be decoded."""
    import cv2

    try:
        if data[:12] == b"\xabKTX 20\xbb\r\n\x1a\n":
            import alktx2

            info = alktx2.inspect_ktx2(bytes(data))
            if int(info["width"]) * int(info["height"]) > MAX_IMAGE_PIXELS:
                warnings.warn(f"{doc.name}: {what} is {info['width']}x{info['height']}, more than "
                              f"{MAX_IMAGE_PIXELS} pixels; not decoded", stacklevel=4)
                return None
            data, _ = alktx2.decode_ktx2_to_bytes(bytes(data), format="png")
        elif data[:4] == b"sB\x00\x00" or data[:2] == b"sB":
            warnings.warn(f"{doc.name}: {what} is a bare .basis file (only KTX2 is decoded)", stacklevel=4)
            return None
        if len(data) >= 24 and data[:8] == b"\x89PNG\r\n\x1a\n":
            w, h = struct.unpack(">II", data[16:24])
            if w * h > MAX_IMAGE_PIXELS:
                warnings.warn(f"{doc.name}: {what} is {w}x{h}, more than {MAX_IMAGE_PIXELS} pixels; not decoded",
                              stacklevel=4)
                return None
        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    except Exception as e:  # any decoder failure: the texture is skipped, named
        warnings.warn(f"{doc.name}: {what} could not be decoded ({type(e).__name__}: {e})", stacklevel=4)
        return None
    if img is None or img.size == 0:
        warnings.warn(f"{doc.name}: {what} could not be decoded (not PNG/JPEG/WebP/KTX2, or more than "
                      f"{MAX_IMAGE_PIXELS} pixels)", stacklevel=4)
        return None
    if img.dtype == np.uint16:
        img = (img >> 8).astype(np.uint8)
    elif img.dtype != np.uint8:
        warnings.warn(f"{doc.name}: {what} has pixel type {img.dtype}; not used", stacklevel=4)
        return None
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=2)
    if img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGBA)
    elif img.shape[2] == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    else:
        img = np.repeat(img[..., :1], 3, axis=2)
    return np.ascontiguousarray(img[..., :3])


class _Images:
    """Decodes each image once, keeps the total under MAX_TEXTURE_BYTES (halving what would exceed it)."""

    def __init__(self, doc: _Doc):
        self.doc = doc
        self.cache: dict[int, np.ndarray | None] = {}
        self.total = 0

    def get(self, i) -> np.ndarray | None:
        if i in self.cache:
            return self.cache[i]
        doc = self.doc
        im = doc.item("images", i)
        if "bufferView" in im:
            buf, off, n, _ = doc.view(im["bufferView"])
            data = buf[off: off + n]
        elif "uri" in im:
            data = doc.external(im["uri"])
        else:
            raise doc.fail(f"image {i} has neither a bufferView nor a uri")
        img = None if data is None else _decode_image(doc, data, f"image {i}")
        if img is not None and self.total + img.nbytes > MAX_TEXTURE_BYTES:
            import cv2

            warnings.warn(f"{doc.name}: textures exceed {MAX_TEXTURE_BYTES} bytes decoded; image {i} is "
                          f"used at reduced resolution", stacklevel=3)
            while self.total + img.nbytes > MAX_TEXTURE_BYTES and img.shape[0] * img.shape[1] > 1:
                h, w = img.shape[:2]
                img = cv2.resize(img, (max(1, w // 2), max(1, h // 2)), interpolation=cv2.INTER_AREA)
                img = img.reshape(max(1, h // 2), max(1, w // 2), 3)
        if img is not None:
            self.total += img.nbytes
        self.cache[i] = img
        return img


def _material(doc: _Doc, images: _Images, mi) -> tuple[Material, int]:
    """The Material of glTF material ``mi`` (None: the default material) and the TEXCOORD set it reads."""
    if mi is None:
        return Material(name="default"), 0
    m = doc.item("materials", mi)
    pbr = m.get("pbrMetallicRoughness", {})
    if not isinstance(pbr, dict):
        raise doc.fail(f"material {mi}: pbrMetallicRoughness must be an object")
    try:
        factor = tuple(float(x) for x in pbr.get("baseColorFactor", (1.0, 1.0, 1.0, 1.0)))
        if len(factor) != 4:
            raise ValueError
    except (TypeError, ValueError) as e:
        raise doc.fail(f"material {mi} has an invalid baseColorFactor") from e
    info = pbr.get("baseColorTexture")
    image, wrap_s, wrap_t, texcoord, tf = None, REPEAT, REPEAT, 0, np.eye(3)
    if isinstance(info, dict) and "index" in info:
        tex = doc.item("textures", info["index"])
        src = tex.get("source")
        ext = tex.get("extensions", {}) if isinstance(tex.get("extensions", {}), dict) else {}
        for key in ("KHR_texture_basisu", "EXT_texture_webp"):
            if isinstance(ext.get(key), dict) and "source" in ext[key]:
                src = ext[key]["source"]
                break
        if src is not None:
            image = images.get(src)
        if "sampler" in tex:
            smp = doc.item("samplers", tex["sampler"])
            wrap_s, wrap_t = smp.get("wrapS", REPEAT), smp.get("wrapT", REPEAT)
            if wrap_s not in WRAP_MODES or wrap_t not in WRAP_MODES:
                raise doc.fail(f"sampler {tex['sampler']} has an unknown wrap mode ({wrap_s!r}, {wrap_t!r})")
        texcoord = info.get("texCoord", 0)
        tt = info.get("extensions", {}).get("KHR_texture_transform") if isinstance(info.get("extensions"), dict) else None
        if isinstance(tt, dict):
            try:
                off = [float(x) for x in tt.get("offset", (0.0, 0.0))]
                rot = float(tt.get("rotation", 0.0))
                sc = [float(x) for x in tt.get("scale", (1.0, 1.0))]
                if len(off) != 2 or len(sc) != 2 or not all(map(math.isfinite, off + sc + [rot])):
                    raise ValueError
            except (TypeError, ValueError) as e:
                raise doc.fail(f"material {mi}: invalid KHR_texture_transform") from e
            tf = Material.texture_transform(off, rot, sc)
            texcoord = tt.get("texCoord", texcoord)
        if not isinstance(texcoord, int) or not 0 <= texcoord < 8:
            raise doc.fail(f"material {mi}: invalid texCoord {texcoord!r}")
    name = m.get("name", "")
    return Material(image=image, factor=factor, wrap_s=wrap_s, wrap_t=wrap_t, uv_transform=tf,
                    texcoord=texcoord, name=name if isinstance(name, str) else ""), texcoord


def _triangles(doc: _Doc, prim: dict, nverts: int, where: str) -> np.ndarray:
    mode = prim.get("mode", 4)
    if "indices" in prim:
        idx = doc.accessor(prim["indices"], ("SCALAR",), (5121, 5123, 5125), f"{where} indices").reshape(-1)
    else:
        idx = np.arange(nverts, dtype=np.int64)
    if len(idx) and (idx.min() < 0 or idx.max() >= nverts):
        raise doc.fail(f"{where}: an index points past its {nverts} vertices")
    if mode == 4:
        return idx[: len(idx) // 3 * 3].reshape(-1, 3)
    if len(idx) < 3:
        return np.zeros((0, 3), np.int64)
    k = np.arange(len(idx) - 2)
    if mode == 5:  # strip: every other triangle flips winding
        a, b = np.where(k % 2 == 0, idx[k], idx[k + 1]), np.where(k % 2 == 0, idx[k + 1], idx[k])
        return np.stack([a, b, idx[k + 2]], 1)
    return np.stack([np.full(len(k), idx[0]), idx[k + 1], idx[k + 2]], 1)  # fan


def _sample_nearest(img: np.ndarray, uv: np.ndarray, ws: int, wt: int) -> np.ndarray:
    """(n, 3) texel colours at UVs (n, 2), nearest texel, glTF wrap modes."""
    h, w = img.shape[:2]

    def wrap(x, n, mode):
        if mode == REPEAT:
            return np.mod(x, n)
        if mode == CLAMP_TO_EDGE:
            return np.clip(x, 0, n - 1)
        m = np.mod(x, 2 * n)
        return np.where(m < n, m, 2 * n - 1 - m)

    x = wrap(np.floor(uv[:, 0] * w).astype(np.int64), w, ws)
    y = wrap(np.floor(uv[:, 1] * h).astype(np.int64), h, wt)
    return img[y, x, :3].astype(np.float64)


UNCOLOURED = 160  # grey of faces with neither a material nor vertex colours


def _doc_scene(doc: _Doc, up: str, spec: dict, name: str) -> Scene:
    if up not in ("y", "z"):
        raise ValueError(f"up axis must be 'y' or 'z', got {up!r}")
    images = _Images(doc)
    parsed: dict = {}  # glTF material index -> (Material, texCoord set)
    index: dict = {}  # (glTF material index, texture usable) -> Scene material index
    materials: list[Material] = []
    verts, faces, uvs, fmat, vcols = [], [], [], [], []
    nv = nf = 0
    for mesh_i, m4 in _mesh_instances(doc):
        mesh = doc.item("meshes", mesh_i)
        prims = mesh.get("primitives", [])
        if not isinstance(prims, list):
            raise doc.fail(f"mesh {mesh_i} primitives must be a list")
        for pi, prim in enumerate(prims):
            where = f"mesh {mesh_i} primitive {pi}"
            if not isinstance(prim, dict):
                raise doc.fail(f"{where} must be an object")
            if prim.get("mode", 4) not in (4, 5, 6):
                continue  # points and lines
            attrs = prim.get("attributes", {})
            if not isinstance(attrs, dict) or "POSITION" not in attrs:
                raise doc.fail(f"{where} has no POSITION")
            pos = doc.accessor(attrs["POSITION"], ("VEC3",), (5126,), f"{where} POSITION")
            tri = _triangles(doc, prim, len(pos), where)
            if len(tri) == 0:
                continue
            nf += len(tri)
            if nf > MAX_FACES:
                raise doc.fail(f"more than {MAX_FACES} triangles")
            mi = prim.get("material")
            if mi not in parsed:
                parsed[mi] = _material(doc, images, mi)
            mat, tc = parsed[mi]
            uv = None
            if mat.image is not None:
                if f"TEXCOORD_{tc}" in attrs:
                    uv = doc.accessor(attrs[f"TEXCOORD_{tc}"], ("VEC2",), (5126, 5121, 5123), f"{where} TEXCOORD_{tc}")
                    if len(uv) != len(pos):
                        raise doc.fail(f"{where}: TEXCOORD_{tc} has {len(uv)} entries for {len(pos)} vertices")
                else:
                    warnings.warn(f"{doc.name}: {where} has a texture but no TEXCOORD_{tc}; using its plain colour",
                                  stacklevel=3)
            key = (mi, uv is not None)
            if mi is not None and key not in index:  # a textured material used without UVs becomes a plain copy of itself
                materials.append(mat if uv is not None or mat.image is None else Material(
                    factor=mat.factor, wrap_s=mat.wrap_s, wrap_t=mat.wrap_t, texcoord=mat.texcoord, name=mat.name))
                index[key] = len(materials) - 1
            verts.append(pos if np.array_equal(m4, np.eye(4)) else _apply(m4[:3, :3], pos) + m4[:3, 3])
            faces.append(tri + nv)
            nv += len(pos)
            uvs.append(None if uv is None else uv[tri].astype(np.float32))
            fmat.append(np.full(len(tri), -1 if mi is None else index[key], np.int32))
            if "COLOR_0" in attrs:
                c = doc.accessor(attrs["COLOR_0"], ("VEC3", "VEC4"), (5126, 5121, 5123), f"{where} COLOR_0")
                if len(c) != len(pos):
                    raise doc.fail(f"{where}: COLOR_0 has {len(c)} entries for {len(pos)} vertices")
                c = np.clip(np.rint(np.clip(c[:, :3], 0.0, 1.0) * 255.0), 0, 255).astype(np.uint8)
                vcols.append(c[tri])
            else:
                vcols.append(None)
    if not faces:
        raise doc.fail("the file holds no triangles")
    v = np.concatenate(verts)
    if up == "y":
        v = _apply(ZUP_FROM_YUP, v)
    f = np.concatenate(faces)
    F = len(f)
    fm = np.concatenate(fmat)
    has_vc = any(c is not None for c in vcols)
    no_colour = np.concatenate([np.full(len(fa), c is None) for c, fa in zip(vcols, faces)]) & (fm < 0)
    vc = np.concatenate([np.full((len(fa), 3, 3), 255, np.uint8) if c is None else c
                         for c, fa in zip(vcols, faces)]) if has_vc else None
    if vc is not None:
        vc[no_colour] = UNCOLOURED  # faces without a material show their vertex colours: grey here
    # face colours: factor x texture at the mean UV (nearest texel) x mean vertex colour
    col = np.full((F, 3), 255.0)
    uv_all = None
    tex_mats = [k for k, mt in enumerate(materials) if mt.image is not None]
    if materials:
        factor = np.array([mt.factor[:3] for mt in materials] + [(1.0, 1.0, 1.0)], np.float64)
        col *= factor[fm]  # row -1: no material
    if tex_mats:
        uv_all = np.concatenate([np.zeros((len(fa), 3, 2), np.float32) if u is None else u
                                 for u, fa in zip(uvs, faces)])
        for k in tex_mats:
            mt = materials[k]
            sel = np.flatnonzero(fm == k)
            muv = uv_all[sel].astype(np.float64).mean(axis=1)
            muv = _apply(mt.uv_transform[:2, :2], muv) + mt.uv_transform[:2, 2]
            col[sel] *= _sample_nearest(mt.image, muv, mt.wrap_s, mt.wrap_t) / 255.0
    if vc is not None:
        col *= vc.astype(np.float64).mean(axis=1) / 255.0
    else:
        col[no_colour] = UNCOLOURED
    face_colors = np.clip(np.rint(col), 0, 255).astype(np.uint8)
    varying_vc = vc is not None and bool(np.any(vc != vc[:, :1]))
    if not tex_mats and not varying_vc:  # flat colours only: an untextured scene, lit
        return Scene(v, f, face_colors, spec=spec, name=name)
    return Scene(v, f, face_colors, spec=spec, name=name, face_uv=uv_all, face_material=fm,
                 face_vertex_colors=vc, materials=materials)


# ---------------------------------------------------------------------- writing
def _export_untextured(scene: Scene) -> bytes:
    """One vertex colour per corner, faces unshared (trimesh's writer)."""
    import trimesh

    v = scene.vertices[scene.faces].reshape(-1, 3) @ ZUP_FROM_YUP  # z-up -> y-up (inverse = transpose)
    f = np.arange(len(v)).reshape(-1, 3)
    vc = np.concatenate([np.repeat(scene.face_colors, 3, axis=0), np.full((len(v), 1), 255, np.uint8)], 1)
    mesh = trimesh.Trimesh(v.astype(np.float32), f, vertex_colors=vc, process=False)
    return trimesh.Scene(mesh).export(file_type="glb")


def _encode_image(img: np.ndarray, ktx2: bool) -> tuple[bytes, str]:
    import cv2

    rgb = np.ascontiguousarray(img[..., :3])
    if ktx2:
        import alktx2

        rgba = np.concatenate([rgb, np.full(rgb.shape[:2] + (1,), 255, np.uint8)], 2)
        return alktx2.encode_raw_rgba_to_ktx2(rgba.tobytes(), rgb.shape[1], rgb.shape[0], has_alpha=False,
                                              codec="uastc", threads=1), "image/ktx2"
    ok, buf = cv2.imencode(".png", rgb[..., ::-1])
    if not ok:
        raise ValueError("could not encode a texture as PNG")
    return buf.tobytes(), "image/png"


def _export_textured(scene: Scene, ktx2: bool) -> bytes:
    """Our own writer: one primitive per material, UVs with each material's transform applied (so no
    KHR_texture_transform is needed), COLOR_0 where the scene has vertex colours or a face has no material."""
    F = scene.num_faces
    fm = scene.face_material if scene.face_material is not None else np.full(F, -1, np.int32)
    pos = _apply(ZUP_FROM_YUP.T, scene.vertices[scene.faces].reshape(-1, 3)).astype(np.float32).reshape(-1, 3, 3)
    uv = scene.face_uv
    vc = scene.face_vertex_colors
    blob = bytearray()
    views, accessors = [], []

    def add_view(data: bytes, target: int | None = None) -> int:
        while len(blob) % 4:
            blob.append(0)
        views.append({"buffer": 0, "byteOffset": len(blob), "byteLength": len(data)})
        if target is not None:
            views[-1]["target"] = target
        blob.extend(data)
        return len(views) - 1

    def add_accessor(arr: np.ndarray, ctype: int, typ: str, normalized: bool = False, minmax: bool = False) -> int:
        acc = {"bufferView": add_view(np.ascontiguousarray(arr).tobytes(), 34962), "componentType": ctype,
               "count": len(arr), "type": typ}
        if normalized:
            acc["normalized"] = True
        if minmax:
            acc["min"] = [float(x) for x in arr.min(axis=0)]
            acc["max"] = [float(x) for x in arr.max(axis=0)]
        accessors.append(acc)
        return len(accessors) - 1

    images, textures, samplers, gl_mats = [], [], [], []
    image_of: dict[int, int] = {}
    for m in scene.materials:
        gm = {"pbrMetallicRoughness": {"baseColorFactor": [float(x) for x in m.factor], "metallicFactor": 0.0,
                                       "roughnessFactor": 1.0}, "name": m.name or f"material{len(gl_mats)}"}
        if m.image is not None:
            key = id(m.image)
            if key not in image_of:
                data, mime = _encode_image(m.image, ktx2)
                images.append({"bufferView": add_view(data), "mimeType": mime})
                image_of[key] = len(images) - 1
            samplers.append({"magFilter": 9729, "minFilter": 9987, "wrapS": m.wrap_s, "wrapT": m.wrap_t})
            tex = {"sampler": len(samplers) - 1}
            if ktx2:
                tex["extensions"] = {"KHR_texture_basisu": {"source": image_of[key]}}
            else:
                tex["source"] = image_of[key]
            textures.append(tex)
            gm["pbrMetallicRoughness"]["baseColorTexture"] = {"index": len(textures) - 1, "texCoord": 0}
        gl_mats.append(gm)
    prims = []
    for k in np.unique(fm):
        sel = np.flatnonzero(fm == k)
        attrs = {"POSITION": add_accessor(pos[sel].reshape(-1, 3), 5126, "VEC3", minmax=True)}
        prim = {"attributes": attrs, "mode": 4}
        if k >= 0:
            prim["material"] = int(k)
            m = scene.materials[k]
            if m.image is not None and uv is not None:
                t = m.uv_transform
                u = _apply(t[:2, :2], uv[sel].reshape(-1, 2).astype(np.float64)) + t[:2, 2]
                attrs["TEXCOORD_0"] = add_accessor(u.astype(np.float32), 5126, "VEC2")
        if vc is not None or k < 0:
            # faces without a material show their vertex colours, or their face colour
            c = vc[sel] if vc is not None else np.repeat(scene.face_colors[sel][:, None], 3, axis=1)
            rgba = np.concatenate([c.reshape(-1, 3), np.full((len(sel) * 3, 1), 255, np.uint8)], 1)
            attrs["COLOR_0"] = add_accessor(rgba, 5121, "VEC4", normalized=True)
        prims.append(prim)
    doc = {"asset": {"version": "2.0", "generator": "metricnet-data"}, "scene": 0, "scenes": [{"nodes": [0]}],
           "nodes": [{"mesh": 0, "name": scene.name or "scene"}], "meshes": [{"primitives": prims}],
           "accessors": accessors, "bufferViews": views, "buffers": [{"byteLength": 0}]}
    if gl_mats:
        doc["materials"] = gl_mats
    if textures:
        doc.update(textures=textures, images=images, samplers=samplers)
    if ktx2 and textures:
        doc["extensionsUsed"] = ["KHR_texture_basisu"]
        doc["extensionsRequired"] = ["KHR_texture_basisu"]
    while len(blob) % 4:
        blob.append(0)
    doc["buffers"][0]["byteLength"] = len(blob)
    js = json.dumps(doc, separators=(",", ":"), sort_keys=True).encode()
    js += b" " * (-len(js) % 4)
    total = 12 + 8 + len(js) + 8 + len(blob)
    return b"".join([struct.pack("<4sII", b"glTF", 2, total), struct.pack("<I4s", len(js), b"JSON"), js,
                     struct.pack("<I4s", len(blob), b"BIN\x00"), bytes(blob)])


def export_glb(scene: Scene, path: str | Path | None = None, ktx2: bool = False) -> bytes:
    """Write the scene as a y-up .glb and return its bytes. Untextured scenes: one vertex colour per corner.
    Textured scenes: their materials, textures (PNG; KTX2/Basis Universal with ``ktx2=True``, the HM3D
    ``.basis.glb`` way), samplers' wrap modes, UVs and vertex colours, so they round-trip through ``load_glb``."""
    data = _export_textured(scene, ktx2) if scene.textured else _export_untextured(scene)
    if path is not None:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_bytes(data)
        tmp.replace(path)
    return data


# ---------------------------------------------------------------------- entry points
def _guarded(doc: _Doc, up: str, spec: dict, name: str) -> Scene:
    """_doc_scene with any stray type error of a crafted document turned into a ValueError naming the file."""
    try:
        return _doc_scene(doc, up, spec, name)
    except (TypeError, KeyError, AttributeError, IndexError, OverflowError, struct.error) as e:
        raise doc.fail(f"malformed glTF ({type(e).__name__}: {e})") from e


def load_glb_bytes(data: bytes, up: str = "y", name: str = "<bytes>") -> Scene:
    """A Scene from glb bytes (external URIs are not read: the bytes have no folder)."""
    doc = _parse(bytes(data), name, None)
    return _guarded(doc, up, {"kind": "bytes"}, "")


def load_glb(path: Path, up: str = "y") -> Scene:
    """A Scene from a .glb or .gltf file (see the module docstring for what is read and the limits)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: scene file not found")
    size = path.stat().st_size
    if size > MAX_FILE_BYTES:
        raise ValueError(f"{path}: {size} bytes, more than {MAX_FILE_BYTES}")
    doc = _parse(path.read_bytes(), str(path), path.parent)
    return _guarded(doc, up, {"kind": "mesh", "path": str(path.resolve()), "up": up}, path.stem.split(".")[0])
