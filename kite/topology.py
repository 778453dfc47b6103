"""A kite's fixed topology: springs, triangles and UVs as index arrays, built once per spec.

Point ``(r, c)`` has index ``r * cols + c``. The rest shape is flat, in the kite's own frame:
the head centre at the origin, the tail along +x, the width along y, the normal along +z.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from kite.spec import KiteSpec

STRUCTURAL, SHEAR, BEND = 0, 1, 2


@dataclass(frozen=True, eq=False)
class Topology:
    rows: int
    cols: int
    springs: np.ndarray  # (S, 2) int32: point indices i, j
    spring_kind: np.ndarray  # (S,) int8: STRUCTURAL, SHEAR or BEND
    rest_length: np.ndarray  # (S,) float64, m
    stiffness: np.ndarray  # (S,) float64, N/m
    triangles: np.ndarray  # (T, 3) int32, counter-clockwise seen from +z at rest
    uv: np.ndarray  # (N, 2) float32: u along the length (head 0, tail 1), v across
    rest_positions: np.ndarray  # (N, 3) float64, kite frame
    pinned: np.ndarray  # (P,) int32 point indices
    mass: np.ndarray  # (N,) float64, kg
    inv_mass: np.ndarray  # (N,) float64, 0 for pinned points

    @property
    def n_points(self) -> int:
        return self.rows * self.cols

    def count(self, kind: int) -> int:
        return int(np.count_nonzero(self.spring_kind == kind))


def _grid_pairs(rows: int, cols: int, dr: int, dc: int) -> np.ndarray:
    """Pairs (r, c) -> (r + dr, c + dc) for every point where both lie on the grid."""
    r0, r1 = max(0, -dr), rows - max(0, dr)
    c0, c1 = max(0, -dc), cols - max(0, dc)
    r, c = np.meshgrid(np.arange(r0, r1), np.arange(c0, c1), indexing="ij")
    i = (r * cols + c).ravel()
    j = ((r + dr) * cols + (c + dc)).ravel()
    return np.stack([i, j], axis=1)


@lru_cache(maxsize=64)
def build_topology(spec: KiteSpec) -> Topology:
    rows, cols = spec.rows, spec.cols
    families = [
        (STRUCTURAL, spec.k_structural, [(0, 1), (1, 0)]),
        (SHEAR, spec.k_shear, [(1, 1), (1, -1)]),
        (BEND, spec.k_bend, [(0, 2), (2, 0)]),
    ]
    pairs, kinds, ks = [], [], []
    for kind, k, offsets in families:
        for dr, dc in offsets:
            p = _grid_pairs(rows, cols, dr, dc)
            pairs.append(p)
            kinds.append(np.full(len(p), kind, np.int8))
            ks.append(np.full(len(p), k, np.float64))
    springs = np.concatenate(pairs).astype(np.int32)

    r, c = np.meshgrid(np.arange(rows), np.arange(cols), indexing="ij")
    dx = spec.length_m / (cols - 1)
    dy = spec.width_m / (rows - 1)
    rest = np.zeros((rows * cols, 3))
    rest[:, 0] = (c * dx).ravel()
    rest[:, 1] = (r * dy - spec.width_m / 2).ravel()
    rest_length = np.linalg.norm(rest[springs[:, 1]] - rest[springs[:, 0]], axis=1)

    # Two triangles per grid cell, both counter-clockwise seen from +z.
    rc, cc = np.meshgrid(np.arange(rows - 1), np.arange(cols - 1), indexing="ij")
    p00 = (rc * cols + cc).ravel()
    p01, p10 = p00 + 1, p00 + cols
    p11 = p10 + 1
    triangles = np.concatenate([np.stack([p00, p01, p11], 1), np.stack([p00, p11, p10], 1)]).astype(np.int32)

    uv = np.stack([(c / (cols - 1)).ravel(), (r / (rows - 1)).ravel()], 1).astype(np.float32)
    pinned = np.array([pr * cols + pc for pr, pc in spec.pinned_points], np.int32)
    mass = np.full(rows * cols, spec.mass_per_point)
    inv_mass = 1.0 / mass
    inv_mass[pinned] = 0.0
    topo = Topology(
        rows=rows,
        cols=cols,
        springs=springs,
        spring_kind=np.concatenate(kinds),
        rest_length=rest_length,
        stiffness=np.concatenate(ks),
        triangles=triangles,
        uv=uv,
        rest_positions=rest,
        pinned=pinned,
        mass=mass,
        inv_mass=inv_mass,
    )
    for a in (springs, topo.spring_kind, rest_length, topo.stiffness, triangles, uv, rest, pinned, mass, inv_mass):
        a.setflags(write=False)
    return topo
