"""Compiled kernels: forces, the six integrators and the blow-up check, over batched kites.

Everything here is numba-compiled and works on float32 or float64 arrays alike. Arrays:

    X, V: (K, 3, N)  positions (m) and velocities (m/s) of K kites of N points, one plane
                     per coordinate (structure of arrays, so that loops over points vectorize)
    XL: (K, 3, N)    the rounding left over from each position update (compensated summation):
                     a float32 position 9 m from the origin has a spacing of 1 um, coarser than
                     a slow point's step; carrying the remainder makes float32 positions
                     accumulate almost like float64 ones (measured, verlet at 0.55 ms, RMS
                     distance at t = 2 s from the float64 run: a kite released in a 2 m/s
                     crosswind 65 um without, 23 um with; a hanging kite 8.3 um, 1.3 um)
    which: (W,) int64 the kites to advance in this call
    anchors: (K, P, 3) where each kite's P pinned points must be at the end of the call
    params: (N_PARAMS,) scalars in the batch's dtype, laid out by the P_* indices below
    g: the kite's geometry, the tuple built by ``Flock``: see ``G_*`` below

Scalars travel in ``params`` (the batch's own dtype) so that float32 arithmetic stays
float32: a Python float literal would promote every expression it touches to float64.

Springs and triangles are index arrays, but a grid's springs come in runs where both ends
advance by one point at a time (a row of structural springs, say). The force loops walk
those runs (``spring_runs``: start spring, first i, first j, length), so that the compiler
sees unit-stride loads and vectorizes them; accumulation into the points is a separate pass
per end, which has no conflicts within a run.

Pinned points are kinematic: at the start of a call each gets the constant velocity that
carries it to its anchor by the call's end, and zero acceleration (inverse mass 0), so every
integrator moves it along the same straight line; at the end it is snapped onto the anchor.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

# The kernels' own compile options: fast math without reassociation. The elementwise loops
# vectorize without it, and it would fold away the compensated position sums (``_move``),
# whose rounding terms are zero in exact arithmetic. "nnan" lets the compiler assume no NaN,
# which is why the blow-up check (``_kite_ok``) is compiled without any of these flags.
_FAST = dict(cache=True, fastmath={"nsz", "contract"}, error_model="numpy", nogil=True)

EULER, SYMPLECTIC_EULER, MIDPOINT, VERLET, RK4, IMPLICIT_EULER = range(6)

# Layout of ``params``.
P_H = 0  # dt, s
P_HALF_H = 1  # dt / 2
P_SIXTH_H = 2  # dt / 6
P_WIND_K = 3  # mu_w / 6: per-vertex wind factor on a raw (2 x area) triangle normal
P_MU_D = 4  # viscous drag per point, N s/m
P_G = 5  # gravity vector, 3 entries, m/s^2
P_WIND = 8  # wind velocity, 3 entries, m/s
P_ONE = 11
P_THIRD = 12
P_TWO = 13
P_MU_W = 14  # mu_w, N s/m^3
P_CG_TOL = 15  # implicit_euler: relative residual at which CG stops
P_HALF_H2 = 16  # dt^2 / 2
P_DAMPED = 17  # 1 if any spring has damping
P_STRETCH = 18  # a spring longer than this many rest lengths is a blow-up
P_SPEED = 19  # a point faster than this (m/s) is a blow-up
N_PARAMS = 20

# Layout of the geometry tuple ``g``.
G_SI, G_SJ, G_REST, G_K, G_C, G_TRIS, G_MASS, G_INV_MASS, G_SPRING_RUNS, G_TRI_RUNS, G_PINNED = range(11)

WORKSPACE = 10  # (3, N) scratch planes per kite


def runs(index_columns: np.ndarray) -> np.ndarray:
    """Maximal runs over rows where every column advances by one: (R, 1 + C + 1) int64.

    Each row is (first row, first value of each column, length).
    """
    cols = np.asarray(index_columns, np.int64)
    if len(cols) == 0:
        return np.zeros((0, cols.shape[1] + 2), np.int64)
    step = np.all(np.diff(cols, axis=0) == 1, axis=1)
    starts = np.concatenate([[0], np.nonzero(~step)[0] + 1])
    lengths = np.diff(np.concatenate([starts, [len(cols)]]))
    return np.column_stack([starts, cols[starts], lengths]).astype(np.int64)


@njit(**_FAST)
def _accumulate(out, f, sign):
    for q in range(out.shape[0]):
        out[q] += sign * f[q]


@njit(**_FAST)
def accelerations(x, v, a, tmp, g, p):
    """a = F(x, v) / m for one kite: springs, gravity, viscous drag, wind per triangle.

    x, v, a: (3, N); tmp: (3, max(S, T)) scratch for per-spring and per-triangle forces.
    """
    rest, ks, cs, mass, inv_mass = g[G_REST], g[G_K], g[G_C], g[G_MASS], g[G_INV_MASS]
    sr, tr = g[G_SPRING_RUNS], g[G_TRI_RUNS]
    n = x.shape[1]
    mu_d = p[P_MU_D]
    gx, gy, gz = p[P_G], p[P_G + 1], p[P_G + 2]
    x0, x1, x2 = x[0], x[1], x[2]
    v0, v1, v2 = v[0], v[1], v[2]
    a0, a1, a2 = a[0], a[1], a[2]
    t0, t1, t2 = tmp[0], tmp[1], tmp[2]
    for i in range(n):
        m = mass[i]
        a0[i] = m * gx - mu_d * v0[i]
        a1[i] = m * gy - mu_d * v1[i]
        a2[i] = m * gz - mu_d * v2[i]
    one = p[P_ONE]
    damped = p[P_DAMPED] != 0
    # Springs: force on i along u = (x_j - x_i) / L, minus on j. Each run is sliced into
    # views indexed from 0, which lets the compiler drop negative-index checks and vectorize.
    for r in range(sr.shape[0]):
        s0, i0, j0, ln = sr[r, 0], sr[r, 1], sr[r, 2], sr[r, 3]
        xi0, xi1, xi2 = x0[i0 : i0 + ln], x1[i0 : i0 + ln], x2[i0 : i0 + ln]
        xj0, xj1, xj2 = x0[j0 : j0 + ln], x1[j0 : j0 + ln], x2[j0 : j0 + ln]
        k_r, rest_r = ks[s0 : s0 + ln], rest[s0 : s0 + ln]
        o0, o1, o2 = t0[s0 : s0 + ln], t1[s0 : s0 + ln], t2[s0 : s0 + ln]
        for q in range(ln):
            dx = xj0[q] - xi0[q]
            dy = xj1[q] - xi1[q]
            dz = xj2[q] - xi2[q]
            length = np.sqrt(dx * dx + dy * dy + dz * dz)
            f = k_r[q] * (length - rest_r[q]) / length
            o0[q] = f * dx
            o1[q] = f * dy
            o2[q] = f * dz
        if damped:
            c_r = cs[s0 : s0 + ln]
            vi0, vi1, vi2 = v0[i0 : i0 + ln], v1[i0 : i0 + ln], v2[i0 : i0 + ln]
            vj0, vj1, vj2 = v0[j0 : j0 + ln], v1[j0 : j0 + ln], v2[j0 : j0 + ln]
            for q in range(ln):
                dx = xj0[q] - xi0[q]
                dy = xj1[q] - xi1[q]
                dz = xj2[q] - xi2[q]
                f = c_r[q] * ((vj0[q] - vi0[q]) * dx + (vj1[q] - vi1[q]) * dy + (vj2[q] - vi2[q]) * dz)
                f /= dx * dx + dy * dy + dz * dz
                o0[q] += f * dx
                o1[q] += f * dy
                o2[q] += f * dz
    for end in range(1, 3):
        sign = one if end == 1 else -one
        for r in range(sr.shape[0]):
            s0, i0, ln = sr[r, 0], sr[r, end], sr[r, 3]
            _accumulate(a0[i0 : i0 + ln], t0[s0 : s0 + ln], sign)
            _accumulate(a1[i0 : i0 + ln], t1[s0 : s0 + ln], sign)
            _accumulate(a2[i0 : i0 + ln], t2[s0 : s0 + ln], sign)
    # Wind on each triangle: mu_w * area * (n_hat . v_rel) n_hat, a third to each corner.
    wk = p[P_WIND_K]
    if wk != 0:
        third = p[P_THIRD]
        wx, wy, wz = p[P_WIND], p[P_WIND + 1], p[P_WIND + 2]
        for r in range(tr.shape[0]):
            k0, ia, ib, ic, ln = tr[r, 0], tr[r, 1], tr[r, 2], tr[r, 3], tr[r, 4]
            xa0, xa1, xa2 = x0[ia : ia + ln], x1[ia : ia + ln], x2[ia : ia + ln]
            xb0, xb1, xb2 = x0[ib : ib + ln], x1[ib : ib + ln], x2[ib : ib + ln]
            xc0, xc1, xc2 = x0[ic : ic + ln], x1[ic : ic + ln], x2[ic : ic + ln]
            va0, va1, va2 = v0[ia : ia + ln], v1[ia : ia + ln], v2[ia : ia + ln]
            vb0, vb1, vb2 = v0[ib : ib + ln], v1[ib : ib + ln], v2[ib : ib + ln]
            vc0, vc1, vc2 = v0[ic : ic + ln], v1[ic : ic + ln], v2[ic : ic + ln]
            o0, o1, o2 = t0[k0 : k0 + ln], t1[k0 : k0 + ln], t2[k0 : k0 + ln]
            for q in range(ln):
                e1x, e1y, e1z = xb0[q] - xa0[q], xb1[q] - xa1[q], xb2[q] - xa2[q]
                e2x, e2y, e2z = xc0[q] - xa0[q], xc1[q] - xa1[q], xc2[q] - xa2[q]
                nx = e1y * e2z - e1z * e2y
                ny = e1z * e2x - e1x * e2z
                nz = e1x * e2y - e1y * e2x
                nn = np.sqrt(nx * nx + ny * ny + nz * nz)
                rx = wx - (va0[q] + vb0[q] + vc0[q]) * third
                ry = wy - (va1[q] + vb1[q] + vc1[q]) * third
                rz = wz - (va2[q] + vb2[q] + vc2[q]) * third
                # area = nn / 2 and n_hat = n / nn; a degenerate triangle feels no wind
                s_w = wk * (nx * rx + ny * ry + nz * rz) / nn if nn > 0 else nn
                o0[q] = s_w * nx
                o1[q] = s_w * ny
                o2[q] = s_w * nz
        for corner in range(1, 4):
            for r in range(tr.shape[0]):
                k0, i0, ln = tr[r, 0], tr[r, corner], tr[r, 4]
                _accumulate(a0[i0 : i0 + ln], t0[k0 : k0 + ln], one)
                _accumulate(a1[i0 : i0 + ln], t1[k0 : k0 + ln], one)
                _accumulate(a2[i0 : i0 + ln], t2[k0 : k0 + ln], one)
    for i in range(n):
        w = inv_mass[i]
        a0[i] *= w
        a1[i] *= w
        a2[i] *= w


@njit(**_FAST)
def _move(x, xl, d, i, step):
    """x[d, i] += step, keeping the rounding error in xl (Fast2Sum: |x| >= |step + xl| here)."""
    y = step + xl[d, i]
    t = x[d, i] + y
    xl[d, i] = y - (t - x[d, i])
    x[d, i] = t


@njit(**_FAST)
def _move_all(x, xl, h, v):
    """x += h * v with compensation, over (3, N) planes."""
    for d in range(3):
        for i in range(x.shape[1]):
            _move(x, xl, d, i, h * v[d, i])


@njit(**_FAST)
def _axpy(out, x, h, y):
    """out = x + h * y over (3, N) planes."""
    for d in range(3):
        od, xd, yd = out[d], x[d], y[d]
        for i in range(xd.shape[0]):
            od[i] = xd[i] + h * yd[i]


@njit(**_FAST)
def _step_euler(x, xl, v, ws, tmp, g, p):
    a = ws[0]
    h = p[P_H]
    accelerations(x, v, a, tmp, g, p)
    _move_all(x, xl, h, v)
    _axpy(v, v, h, a)


@njit(**_FAST)
def _step_symplectic_euler(x, xl, v, ws, tmp, g, p):
    """The paper's equations: v' = v + dt a(x, v), then x' = x + dt v'."""
    a = ws[0]
    h = p[P_H]
    accelerations(x, v, a, tmp, g, p)
    _axpy(v, v, h, a)
    _move_all(x, xl, h, v)


@njit(**_FAST)
def _step_midpoint(x, xl, v, ws, tmp, g, p):
    a, xm, vm = ws[0], ws[1], ws[2]
    h, hh = p[P_H], p[P_HALF_H]
    accelerations(x, v, a, tmp, g, p)
    _axpy(xm, x, hh, v)
    _axpy(vm, v, hh, a)
    accelerations(xm, vm, a, tmp, g, p)
    _move_all(x, xl, h, vm)
    _axpy(v, v, h, a)


@njit(**_FAST)
def _step_verlet(x, xl, v, ws, tmp, g, p):
    """Velocity Verlet; ws[0] carries a(x, v) from the previous step.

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
    accelerations(x, vp, a_new, tmp, g, p)
    for d in range(3):
        vd, ad, and_ = v[d], a[d], a_new[d]
        for i in range(vd.shape[0]):
            vd[i] += hh * (ad[i] + and_[i])
            ad[i] = and_[i]


def verlet_step_cost(n_points: int, n_springs: int, n_triangles: int, itemsize: int = 4) -> tuple[int, int]:
    """(flops, bytes) of one verlet step of one undamped kite, as the loops above execute it.

    Counted from the code, per point (gravity and drag, the division by the mass, the two
    verlet loops with the compensated move), per spring (the force, then adding it into both
    ends) and per triangle (the wind, then adding it into three corners). An FMA counts as two
    flops, a square root or a division as one. Bytes are the loads and stores the loops issue
    (``itemsize`` each): what the core moves to and from L1/L2, since one kite's state and
    scratch (~50 KB) stay in the caches for a whole call; keep these in step with the loops.
    """
    flops = 45 * n_points + 27 * n_springs + 61 * n_triangles
    words = 50 * n_points + 29 * n_springs + 48 * n_triangles
    return flops, words * itemsize


@njit(**_FAST)
def _step_rk4(x, xl, v, ws, tmp, g, p):
    a, xs, vs, sx, sv = ws[0], ws[1], ws[2], ws[3], ws[4]
    h, hh, h6, two = p[P_H], p[P_HALF_H], p[P_SIXTH_H], p[P_TWO]
    n = x.shape[1]
    accelerations(x, v, a, tmp, g, p)  # k1
    for d in range(3):
        for i in range(n):
            sx[d, i] = v[d, i]
            sv[d, i] = a[d, i]
            xs[d, i] = x[d, i] + hh * v[d, i]
            vs[d, i] = v[d, i] + hh * a[d, i]
    accelerations(xs, vs, a, tmp, g, p)  # k2
    for d in range(3):
        for i in range(n):
            sx[d, i] += two * vs[d, i]
            sv[d, i] += two * a[d, i]
            xs[d, i] = x[d, i] + hh * vs[d, i]
            vs[d, i] = v[d, i] + hh * a[d, i]
    accelerations(xs, vs, a, tmp, g, p)  # k3
    for d in range(3):
        for i in range(n):
            sx[d, i] += two * vs[d, i]
            sv[d, i] += two * a[d, i]
            xs[d, i] = x[d, i] + h * vs[d, i]
            vs[d, i] = v[d, i] + h * a[d, i]
    accelerations(xs, vs, a, tmp, g, p)  # k4
    for d in range(3):
        for i in range(n):
            _move(x, xl, d, i, h6 * (sx[d, i] + vs[d, i]))
            v[d, i] += h6 * (sv[d, i] + a[d, i])


@njit(**_FAST)
def _cross(ax, ay, az, bx, by, bz):
    """a x b: a triangle's normal (twice its area long) from two of its edges."""
    return ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx


@njit(**_FAST)
def _implicit_operator(q, out, h, g, mu_d, c_iso, c_dir, u, nw):
    """out = (M - h dF/dv - h^2 dF/dx) q, with the pinned rows filtered out.

    Per spring, the Jacobians contribute c_iso I + c_dir u u^T (already multiplied by h^2 or
    h), per triangle the wind's velocity derivative nw nw^T, as in Baraff and Witkin.
    """
    si, sj, tris, mass, pinned = g[G_SI], g[G_SJ], g[G_TRIS], g[G_MASS], g[G_PINNED]
    n = q.shape[1]
    for d in range(3):
        for i in range(n):
            out[d, i] = (mass[i] + h * mu_d) * q[d, i]
    for s in range(si.shape[0]):
        i = si[s]
        j = sj[s]
        dx = q[0, j] - q[0, i]
        dy = q[1, j] - q[1, i]
        dz = q[2, j] - q[2, i]
        ud = c_dir[s] * (u[0, s] * dx + u[1, s] * dy + u[2, s] * dz)
        ci = c_iso[s]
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
        sw = h * (
            nw[0, t] * (q[0, ia] + q[0, ib] + q[0, ic])
            + nw[1, t] * (q[1, ia] + q[1, ib] + q[1, ic])
            + nw[2, t] * (q[2, ia] + q[2, ib] + q[2, ic])
        )
        for d in range(3):
            e = sw * nw[d, t]
            out[d, ia] += e
            out[d, ib] += e
            out[d, ic] += e
    for k in range(pinned.shape[0]):
        for d in range(3):
            out[d, pinned[k]] = 0


@njit(**_FAST)
def _dot(a, b):
    acc = 0.0
    for d in range(3):
        for i in range(a.shape[1]):
            acc += a[d, i] * b[d, i]
    return acc


@njit(**_FAST)
def _step_implicit_euler(x, xl, v, ws, tmp, g, p, sw, max_iter):
    """Backward Euler, one Newton step, solved by Jacobi-preconditioned CG (Baraff and Witkin 1998).

    (M - h dF/dv - h^2 dF/dx) dv = h (F0 + h dF/dx v0);  v' = v0 + dv;  x' = x0 + h v'.
    Compressed springs drop their negative transverse stiffness so the matrix stays positive
    definite. ``sw`` is per-spring (c_iso, c_dir, u) and per-triangle nw scratch; ws[5]
    carries dv from the previous step as CG's first guess. Returns the CG iterations.
    """
    si, sj, rest, ks, cs, tris, mass, pinned = (
        g[G_SI], g[G_SJ], g[G_REST], g[G_K], g[G_C], g[G_TRIS], g[G_MASS], g[G_PINNED]
    )  # fmt: skip
    f0, b, r, z, d, dv, q, diag = ws[0], ws[1], ws[2], ws[3], ws[4], ws[5], ws[6], ws[7]
    h, one = p[P_H], p[P_ONE]
    hsq = h * h
    n = x.shape[1]
    ns = si.shape[0]
    c_iso, c_dir = sw[0, 0, :ns], sw[0, 1, :ns]
    u = sw[1, :, :ns]
    nw = sw[2, :, : tris.shape[0]]
    mu_d = p[P_MU_D]
    accelerations(x, v, f0, tmp, g, p)
    for dd in range(3):
        for i in range(n):
            f0[dd, i] *= mass[i]  # back to forces; pinned rows are filtered below
            diag[dd, i] = mass[i] + h * mu_d
            b[dd, i] = 0
    # Spring Jacobians, and b = h (F0 + h dF/dx v0) built from them.
    for s in range(ns):
        i = si[s]
        j = sj[s]
        dx = x[0, j] - x[0, i]
        dy = x[1, j] - x[1, i]
        dz = x[2, j] - x[2, i]
        length = np.sqrt(dx * dx + dy * dy + dz * dz)
        inv = one / length
        u[0, s], u[1, s], u[2, s] = dx * inv, dy * inv, dz * inv
        alpha = one - rest[s] * inv
        if alpha < 0:
            alpha = 0
        k = ks[s]
        ki = k * alpha
        kd = k * (one - alpha)
        c_iso[s] = hsq * ki
        c_dir[s] = hsq * kd + h * cs[s]
        ud = kd * (u[0, s] * (v[0, j] - v[0, i]) + u[1, s] * (v[1, j] - v[1, i]) + u[2, s] * (v[2, j] - v[2, i]))
        for dd in range(3):
            e = ki * (v[dd, j] - v[dd, i]) + ud * u[dd, s]
            b[dd, i] += h * e
            b[dd, j] -= h * e
            w = c_iso[s] + c_dir[s] * u[dd, s] * u[dd, s]
            diag[dd, i] += w
            diag[dd, j] += w
    mu_w = p[P_MU_W]
    for t in range(tris.shape[0]):
        ia, ib, ic = tris[t, 0], tris[t, 1], tris[t, 2]
        nx, ny, nz = _cross(
            x[0, ib] - x[0, ia], x[1, ib] - x[1, ia], x[2, ib] - x[2, ia],
            x[0, ic] - x[0, ia], x[1, ic] - x[1, ia], x[2, ic] - x[2, ia],
        )  # fmt: skip
        nn = np.sqrt(nx * nx + ny * ny + nz * nz)
        if nn == 0 or mu_w == 0:
            nw[0, t] = 0
            nw[1, t] = 0
            nw[2, t] = 0
            continue
        # mu_w A / 9 n_hat n_hat^T = (sqrt(mu_w nn / 18) n_hat)(...)^T with A = nn / 2
        scale = np.sqrt(mu_w * nn / 18) / nn
        nw[0, t], nw[1, t], nw[2, t] = nx * scale, ny * scale, nz * scale
        for dd in range(3):
            w = h * nw[dd, t] * nw[dd, t]
            diag[dd, ia] += w
            diag[dd, ib] += w
            diag[dd, ic] += w
    for dd in range(3):
        for i in range(n):
            b[dd, i] = h * (f0[dd, i] + b[dd, i])
    for k in range(pinned.shape[0]):
        for dd in range(3):
            b[dd, pinned[k]] = 0
            dv[dd, pinned[k]] = 0
    # Preconditioned conjugate gradients on the filtered system.
    _implicit_operator(dv, q, h, g, mu_d, c_iso, c_dir, u, nw)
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
            _implicit_operator(d, q, h, g, mu_d, c_iso, c_dir, u, nw)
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


@njit(cache=True, nogil=True)
def _kite_ok(x, v, g, p):
    """The kite is finite everywhere, no spring exceeds P_STRETCH rest lengths and no point
    moves faster than P_SPEED. Compiled without fastmath, which would let the compiler assume
    that NaN never occurs; inlined into the fast kernels, it keeps its own flags."""
    si, sj, rest = g[G_SI], g[G_SJ], g[G_REST]
    stretch, speed = p[P_STRETCH], p[P_SPEED]
    speed2 = speed * speed
    for i in range(x.shape[1]):
        for d in range(3):
            if not (np.isfinite(x[d, i]) and np.isfinite(v[d, i])):
                return False
        if v[0, i] * v[0, i] + v[1, i] * v[1, i] + v[2, i] * v[2, i] > speed2:
            return False
    for s in range(si.shape[0]):
        i = si[s]
        j = sj[s]
        dx = x[0, j] - x[0, i]
        dy = x[1, j] - x[1, i]
        dz = x[2, j] - x[2, i]
        lim = stretch * rest[s]
        if dx * dx + dy * dy + dz * dz > lim * lim:
            return False
    return True


@njit(**_FAST)
def _advance_kite(x, xl, v, anchors, method, n_steps, g, p, max_iter, cg):
    """One kite (x, xl, v: (3, N); anchors: (P, 3)) by ``n_steps`` steps of ``method``; True if
    the kite passes the blow-up check afterwards.

    cg: (2,) int64, incremented by the CG iterations and the solves that hit ``max_iter``.
    """
    pinned = g[G_PINNED]
    n = x.shape[1]
    nst = max(g[G_SI].shape[0], g[G_TRIS].shape[0])
    span = p[P_H] * n_steps
    for q in range(pinned.shape[0]):
        i = pinned[q]
        for d in range(3):
            v[d, i] = (anchors[q, d] - x[d, i]) / span
    ws = np.zeros((WORKSPACE, 3, n), x.dtype)
    tmp = np.zeros((3, nst), x.dtype)
    if method == EULER:
        for _ in range(n_steps):
            _step_euler(x, xl, v, ws, tmp, g, p)
    elif method == SYMPLECTIC_EULER:
        for _ in range(n_steps):
            _step_symplectic_euler(x, xl, v, ws, tmp, g, p)
    elif method == MIDPOINT:
        for _ in range(n_steps):
            _step_midpoint(x, xl, v, ws, tmp, g, p)
    elif method == VERLET:
        accelerations(x, v, ws[0], tmp, g, p)
        for _ in range(n_steps):
            _step_verlet(x, xl, v, ws, tmp, g, p)
    elif method == RK4:
        for _ in range(n_steps):
            _step_rk4(x, xl, v, ws, tmp, g, p)
    else:
        sw = np.zeros((3, 3, nst), x.dtype)
        for _ in range(n_steps):
            iters = _step_implicit_euler(x, xl, v, ws, tmp, g, p, sw, max_iter)
            cg[0] += iters
            if iters >= max_iter:
                cg[1] += 1
    for q in range(pinned.shape[0]):
        i = pinned[q]
        for d in range(3):
            x[d, i] = anchors[q, d]
            xl[d, i] = 0
            v[d, i] = 0
    return _kite_ok(x, v, g, p)


@njit(parallel=True, **_FAST)
def advance(X, XL, V, which, method, n_steps, anchors, g, p, max_iter, cg, ok):
    """Advance the kites ``which`` by ``n_steps`` steps of ``method``, in place, in parallel
    over kites, and check each: ok[w] for kite which[w].

    cg: (K, 2) int64 per-kite CG counters (see ``_advance_kite``). The check runs inside the
    same parallel region: a second region per call would make every call wait twice for the
    other thread to be scheduled, which on a busy machine costs more than the stepping.
    """
    for w in prange(which.shape[0]):
        k = which[w]
        ok[w] = _advance_kite(X[k], XL[k], V[k], anchors[k], method, n_steps, g, p, max_iter, cg[k])


@njit(**_FAST)
def advance_serial(X, XL, V, which, method, n_steps, anchors, g, p, max_iter, cg, ok):
    """``advance`` on the calling thread: for one kite, where starting a parallel region costs
    more than the work (milliseconds on a loaded machine, against microseconds of stepping)."""
    for w in range(which.shape[0]):
        k = which[w]
        ok[w] = _advance_kite(X[k], XL[k], V[k], anchors[k], method, n_steps, g, p, max_iter, cg[k])


# -- velocity Verlet over blocks of kites ------------------------------------------------------
#
# The per-kite kernels above vectorize along a kite's springs, in runs of at most a kite's
# length (49 here), with a scalar remainder after every run and the scratch traffic of one
# pass per spring end. Kites of one flock share everything but their state, so the block
# kernel lays ``LANES`` of them side by side instead, lane innermost, and every loop runs over
# the lanes: the same instructions for every lane, whatever the spring or triangle. Measured
# on this machine (default kite, float32, one core): 3.8 us per kite step per kite, 1.9 us in
# blocks of 64.
#
#     x, xl, u, an, vp: (N, 3, LANES) one block's positions, their compensation terms, the
#                       half-kicked velocities (``_block_sweep``), the force being summed, and
#                       the velocity it is evaluated at; points in the kernel's order (below)
#
# Points are renumbered across the width first (``block_geometry``), and springs and triangles
# are grouped by their lowest point. One sweep then walks the points in order: it adds the
# forces of the springs and triangles that start at point i, after which no force on i is
# still to come, and updates i at once. Point i's new position is only read by springs and
# triangles whose lowest point is i or later, which is what the next sweep needs: a sweep is
# one verlet step, and its working set is the few points of the window, in L1.
#
# A loop that both reads positions and adds into forces is not vectorized by LLVM (it would
# need more run-time overlap checks than it allows); each force goes through the small
# scratch ``f`` (3, LANES) instead, which keeps every loop to one output.

LANES = 64  # kites per block: 64 float32 lanes keep a block (1 MB) in this core's L2


def block_geometry(rows: int, cols: int, springs, triangles, stiffness, rest, mass, inv_mass, pinned) -> tuple:
    """The geometry tuple of the block kernel for a kite of ``rows`` x ``cols`` points.

    (perm, soff, sj, k, rest, toff, tris, mass, inv_mass, pinned): ``perm`` (N,) maps the
    kernel's point order (across the width first) to the kite's; spring s joins point i, with
    soff[i] <= s < soff[i + 1], to sj[s] > i; triangles likewise, by their lowest point;
    ``pinned`` in the kernel's order. Arrays of values come in the dtype they are given in.
    """
    n = rows * cols
    r, c = np.divmod(np.arange(n), cols)
    perm = np.lexsort((r, c))
    order_of = np.empty(n, np.int64)
    order_of[perm] = np.arange(n)
    ends = order_of[np.asarray(springs, np.int64)]
    lo, hi = ends.min(axis=1), ends.max(axis=1)  # a spring's force is the same seen from either end
    by_spring = np.lexsort((hi, lo))
    soff = np.searchsorted(lo[by_spring], np.arange(n + 1))
    tris = order_of[np.asarray(triangles, np.int64)]  # corner order kept: it sets the normal's side
    first = tris.min(axis=1)
    by_tri = np.argsort(first, kind="stable")
    toff = np.searchsorted(first[by_tri], np.arange(n + 1))
    return (
        perm.astype(np.int64), soff.astype(np.int64), np.ascontiguousarray(hi[by_spring]),
        np.ascontiguousarray(stiffness[by_spring]), np.ascontiguousarray(rest[by_spring]),
        toff.astype(np.int64), np.ascontiguousarray(tris[by_tri]), np.ascontiguousarray(mass[perm]),
        np.ascontiguousarray(inv_mass[perm]), order_of[np.asarray(pinned, np.int64)],
    )  # fmt: skip


def verlet_block_step_cost(n_points: int, n_springs: int, n_triangles: int, itemsize: int = 4) -> tuple[int, int]:
    """(flops, bytes) of one verlet step of one kite in the block kernel, as its loops execute it.

    Per lane: per point, the update (12 flops, 4 loads and 5 stores a coordinate); per spring,
    the force (15 flops, 6 loads, 3 stores into ``f``) and its addition into both ends
    (6 flops, 12 loads, 6 stores); per triangle, the wind (43 flops, 18 loads, 3 stores) and its
    addition into three corners (9 flops, 18 loads, 9 stores). Counted like
    ``verlet_step_cost``: an FMA two flops, a square root or a division one; keep in step.
    """
    flops = 36 * n_points + 21 * n_springs + 52 * n_triangles
    words = 27 * n_points + 27 * n_springs + 48 * n_triangles
    return flops, words * itemsize


@njit(cache=True, nogil=True)
def _block_ok(x, v, bg, p, ok):
    """``_kite_ok`` for every lane of a block at once (ok: (LANES,) bool, cleared for a lane
    that fails), the lanes innermost so that the checks vectorize; compiled without fastmath,
    like ``_kite_ok``, so that NaN is NaN."""
    soff, sj, rest = bg[1], bg[2], bg[4]
    stretch, speed = p[P_STRETCH], p[P_SPEED]
    speed2 = speed * speed
    for b in range(LANES):
        ok[b] = True
    for i in range(x.shape[0]):
        xi, vi = x[i], v[i]
        for b in range(LANES):
            finite = (np.isfinite(xi[0, b]) & np.isfinite(xi[1, b]) & np.isfinite(xi[2, b])
                      & np.isfinite(vi[0, b]) & np.isfinite(vi[1, b]) & np.isfinite(vi[2, b]))  # fmt: skip
            slow = vi[0, b] * vi[0, b] + vi[1, b] * vi[1, b] + vi[2, b] * vi[2, b] <= speed2
            ok[b] &= finite & slow
        for s in range(soff[i], soff[i + 1]):
            xj = x[sj[s]]
            lim = stretch * rest[s]
            lim2 = lim * lim
            for b in range(LANES):
                dx = xj[0, b] - xi[0, b]
                dy = xj[1, b] - xi[1, b]
                dz = xj[2, b] - xi[2, b]
                ok[b] &= dx * dx + dy * dy + dz * dz <= lim2


@njit(**_FAST)
def _block_sweep(x, xl, u, an, vp, f, mode, bg, p):
    """One force evaluation at (x, vp), each point updated as soon as its force is complete.

    ``_step_verlet`` with the half-kicked velocity u = v + h/2 a carried instead of v and a,
    which saves a plane: x += h u is its x += h v + h^2/2 a, and the force is evaluated at
    vp = u + h/2 a = v + h a; ``an`` starts as gravity and drag at vp. mode 0 starts a call
    (u holds v: half a kick), 1 is a whole step (the two half kicks of v in one), 2 ends a
    call (the closing half kick: u holds v again).
    """
    soff, sj, ks, rest, toff, tris, mass, inv_mass = bg[1], bg[2], bg[3], bg[4], bg[5], bg[6], bg[7], bg[8]
    h, hh, mu_d, wk, third = p[P_H], p[P_HALF_H], p[P_MU_D], p[P_WIND_K], p[P_THIRD]
    wx, wy, wz = p[P_WIND], p[P_WIND + 1], p[P_WIND + 2]
    f0, f1, f2 = f[0], f[1], f[2]
    for i in range(x.shape[0]):
        xi, ai = x[i], an[i]
        for s in range(soff[i], soff[i + 1]):
            xj, aj = x[sj[s]], an[sj[s]]
            k, rest_s = ks[s], rest[s]
            for b in range(LANES):
                dx = xj[0, b] - xi[0, b]
                dy = xj[1, b] - xi[1, b]
                dz = xj[2, b] - xi[2, b]
                length = np.sqrt(dx * dx + dy * dy + dz * dz)
                fs = k * (length - rest_s) / length
                f0[b] = fs * dx
                f1[b] = fs * dy
                f2[b] = fs * dz
            for d in range(3):
                for b in range(LANES):
                    ai[d, b] += f[d, b]
            for d in range(3):
                for b in range(LANES):
                    aj[d, b] -= f[d, b]
        if wk != 0:
            for t in range(toff[i], toff[i + 1]):
                ia, ib, ic = tris[t, 0], tris[t, 1], tris[t, 2]
                xa, xb, xc, va, vb, vc = x[ia], x[ib], x[ic], vp[ia], vp[ib], vp[ic]
                for b in range(LANES):
                    nx, ny, nz = _cross(
                        xb[0, b] - xa[0, b], xb[1, b] - xa[1, b], xb[2, b] - xa[2, b],
                        xc[0, b] - xa[0, b], xc[1, b] - xa[1, b], xc[2, b] - xa[2, b],
                    )  # fmt: skip
                    nn = np.sqrt(nx * nx + ny * ny + nz * nz)
                    rx = wx - (va[0, b] + vb[0, b] + vc[0, b]) * third
                    ry = wy - (va[1, b] + vb[1, b] + vc[1, b]) * third
                    rz = wz - (va[2, b] + vb[2, b] + vc[2, b]) * third
                    s_w = wk * (nx * rx + ny * ry + nz * rz) / nn if nn > 0 else nn  # as ``accelerations``
                    f0[b] = s_w * nx
                    f1[b] = s_w * ny
                    f2[b] = s_w * nz
                for corner in (an[ia], an[ib], an[ic]):
                    for d in range(3):
                        for b in range(LANES):
                            corner[d, b] += f[d, b]
        w, m = inv_mass[i], mass[i]
        for d in range(3):
            gd = m * p[P_G + d]
            xd, xld, ud, and_, vpd = x[i, d], xl[i, d], u[i, d], an[i, d], vp[i, d]
            if mode == 2:
                for b in range(LANES):
                    ud[b] += hh * (and_[b] * w)  # the closing half kick: u is v again
                continue
            kick = hh if mode == 0 else h  # a call's first half kick; then two halves in one
            for b in range(LANES):
                a_new = and_[b] * w
                u_new = ud[b] + kick * a_new
                ud[b] = u_new
                v_pred = u_new + hh * a_new
                vpd[b] = v_pred
                y = h * u_new + xld[b]  # the compensated move of ``_move``
                moved = xd[b] + y
                xld[b] = y - (moved - xd[b])
                xd[b] = moved
                and_[b] = gd - mu_d * v_pred


@njit(**_FAST)
def _verlet_block(x, xl, u, an, vp, f, n_steps, bg, p):
    """``n_steps`` verlet steps of one block (u holds v on entry and exit): n_steps + 1
    sweeps, as ``_advance_kite``'s force evaluation at the start of a call and one per step."""
    mass, mu_d = bg[7], p[P_MU_D]
    for i in range(x.shape[0]):
        for d in range(3):
            gd = mass[i] * p[P_G + d]
            for b in range(LANES):
                vp[i, d, b] = u[i, d, b]
                an[i, d, b] = gd - mu_d * u[i, d, b]
    _block_sweep(x, xl, u, an, vp, f, 0, bg, p)
    for _ in range(n_steps - 1):
        _block_sweep(x, xl, u, an, vp, f, 1, bg, p)
    _block_sweep(x, xl, u, an, vp, f, 2, bg, p)


@njit(**_FAST)
def _load_block(X, XL, V, which, n_steps, anchors, g, bg, p, x, xl, v, kites, blk):
    """Block ``blk`` of ``which`` into the planes x, xl, v (u = v), the pinned points given the
    velocity that carries them onto their anchors in the call; kites[b] is lane b's kite."""
    pinned, perm = g[G_PINNED], bg[0]
    n_which = which.shape[0]
    span = p[P_H] * n_steps
    for b in range(LANES):
        kites[b] = which[min(blk * LANES + b, n_which - 1)]
    # Lanes innermost: each write fills a row, each read comes from a kite's plane, in L2.
    for i in range(X.shape[2]):
        o = perm[i]
        for d in range(3):
            xd, xld, vd = x[i, d], xl[i, d], v[i, d]
            for b in range(LANES):
                xd[b] = X[kites[b], d, o]
                xld[b] = XL[kites[b], d, o]
                vd[b] = V[kites[b], d, o]
    for b in range(LANES):
        k = kites[b]
        for q in range(pinned.shape[0]):  # kinematic, as in ``_advance_kite``
            for d in range(3):
                v[bg[9][q], d, b] = (anchors[k, q, d] - X[k, d, pinned[q]]) / span


@njit(**_FAST)
def _store_block(X, XL, V, which, anchors, bg, p, x, xl, v, kites, lanes_ok, ok, blk):
    """The pinned points onto their anchors, the check of ``_advance_kite`` for every lane, and
    the lanes that pass written back; a lane that fails is left as it was before the call."""
    n_which = which.shape[0]
    for b in range(min(LANES, n_which - blk * LANES)):
        k = which[blk * LANES + b]
        for q in range(bg[9].shape[0]):
            for d in range(3):
                x[bg[9][q], d, b] = anchors[k, q, d]
                xl[bg[9][q], d, b] = 0
                v[bg[9][q], d, b] = 0
    _block_ok(x, v, bg, p, lanes_ok)
    used = min(LANES, n_which - blk * LANES)
    for b in range(used):
        ok[blk * LANES + b] = lanes_ok[b]
        if not lanes_ok[b]:
            kites[b] = -1  # for the guard to retry
    for b in range(used, LANES):
        kites[b] = -1  # a copy of the block's last kite
    perm = bg[0]
    for i in range(X.shape[2]):
        o = perm[i]
        for d in range(3):
            xd, xld, vd = x[i, d], xl[i, d], v[i, d]
            for b in range(LANES):
                k = kites[b]
                if k >= 0:
                    X[k, d, o] = xd[b]
                    XL[k, d, o] = xld[b]
                    V[k, d, o] = vd[b]


@njit(parallel=True, **_FAST)
def advance_verlet_blocks(X, XL, V, which, n_steps, anchors, g, bg, p, work, scratch, lane_flags, lane_kites, ok):
    """``advance`` for undamped velocity Verlet, ``LANES`` kites of ``which`` at a time, in
    parallel over blocks; ok[w] for kite which[w], checked in the same parallel region.

    work: (B, 5, N, 3, LANES) and scratch: (B, 3, LANES) of X's dtype, lane_flags: (B, LANES)
    bool and lane_kites: (B, LANES) int64, where B >= ceil(W / LANES).
    A block's unused lanes fly a copy of its last kite, which is not written back.
    """
    for blk in prange((which.shape[0] + LANES - 1) // LANES):
        x, xl, v, an, vp = work[blk, 0], work[blk, 1], work[blk, 2], work[blk, 3], work[blk, 4]
        _load_block(X, XL, V, which, n_steps, anchors, g, bg, p, x, xl, v, lane_kites[blk], blk)
        _verlet_block(x, xl, v, an, vp, scratch[blk], n_steps, bg, p)
        _store_block(X, XL, V, which, anchors, bg, p, x, xl, v, lane_kites[blk], lane_flags[blk], ok, blk)


@njit(parallel=True, **_FAST)
def advance_native_blocks(block_step, X, XL, V, which, n_steps, anchors, bg, p, work, lane_flags, lane_kites, ok):
    """``advance_verlet_blocks`` with kite/native's C block step (``native.block_step``): ``block_step``
    is its ctypes function for X's dtype, which gathers, steps, checks and writes back one block;
    bg's and p's arrays are of X's dtype, contiguous, and work's planes (n, 3, LANES) each
    contiguous (``native.work_planes``). lane_flags is set to each lane's check."""
    n = X.shape[2]
    n_which = which.shape[0]
    perm, soff, sj, ks, rest, toff, tris, mass, inv_mass, pk = bg
    n_blocks = (n_which + LANES - 1) // LANES
    for t in prange(n_blocks):
        # The last block may be partial, and the C step does only the lanes it uses. The
        # threads get equal runs of t, the first ones the longer runs when they cannot be equal
        # (OpenMP's static schedule): last block first puts the short block in a longer run
        # (measured, 520 kites on 2 threads: 1.40 us a kite step in order, 1.17 last first; 1.12 at 512).
        blk = n_blocks - 1 - t
        x, xl, v, an, vp = work[blk, 0], work[blk, 1], work[blk, 2], work[blk, 3], work[blk, 4]
        kites, flags = lane_kites[blk], lane_flags[blk]
        for b in range(LANES):
            kites[b] = which[min(blk * LANES + b, n_which - 1)]
        used = min(LANES, n_which - blk * LANES)
        block_step(
            n, X.ctypes.data, XL.ctypes.data, V.ctypes.data, kites.ctypes.data, used, perm.ctypes.data,
            pk.shape[0], pk.ctypes.data, anchors.ctypes.data, n_steps,
            x.ctypes.data, xl.ctypes.data, v.ctypes.data, an.ctypes.data, vp.ctypes.data,
            soff.ctypes.data, sj.ctypes.data, ks.ctypes.data, rest.ctypes.data, toff.ctypes.data, tris.ctypes.data,
            mass.ctypes.data, inv_mass.ctypes.data, p.ctypes.data, flags.ctypes.data,
        )  # fmt: skip
        for b in range(used):
            ok[blk * LANES + b] = flags[b]
