"""Seamless procedural textures for the ``rooms-v2`` generator, drawn with numpy from a seeded ``Generator``.

Every function returns ``(image, metres)``: an (S, S, 3) uint8 image that tiles seamlessly (its noise wraps
around) and the real size in metres one repeat of it covers, drawn from the range such surfaces have (plank width
0.09-0.22 m, tiles 0.2-0.6 m, ...), so that the texture carries a metric cue the way real floors and walls do.
The same generator state gives the same bytes.
"""

from __future__ import annotations

import numpy as np

SIZE = 128  # pixels per side; textures repeat across a surface, so a small image is enough


def noise(rng: np.random.Generator, size: int, cells: int, octaves: int = 1) -> np.ndarray:
    """(size, size) float32 value noise in [0, 1] that wraps around: ``cells`` lattice cells per side, octaves
    of doubling frequency and halving amplitude (bilinear with smoothstep between lattice values)."""
    out = np.zeros((size, size), np.float64)
    amp, total = 1.0, 0.0
    for o in range(octaves):
        n = max(1, int(cells) << o)
        lat = rng.random((n, n))
        t = np.arange(size) * (n / size)
        i0 = np.floor(t).astype(np.int64) % n
        i1 = (i0 + 1) % n
        f = t - np.floor(t)
        f = f * f * (3.0 - 2.0 * f)
        rows = lat[i0] * (1 - f)[:, None] + lat[i1] * f[:, None]  # (size, n)
        layer = rows[:, i0] * (1 - f)[None, :] + rows[:, i1] * f[None, :]
        out += amp * layer
        total += amp
        amp *= 0.5
    return (out / total).astype(np.float32)


def _img(rgb: np.ndarray) -> np.ndarray:
    return np.clip(np.rint(rgb), 0, 255).astype(np.uint8)


def hsv(h, s, v) -> np.ndarray:
    h = (h % 1.0) * 6.0
    i = int(h)
    f = h - i
    p, q, t = v * (1 - s), v * (1 - s * f), v * (1 - s * (1 - f))
    return np.array([(v, t, p), (q, v, p), (p, v, t), (p, q, v), (t, p, v), (v, p, q)][i % 6]) * 255.0


def _shade(base: np.ndarray, field: np.ndarray) -> np.ndarray:
    """(S, S, 3): ``base`` colour scaled by a brightness field."""
    return base[None, None, :] * field[..., None]


def wood_planks(rng, size: int = SIZE):
    """Parquet / floorboards: planks along u with dark seams, staggered end joints, grain and per-plank tone."""
    n_planks = int(rng.integers(5, 10))
    plank_m = float(rng.uniform(0.09, 0.22))
    base = hsv(rng.uniform(0.05, 0.11), rng.uniform(0.35, 0.7), rng.uniform(0.35, 0.85))
    rows = np.arange(size) * n_planks // size  # plank index of each pixel row
    within = (np.arange(size) * n_planks % size) / size  # 0..1 across a plank
    grain = noise(rng, size, 24, 2)[:, 0]  # grain lines run along u: the brightness varies across v
    blotch = noise(rng, size, 4, 2)
    tone = 0.78 + 0.35 * rng.random(n_planks)
    field = tone[rows][:, None] * (0.8 + 0.25 * grain[:, None] + 0.12 * blotch)
    # end joints: each plank row breaks once per repeat at its own offset
    joint = rng.integers(0, size, n_planks)
    col = np.arange(size)
    end = np.abs(((col[None, :] - joint[rows][:, None]) % size)) < 1
    seam = (within < 1.0 / (size / n_planks))[:, None] | end
    field = np.where(seam, field * 0.45, field)
    return _img(_shade(base, field)), plank_m * n_planks


def tiles(rng, size: int = SIZE):
    """Ceramic / stone tiles: an n x n grid with grout lines, per-tile tone and a mottled (marble-like) surface."""
    n = int(rng.choice([2, 3, 4]))
    tile_m = float(rng.uniform(0.2, 0.6))
    light = rng.uniform() < 0.6
    hue, sat = rng.uniform(0.0, 1.0), rng.uniform(0.0, 0.35)
    base = hsv(hue, sat, rng.uniform(0.7, 0.95) if light else rng.uniform(0.25, 0.5))
    grout = hsv(rng.uniform(0, 1), rng.uniform(0.0, 0.15), rng.uniform(0.3, 0.8))
    idx = np.arange(size) * n // size
    tone = 0.85 + 0.25 * rng.random((n, n))
    mottle = noise(rng, size, 6, 3)
    field = tone[idx[:, None], idx[None, :]] * (0.85 + 0.25 * mottle)
    rgb = _shade(base, field)
    w = max(1, size // (n * 24))
    line = ((np.arange(size) * n) % size) < w * n
    g = line[:, None] | line[None, :]
    rgb[g] = grout
    return _img(rgb), tile_m * n


def carpet(rng, size: int = SIZE):
    """Carpet: fine fibre noise over a soft blotchy base, sometimes with a border-free geometric pattern."""
    base = hsv(rng.uniform(0, 1), rng.uniform(0.15, 0.7), rng.uniform(0.25, 0.75))
    fibre = rng.random((size, size))
    blotch = noise(rng, size, 4, 2)
    field = 0.8 + 0.25 * blotch + 0.18 * (fibre - 0.5)
    rgb = _shade(base, field)
    if rng.uniform() < 0.4:  # a repeating diamond / grid pattern in a second colour
        k = int(rng.choice([2, 4]))
        u = (np.arange(size) * k % size) / size
        d = np.abs(u[:, None] - 0.5) + np.abs(u[None, :] - 0.5)
        alt = hsv(rng.uniform(0, 1), rng.uniform(0.2, 0.7), rng.uniform(0.2, 0.7))
        m = (d > 0.42) & (d < 0.5)
        rgb[m] = alt * field[m][:, None]
    return _img(rgb), float(rng.uniform(0.35, 0.8))


def paint(rng, size: int = SIZE, base: np.ndarray | None = None):
    """Painted plaster: a flat colour with faint roller texture and low-frequency unevenness."""
    if base is None:
        base = hsv(rng.uniform(0, 1), rng.uniform(0.03, 0.25), rng.uniform(0.6, 0.95))
    field = 0.93 + 0.07 * noise(rng, size, 3, 2) + 0.04 * (rng.random((size, size)) - 0.5)
    return _img(_shade(base, field)), float(rng.uniform(0.8, 1.6))


def wallpaper(rng, size: int = SIZE):
    """Wallpaper: vertical stripes or a lattice of motifs (dots / diamonds) over a paper texture."""
    base = hsv(rng.uniform(0, 1), rng.uniform(0.05, 0.35), rng.uniform(0.55, 0.92))
    alt = base * rng.uniform(0.6, 0.85) if rng.uniform() < 0.6 else hsv(rng.uniform(0, 1), rng.uniform(0.1, 0.5),
                                                                          rng.uniform(0.35, 0.8))
    paper = 0.95 + 0.05 * noise(rng, size, 8, 2)
    rgb = _shade(base, paper)
    u = np.arange(size) / size
    kind = int(rng.integers(3))
    if kind == 0:  # stripes along v (vertical on a wall: u runs along the wall)
        k = int(rng.choice([2, 3, 4, 6]))
        frac = rng.uniform(0.2, 0.5)
        m = np.broadcast_to(((u * k) % 1.0 < frac)[None, :], (size, size))
    elif kind == 1:  # dots on a lattice
        k = int(rng.choice([3, 4, 6]))
        fu = (u * k) % 1.0 - 0.5
        r = rng.uniform(0.12, 0.3)
        m = (fu[:, None] ** 2 + fu[None, :] ** 2) < r * r
    else:  # diamonds
        k = int(rng.choice([2, 3, 4]))
        fu = np.abs((u * k) % 1.0 - 0.5)
        d = fu[:, None] + fu[None, :]
        m = (d > 0.3) & (d < 0.4)
    rgb[m] = alt * paper[m][:, None]
    return _img(rgb), float(rng.uniform(0.45, 1.0))


def ceiling(rng, size: int = SIZE):
    """Ceilings: plain paint, acoustic tiles in a grid (0.6 m), or wooden boards."""
    kind = int(rng.integers(3))
    if kind == 0:
        return paint(rng, size, hsv(rng.uniform(0, 1), rng.uniform(0.0, 0.06), rng.uniform(0.85, 0.97)))
    if kind == 1:
        base = hsv(rng.uniform(0, 1), rng.uniform(0.0, 0.05), rng.uniform(0.8, 0.95))
        n = 2
        speck = rng.random((size, size)) < 0.06
        field = 0.95 + 0.05 * noise(rng, size, 8, 1) - 0.2 * speck
        rgb = _shade(base, field)
        line = ((np.arange(size) * n) % size) < 2 * n
        rgb[line[:, None] | line[None, :]] = base * 0.7
        return _img(rgb), float(rng.uniform(0.55, 0.65)) * n
    img, m = wood_planks(rng, size)
    return img, m


def wood(rng, size: int = SIZE):
    """Furniture wood: continuous grain without seams (table tops, shelves, legs)."""
    base = hsv(rng.uniform(0.04, 0.11), rng.uniform(0.3, 0.75), rng.uniform(0.25, 0.8))
    g = noise(rng, size, 2, 3)
    field = 0.8 + 0.12 * np.sin(g * 40.0) + 0.15 * noise(rng, size, 4, 2)
    return _img(_shade(base, field)), float(rng.uniform(0.4, 0.9))


def fabric(rng, size: int = SIZE):
    """Upholstery: a woven check of two close tones plus fine noise."""
    base = hsv(rng.uniform(0, 1), rng.uniform(0.1, 0.75), rng.uniform(0.2, 0.8))
    k = int(rng.choice([16, 32]))
    x = np.arange(size) * k // size
    weave = ((x[:, None] + x[None, :]) % 2) * 0.08
    field = 0.85 + weave + 0.12 * noise(rng, size, 5, 2) + 0.06 * (rng.random((size, size)) - 0.5)
    return _img(_shade(base, field)), float(rng.uniform(0.15, 0.35))


def leaves(rng, size: int = SIZE):
    """Foliage: dark and light greens in blobs."""
    base = hsv(rng.uniform(0.22, 0.38), rng.uniform(0.45, 0.85), rng.uniform(0.3, 0.65))
    field = 0.55 + 0.7 * noise(rng, size, 10, 2)
    return _img(_shade(base, field)), float(rng.uniform(0.2, 0.4))


def plain(rng, size: int = 16, base: np.ndarray | None = None, grain: float = 0.05):
    """A nearly flat colour (metal, plastic, ceramic): small image, faint noise."""
    if base is None:
        base = hsv(rng.uniform(0, 1), rng.uniform(0.0, 0.6), rng.uniform(0.2, 0.9))
    field = 1.0 - grain + 2 * grain * noise(rng, size, 2, 1)
    return _img(_shade(base, field)), float(rng.uniform(0.3, 1.0))


def cardboard(rng, size: int = SIZE):
    base = hsv(rng.uniform(0.07, 0.1), rng.uniform(0.4, 0.6), rng.uniform(0.55, 0.75))
    field = 0.9 + 0.1 * noise(rng, size, 6, 2)
    field[:, : max(1, size // 40)] *= 0.8  # a taped seam
    return _img(_shade(base, field)), float(rng.uniform(0.3, 0.5))


FLOORS = {"wood": wood_planks, "tiles": tiles, "carpet": carpet}
WALLS = {"paint": paint, "wallpaper": wallpaper}
