"""The scene type (``Scene``: a z-up triangle mesh in metres with one RGB colour per face, optional textures, and
the spec that re-creates it) and ``MeshBuilder``, the boxes-and-quads builder the procedural generator draws with.

Textures (all optional; a Scene without them is *untextured*: rendered with lit flat face colours, and its digest
is that of the colours and geometry alone):

- ``Scene.materials``: list of ``Material``.
- ``Scene.face_material``: (F,) int32, an index into ``materials`` per face, -1 = no material.
- ``Scene.face_uv``: (F, 3, 2) float32 texture coordinates of each face's three corners, in glTF's convention
  (u to the right, v *down*: (0, 0) is the top-left corner of the image, (1, 1) the bottom-right; values outside
  [0, 1] repeat, clamp or mirror by the material's wrap modes).
- ``Scene.face_vertex_colors``: (F, 3, 3) uint8 RGB of each face's three corners (glTF COLOR_0), interpolated
  across the face.

A Scene with any of the three arrays is *textured*: rendered unlit (photographic textures carry their own
lighting, as in Habitat). A face's colour at a point is ``factor * texture(uv) * vertex colour``, each term
present only where the face has it (a material without an image contributes its factor; a face without a
material shows its vertex colours when the scene has them, else its ``face_colors`` entry). ``face_colors``
always holds one representative colour per face (fallback, navigable-grid code, exports to formats without
textures).

Vertex colours multiply as display values (``/ 255``), and so does ``factor``: no sRGB-to-linear conversion.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass, field

import numpy as np

# glTF sampler wrap modes
REPEAT, CLAMP_TO_EDGE, MIRRORED_REPEAT = 10497, 33071, 33648
WRAP_MODES = (REPEAT, CLAMP_TO_EDGE, MIRRORED_REPEAT)


@dataclass
class Material:
    """A glTF-style base-colour material.

    ``image``: (H, W, 3) or (H, W, 4) uint8 base-colour texture (sRGB values, row 0 = v 0 = the top), or None.
    ``factor``: baseColorFactor RGBA in [0, 1], multiplied with the texture (alpha is kept, not blended).
    ``wrap_s`` / ``wrap_t``: wrap mode along u / v, one of REPEAT (10497), CLAMP_TO_EDGE (33071),
    MIRRORED_REPEAT (33648).
    ``uv_transform``: (3, 3) float64 matrix applied to (u, v, 1) before wrapping (KHR_texture_transform:
    ``T(offset) @ R(rotation) @ S(scale)``; identity when absent).
    ``texcoord``: which TEXCOORD_n set the face UVs were read from (informational; written back on export).
    ``name``: free text.
    """

    image: np.ndarray | None = None
    factor: tuple = (1.0, 1.0, 1.0, 1.0)
    wrap_s: int = REPEAT
    wrap_t: int = REPEAT
    uv_transform: np.ndarray = field(default_factory=lambda: np.eye(3))
    texcoord: int = 0
    name: str = ""

    def __post_init__(self):
        if self.image is not None:
            img = np.asarray(self.image)
            if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] not in (3, 4) or min(img.shape[:2]) < 1:
                raise ValueError(f"material image must be (H, W, 3|4) uint8, got {img.shape} {img.dtype}")
            self.image = np.ascontiguousarray(img)
        f = np.asarray(self.factor, dtype=np.float64).reshape(-1)
        if len(f) == 3:
            f = np.r_[f, 1.0]
        if len(f) != 4 or not np.all(np.isfinite(f)):
            raise ValueError(f"material factor must be RGBA, got {self.factor!r}")
        self.factor = tuple(float(x) for x in np.clip(f, 0.0, 1.0))
        for w in (self.wrap_s, self.wrap_t):
            if int(w) not in WRAP_MODES:
                raise ValueError(f"wrap mode must be one of {WRAP_MODES}, got {w!r}")
        self.wrap_s, self.wrap_t = int(self.wrap_s), int(self.wrap_t)
        t = np.asarray(self.uv_transform, dtype=np.float64)
        if t.shape != (3, 3) or not np.all(np.isfinite(t)):
            raise ValueError("material uv_transform must be a finite 3x3 matrix")
        self.uv_transform = t
        self.texcoord = int(self.texcoord)

    @staticmethod
    def texture_transform(offset=(0.0, 0.0), rotation: float = 0.0, scale=(1.0, 1.0)) -> np.ndarray:
        """The 3x3 UV matrix of KHR_texture_transform (offset, rotation in radians, scale)."""
        c, s = math.cos(rotation), math.sin(rotation)
        t = np.array([[1.0, 0.0, offset[0]], [0.0, 1.0, offset[1]], [0.0, 0.0, 1.0]])
        r = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
        return t @ r @ np.diag([float(scale[0]), float(scale[1]), 1.0])

    def mean_color(self) -> np.ndarray:
        """(3,) float64 RGB 0..255: the mean texture colour times the factor (the face colour of textured faces)."""
        base = np.asarray(self.factor[:3]) * 255.0
        if self.image is None:
            return base
        return self.image[..., :3].reshape(-1, 3).mean(axis=0) * np.asarray(self.factor[:3])

    def digest_into(self, h) -> None:
        h.update(repr((self.factor, self.wrap_s, self.wrap_t, self.texcoord)).encode())
        h.update(np.ascontiguousarray(self.uv_transform, dtype=np.float64).tobytes())
        if self.image is None:
            h.update(b"no-image")
        else:
            h.update(repr(self.image.shape).encode())
            h.update(self.image.tobytes())


@dataclass
class Scene:
    vertices: np.ndarray  # (V, 3) float64, z-up metres
    faces: np.ndarray  # (F, 3) int64
    face_colors: np.ndarray  # (F, 3) uint8 RGB
    spec: dict = field(default_factory=dict)
    name: str = ""
    face_uv: np.ndarray | None = None  # (F, 3, 2) float32 corner UVs (glTF convention, v down)
    face_material: np.ndarray | None = None  # (F,) int32 index into materials, -1 = none
    face_vertex_colors: np.ndarray | None = None  # (F, 3, 3) uint8 corner RGB
    materials: list = field(default_factory=list)  # list[Material]

    def __post_init__(self):
        n = len(self.faces)
        if self.face_uv is not None:
            self.face_uv = np.ascontiguousarray(self.face_uv, dtype=np.float32)
            if self.face_uv.shape != (n, 3, 2):
                raise ValueError(f"face_uv must be ({n}, 3, 2), got {self.face_uv.shape}")
        if self.face_material is not None:
            self.face_material = np.ascontiguousarray(self.face_material, dtype=np.int32)
            if self.face_material.shape != (n,):
                raise ValueError(f"face_material must be ({n},), got {self.face_material.shape}")
            if n and (self.face_material.min() < -1 or self.face_material.max() >= len(self.materials)):
                raise ValueError(f"face_material indices must be -1 or below {len(self.materials)} materials")
        if self.face_vertex_colors is not None:
            self.face_vertex_colors = np.ascontiguousarray(self.face_vertex_colors, dtype=np.uint8)
            if self.face_vertex_colors.shape != (n, 3, 3):
                raise ValueError(f"face_vertex_colors must be ({n}, 3, 3), got {self.face_vertex_colors.shape}")
        if self.face_material is not None and self.face_uv is None and any(
                m.image is not None for m in self.materials):
            raise ValueError("a scene with textured materials needs face_uv")

    @property
    def textured(self) -> bool:
        """True when the scene carries UVs, materials or vertex colours (rendered unlit)."""
        return self.face_uv is not None or self.face_material is not None or self.face_vertex_colors is not None

    @property
    def bounds(self) -> np.ndarray:
        return np.stack([self.vertices.min(axis=0), self.vertices.max(axis=0)])

    @property
    def num_faces(self) -> int:
        return len(self.faces)

    def mesh(self):
        """A trimesh.Trimesh view (vertices not merged, face colours attached)."""
        import trimesh

        m = trimesh.Trimesh(self.vertices, self.faces, process=False)
        m.visual.face_colors = np.concatenate([self.face_colors, np.full((len(self.faces), 1), 255, np.uint8)], 1)
        return m

    def face_normals(self) -> np.ndarray:
        tri = self.vertices[self.faces]
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        ln = np.linalg.norm(n, axis=1, keepdims=True)
        return n / np.where(ln > 0, ln, 1.0)

    def digest(self) -> str:
        h = hashlib.sha256()
        for a in (self.vertices[self.faces].astype(np.float32), self.face_colors):  # independent of vertex sharing
            h.update(np.ascontiguousarray(a).tobytes())
        if self.textured:  # untextured scenes keep the digest of geometry and colours alone
            for tag, a in ((b"uv", self.face_uv), (b"mat", self.face_material), (b"vc", self.face_vertex_colors)):
                h.update(tag)
                h.update(b"-" if a is None else np.ascontiguousarray(a).tobytes())
            for m in self.materials:
                m.digest_into(h)
        return h.hexdigest()[:16]


BOX_CORNERS = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], dtype=np.float64)


# outward-facing triangles of the unit cube with corners indexed as x*4 + y*2 + z
BOX_FACES = np.array([
    [0, 1, 3], [0, 3, 2],  # x = 0
    [4, 6, 7], [4, 7, 5],  # x = 1
    [0, 4, 5], [0, 5, 1],  # y = 0
    [2, 3, 7], [2, 7, 6],  # y = 1
    [0, 2, 6], [0, 6, 4],  # z = 0
    [1, 5, 7], [1, 7, 3],  # z = 1
], dtype=np.int64)


class MeshBuilder:
    """Collects triangles with colours; every piece is a closed solid or a one-sided quad.

    Textured pieces: register a ``Material`` with ``material(m) -> index``, then draw with ``textured_quad`` /
    ``textured_box`` (UVs in metres: one texture repeat per ``tile_m`` metres) or ``add(..., uv=, material=)``.
    ``scene(spec, name)`` returns the Scene (textured when any textured piece was drawn; untextured pieces of a
    textured scene get material -1 and show their flat colour, unlit). ``build()`` returns the bare
    (vertices, faces, face colours).
    """

    def __init__(self):
        self.verts: list[np.ndarray] = []
        self.faces: list[np.ndarray] = []
        self.colors: list[np.ndarray] = []
        self.uvs: list[np.ndarray | None] = []  # per piece: (f, 3, 2) corner UVs or None
        self.mats: list[np.ndarray] = []  # per piece: (f,) int32 material index per face (-1 = none)
        self.materials: list[Material] = []
        self._mat_color: list[np.ndarray] = []
        self._quads: list[tuple] = []  # textured quads not yet turned into arrays (``_flush_quads``)
        self._any_textured = False
        self.n = 0

    def material(self, m: Material) -> int:
        """Register a material (the same object twice gives the same index); returns its index."""
        for i, have in enumerate(self.materials):
            if have is m:
                return i
        self.materials.append(m)
        self._mat_color.append(m.mean_color())
        return len(self.materials) - 1

    def add(self, v: np.ndarray, f: np.ndarray, color, uv: np.ndarray | None = None, material: int = -1) -> None:
        """Vertices (V, 3), faces (f, 3) local indices, colour (3,) or (f, 3); optional per-vertex UVs (V, 2) and
        a material index. ``color=None`` with a material uses the material's mean colour."""
        if color is None:
            if material < 0:
                raise ValueError("a piece without a material needs a colour")
            color = self._mat_color[material]
        c = np.asarray(color, dtype=np.float64).reshape(-1, 3)
        c = np.broadcast_to(c, (len(f), 3)) if len(c) == 1 else c
        if material >= len(self.materials) or material < -1:
            raise ValueError(f"material index {material} out of range ({len(self.materials)} registered)")
        self._flush_quads()
        self.verts.append(v)
        self.faces.append(f + self.n)
        self.colors.append(np.clip(np.rint(c), 0, 255).astype(np.uint8))
        self.uvs.append(None if uv is None else np.asarray(uv, dtype=np.float32)[f])
        self.mats.append(np.full(len(f), int(material), np.int32))
        self._any_textured |= uv is not None or material >= 0
        self.n += len(v)

    def textured_quad(self, origin, u_edge, v_edge, material: int, tile_m=1.0, uv_offset=(0.0, 0.0),
                      color=None) -> None:
        """A one-sided parallelogram textured like a picture: ``origin`` is the image's top-left corner,
        ``u_edge`` runs to the right and ``v_edge`` down as seen from the front (the front normal is
        ``v_edge x u_edge``; triangles wind counter-clockwise seen from there). UVs are in metres: one texture
        repeat per ``tile_m`` metres (a number or (along u, along v)), starting at ``uv_offset``.

        Quads are collected as numbers and turned into arrays together (``_flush_quads``): the same vertices,
        UVs and colours as drawing each through ``add``."""
        if color is None:
            if material < 0:
                raise ValueError("a piece without a material needs a colour")
        else:
            color = np.asarray(color, dtype=np.float64).reshape(3)
        if material >= len(self.materials) or material < -1:
            raise ValueError(f"material index {material} out of range ({len(self.materials)} registered)")
        o, eu, ev = (np.asarray(a, dtype=np.float64).reshape(3).tolist() for a in (origin, u_edge, v_edge))
        t = np.asarray(tile_m, dtype=np.float64)
        su, sv = (float(t), float(t)) if t.ndim == 0 else t.reshape(2).tolist()
        off = np.asarray(uv_offset, dtype=np.float64).reshape(2).tolist()
        self._quads.append((o, eu, ev, su, sv, off, int(material), color))
        self.n += 4

    _QUAD_FACES = np.array([[0, 2, 1], [0, 3, 2]], np.int64)

    def _flush_quads(self) -> None:
        """The collected quads as one piece: for each, vertices (o, o + eu, o + eu + ev, o + ev), UVs
        (0, 0), (lu, 0), (lu, lv), (0, lv) plus the offset with lu = |eu| / tile_u, lv = |ev| / tile_v."""
        q = self._quads
        if not q:
            return
        k = len(q)
        o = np.array([e[0] for e in q], np.float64)
        eu = np.array([e[1] for e in q], np.float64)
        ev = np.array([e[2] for e in q], np.float64)
        tile = np.array([(e[3], e[4]) for e in q], np.float64)
        off = np.array([e[5] for e in q], np.float64)
        mats = np.array([e[6] for e in q], np.int32)
        ou = o + eu
        v = np.stack([o, ou, ou + ev, o + ev], 1).reshape(-1, 3)
        # one norm per edge vector, as np.linalg.norm computes it for a single vector (a dot product)
        lu = np.sqrt(np.array([np.dot(x, x) for x in eu])) / tile[:, 0]
        lv = np.sqrt(np.array([np.dot(x, x) for x in ev])) / tile[:, 1]
        uv = np.zeros((k, 4, 2), np.float64)
        uv[:, 1, 0] = lu
        uv[:, 2, 0] = lu
        uv[:, 2, 1] = lv
        uv[:, 3, 1] = lv
        uv = (uv + off[:, None, :]).astype(np.float32)
        uv = uv[:, self._QUAD_FACES].reshape(-1, 3, 2)
        base = self.n - 4 * k + 4 * np.arange(k, dtype=np.int64)
        f = (base[:, None, None] + self._QUAD_FACES[None]).reshape(-1, 3)
        col = np.array([self._mat_color[m] if c is None else c for (*_, m, c) in q], np.float64)
        col = np.repeat(np.clip(np.rint(col), 0, 255).astype(np.uint8), 2, axis=0)
        self._quads = []
        self.verts.append(v)
        self.faces.append(f)
        self.colors.append(col)
        self.uvs.append(uv)
        self.mats.append(np.repeat(mats, 2))
        self._any_textured = True

    def textured_box(self, lo, hi, material: int, yaw: float = 0.0, tile_m=1.0, color=None) -> None:
        """An axis-aligned box (turned by ``yaw`` about its centre), each face a ``textured_quad`` seen from
        outside: sides upright (image top at the box top), the top with image right = +x and up = +y, the bottom
        with right = +x seen from below. ``tile_m``: metres per texture repeat."""
        lo, hi = np.asarray(lo, float), np.asarray(hi, float)
        s = hi - lo
        ex, ey, ez = np.array([s[0], 0, 0]), np.array([0, s[1], 0]), np.array([0, 0, s[2]])
        quads = [  # (top-left corner, right, down) seen from outside
            (lo + ey + ez, -ey, -ez),  # x = lo
            (lo + ex + ez, ey, -ez),  # x = hi
            (lo + ez, ex, -ez),  # y = lo
            (lo + ex + ey + ez, -ex, -ez),  # y = hi
            (lo, ex, ey),  # z = lo (bottom)
            (lo + ey + ez, ex, -ey),  # z = hi (top)
        ]
        if yaw:
            c = 0.5 * (lo + hi)
            cs, sn = math.cos(yaw), math.sin(yaw)
            rz = np.array([[cs, -sn, 0.0], [sn, cs, 0.0], [0.0, 0.0, 1.0]])
            quads = [(c + rz @ (o - c), rz @ eu, rz @ ev) for o, eu, ev in quads]
        for o, eu, ev in quads:
            self.textured_quad(o, eu, ev, material, tile_m=tile_m, color=color)

    def box(self, lo, hi, color, yaw: float = 0.0) -> None:
        lo, hi = np.asarray(lo, float), np.asarray(hi, float)
        v = lo + BOX_CORNERS * (hi - lo)
        if yaw:
            c = 0.5 * (lo + hi)
            cs, sn = math.cos(yaw), math.sin(yaw)
            xy = v[:, :2] - c[:2]
            v = v.copy()
            v[:, 0] = c[0] + cs * xy[:, 0] - sn * xy[:, 1]
            v[:, 1] = c[1] + sn * xy[:, 0] + cs * xy[:, 1]
        self.add(v, BOX_FACES, color)

    def cylinder(self, cx, cy, z0, z1, r, color, sections: int = 12) -> None:
        a = np.arange(sections) * (2 * math.pi / sections)
        ring = np.stack([cx + r * np.cos(a), cy + r * np.sin(a)], 1)
        v = np.concatenate([np.c_[ring, np.full(sections, z0)], np.c_[ring, np.full(sections, z1)],
                            [[cx, cy, z0], [cx, cy, z1]]])
        i = np.arange(sections)
        j = (i + 1) % sections
        side = np.concatenate([np.stack([i, j, sections + j], 1), np.stack([i, sections + j, sections + i], 1)])
        bottom = np.stack([np.full(sections, 2 * sections), j, i], 1)
        top = np.stack([np.full(sections, 2 * sections + 1), sections + i, sections + j], 1)
        self.add(v, np.concatenate([side, bottom, top]), color)

    def tiled_quad(self, x0, y0, x1, y1, z, tile, colors_fn, up: bool = True) -> None:
        """A horizontal rectangle cut into tiles; colors_fn(ix, iy) -> (n, 3) colours per tile."""
        nx = max(1, int(round((x1 - x0) / tile)))
        ny = max(1, int(round((y1 - y0) / tile)))
        xs = np.linspace(x0, x1, nx + 1)
        ys = np.linspace(y0, y1, ny + 1)
        ix, iy = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
        ix, iy = ix.ravel(), iy.ravel()
        a = np.c_[xs[ix], ys[iy]]
        b = np.c_[xs[ix + 1], ys[iy]]
        c = np.c_[xs[ix + 1], ys[iy + 1]]
        d = np.c_[xs[ix], ys[iy + 1]]
        n = len(ix)
        v = np.concatenate([a, b, c, d])
        v = np.c_[v, np.full(len(v), z)]
        k = np.arange(n)
        if up:
            f = np.concatenate([np.stack([k, n + k, 2 * n + k], 1), np.stack([k, 2 * n + k, 3 * n + k], 1)])
        else:
            f = np.concatenate([np.stack([k, 2 * n + k, n + k], 1), np.stack([k, 3 * n + k, 2 * n + k], 1)])
        col = np.asarray(colors_fn(ix, iy), dtype=np.float64)
        self.add(v, f, np.concatenate([col, col]))

    def build(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        self._flush_quads()
        v = np.concatenate(self.verts).astype(np.float32).astype(np.float64)  # float32-exact: glb round trip
        return v, np.concatenate(self.faces), np.concatenate(self.colors)

    @property
    def textured(self) -> bool:
        return self._any_textured or bool(self._quads)

    def scene(self, spec: dict | None = None, name: str = "") -> Scene:
        """The Scene of everything drawn (untextured, exactly as ``Scene(*build())``, when nothing is textured)."""
        v, f, c = self.build()
        if not self.textured:
            return Scene(v, f, c, spec=dict(spec or {}), name=name)
        uv = np.concatenate([np.zeros((len(fa), 3, 2), np.float32) if u is None else u
                             for u, fa in zip(self.uvs, self.faces)])
        mat = np.concatenate(self.mats)
        return Scene(v, f, c, spec=dict(spec or {}), name=name, face_uv=uv, face_material=mat,
                     materials=list(self.materials))
