"""The kite as a Taichi user would write it, on the CPU backend (all cores).

The same model and integrator as ``bench.peers_numpy`` (see there), in the idiom of Taichi's
own cloth example (``examples/ggui_examples/mass_spring_3d_ggui.py``): vector fields shaped
(kites, rows, cols), one ``substep`` kernel a step whose top-level loops Taichi runs in
parallel one after another, and each point gathering its springs' forces over a static list
of grid offsets (so no atomics; each spring is evaluated from both ends). Wind is computed
once per triangle into a field and gathered the same way by the triangles' corners.
"""

from __future__ import annotations

import math

import numpy as np
import taichi as ti

from bench.peers_scene import PeerScene


def init(cold_cache: bool) -> None:
    """Start Taichi on the CPU in float32; ``cold_cache`` turns its offline cache off, so the first call compiles."""
    ti.init(arch=ti.cpu, default_fp=ti.f32, offline_cache=not cold_cache, log_level=ti.WARN)


# Springs as grid offsets (d_row, d_col) with their kind (0 structural, 1 shear, 2 bend), both ways.
SPRING_OFFSETS = [
    (dr * sign, dc * sign, kind)
    for kind, offsets in ((0, [(0, 1), (1, 0)]), (1, [(1, 1), (1, -1)]), (2, [(0, 2), (2, 0)]))
    for dr, dc in offsets
    for sign in (1, -1)
]
# A grid cell (r, c) has triangles 0: (r, c), (r, c+1), (r+1, c+1) and 1: (r, c), (r+1, c+1), (r+1, c).
# The (cell offset, triangle) pairs a point is a corner of:
CORNER_OF = [(0, 0, 0), (0, -1, 0), (-1, -1, 0), (0, 0, 1), (-1, -1, 1), (-1, 0, 1)]


@ti.data_oriented
class TaichiKites:
    name = "taichi"

    def __init__(self, scene: PeerScene):
        k, rows, cols = scene.n_kites, scene.rows, scene.cols
        self.x = ti.Vector.field(3, ti.f32, shape=(k, rows, cols))  # m
        self.v = ti.Vector.field(3, ti.f32, shape=(k, rows, cols))  # m/s
        self.a = ti.Vector.field(3, ti.f32, shape=(k, rows, cols))  # m/s^2, carried from the last step
        self.v_pred = ti.Vector.field(3, ti.f32, shape=(k, rows, cols))
        self.wind_force = ti.Vector.field(3, ti.f32, shape=(k, rows - 1, cols - 1, 2))  # N, per corner
        self.inv_mass = ti.field(ti.f32, shape=(rows, cols))  # 0 on pinned points
        self.x.from_numpy(scene.x0.reshape(k, rows, cols, 3).astype(np.float32))
        self.inv_mass.from_numpy(scene.inv_mass.reshape(rows, cols).astype(np.float32))
        # Constants of the run: Taichi compiles them into the kernels.
        self.rows, self.cols = rows, cols
        self.h = scene.dt
        self.c = scene.spring_damping
        self.mass = float(scene.mass[0])  # uniform, as in the paper
        self.mu_d, self.mu_w = scene.mu_drag, scene.mu_wind
        self.gravity = ti.Vector([0.0, 0.0, -scene.gravity])
        self.wind = ti.Vector(list(scene.wind))
        dy, dx = scene.spacing
        self.springs = [
            (dr, dc, scene.k_by_kind[kind], math.hypot(dr * dy, dc * dx)) for dr, dc, kind in SPRING_OFFSETS
        ]
        self.first_accelerations()

    @ti.func
    def wind_per_triangle(self):
        """mu_w * area * (n_hat . v_rel) n_hat on each triangle; a third of it goes to each corner."""
        for k, r, c, t in self.wind_force:
            pa = ti.Vector([r, c])
            pb = ti.Vector([r, c + 1]) if t == 0 else ti.Vector([r + 1, c + 1])
            pc = ti.Vector([r + 1, c + 1]) if t == 0 else ti.Vector([r + 1, c])
            xa, xb, xc = self.x[k, pa], self.x[k, pb], self.x[k, pc]
            n = (xb - xa).cross(xc - xa)  # |n| = 2 area
            v_rel = self.wind - (self.v_pred[k, pa] + self.v_pred[k, pb] + self.v_pred[k, pc]) / 3
            self.wind_force[k, r, c, t] = self.mu_w / 6 * n.dot(v_rel) / n.norm() * n

    @ti.func
    def acceleration(self, k, r, c):
        """F(x, v_pred) / m at point (r, c) of kite k."""
        i = ti.Vector([r, c])
        force = self.mass * self.gravity - self.mu_d * self.v_pred[k, i]
        for dr, dc, stiffness, rest in ti.static(self.springs):
            j = i + ti.Vector([dr, dc])
            if 0 <= j[0] < self.rows and 0 <= j[1] < self.cols:
                d = self.x[k, j] - self.x[k, i]
                length = d.norm()
                force += stiffness * (length - rest) / length * d
                if ti.static(self.c != 0):
                    force += self.c * (self.v_pred[k, j] - self.v_pred[k, i]).dot(d) / (length * length) * d
        for cr, cc, t in ti.static(CORNER_OF):
            cell = i + ti.Vector([cr, cc])
            if 0 <= cell[0] < self.rows - 1 and 0 <= cell[1] < self.cols - 1:
                force += self.wind_force[k, cell[0], cell[1], t]
        return force * self.inv_mass[i]

    @ti.kernel
    def first_accelerations(self):
        for k, r, c in self.x:
            self.v_pred[k, r, c] = self.v[k, r, c]
        self.wind_per_triangle()
        for k, r, c in self.x:
            self.a[k, r, c] = self.acceleration(k, r, c)

    @ti.kernel
    def substep(self):
        h = self.h
        for k, r, c in self.x:
            self.v_pred[k, r, c] = self.v[k, r, c] + h * self.a[k, r, c]
            self.x[k, r, c] += h * self.v[k, r, c] + h * h / 2 * self.a[k, r, c]
        self.wind_per_triangle()
        for k, r, c in self.x:
            a_new = self.acceleration(k, r, c)
            self.v[k, r, c] += h / 2 * (self.a[k, r, c] + a_new)
            self.a[k, r, c] = a_new

    def step(self, n_steps: int) -> None:
        for _ in range(n_steps):
            self.substep()
        ti.sync()

    def positions(self) -> np.ndarray:
        """(K, N, 3), m."""
        return self.x.to_numpy().reshape(self.x.shape[0], self.rows * self.cols, 3)
