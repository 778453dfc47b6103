"""The kite as an NVIDIA Warp user would write it, on the CPU device.

The same model and integrator as ``bench.peers_numpy`` (see there), in Warp's idiom (that of
``warp.sim``'s spring and triangle kernels): arrays of ``vec3`` shaped (kites, points), one
thread per (kite, spring) and (kite, triangle) scattering with ``wp.atomic_add``, a kernel
launch for each phase of a step. Warp runs CPU kernels on one thread.
"""

from __future__ import annotations

import numpy as np
import warp as wp

from bench.peers_scene import PeerScene


def init(cold_cache: bool, cache_dir: str | None = None) -> None:
    """Start Warp quietly; with ``cold_cache`` its kernel cache is an empty folder, so the first launch compiles."""
    wp.config.quiet = True
    if cold_cache and cache_dir:
        wp.config.kernel_cache_dir = cache_dir
    wp.init()


@wp.kernel
def predict(
    x: wp.array2d(dtype=wp.vec3),
    v: wp.array2d(dtype=wp.vec3),
    a: wp.array2d(dtype=wp.vec3),
    v_pred: wp.array2d(dtype=wp.vec3),
    h: float,
):
    k, i = wp.tid()
    v_pred[k, i] = v[k, i] + h * a[k, i]
    x[k, i] = x[k, i] + h * v[k, i] + (h * h * 0.5) * a[k, i]


@wp.kernel
def gravity_and_drag(
    v: wp.array2d(dtype=wp.vec3),
    mass: wp.array(dtype=float),
    gravity: wp.vec3,
    mu_d: float,
    force: wp.array2d(dtype=wp.vec3),
):
    k, i = wp.tid()
    force[k, i] = mass[i] * gravity - mu_d * v[k, i]


@wp.kernel
def eval_springs(
    x: wp.array2d(dtype=wp.vec3),
    v: wp.array2d(dtype=wp.vec3),
    springs: wp.array2d(dtype=int),
    rest: wp.array(dtype=float),
    ks: wp.array(dtype=float),
    c: float,
    force: wp.array2d(dtype=wp.vec3),
):
    k, s = wp.tid()
    i = springs[s, 0]
    j = springs[s, 1]
    d = x[k, j] - x[k, i]
    length = wp.length(d)
    f = ks[s] * (length - rest[s]) / length * d
    if c != 0.0:
        f = f + c * wp.dot(v[k, j] - v[k, i], d) / (length * length) * d
    wp.atomic_add(force, k, i, f)
    wp.atomic_sub(force, k, j, f)


@wp.kernel
def eval_wind(
    x: wp.array2d(dtype=wp.vec3),
    v: wp.array2d(dtype=wp.vec3),
    tris: wp.array2d(dtype=int),
    wind: wp.vec3,
    mu_w: float,
    force: wp.array2d(dtype=wp.vec3),
):
    k, t = wp.tid()
    a = tris[t, 0]
    b = tris[t, 1]
    c = tris[t, 2]
    n = wp.cross(x[k, b] - x[k, a], x[k, c] - x[k, a])  # |n| = 2 area
    v_rel = wind - (v[k, a] + v[k, b] + v[k, c]) / 3.0
    f = mu_w / 6.0 * wp.dot(n, v_rel) / wp.length(n) * n
    wp.atomic_add(force, k, a, f)
    wp.atomic_add(force, k, b, f)
    wp.atomic_add(force, k, c, f)


@wp.kernel
def correct(
    v: wp.array2d(dtype=wp.vec3),
    a: wp.array2d(dtype=wp.vec3),
    force: wp.array2d(dtype=wp.vec3),
    inv_mass: wp.array(dtype=float),
    h: float,
):
    k, i = wp.tid()
    a_new = force[k, i] * inv_mass[i]
    v[k, i] = v[k, i] + (h * 0.5) * (a[k, i] + a_new)
    a[k, i] = a_new


@wp.kernel
def to_acceleration(force: wp.array2d(dtype=wp.vec3), inv_mass: wp.array(dtype=float), a: wp.array2d(dtype=wp.vec3)):
    k, i = wp.tid()
    a[k, i] = force[k, i] * inv_mass[i]


class WarpKites:
    name = "warp"

    def __init__(self, scene: PeerScene):
        dev = "cpu"
        self.shape = scene.x0.shape[:2]
        self.n_springs, self.n_tris = len(scene.springs), len(scene.triangles)
        self.x = wp.array(scene.x0.astype(np.float32), dtype=wp.vec3, device=dev)
        self.v = wp.zeros(self.shape, dtype=wp.vec3, device=dev)
        self.a = wp.zeros(self.shape, dtype=wp.vec3, device=dev)
        self.v_pred = wp.zeros(self.shape, dtype=wp.vec3, device=dev)
        self.force = wp.zeros(self.shape, dtype=wp.vec3, device=dev)
        self.springs = wp.array(scene.springs.astype(np.int32), dtype=int, device=dev)
        self.rest = wp.array(scene.rest_length.astype(np.float32), dtype=float, device=dev)
        self.ks = wp.array(scene.stiffness.astype(np.float32), dtype=float, device=dev)
        self.tris = wp.array(scene.triangles.astype(np.int32), dtype=int, device=dev)
        self.mass = wp.array(scene.mass.astype(np.float32), dtype=float, device=dev)
        self.inv_mass = wp.array(scene.inv_mass.astype(np.float32), dtype=float, device=dev)
        self.h = float(scene.dt)
        self.c = float(scene.spring_damping)
        self.mu_d, self.mu_w = float(scene.mu_drag), float(scene.mu_wind)
        self.gravity = wp.vec3(0.0, 0.0, -float(scene.gravity))
        self.wind = wp.vec3(*scene.wind)
        self.forces(self.v)
        wp.launch(to_acceleration, dim=self.shape, inputs=[self.force, self.inv_mass, self.a])

    def forces(self, v) -> None:
        """force = F(x, v), N."""
        wp.launch(gravity_and_drag, dim=self.shape, inputs=[v, self.mass, self.gravity, self.mu_d, self.force])
        wp.launch(
            eval_springs,
            dim=(self.shape[0], self.n_springs),
            inputs=[self.x, v, self.springs, self.rest, self.ks, self.c, self.force],
        )
        wp.launch(
            eval_wind, dim=(self.shape[0], self.n_tris), inputs=[self.x, v, self.tris, self.wind, self.mu_w, self.force]
        )

    def step(self, n_steps: int) -> None:
        for _ in range(n_steps):
            wp.launch(predict, dim=self.shape, inputs=[self.x, self.v, self.a, self.v_pred, self.h])
            self.forces(self.v_pred)
            wp.launch(correct, dim=self.shape, inputs=[self.v, self.a, self.force, self.inv_mass, self.h])
        wp.synchronize()

    def positions(self) -> np.ndarray:
        return self.x.numpy()
