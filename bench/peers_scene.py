"""What every implementation in `kites bench peers` is handed: the release scene's K kites as plain arrays.

One scene object, built from our own topology and initial state, is what makes the peers the
same model as ours: the same springs, rest lengths, triangles, masses, pinned points, wind,
dt and starting positions. Each peer then does the arithmetic its own way.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bench import release
from kite.spec import KiteSpec
from kite.stability import auto_dt
from kite.topology import build_topology

INTEGRATOR = "verlet"  # everyone's: our default for flying


@dataclass(frozen=True)
class PeerScene:
    rows: int  # point (r, c) is r * cols + c; column 0 is the head
    cols: int
    spacing: tuple[float, float]  # m between neighbouring points at rest: across (rows), along (cols)
    k_by_kind: tuple[float, float, float]  # N/m: structural, shear, bend
    x0: np.ndarray  # (K, N, 3) float32 starting positions, m (at rest)
    springs: np.ndarray  # (S, 2) int32 point indices
    rest_length: np.ndarray  # (S,) m
    stiffness: np.ndarray  # (S,) N/m
    spring_damping: float  # N s/m
    triangles: np.ndarray  # (T, 3) int32, counter-clockwise at rest
    mass: np.ndarray  # (N,) kg
    inv_mass: np.ndarray  # (N,) 1/kg, 0 on pinned points
    gravity: float  # m/s^2 along -z
    wind: tuple[float, float, float]  # m/s
    mu_drag: float  # N s/m per point
    mu_wind: float  # N s/m^3
    dt: float  # s

    @property
    def n_kites(self) -> int:
        return self.x0.shape[0]


def peer_scene(spec: KiteSpec, n_kites: int) -> PeerScene:
    """The release scene (bench.release) with ``n_kites`` kites, at our default integrator's auto step."""
    topo = build_topology(spec)
    flock = release.release(spec, INTEGRATOR, "auto", dtype=np.float32, n_kites=n_kites)
    return PeerScene(
        rows=spec.rows,
        cols=spec.cols,
        spacing=(spec.width_m / (spec.rows - 1), spec.length_m / (spec.cols - 1)),
        k_by_kind=(spec.k_structural, spec.k_shear, spec.k_bend),
        x0=np.ascontiguousarray(flock.x, np.float32),
        springs=np.ascontiguousarray(topo.springs),
        rest_length=np.asarray(topo.rest_length),
        stiffness=np.asarray(topo.stiffness),
        spring_damping=float(spec.spring_damping),
        triangles=np.ascontiguousarray(topo.triangles),
        mass=np.asarray(topo.mass),
        inv_mass=np.asarray(topo.inv_mass),
        gravity=float(spec.gravity),
        wind=tuple(float(w) for w in release.WIND),
        mu_drag=float(spec.mu_drag),
        mu_wind=float(spec.wind_coefficient),
        dt=auto_dt(spec, INTEGRATOR),
    )
