"""The reference tier's forces, each one small function with its Jacobian beside it.

Every integrator (kite/integrators.py) evaluates the forces through ``accelerations`` and
implicit_euler linearises them through ``jacobians``; nothing else evaluates a force in
Python's tier. The fast tier's twin of each function is a block in kite/native/forces.h.
What each reads is declared in kite/model.py (``FORCES``), and a force a scene does not use
is not evaluated (its coefficient is tested once per call, not multiplied in).

Arrays, for one kite of N points, S springs and T triangles:

    x, v: (3, N)      positions (m) and the velocities the forces see (m/s)
    t: s              the time since the call's start (only the waves read it)
    a: (3, N)         the forces, summed per point (N), and then divided by the mass (m/s^2)
    f: (3, max(S, T)) scratch: the force of each spring (on its first end) or triangle (on
                      each corner), gathered into the points by ``scatter_springs`` and
                      ``scatter_triangles``
    g: model.Geometry; p: the params, by model.P_*

The loops walk runs of springs or triangles whose points advance by one (model.runs),
through views indexed from 0, so that LLVM sees unit strides and vectorizes them.

Jacobians, for implicit_euler's matrix A = M - h dF/dv - h^2 dF/dx (Baraff and Witkin), come
in three forms, which ``integrators.implicit_operator`` applies:

    j_point: (N,)     a multiple of the identity per point (the mass, and drag's h mu_d)
    j_spring: (2, S)  per spring, c_iso I + c_dir u u^T, on u: (3, S) its unit direction
    j_tri: (6, T)     per triangle, c_iso I + c_dir n_hat n_hat^T on the sum of its corners'
                      velocities, into each corner: rows 0-2 n_hat, 3 c_iso, 4 c_dir (h and
                      1/9 folded in), 5 |n| (twice the area), written by ``triangle_normals``

A new force's Jacobian adds into one of them; one of another shape needs its own term there.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from kite.model import (
    P_BUOYANCY,
    P_CREST,
    P_CURRENT,
    P_DAMPED,
    P_DRAG_WIND,
    P_G,
    P_INV_AFLOAT,
    P_INV_LAYER,
    P_LEVEL,
    P_MU_D,
    P_MU_T,
    P_MU_W,
    P_N_WAVES,
    P_ONE,
    P_RELATIVE,
    P_SKIN_K,
    P_THIRD,
    P_WATER,
    P_WATER_DRAG,
    P_WAVES,
    P_WIND,
    P_WIND_K,
)
from kite.water import WAVE_PARAMS

# The kernels' compile options: fast math without reassociation. The elementwise loops
# vectorize without it, and it would fold away the compensated position sums
# (``integrators._move``), whose rounding terms are zero in exact arithmetic. "nnan" would let
# the compiler assume no NaN, which is why the blow-up check is compiled without these flags.
FAST = dict(cache=True, fastmath={"nsz", "contract"}, error_model="numpy", nogil=True)


@njit(**FAST)
def cross(ax, ay, az, bx, by, bz):
    """a x b: a triangle's normal (twice its area long) from two of its edges."""
    return ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx


@njit(**FAST)
def planes(a, start, ln):
    """The three coordinate planes of a (3, N) array over points start .. start + ln - 1."""
    return a[0, start : start + ln], a[1, start : start + ln], a[2, start : start + ln]


@njit(**FAST)
def spring_vector(x, i, j):
    """x_j - x_i of (3, N) planes: a spring's vector from its first end to its second."""
    return x[0, j] - x[0, i], x[1, j] - x[1, i], x[2, j] - x[2, i]


# -- gravity: m g on every point ---------------------------------------------------------------


@njit(**FAST)
def gravity(a, g, p):
    """a = m g (it starts the sum); constant, so it has no Jacobian."""
    mass = g.mass
    for d in range(3):
        ad, gd = a[d], p[P_G + d]
        for i in range(ad.shape[0]):
            ad[i] = mass[i] * gd


# -- drag: -mu_d v on every point --------------------------------------------------------------


@njit(**FAST)
def drag(v, a, g, p):
    mu_d = p[P_MU_D]
    for d in range(3):
        ad, vd = a[d], v[d]
        for i in range(ad.shape[0]):
            ad[i] -= mu_d * vd[i]


@njit(**FAST)
def drag_jacobian(h, g, p, j_point):
    """-h dF/dv = h mu_d I on every point."""
    hm = h * p[P_MU_D]
    for i in range(j_point.shape[0]):
        j_point[i] += hm


# -- drag by the air: + mu_d w on every point, so that the drag is -mu_d (v - w) ---------------


@njit(**FAST)
def drag_wind(a, g, p):
    """The relative air's part of the drag: constant, so it has no Jacobian (drag's is the same)."""
    for d in range(3):
        ad, push = a[d], p[P_DRAG_WIND + d]
        for i in range(ad.shape[0]):
            ad[i] += push


# -- water: buoyancy and drag relative to the water below its moving surface (kite/water.py) -------


@njit(inline="always", **FAST)
def sincos(theta, one):
    """sin and cos of ``theta`` in its own precision (``one`` is 1 in it): the fast tier's
    polynomial (kite/native/forces.h's ``sincos``: the nearest multiple of 2 pi taken off, the half
    angle's Taylor series to its 21st power, sin = 2 s c, cos = 1 - 2 s^2), a third of the time of
    libm's two calls here and the same numbers in both tiers."""
    n = np.floor(theta * (one * 0.15915494309189535) + one * 0.5)
    r = theta - n * (one * 6.283185307179586) - n * (one * 2.4492935982947064e-16)
    half = r * (one * 0.5)
    h2 = half * half
    ps = one * 1.9572941063391263e-20
    pc = one * 4.110317623312165e-19
    ps = ps * h2 - one * 8.22063524662433e-18
    pc = pc * h2 - one * 1.5619206968586225e-16
    ps = ps * h2 + one * 2.8114572543455206e-15
    pc = pc * h2 + one * 4.779477332387385e-14
    ps = ps * h2 - one * 7.647163731819816e-13
    pc = pc * h2 - one * 1.1470745597729725e-11
    ps = ps * h2 + one * 1.6059043836821613e-10
    pc = pc * h2 + one * 2.08767569878681e-09
    ps = ps * h2 - one * 2.505210838544172e-08
    pc = pc * h2 - one * 2.755731922398589e-07
    ps = ps * h2 + one * 2.7557319223985893e-06
    pc = pc * h2 + one * 2.48015873015873e-05
    ps = ps * h2 - one * 0.0001984126984126984
    pc = pc * h2 - one * 0.001388888888888889
    ps = ps * h2 + one * 0.008333333333333333
    pc = pc * h2 + one * 0.041666666666666664
    ps = ps * h2 - one * 0.16666666666666666
    pc = pc * h2 - one * 0.5
    ps = ps * h2 + one
    pc = pc * h2 + one
    sh = ps * half
    return (one + one) * sh * pc, one - (sh + sh) * sh


@njit(inline="always", **FAST)
def wet(x0, x1, x2, t, p, cs):
    """A point's depth below the surface at time t and, in cs (2, MAX_WAVES), each wave's cosine
    and sine of its phase there; the depth is negative above it (and is not worked out above the
    highest crest, where it returns crest - z <= 0 and leaves cs alone)."""
    crest = p[P_CREST]
    if x2 >= crest:
        return crest - x2
    eta = p[P_LEVEL]
    for q in range(int(p[P_N_WAVES])):
        o = P_WAVES + WAVE_PARAMS * q
        theta = p[o] * x0 + p[o + 1] * x1 + p[o + 4] - p[o + 3] * t
        sn, c = sincos(theta, p[P_ONE])
        cs[0, q] = c
        cs[1, q] = sn
        eta += p[o + 2] * c
    return eta - x2


@njit(**FAST)
def water(x, v, a, f, g, p, t):
    """Adds each wet point's buoyancy f m b (up), drag f m rate (u - v) relative to the water and
    the air's viscous drag given back, f_air (mu_d v - mu_d w), where f = min(1, depth / layer) is
    how wet it is and f_air = min(1, depth / afloat) how far it has sunk to where it floats (a
    floating point feels no air drag, so that it drifts with the current); ``f`` is the forces'
    scratch (free until the springs), its first rows hold each wave's cosine and sine. The
    buoyancy's derivative by position is left out of the Jacobian (as the wind's normal turning
    is); the drag's is ``water_jacobian``."""
    mass = g.mass
    one, inv_layer, rate, lift, mu_d = p[P_ONE], p[P_INV_LAYER], p[P_WATER_DRAG], p[P_BUOYANCY], p[P_MU_D]
    inv_afloat = p[P_INV_AFLOAT]
    dw0, dw1, dw2 = p[P_DRAG_WIND], p[P_DRAG_WIND + 1], p[P_DRAG_WIND + 2]
    n_waves = int(p[P_N_WAVES])
    for i in range(x.shape[1]):
        x0, x1, x2 = x[0, i], x[1, i], x[2, i]
        depth = wet(x0, x1, x2, t, p, f)  # above the highest crest: a compare, and dry
        if depth <= 0:
            continue
        fw = min(one, depth * inv_layer)
        fa = min(one, depth * inv_afloat)
        u0, u1, u2 = p[P_CURRENT], p[P_CURRENT + 1], p[P_CURRENT + 2]
        for q in range(n_waves):
            o = P_WAVES + WAVE_PARAMS * q
            kq = p[o + 5] * depth
            fade = one / (one + kq * (one + kq * (0.5 + kq * (one / 6))))
            c, sn = f[0, q] * fade, f[1, q] * fade
            u0 += p[o + 6] * c
            u1 += p[o + 7] * c
            u2 += p[o + 8] * sn
        mr = mass[i] * rate
        v0, v1, v2 = v[0, i], v[1, i], v[2, i]
        a[0, i] += fw * (mr * (u0 - v0)) + fa * (mu_d * v0 - dw0)
        a[1, i] += fw * (mr * (u1 - v1)) + fa * (mu_d * v1 - dw1)
        a[2, i] += fw * (mr * (u2 - v2) + mass[i] * lift) + fa * (mu_d * v2 - dw2)


@njit(**FAST)
def water_jacobian(x, h, g, p, t, j_point, cs):
    """-h dF/dv = h (f m rate - f_air mu_d) I on a wet point (>= -h mu_d f_air: with the drag's
    h mu_d, the point's multiple stays at least its mass)."""
    mass = g.mass
    one, inv_layer, rate, mu_d, inv_afloat = p[P_ONE], p[P_INV_LAYER], p[P_WATER_DRAG], p[P_MU_D], p[P_INV_AFLOAT]
    for i in range(x.shape[1]):
        depth = wet(x[0, i], x[1, i], x[2, i], t, p, cs)
        if depth > 0:
            j_point[i] += h * (min(one, depth * inv_layer) * mass[i] * rate - min(one, depth * inv_afloat) * mu_d)


# -- spring: k (|d| - rest) d / |d| on its first end, d = x_j - x_i -------------------------------


@njit(**FAST)
def spring(x, f, g, p):
    sr = g.spring_runs
    for r in range(sr.shape[0]):
        s0, i0, j0, ln = sr[r, 0], sr[r, 1], sr[r, 2], sr[r, 3]
        xi0, xi1, xi2 = planes(x, i0, ln)
        xj0, xj1, xj2 = planes(x, j0, ln)
        k_r, rest_r = g.k[s0 : s0 + ln], g.rest[s0 : s0 + ln]
        o0, o1, o2 = planes(f, s0, ln)
        for q in range(ln):
            dx = xj0[q] - xi0[q]
            dy = xj1[q] - xi1[q]
            dz = xj2[q] - xi2[q]
            length = np.sqrt(dx * dx + dy * dy + dz * dz)
            fs = k_r[q] * (length - rest_r[q]) / length
            o0[q] = fs * dx
            o1[q] = fs * dy
            o2[q] = fs * dz


@njit(**FAST)
def spring_jacobian(x, v, h, g, p, j_spring, u, b):
    """-h^2 dF/dx per spring: c_iso = h^2 k alpha, c_dir = h^2 k (1 - alpha), alpha = 1 - rest/|d|,
    and h dF/dx v into b (backward Euler's right-hand side). A compressed spring's negative
    transverse stiffness is dropped (alpha >= 0), so that A stays positive definite."""
    si, sj, rest, ks = g.si, g.sj, g.rest, g.k
    one = p[P_ONE]
    hsq = h * h
    for s in range(si.shape[0]):
        i = si[s]
        j = sj[s]
        dx, dy, dz = spring_vector(x, i, j)
        length = np.sqrt(dx * dx + dy * dy + dz * dz)
        inv = one / length
        u[0, s], u[1, s], u[2, s] = dx * inv, dy * inv, dz * inv
        alpha = one - rest[s] * inv
        if alpha < 0:
            alpha = 0
        k = ks[s]
        ki = k * alpha
        kd = k * (one - alpha)
        j_spring[0, s] = hsq * ki
        j_spring[1, s] = hsq * kd
        ud = kd * (u[0, s] * (v[0, j] - v[0, i]) + u[1, s] * (v[1, j] - v[1, i]) + u[2, s] * (v[2, j] - v[2, i]))
        for d in range(3):
            e = ki * (v[d, j] - v[d, i]) + ud * u[d, s]
            b[d, i] += h * e
            b[d, j] -= h * e


# -- spring damping: c ((v_j - v_i) . d) d / |d|^2 on its first end -----------------------------


@njit(**FAST)
def spring_damping(x, v, f, g, p):
    """Adds into ``spring``'s forces in f (so it runs after it, before the scatter)."""
    sr = g.spring_runs
    for r in range(sr.shape[0]):
        s0, i0, j0, ln = sr[r, 0], sr[r, 1], sr[r, 2], sr[r, 3]
        xi0, xi1, xi2 = planes(x, i0, ln)
        xj0, xj1, xj2 = planes(x, j0, ln)
        vi0, vi1, vi2 = planes(v, i0, ln)
        vj0, vj1, vj2 = planes(v, j0, ln)
        c_r = g.c[s0 : s0 + ln]
        o0, o1, o2 = planes(f, s0, ln)
        for q in range(ln):
            dx = xj0[q] - xi0[q]
            dy = xj1[q] - xi1[q]
            dz = xj2[q] - xi2[q]
            fd = c_r[q] * ((vj0[q] - vi0[q]) * dx + (vj1[q] - vi1[q]) * dy + (vj2[q] - vi2[q]) * dz)
            fd /= dx * dx + dy * dy + dz * dz
            o0[q] += fd * dx
            o1[q] += fd * dy
            o2[q] += fd * dz


@njit(**FAST)
def spring_damping_jacobian(h, g, p, j_spring):
    """-h dF/dv = h c u u^T per spring (u from ``spring_jacobian``, which runs first)."""
    c = g.c
    for s in range(c.shape[0]):
        j_spring[1, s] += h * c[s]


# -- the air on each triangle, a third to each corner: wind (the pressure) and skin friction ------
#
#   wind:           mu_w area (n_hat . r) n_hat
#   skin friction:  mu_t area (I - n_hat n_hat^T) r      (the relative air's; mu_t = 0 in the paper's)
#
# with r = w - v, the air speed at the triangle (v the corners' mean velocity). One loop runs
# both, as the fast tier's ``triangle_forces`` does: they read the same normal and air speed, and
# a second pass over the triangles cost a quarter of a kite's step.


@njit(**FAST)
def wind(x, v, f, g, p):
    """Writes each triangle's share per corner into f, on the raw normal n (twice the area):
    (wk - sk) (n . r) / |n| n + sk |n| r, wk = mu_w / 6, sk = mu_t / 6; a degenerate triangle
    feels no air."""
    tr = g.tri_runs
    wk, sk, third = p[P_WIND_K], p[P_SKIN_K], p[P_THIRD]
    normal_k = wk - sk
    wx, wy, wz = p[P_WIND], p[P_WIND + 1], p[P_WIND + 2]
    for r in range(tr.shape[0]):
        k0, ia, ib, ic, ln = tr[r, 0], tr[r, 1], tr[r, 2], tr[r, 3], tr[r, 4]
        xa0, xa1, xa2 = planes(x, ia, ln)
        xb0, xb1, xb2 = planes(x, ib, ln)
        xc0, xc1, xc2 = planes(x, ic, ln)
        va0, va1, va2 = planes(v, ia, ln)
        vb0, vb1, vb2 = planes(v, ib, ln)
        vc0, vc1, vc2 = planes(v, ic, ln)
        o0, o1, o2 = planes(f, k0, ln)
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
            s_w = normal_k * (nx * rx + ny * ry + nz * rz) / nn if nn > 0 else nn
            s_t = sk * nn  # 0 in the paper's air: a branch here kept LLVM from vectorizing (5.8 us a step against 4.7)
            o0[q] = s_w * nx + s_t * rx
            o1[q] = s_w * ny + s_t * ry
            o2[q] = s_w * nz + s_t * rz


@njit(**FAST)
def triangle_normals(x, g, p, j_tri):
    """j_tri's rows 0-2 (n_hat) and 5 (|n|, twice the area) at x, its coefficients (3, 4) zeroed:
    what the triangles' Jacobians share. A degenerate triangle gets a zero normal."""
    tris = g.tris
    for t in range(tris.shape[0]):
        ia, ib, ic = tris[t, 0], tris[t, 1], tris[t, 2]
        nx, ny, nz = cross(
            x[0, ib] - x[0, ia], x[1, ib] - x[1, ia], x[2, ib] - x[2, ia],
            x[0, ic] - x[0, ia], x[1, ic] - x[1, ia], x[2, ic] - x[2, ia],
        )  # fmt: skip
        nn = np.sqrt(nx * nx + ny * ny + nz * nz)
        inv = 1 / nn if nn > 0 else nn
        j_tri[0, t], j_tri[1, t], j_tri[2, t] = nx * inv, ny * inv, nz * inv
        j_tri[3, t], j_tri[4, t], j_tri[5, t] = 0, 0, nn


@njit(**FAST)
def wind_jacobian(h, g, p, j_tri):
    """-h dF/dv on a triangle's corners: h mu_w A / 9 n_hat n_hat^T from each corner's velocity
    to each corner's force (A = |n| / 2), into c_dir. The wind's derivative by position (the
    normal turning) is left out, as in Baraff and Witkin."""
    c = h * p[P_MU_W] / 18
    for t in range(j_tri.shape[1]):
        j_tri[4, t] += c * j_tri[5, t]


@njit(**FAST)
def skin_friction_jacobian(h, g, p, j_tri):
    """-h dF/dv = h mu_t A / 9 (I - n_hat n_hat^T) between every two corners: into c_iso, and
    out of c_dir (so c_iso + c_dir, the normal's, stays the pressure's alone, >= 0)."""
    c = h * p[P_MU_T] / 18
    for t in range(j_tri.shape[1]):
        e = c * j_tri[5, t]
        j_tri[3, t] += e
        j_tri[4, t] -= e


# -- the sums ------------------------------------------------------------------------------------


@njit(**FAST)
def _accumulate(out, f, sign):
    for q in range(out.shape[0]):
        out[q] += sign * f[q]


@njit(**FAST)
def scatter_springs(a, f, g, p):
    """Each spring's force f[:, s] onto its first end, minus onto its second."""
    sr = g.spring_runs
    one = p[P_ONE]
    for end in range(1, 3):
        sign = one if end == 1 else -one
        for r in range(sr.shape[0]):
            s0, i0, ln = sr[r, 0], sr[r, end], sr[r, 3]
            for d in range(3):
                _accumulate(a[d, i0 : i0 + ln], f[d, s0 : s0 + ln], sign)


@njit(**FAST)
def scatter_triangles(a, f, g, p):
    """Each triangle's force f[:, t] onto each of its three corners."""
    tr = g.tri_runs
    one = p[P_ONE]
    for corner in range(1, 4):
        for r in range(tr.shape[0]):
            k0, i0, ln = tr[r, 0], tr[r, corner], tr[r, 4]
            for d in range(3):
                _accumulate(a[d, i0 : i0 + ln], f[d, k0 : k0 + ln], one)


@njit(**FAST)
def accelerations(x, v, a, f, g, p, t):
    """a = F(x, v, t) / m for one kite: every force the scene uses, t s after the call's start."""
    gravity(a, g, p)
    drag(v, a, g, p)
    if p[P_RELATIVE] != 0:
        drag_wind(a, g, p)
    if p[P_WATER] != 0:
        water(x, v, a, f, g, p, t)
    spring(x, f, g, p)
    if p[P_DAMPED] != 0:
        spring_damping(x, v, f, g, p)
    scatter_springs(a, f, g, p)
    if p[P_WIND_K] != 0 or p[P_SKIN_K] != 0:
        wind(x, v, f, g, p)
        scatter_triangles(a, f, g, p)
    inv_mass = g.inv_mass
    for d in range(3):
        ad = a[d]
        for i in range(ad.shape[0]):
            ad[i] *= inv_mass[i]


@njit(**FAST)
def jacobians(x, v, h, g, p, j_point, j_spring, u, j_tri, b, t):
    """The three forms of A = M - h dF/dv - h^2 dF/dx at (x, v, t) (see the module docstring),
    and h dF/dx v added into b. j_tri's rows 0-1 are scratch for the water's waves until the
    triangles write them."""
    mass = g.mass
    for i in range(j_point.shape[0]):
        j_point[i] = mass[i]
    drag_jacobian(h, g, p, j_point)
    if p[P_WATER] != 0:
        water_jacobian(x, h, g, p, t, j_point, j_tri)
    spring_jacobian(x, v, h, g, p, j_spring, u, b)
    if p[P_DAMPED] != 0:
        spring_damping_jacobian(h, g, p, j_spring)
    if p[P_WIND_K] != 0 or p[P_SKIN_K] != 0:
        triangle_normals(x, g, p, j_tri)
        if p[P_WIND_K] != 0:
            wind_jacobian(h, g, p, j_tri)
        if p[P_SKIN_K] != 0:
            skin_friction_jacobian(h, g, p, j_tri)
    else:
        j_tri[:] = 0
