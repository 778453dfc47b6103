"""What a kite shows: Matisse-like cut-out patterns, and how a kite's triangles take their colours.

The 2002 kites were texture-mapped with scanned tails of Jackie Matisse's kites. We ship
generated patterns instead (no scanned artwork): strips, confetti, waves, leaves and
zigzags in the colours of Henri Matisse's cut-outs, one PNG per name in this folder
(``python -m viewer.imagery`` writes them; a name without a PNG is generated on the fly, and
any PNG dropped here becomes a choosable imagery under its file name).

An image lies on the tail with ``u`` (the tail's length, head 0 to tail 1) along its width
and ``v`` (across the tail) along its height, as in ``kite.topology``'s UVs.

viser's simple meshes take one colour each, and a textured GLB streamed every frame makes
the node vanish until the browser has parsed it. So a kite does not carry its image as a
texture: each triangle takes the image's colour at its UV centroid, snapped to one small
palette (``PALETTE``, ten colours, shared by every imagery: ``triangle_colours``), and the
viewer draws one merged mesh per colour across all kites (``viewer.kites``): at most ten
meshes, however many kites fly.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

import numpy as np

FOLDER = Path(__file__).resolve().parent
SIZE = (96, 1440)  # pixels (across v, along u): the tail's 0.61 m x 9.14 m
# One small palette for every imagery, after the colours of Matisse's cut-outs: a kite's
# triangles are snapped to it, so however many kites and images there are, the viewer draws
# at most this many meshes.
PALETTE = (
    "#1d3f8f",  # ultramarine
    "#2a2a72",  # night blue
    "#24a4b8",  # turquoise
    "#2f7d32",  # leaf green
    "#f2c230",  # yellow
    "#f6a51c",  # orange
    "#d9412b",  # red
    "#e2366f",  # pink
    "#f4efe1",  # paper white
    "#111111",  # black
)
# Each pattern's colours, taken from PALETTE; the first is the ground the others sit on.
PALETTES = {
    "matisse-bands": ["#1d3f8f", "#f2c230", "#d9412b", "#f4efe1"],
    "matisse-confetti": ["#2a2a72", "#e2366f", "#24a4b8", "#f6a51c"],
    "matisse-waves": ["#2a2a72", "#24a4b8", "#f4efe1", "#1d3f8f"],
    "matisse-leaves": ["#f2c230", "#2f7d32", "#d9412b", "#1d3f8f"],
    "matisse-zigzag": ["#111111", "#f4efe1", "#f6a51c", "#24a4b8"],
}
DEFAULT = "matisse-bands"


def rgb(hex_colour: str) -> tuple[int, int, int]:
    h = hex_colour.lstrip("#")
    return int(h[0:2], 16), int(h[2:4], 16), int(h[4:6], 16)


def _grid(size: tuple[int, int] = SIZE) -> tuple[np.ndarray, np.ndarray]:
    """(u, v) at every pixel centre, each (H, W) in 0..1."""
    h, w = size
    v, u = np.meshgrid((np.arange(h) + 0.5) / h, (np.arange(w) + 0.5) / w, indexing="ij")
    return u, v


def _bands(rng: np.random.Generator, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Strips of paper laid across the tail, of uneven widths, their edges a little slanted."""
    edges, colours, at, last = [], [], 0.0, -1
    while at < 1.0:
        at += rng.uniform(0.035, 0.1)
        edges.append(at)
        last = int(rng.choice([c for c in range(4) if c != last]))
        colours.append(last)
    slant = rng.uniform(-0.015, 0.015, len(edges))
    index = np.zeros(u.shape, np.int64)
    for edge, tilt, colour in zip(reversed(edges), reversed(slant), reversed(colours), strict=True):
        index[u < edge + tilt * (v - 0.5)] = colour
    return index


def _confetti(rng: np.random.Generator, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Scattered squares and discs on a dark ground."""
    index = np.zeros(u.shape, np.int64)
    aspect = SIZE[1] / SIZE[0]
    for _ in range(55):
        cu, cv = rng.uniform(0, 1), rng.uniform(0, 1)
        r = rng.uniform(0.22, 0.42)  # in units of the tail's width
        du, dv = (u - cu) * aspect, v - cv
        shape = (du**2 + dv**2 < r**2) if rng.random() < 0.5 else (np.abs(du) < r) & (np.abs(dv) < r)
        index[shape] = rng.integers(1, 4)
    return index


def _waves(rng: np.random.Generator, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Bands along the tail whose edges wave, changing colours every few metres."""
    phase = rng.uniform(0, 2 * np.pi)
    s = v + 0.22 * np.sin(2 * np.pi * 6 * u + phase)
    return (np.floor(s * 3).astype(np.int64) + np.floor(u * 5).astype(np.int64)) % 4


def _leaves(rng: np.random.Generator, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Lobed leaves (the seaweed of the late cut-outs) on a yellow ground."""
    index = np.zeros(u.shape, np.int64)
    aspect = SIZE[1] / SIZE[0]
    at = 0.02
    while at < 1.0:
        half = rng.uniform(0.035, 0.06)  # half-length along u
        du, dv = (u - at - half) / half, (v - 0.5) / 0.46
        theta = np.arctan2(dv, du)
        lobes = 1 + 0.28 * np.sin(rng.integers(4, 8) * theta + rng.uniform(0, 2 * np.pi))
        index[du**2 + dv**2 < lobes**2] = rng.integers(1, 4)
        at += 2 * half + rng.uniform(0.0, 0.4) / aspect
    return index


def _zigzag(rng: np.random.Generator, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Chevrons running down the tail."""
    s = u * rng.uniform(14, 18) + 1.4 * np.abs(v - 0.5)
    return np.floor(s).astype(np.int64) % 4


_PATTERNS = {
    "matisse-bands": _bands,
    "matisse-confetti": _confetti,
    "matisse-waves": _waves,
    "matisse-leaves": _leaves,
    "matisse-zigzag": _zigzag,
}


def pattern(name: str) -> np.ndarray:
    """The generated image of ``name``: (H, W, 3) uint8, the same on every run."""
    if name not in _PATTERNS:
        raise KeyError(f"imagery: no pattern named {name!r}; patterns are {', '.join(_PATTERNS)}")
    rng = np.random.default_rng(sum(name.encode()))  # a fixed seed per name
    index = _PATTERNS[name](rng, *_grid())
    palette = np.array([rgb(c) for c in PALETTES[name]], np.uint8)
    return palette[index]


def names() -> tuple[str, ...]:
    """Every choosable imagery: the patterns, then any other PNG in this folder."""
    extra = sorted(p.stem for p in FOLDER.glob("*.png") if p.stem not in _PATTERNS)
    return (*_PATTERNS, *extra)


@lru_cache(maxsize=32)
def image(name: str) -> np.ndarray:
    """(H, W, 3) uint8: the PNG of ``name`` in this folder, else its generated pattern; DEFAULT if unknown."""
    path = FOLDER / f"{name}.png"
    if path.is_file():
        from PIL import Image

        with Image.open(path) as im:
            return np.asarray(im.convert("RGB"), np.uint8)
    if name in _PATTERNS:
        return pattern(name)
    return image(DEFAULT)


def sample(img: np.ndarray, uv: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """(T, 3) uint8: the image's colour at each triangle's UV centroid (nearest pixel)."""
    h, w = img.shape[:2]
    centre = uv[triangles].mean(axis=1)  # (T, 2): u, v
    x = np.clip(np.rint(centre[:, 0] * (w - 1)).astype(np.int64), 0, w - 1)
    y = np.clip(np.rint(centre[:, 1] * (h - 1)).astype(np.int64), 0, h - 1)
    return img[y, x]


def quantize(colours: np.ndarray) -> np.ndarray:
    """(T, 3) uint8 colours snapped to the nearest colour of PALETTE.

    The shipped patterns are drawn in PALETTE's colours and pass through unchanged; any
    other image (a PNG dropped in this folder) is reduced to them.
    """
    palette = np.array([rgb(c) for c in PALETTE], np.int64)
    d = ((colours.astype(np.int64)[:, None, :] - palette[None]) ** 2).sum(axis=2)
    return palette[np.argmin(d, axis=1)].astype(np.uint8)


def triangle_colours(name: str, uv: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """(T, 3) uint8: the colour each triangle of a kite shows in imagery ``name``."""
    return quantize(sample(image(name), uv, triangles))


def write_all(folder: Path = FOLDER) -> list[Path]:
    """Write every generated pattern as ``folder/<name>.png``; returns the paths."""
    from PIL import Image

    paths = []
    for name in _PATTERNS:
        path = folder / f"{name}.png"
        Image.fromarray(pattern(name)).save(path, optimize=True)
        paths.append(path)
    return paths
