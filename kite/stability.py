"""How large a step each integrator can take: the kite's highest vibration frequency, and
each method's stability limit on the damped oscillator at that frequency.

The stiffest mode of a mass-spring kite sets the step: an explicit method is stable while
dt * omega_max stays inside its stability region (2 for symplectic Euler and Verlet, 2.83 for
RK4 without damping). We find omega_max by power iteration on the mass-weighted stiffness of
the kite at rest, with the pinned points held, and the damping rate of that mode from its
Rayleigh quotient; then we step the scalar test oscillator x'' = -omega^2 x - gamma x' with
each method's own update and bisect for the dt where its amplification reaches 1.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from kite.integrators import integrator
from kite.spec import KiteSpec
from kite.topology import build_topology

# The step `dt = "auto"` takes, as a fraction of the predicted limit: the limit is computed at
# rest, and a stretched kite is a little stiffer.
AUTO_SAFETY = 0.85
# A-stable methods have no limit; `auto` gives them the paper's 5 ms step.
AUTO_IMPLICIT_DT = 0.005


@dataclass(frozen=True)
class StiffestMode:
    omega: float  # rad/s
    damping_rate: float  # 1/s: the mode decays like exp(-damping_rate t / 2)
    iterations: int


def _stiffness_matvec(q, i, j, k, u, n):
    """(K q) for the rest stiffness K = sum_s k_s u_s u_s^T (q_i - q_j)."""
    t = k * np.einsum("sd,sd->s", u, q[i] - q[j])
    f = t[:, None] * u
    out = np.zeros((n, 3))
    for d in range(3):
        out[:, d] = np.bincount(i, f[:, d], n) - np.bincount(j, f[:, d], n)
    return out


@lru_cache(maxsize=64)
def stiffest_mode(spec: KiteSpec, tol: float = 1e-10, max_iter: int = 20000) -> StiffestMode:
    """omega_max of the kite at rest (pinned points held), by power iteration."""
    topo = build_topology(spec)
    n = topo.n_points
    i, j = topo.springs[:, 0], topo.springs[:, 1]
    d = topo.rest_positions[j] - topo.rest_positions[i]
    u = d / np.linalg.norm(d, axis=1)[:, None]
    free = np.ones(n, bool)
    free[topo.pinned] = False
    inv_sqrt_m = 1.0 / np.sqrt(topo.mass)
    if not free.any():  # every point pinned: nothing vibrates, any step is stable
        return StiffestMode(omega=0.0, damping_rate=0.0, iterations=0)
    rng = np.random.default_rng(0)
    y = rng.standard_normal((n, 3)) * free[:, None]
    y /= np.linalg.norm(y)
    lam = 0.0
    it = 0
    for it in range(1, max_iter + 1):  # noqa: B007 (the count is reported)
        z = _stiffness_matvec(y * inv_sqrt_m[:, None], i, j, topo.stiffness, u, n) * inv_sqrt_m[:, None]
        z *= free[:, None]
        lam_new = float(np.sum(y * z))
        y = z / np.linalg.norm(z)
        if abs(lam_new - lam) <= tol * abs(lam_new):
            lam = lam_new
            break
        lam = lam_new
    # Damping of that mode: drag is uniform; spring damping acts like the stiffness, scaled by c/k.
    q = y * inv_sqrt_m[:, None]
    c = np.full(len(i), spec.spring_damping)
    spring_part = float(np.sum(q * _stiffness_matvec(q, i, j, c, u, n)))
    gamma = (spec.mu_drag * float(np.sum(q * q)) + spring_part) / float(np.sum(q * q * topo.mass[:, None]))
    return StiffestMode(omega=math.sqrt(max(lam, 0.0)), damping_rate=gamma, iterations=it)


def _amplification(method: str, h: float, omega: float, gamma: float) -> np.ndarray:
    """One step of ``method`` on a = -omega^2 x - gamma v, as a matrix on (x, v) or (x, v, a)."""
    record = integrator(method)

    def acc(x, v):
        return -omega * omega * x - gamma * v

    return np.array([record.oscillator(list(e), h, acc) for e in np.eye(record.state)]).T


def spectral_radius(method: str, h: float, omega: float, gamma: float) -> float:
    return float(np.max(np.abs(np.linalg.eigvals(_amplification(method, h, omega, gamma)))))


def predicted_stable_dt(method: str, omega: float, gamma: float) -> float | None:
    """Largest dt at which ``method`` does not amplify the mode (omega, gamma).

    None if there is no limit (A-stable, or nothing vibrates: omega 0); 0.0 if the method
    amplifies the mode at every step (explicit Euler or midpoint on an undamped oscillator).
    """
    if integrator(method).a_stable or omega <= 0.0:
        return None

    def stable(h):
        return spectral_radius(method, h, omega, gamma) <= 1 + 1e-12

    lo = 1e-6 / omega
    if not stable(lo):
        return 0.0  # unstable at any useful step: explicit Euler or midpoint without damping
    hi = lo
    while stable(hi):
        lo, hi = hi, hi * 1.5
        if hi > 1e3:
            return None
    for _ in range(60):
        mid = math.sqrt(lo * hi)
        lo, hi = (mid, hi) if stable(mid) else (lo, mid)
    return lo


def auto_dt(spec: KiteSpec, method: str) -> float:
    """The step `dt = "auto"` picks: a safe fraction of the predicted limit."""
    mode = stiffest_mode(spec)
    limit = predicted_stable_dt(method, mode.omega, mode.damping_rate)
    if limit == 0.0:
        raise ValueError(f"dt: {method} has no stable step for this kite without drag; pick another integrator")
    return AUTO_IMPLICIT_DT if limit is None else AUTO_SAFETY * limit
