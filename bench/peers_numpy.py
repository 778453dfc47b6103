"""The kite as a numpy user would write it: whole-array operations, no compiled code.

The same model as ``kite.kernels`` (springs along their direction, gravity, viscous drag, wind
on each triangle by its normal and area, pinned head points) and the same integrator as our
default (velocity Verlet with the velocity-dependent forces at the Euler-predicted velocity),
in float32. All K kites are one ``(K, N, 3)`` array; the springs' and triangles' forces are
gathered with fancy indexing and scattered back with ``np.bincount`` on flattened indices
(numpy's fast way to sum into repeated indices; ``np.add.at`` is the slower, obvious one).
"""

from __future__ import annotations

import numpy as np

from bench.peers_scene import PeerScene


class NumpyKites:
    name = "numpy"

    def __init__(self, scene: PeerScene):
        f = np.float32
        self.s = scene
        self.k_kites, self.n = scene.x0.shape[:2]
        self.x = scene.x0.astype(f)  # (K, N, 3) m
        self.v = np.zeros_like(self.x)  # (K, N, 3) m/s
        self.si, self.sj = scene.springs[:, 0], scene.springs[:, 1]
        self.rest, self.k, self.c = scene.rest_length.astype(f), scene.stiffness.astype(f), f(scene.spring_damping)
        self.tris = scene.triangles
        self.mass = scene.mass.astype(f)[None, :, None]  # (1, N, 1) kg
        self.inv_mass = scene.inv_mass.astype(f)[None, :, None]  # 0 on pinned points
        self.gravity = np.array([0, 0, -scene.gravity], f)
        self.wind = np.array(scene.wind, f)
        self.mu_d, self.mu_w = f(scene.mu_drag), f(scene.mu_wind)
        self.h = f(scene.dt)
        # Offsets that turn per-kite point indices into indices of the flattened (K * N) array.
        self.base = (np.arange(self.k_kites) * self.n)[:, None]
        self.a = self.accelerations(self.x, self.v)

    def _scatter(self, index: np.ndarray, values: np.ndarray) -> np.ndarray:
        """Sum ``values`` (K, M, 3) into points ``index`` (M,) of every kite: (K, N, 3)."""
        flat = (self.base + index[None, :]).ravel()
        size = self.k_kites * self.n
        out = [np.bincount(flat, values[..., d].ravel(), size) for d in range(3)]
        return np.stack(out, axis=-1).reshape(self.k_kites, self.n, 3).astype(np.float32)

    def accelerations(self, x: np.ndarray, v: np.ndarray) -> np.ndarray:
        f = self.mass * self.gravity - self.mu_d * v
        # Springs: Hooke's law along the spring, plus damping of the stretching rate.
        d = x[:, self.sj] - x[:, self.si]  # (K, S, 3)
        length = np.linalg.norm(d, axis=2, keepdims=True)
        fs = self.k[None, :, None] * (length - self.rest[None, :, None]) / length * d
        if self.c:
            dv = v[:, self.sj] - v[:, self.si]
            fs += self.c * np.sum(dv * d, axis=2, keepdims=True) / length**2 * d
        f += self._scatter(self.si, fs) - self._scatter(self.sj, fs)
        # Wind: mu_w * area * (n_hat . v_rel) n_hat on each triangle, a third to each corner.
        a, b, c = self.tris[:, 0], self.tris[:, 1], self.tris[:, 2]
        n = np.cross(x[:, b] - x[:, a], x[:, c] - x[:, a])  # (K, T, 3), |n| = 2 area
        nn = np.linalg.norm(n, axis=2, keepdims=True)
        v_rel = self.wind - (v[:, a] + v[:, b] + v[:, c]) / 3
        fw = self.mu_w / 6 * np.sum(n * v_rel, axis=2, keepdims=True) / nn * n
        for corner in (a, b, c):
            f += self._scatter(corner, fw)
        return f * self.inv_mass

    def step(self, n_steps: int) -> None:
        h = self.h
        for _ in range(n_steps):
            v_pred = self.v + h * self.a
            self.x += h * self.v + (h * h / 2) * self.a
            a_new = self.accelerations(self.x, v_pred)
            self.v += (h / 2) * (self.a + a_new)
            self.a = a_new

    def positions(self) -> np.ndarray:
        return self.x
