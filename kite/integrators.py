"""The six integrators, as data: ``METHODS[name]`` is everything the project knows of one.

Each record names its compiled step (below, dispatched by ``code`` in ``kernels._steps``), its
order, its force evaluations a step, its update on the scalar test oscillator (from which
kite/stability.py bisects its stable step), and whether the fast tier (kite/native) has it.
numba caches no function that takes another compiled function as an argument (measured: a
cache miss and a fresh compile in every process), so the compiled side looks up the step by
the record's ``code`` in one switch.

Steps work on one kite, (3, N) planes, from t s after the call's start (the waves' clock);
``ws`` is (WORKSPACE, 3, N) scratch, ``f`` the forces' (3, max(S, T)) scratch (kite/forces.py),
g the model.Geometry and p the params (model.P_*).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numba import njit

from kite.forces import FAST, accelerations, jacobians, spring_vector
from kite.model import (
    P_CG_TOL,
    P_FRICTION,
    P_H,
    P_HALF_H,
    P_HALF_H2,
    P_N_PLANES,
    P_ONE,
    P_PLANES,
    P_SIXTH_H,
    P_TINY,
    P_TWO,
)

WORKSPACE = 10  # (3, N) scratch planes per kite


@njit(**FAST)
def _move(x, xl, d, i, step):
    """x[d, i] += step, keeping the rounding error in xl (Fast2Sum: |x| >= |step + xl| here).

    xl carries what each position update rounded away (compensated summation): a float32
    position 9 m from the origin has a spacing of 1 um, coarser than a slow point's step
    (measured, verlet at 0.55 ms, RMS distance at t = 2 s from the float64 run: a kite
    released in a 2 m/s crosswind 65 um without, 23 um with)."""
    y = step + xl[d, i]
    t = x[d, i] + y
    xl[d, i] = y - (t - x[d, i])
    x[d, i] = t


@njit(**FAST)
def _move_all(x, xl, h, v):
    """x += h * v with compensation, over (3, N) planes."""
    for d in range(3):
        for i in range(x.shape[1]):
            _move(x, xl, d, i, h * v[d, i])


@njit(**FAST)
def _axpy(out, x, h, y):
    """out = x + h * y over (3, N) planes."""
    for d in range(3):
        od, xd, yd = out[d], x[d], y[d]
        for i in range(xd.shape[0]):
            od[i] = xd[i] + h * yd[i]


# -- the planes: a projection after each step (kite/planes.py) ---------------------------------


@njit(**FAST)
def project(x0, x1, x2, u0, u1, u2, p):
    """One point at x onto every plane it is below, and its velocity u with it: the part of u
    into the plane removed (the impulse j), the tangential part cut by friction j mu, to zero
    when that is more, and the move the step made with the part cut, h cut u_t, taken back (so
    that a point friction holds does not creep). Returns the new x and u, and whether a plane
    was touched. The fast tier's twin is ``project`` in kite/native/forces.h, the same
    operations on W lanes."""
    touched = False
    one, tiny, h = p[P_ONE], p[P_TINY], p[P_H]
    for q in range(int(p[P_N_PLANES])):
        o = P_PLANES + 4 * q
        nx, ny, nz = p[o], p[o + 1], p[o + 2]
        depth = p[o + 3] - (nx * x0 + ny * x1 + nz * x2)
        if depth > 0:
            touched = True
            x0 += depth * nx
            x1 += depth * ny
            x2 += depth * nz
            un = nx * u0 + ny * u1 + nz * u2
            j = -un if un < 0 else 0 * un
            u0 += j * nx
            u1 += j * ny
            u2 += j * nz
            un += j
            t0, t1, t2 = u0 - un * nx, u1 - un * ny, u2 - un * nz
            tl = np.sqrt(max(t0 * t0 + t1 * t1 + t2 * t2, tiny))
            cut = min(one, p[P_FRICTION + q] * j / tl)
            u0 -= cut * t0
            u1 -= cut * t1
            u2 -= cut * t2
            # the step moved the point by h u: take back what friction took from u
            hc = h * cut
            x0 -= hc * t0
            x1 -= hc * t1
            x2 -= hc * t2
    return x0, x1, x2, u0, u1, u2, touched


@njit(**FAST)
def project_planes(x, v, g, p):
    """Every free point of a kite (x, v: (3, N)) onto the planes, after a step that carries v."""
    inv_mass = g.inv_mass
    for i in range(x.shape[1]):
        if inv_mass[i] == 0:
            continue  # a pinned point moves as its anchor does
        x0, x1, x2, u0, u1, u2, touched = project(x[0, i], x[1, i], x[2, i], v[0, i], v[1, i], v[2, i], p)
        if touched:
            x[0, i], x[1, i], x[2, i], v[0, i], v[1, i], v[2, i] = x0, x1, x2, u0, u1, u2


@njit(**FAST)
def step_euler(x, xl, v, ws, f, g, p, t):
    a = ws[0]
    h = p[P_H]
    accelerations(x, v, a, f, g, p, t)
    _move_all(x, xl, h, v)
    _axpy(v, v, h, a)


@njit(**FAST)
def step_symplectic_euler(x, xl, v, ws, f, g, p, t):
    """The paper's equations: v' = v + dt a(x, v), then x' = x + dt v'."""
    a = ws[0]
    h = p[P_H]
    accelerations(x, v, a, f, g, p, t)
    _axpy(v, v, h, a)
    _move_all(x, xl, h, v)


@njit(**FAST)
def step_midpoint(x, xl, v, ws, f, g, p, t):
    a, xm, vm = ws[0], ws[1], ws[2]
    h, hh = p[P_H], p[P_HALF_H]
    accelerations(x, v, a, f, g, p, t)
    _axpy(xm, x, hh, v)
    _axpy(vm, v, hh, a)
    accelerations(xm, vm, a, f, g, p, t + hh)
    _move_all(x, xl, h, vm)
    _axpy(v, v, h, a)


@njit(**FAST)
def step_verlet(x, xl, v, ws, f, g, p, t):
    """Velocity Verlet; ws[0] carries a(x, v) from the previous step (``start_verlet``).

    Drag, wind and spring damping depend on velocity, which velocity Verlet does not know at
    the new position yet. Evaluating them at the half-step velocity would cost an order, so
    the force is evaluated at the Euler-predicted velocity v + dt a, which keeps the method
    second order with one force evaluation per step (and is exactly velocity Verlet when the
    forces do not depend on velocity).
    """
    a, a_new, vp = ws[0], ws[1], ws[2]
    h, hh, hh2 = p[P_H], p[P_HALF_H], p[P_HALF_H2]
    for d in range(3):
        vd, ad, vpd = v[d], a[d], vp[d]
        for i in range(vd.shape[0]):
            vpd[i] = vd[i] + h * ad[i]
            _move(x, xl, d, i, h * vd[i] + hh2 * ad[i])
    if p[P_N_PLANES] != 0:
        _project_verlet(x, v, a, vp, g, p)
    accelerations(x, vp, a_new, f, g, p, t + h)
    for d in range(3):
        vd, ad, and_ = v[d], a[d], a_new[d]
        for i in range(vd.shape[0]):
            vd[i] += hh * (ad[i] + and_[i])
            ad[i] = and_[i]


@njit(**FAST)
def _project_verlet(x, v, a, vp, g, p):
    """The planes in velocity Verlet, on the half-kicked velocity u = v + h/2 a that moved the
    points (x' = x + h u), which is the velocity the fast tier carries: a touched point's v and
    predicted velocity vp are written back from the projected u (v = u - h/2 a, vp = u + h/2 a),
    so the closing half kick gives it u + h/2 a'."""
    inv_mass = g.inv_mass
    hh = p[P_HALF_H]
    for i in range(x.shape[1]):
        if inv_mass[i] == 0:
            continue
        x0, x1, x2, u0, u1, u2, touched = project(
            x[0, i], x[1, i], x[2, i], v[0, i] + hh * a[0, i], v[1, i] + hh * a[1, i], v[2, i] + hh * a[2, i], p
        )
        if touched:
            x[0, i], x[1, i], x[2, i] = x0, x1, x2
            v[0, i], v[1, i], v[2, i] = u0 - hh * a[0, i], u1 - hh * a[1, i], u2 - hh * a[2, i]
            vp[0, i], vp[1, i], vp[2, i] = u0 + hh * a[0, i], u1 + hh * a[1, i], u2 + hh * a[2, i]


@njit(**FAST)
def _rk4_stage(x, v, a, xs, vs, sx, sv, two, c):
    """Adds the stage (vs, a) twice into the sums (sx, sv) and starts the next stage at x + c vs."""
    for d in range(3):
        for i in range(x.shape[1]):
            sx[d, i] += two * vs[d, i]
            sv[d, i] += two * a[d, i]
            xs[d, i] = x[d, i] + c * vs[d, i]
            vs[d, i] = v[d, i] + c * a[d, i]


@njit(**FAST)
def step_rk4(x, xl, v, ws, f, g, p, t):
    a, xs, vs, sx, sv = ws[0], ws[1], ws[2], ws[3], ws[4]
    h, hh, h6, two = p[P_H], p[P_HALF_H], p[P_SIXTH_H], p[P_TWO]
    n = x.shape[1]
    accelerations(x, v, a, f, g, p, t)  # k1
    for d in range(3):
        for i in range(n):
            sx[d, i] = v[d, i]
            sv[d, i] = a[d, i]
            xs[d, i] = x[d, i] + hh * v[d, i]
            vs[d, i] = v[d, i] + hh * a[d, i]
    accelerations(xs, vs, a, f, g, p, t + hh)  # k2
    _rk4_stage(x, v, a, xs, vs, sx, sv, two, hh)
    accelerations(xs, vs, a, f, g, p, t + hh)  # k3
    _rk4_stage(x, v, a, xs, vs, sx, sv, two, h)
    accelerations(xs, vs, a, f, g, p, t + h)  # k4
    for d in range(3):
        for i in range(n):
            _move(x, xl, d, i, h6 * (sx[d, i] + vs[d, i]))
            v[d, i] += h6 * (sv[d, i] + a[d, i])


@njit(**FAST)
def implicit_operator(q, out, g, j_point, j_spring, u, j_tri):
    """out = A q with A's three forms (kite/forces.py's ``jacobians``), the pinned rows filtered out."""
    si, sj, tris, pinned = g.si, g.sj, g.tris, g.pinned
    for d in range(3):
        for i in range(q.shape[1]):
            out[d, i] = j_point[i] * q[d, i]
    for s in range(si.shape[0]):
        i = si[s]
        j = sj[s]
        dx, dy, dz = spring_vector(q, i, j)
        ud = j_spring[1, s] * (u[0, s] * dx + u[1, s] * dy + u[2, s] * dz)
        ci = j_spring[0, s]
        ex = ci * dx + ud * u[0, s]
        ey = ci * dy + ud * u[1, s]
        ez = ci * dz + ud * u[2, s]
        out[0, i] -= ex
        out[1, i] -= ey
        out[2, i] -= ez
        out[0, j] += ex
        out[1, j] += ey
        out[2, j] += ez
    for t in range(tris.shape[0]):
        ia, ib, ic = tris[t, 0], tris[t, 1], tris[t, 2]
        s0 = q[0, ia] + q[0, ib] + q[0, ic]
        s1 = q[1, ia] + q[1, ib] + q[1, ic]
        s2 = q[2, ia] + q[2, ib] + q[2, ic]
        c_iso = j_tri[3, t]
        sw = j_tri[4, t] * (j_tri[0, t] * s0 + j_tri[1, t] * s1 + j_tri[2, t] * s2)
        e0, e1, e2 = c_iso * s0 + sw * j_tri[0, t], c_iso * s1 + sw * j_tri[1, t], c_iso * s2 + sw * j_tri[2, t]
        out[0, ia] += e0
        out[0, ib] += e0
        out[0, ic] += e0
        out[1, ia] += e1
        out[1, ib] += e1
        out[1, ic] += e1
        out[2, ia] += e2
        out[2, ib] += e2
        out[2, ic] += e2
    for k in range(pinned.shape[0]):
        for d in range(3):
            out[d, pinned[k]] = 0


@njit(**FAST)
def _jacobi_diagonal(g, j_point, j_spring, u, j_tri, diag):
    """A's diagonal, CG's preconditioner."""
    si, sj, tris = g.si, g.sj, g.tris
    for d in range(3):
        for i in range(diag.shape[1]):
            diag[d, i] = j_point[i]
    for s in range(si.shape[0]):
        for d in range(3):
            w = j_spring[0, s] + j_spring[1, s] * u[d, s] * u[d, s]
            diag[d, si[s]] += w
            diag[d, sj[s]] += w
    for t in range(tris.shape[0]):
        for d in range(3):
            w = j_tri[3, t] + j_tri[4, t] * j_tri[d, t] * j_tri[d, t]
            diag[d, tris[t, 0]] += w
            diag[d, tris[t, 1]] += w
            diag[d, tris[t, 2]] += w


@njit(**FAST)
def _dot(a, b):
    acc = 0.0
    for d in range(3):
        for i in range(a.shape[1]):
            acc += a[d, i] * b[d, i]
    return acc


@njit(**FAST)
def step_implicit_euler(x, xl, v, ws, f, g, p, jac, max_iter, t):
    """Backward Euler, one Newton step, solved by Jacobi-preconditioned CG (Baraff and Witkin 1998).

    (M - h dF/dv - h^2 dF/dx) dv = h (F0 + h dF/dx v0);  v' = v0 + dv;  x' = x0 + h v'.
    ``jac`` (3, 6, max(N, S, T)) holds the Jacobian's three forms and the springs'
    directions; ws[5] carries dv from the previous step as CG's first guess. Returns the CG
    iterations.
    """
    mass, pinned = g.mass, g.pinned
    f0, b, r, z, d, dv, q, diag = ws[0], ws[1], ws[2], ws[3], ws[4], ws[5], ws[6], ws[7]
    h, one = p[P_H], p[P_ONE]
    n = x.shape[1]
    ns, nt = g.si.shape[0], g.tris.shape[0]
    j_point, j_spring, u, j_tri = jac[0, 0, :n], jac[0, 1:3, :ns], jac[1, :3, :ns], jac[2, :, :nt]
    accelerations(x, v, f0, f, g, p, t)
    for dd in range(3):
        for i in range(n):
            f0[dd, i] *= mass[i]  # back to forces; pinned rows are filtered below
            b[dd, i] = 0
    jacobians(x, v, h, g, p, j_point, j_spring, u, j_tri, b, t)
    _jacobi_diagonal(g, j_point, j_spring, u, j_tri, diag)
    for dd in range(3):
        for i in range(n):
            b[dd, i] = h * (f0[dd, i] + b[dd, i])
    for k in range(pinned.shape[0]):
        for dd in range(3):
            b[dd, pinned[k]] = 0
            dv[dd, pinned[k]] = 0
    # Preconditioned conjugate gradients on the filtered system.
    implicit_operator(dv, q, g, j_point, j_spring, u, j_tri)
    for dd in range(3):
        for i in range(n):
            r[dd, i] = b[dd, i] - q[dd, i]
            z[dd, i] = r[dd, i] / diag[dd, i]
            d[dd, i] = z[dd, i]
    rz = _dot(r, z)
    bb = _dot(b, b)
    tol2 = p[P_CG_TOL] * p[P_CG_TOL] * bb
    iters = 0
    if _dot(r, r) > tol2 and bb > 0:
        for it in range(max_iter):
            iters = it + 1
            implicit_operator(d, q, g, j_point, j_spring, u, j_tri)
            dq = _dot(d, q)
            if dq <= 0:
                break
            alpha = rz / dq
            for dd in range(3):
                for i in range(n):
                    dv[dd, i] += alpha * d[dd, i]
                    r[dd, i] -= alpha * q[dd, i]
            if _dot(r, r) <= tol2:
                break
            for dd in range(3):
                for i in range(n):
                    z[dd, i] = r[dd, i] / diag[dd, i]
            rz_new = _dot(r, z)
            beta = rz_new / rz
            rz = rz_new
            for dd in range(3):
                for i in range(n):
                    d[dd, i] = z[dd, i] + beta * d[dd, i]
    _axpy(v, v, one, dv)
    _move_all(x, xl, h, v)
    return iters


# -- the records -----------------------------------------------------------------------------

OscillatorStep = Callable[[list, float, Callable], list]


def _oscillator_euler(s, h, acc):
    x, v = s[0], s[1]
    return [x + h * v, v + h * acc(x, v)]


def _oscillator_symplectic_euler(s, h, acc):
    x, v = s[0], s[1]
    v2 = v + h * acc(x, v)
    return [x + h * v2, v2]


def _oscillator_midpoint(s, h, acc):
    x, v = s[0], s[1]
    xm, vm = x + h / 2 * v, v + h / 2 * acc(x, v)
    return [x + h * vm, v + h * acc(xm, vm)]


def _oscillator_verlet(s, h, acc):
    x, v, a = s  # the carried acceleration is part of the state
    x2 = x + h * v + h * h / 2 * a
    a2 = acc(x2, v + h * a)
    return [x2, v + h / 2 * (a + a2), a2]


def _oscillator_rk4(s, h, acc):
    x, v = s[0], s[1]
    k1x, k1v = v, acc(x, v)
    k2x, k2v = v + h / 2 * k1v, acc(x + h / 2 * k1x, v + h / 2 * k1v)
    k3x, k3v = v + h / 2 * k2v, acc(x + h / 2 * k2x, v + h / 2 * k2v)
    k4x, k4v = v + h * k3v, acc(x + h * k3x, v + h * k3v)
    return [x + h / 6 * (k1x + 2 * k2x + 2 * k3x + k4x), v + h / 6 * (k1v + 2 * k2v + 2 * k3v + k4v)]


def _oscillator_implicit_euler(s, h, acc):
    x, v = s[0], s[1]
    v2 = (v + h * acc(x, 0.0)) / (1 - h * acc(0.0, 1.0) - h * h * acc(1.0, 0.0))  # acc is linear
    return [x + h * v2, v2]


@dataclass(frozen=True)
class Integrator:
    name: str
    code: int  # its step in ``kernels._steps``
    order: int  # of convergence, by theory (kites bench accuracy measures it)
    evaluations: int  # force evaluations a step
    oscillator: OscillatorStep  # one step on the scalar test oscillator (kite/stability.py)
    state: int = 2  # the test oscillator's state: (x, v), or (x, v, a) where a is carried
    fast_tier: bool = False  # kite/native steps it in blocks of model.LANES kites
    a_stable: bool = False  # stable at any step: ``dt = "auto"`` gives it stability.AUTO_IMPLICIT_DT


METHODS: dict[str, Integrator] = {
    i.name: i
    for i in (
        Integrator("euler", 0, 1, 1, _oscillator_euler),
        Integrator("symplectic_euler", 1, 1, 1, _oscillator_symplectic_euler),
        Integrator("midpoint", 2, 2, 2, _oscillator_midpoint),
        Integrator("verlet", 3, 2, 1, _oscillator_verlet, state=3, fast_tier=True),
        Integrator("rk4", 4, 4, 4, _oscillator_rk4),
        Integrator("implicit_euler", 5, 1, 1, _oscillator_implicit_euler, a_stable=True),
    )
}
INTEGRATORS = tuple(METHODS)  # their names
EULER, SYMPLECTIC_EULER, MIDPOINT, VERLET, RK4, IMPLICIT_EULER = (METHODS[n].code for n in INTEGRATORS)
assert [i.code for i in METHODS.values()] == list(range(len(METHODS)))


def integrator(name: str) -> Integrator:
    try:
        return METHODS[name]
    except (KeyError, TypeError):
        raise ValueError(f"integrator: must be one of {', '.join(INTEGRATORS)}, got {name!r}") from None
