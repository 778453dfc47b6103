/* The fast tier's forces, one block each: the twins of kite/forces.py's functions, on W lanes
 * of kites at once. Included by verlet_block.h once per precision, with `real`, the vector
 * type V and its operations defined (verlet_block.c), and `struct SFX(params)` and
 * `struct SFX(geometry)` declared from kite/model.py's tables.
 *
 * The params and geometry come by value (a copy of the structs, made once a sweep): read
 * through a pointer, gcc reloads their fields after every vector store (__m256 may alias
 * anything); as values they stay in registers.
 *
 * The sweep (verlet_block.h) calls one function per kind of item, and a new force goes into
 * the one of its kind: `point_forces` when a point is updated, `spring_forces` for every
 * spring from a point, `triangle_forces` for every triangle under it. A force a scene does not
 * use is not evaluated: the sweep is compiled with and without spring damping and with and
 * without skin friction, skips the triangles when no triangle force is used (`triangles_used`)
 * and the planes when there are none. The planes are not a force: `project` runs on a point
 * right after its move (see kite/planes.py). */

/* a b - c */
#define VFMSUB_(a, b, c) VSUB(VMUL(a, b), c)

/* 2 / sqrt(l2): twice the inverse length, which saves the Newton step's multiplication by
 * 1/2 (the callers halve their constants instead; exact, as scaling by 2 is). float32 takes
 * the CPU's estimate and one Newton step (relative error below 1e-8 after AVX-512's 14-bit
 * estimate, 1.8e-7 after AVX2's 12-bit one, measured over 1e-4 to 1e3; float32 rounds to
 * 6e-8); float64 an exact square root and division, as the reference tier. */
static inline V SFX(rlen2)(V l2)
{
#if FAST_RSQRT
    const V y = VRSQRT(l2);
    return VMUL(y, VFNMA(VMUL(l2, y), y, VB(3.0)));
#else
    return VDIV(VB(2.0), VSQRT(l2));
#endif
}

/* What every force evaluation of a sweep shares, broadcast once. */
struct SFX(air) {
    V mu_d, third, wk_half, sk_half, wx, wy, wz;
};

static inline struct SFX(air) SFX(air)(const struct SFX(params) P)
{
    return (struct SFX(air)){VB(P.mu_d), VB(P.third), VB((real)0.5 * P.wind_k), VB((real)0.5 * P.skin_k),
                             VB(P.wind[0]), VB(P.wind[1]), VB(P.wind[2])};
}

/* gravity and drag, ``forces.gravity``, ``forces.drag`` and ``forces.drag_wind``:
 * m g_d + mu_d w_d - mu_d v_d on point i, coordinate d, at velocity vp (drag_wind, mu_d w, is 0
 * in the paper's air); this starts the point's force sum. */
static inline V SFX(point_forces)(const struct SFX(geometry) G, const struct SFX(params) P, const struct SFX(air) *A,
                                  int64_t i, int d, V vp)
{
    return VFNMA(A->mu_d, vp, VB(G.mass[i] * P.g[d] + P.drag_wind[d]));
}

/* spring and spring damping, ``forces.spring`` and ``forces.spring_damping``: the force of
 * spring s on its first end, along d = x_j - x_i (dv = v_j - v_i; read only when damped):
 *   k (|d| - rest) / |d|, in float32 as k - (k rest / 2) (2 / |d|) from the estimate,
 *   c (dv . d) / |d|^2.
 * A spring's coefficients are broadcast once (``spring_of``), before the sweep's loop over
 * its lanes: read inside it, gcc reloads them after every store to the forces. */
struct SFX(spring) {
    V k, k_rest_half, rest, c;
};

static inline struct SFX(spring) SFX(spring_of)(const struct SFX(geometry) G, int64_t s, const int damped)
{
    const real k = G.k[s], rest = G.rest[s];
    return (struct SFX(spring)){VB(k), VB((real)0.5 * (k * rest)), VB(rest), damped ? VB(G.c[s]) : VB(0.0)};
}

static inline void SFX(spring_forces)(const struct SFX(spring) *S, const int damped, V dx, V dy, V dz, V dvx, V dvy,
                                      V dvz, V *f0, V *f1, V *f2)
{
    const V l2 = VFMA(dx, dx, VFMA(dy, dy, VMUL(dz, dz)));
#if FAST_RSQRT
    V fs = VFNMA(S->k_rest_half, SFX(rlen2)(l2), S->k);
#else /* as the reference tier: k - k rest / |d| would lose the digits of a spring near its rest length */
    const V len = VSQRT(l2);
    V fs = VDIV(VMUL(S->k, VSUB(len, S->rest)), len);
#endif
    if (damped) {
        const V dvd = VFMA(dvx, dx, VFMA(dvy, dy, VMUL(dvz, dz)));
        fs = VADD(fs, VDIV(VMUL(S->c, dvd), l2));
    }
    *f0 = VMUL(fs, dx), *f1 = VMUL(fs, dy), *f2 = VMUL(fs, dz);
}

/* The forces on a triangle, each corner's share: wind, ``forces.wind``, and skin friction,
 * ``forces.skin_friction`` (where ``skin``),
 *   wk (n . r) / |n| n  +  sk (|n| r - (n . r) / |n| n),  n = e x g (twice the area),
 *   r = wind - velocities / 3,
 * summed as sk |n| r + (wk - sk) (n . r) / |n| n, given two edges from its first corner and the
 * sum of its corners' velocities; a triangle without area feels none. The sweep skips the
 * triangles where ``triangles_used`` is 0. */
static inline int SFX(triangles_used)(const struct SFX(params) P)
{
    return P.wind_k != 0 || P.skin_k != 0;
}

static inline void SFX(triangle_forces)(const struct SFX(air) *A, const int skin, V e0, V e1, V e2, V g0, V g1, V g2,
                                        V vs0, V vs1, V vs2, V *f0, V *f1, V *f2)
{
    const V nx = VFNMA(e2, g1, VMUL(e1, g2));
    const V ny = VFNMA(e0, g2, VMUL(e2, g0));
    const V nz = VFNMA(e1, g0, VMUL(e0, g1));
    const V rx = VFNMA(vs0, A->third, A->wx);
    const V ry = VFNMA(vs1, A->third, A->wy);
    const V rz = VFNMA(vs2, A->third, A->wz);
    const V nn2 = VFMA(nx, nx, VFMA(ny, ny, VMUL(nz, nz)));
    const V n_dot_r = VFMA(nx, rx, VFMA(ny, ry, VMUL(nz, rz)));
#if FAST_RSQRT
    const V rl2 = SFX(rlen2)(nn2); /* 2 / |n| */
    const V sw = VKEEP_POSITIVE(nn2, VMUL(VMUL(skin ? VSUB(A->wk_half, A->sk_half) : A->wk_half, n_dot_r), rl2));
#else
    const V len = VSQRT(nn2);
    const V sw = VKEEP_POSITIVE(
        nn2, VDIV(VMUL(VMUL(skin ? VSUB(A->wk_half, A->sk_half) : A->wk_half, VB(2.0)), n_dot_r), len));
#endif
    if (!skin) {
        *f0 = VMUL(sw, nx), *f1 = VMUL(sw, ny), *f2 = VMUL(sw, nz);
        return;
    }
#if FAST_RSQRT
    const V st = VKEEP_POSITIVE(nn2, VMUL(VMUL(A->sk_half, nn2), rl2)); /* sk |n| */
#else
    const V st = VMUL(VMUL(A->sk_half, VB(2.0)), len);
#endif
    *f0 = VFMA(st, rx, VMUL(sw, nx)), *f1 = VFMA(st, ry, VMUL(sw, ny)), *f2 = VFMA(st, rz, VMUL(sw, nz));
}

/* The water, ``forces.water`` (kite/water.py): sine and cosine of W phases at once, and a wet
 * point's buoyancy, drag in the water and the air's drag given back.
 *
 * sincos: theta reduced to r in [-pi, pi] by the nearest multiple of 2 pi (in two parts, so that
 * the reduction loses nothing for the phases a scene makes), then the half angle's Taylor series
 * (|r/2| <= pi/2: to (r/2)^21 in double, rounding's error, to (r/2)^13 in float, below 6e-8), and
 * sin r = 2 s c, cos r = 1 - 2 s^2. */
static inline __attribute__((always_inline)) void SFX(sincos)(V theta, V *s, V *c)
{
    const int wide = sizeof(real) == 8;
    const real two_pi_hi = wide ? (real)6.283185307179586 : (real)6.2831854820251465;
    const real two_pi_lo = wide ? (real)2.4492935982947064e-16 : (real)-1.7484556000744883e-07;
    const V n = VROUND(VMUL(theta, VB((real)0.15915494309189535)));
    const V r = VFNMA(n, VB(two_pi_lo), VFNMA(n, VB(two_pi_hi), theta));
    const V half = VMUL(r, VB(0.5)), h2 = VMUL(half, half);
    /* sin(x)/x and cos(x) in x^2, Horner from the highest term: (-1)^j / (2j+1)! and (-1)^j / (2j)! */
    static const double sin_c[11] = {1.0, -1.0 / 6, 1.0 / 120, -1.0 / 5040, 1.0 / 362880, -1.0 / 39916800,
                                     1.0 / 6227020800.0, -1.0 / 1307674368000.0, 1.0 / 355687428096000.0,
                                     -1.0 / 121645100408832000.0, 1.0 / 51090942171709440000.0};
    static const double cos_c[11] = {1.0, -1.0 / 2, 1.0 / 24, -1.0 / 720, 1.0 / 40320, -1.0 / 3628800,
                                     1.0 / 479001600, -1.0 / 87178291200.0, 1.0 / 20922789888000.0,
                                     -1.0 / 6402373705728000.0, 1.0 / 2432902008176640000.0};
    const int top = wide ? 10 : 6;
    V ps = VB((real)sin_c[top]), pc = VB((real)cos_c[top]);
    for (int j = top - 1; j >= 0; j--) {
        ps = VFMA(ps, h2, VB((real)sin_c[j]));
        pc = VFMA(pc, h2, VB((real)cos_c[j]));
    }
    const V sh = VMUL(ps, half);
    *s = VMUL(VB(2.0), VMUL(sh, pc));
    *c = VFNMA(VADD(sh, sh), sh, VB(1.0));
}

/* The water's force on one point (three coordinates of W lanes at x, velocity vp), t = tau s into
 * the call; returns 0, leaving f alone, when no lane is below the surface. A dry lane's share is
 * zero (its wet fraction is), and its depth, clamped at 0, keeps the fade finite. */
static inline __attribute__((always_inline)) int SFX(water_forces)(const struct SFX(params) P, real mass, real tau,
                                                                   V x0, V x1, V x2, V v0, V v1, V v2, V *f0, V *f1,
                                                                   V *f2)
{
    if (!VANY_POSITIVE(VSUB(VB(P.crest), x2)))
        return 0;
    const int n_waves = (int)P.n_waves;
    V cw[KITES_MAX_WAVES], sw[KITES_MAX_WAVES];
    V eta = VB(P.level);
    for (int q = 0; q < n_waves; q++) {
        const real *w = P.waves + KITES_WAVE_PARAMS * q;
        const V theta = VFMA(VB(w[0]), x0, VFMA(VB(w[1]), x1, VB(w[4] - w[3] * tau)));
        SFX(sincos)(theta, &sw[q], &cw[q]);
        eta = VFMA(VB(w[2]), cw[q], eta);
    }
    const V depth = VSUB(eta, x2);
    if (!VANY_POSITIVE(depth))
        return 0;
    const V wet = VKEEP_POSITIVE(depth, VMIN(VB(1.0), VMUL(depth, VB(P.inv_layer))));
    const V deep = VMAX(depth, VB(0.0));
    V u0 = VB(P.current[0]), u1 = VB(P.current[1]), u2 = VB(P.current[2]);
    for (int q = 0; q < n_waves; q++) {
        const real *w = P.waves + KITES_WAVE_PARAMS * q;
        const V kq = VMUL(VB(w[5]), deep);
        const V fade = VDIV(VB(1.0), VFMA(kq, VFMA(kq, VFMA(kq, VB((real)(1.0 / 6)), VB(0.5)), VB(1.0)), VB(1.0)));
        u0 = VFMA(VB(w[6]), VMUL(cw[q], fade), u0);
        u1 = VFMA(VB(w[7]), VMUL(cw[q], fade), u1);
        u2 = VFMA(VB(w[8]), VMUL(sw[q], fade), u2);
    }
    /* how far it has sunk towards where it floats: the air's drag given back */
    const V afloat = VKEEP_POSITIVE(depth, VMIN(VB(1.0), VMUL(depth, VB(P.inv_afloat))));
    const V mr = VB(mass * P.water_drag), mu_d = VB(P.mu_d);
    *f0 = VFMA(afloat, VFMSUB_(mu_d, v0, VB(P.drag_wind[0])), VMUL(wet, VMUL(mr, VSUB(u0, v0))));
    *f1 = VFMA(afloat, VFMSUB_(mu_d, v1, VB(P.drag_wind[1])), VMUL(wet, VMUL(mr, VSUB(u1, v1))));
    *f2 = VFMA(afloat, VFMSUB_(mu_d, v2, VB(P.drag_wind[2])), VMUL(wet, VFMA(mr, VSUB(u2, v2), VB(mass * P.buoyancy))));
    return 1;
}

/* The planes, ``integrators.project``: point x (three coordinates of W lanes, just moved by h u)
 * onto every plane it is below, with its velocity u, and the move by the part of u friction took
 * taken back; for a lane above a plane every term is zero, so its x and u come out bit for bit
 * as they went in. Returns whether a lane was below a plane. */
/* min(1, mu j / |t|), tt = |t|^2: float32 from the estimate of 1 / |t| and a Newton step, as a
 * spring's 1 / |d| (relative error below 2e-7), float64 exactly, as the reference tier. */
/* Whether any lane of x is below any plane. */
static inline __attribute__((always_inline)) int SFX(below_a_plane)(const struct SFX(params) P, V x0, V x1, V x2)
{
    const int n_planes = (int)P.n_planes;
    for (int q = 0; q < n_planes; q++) {
        const V n_dot_x =
            VFMA(VB(P.planes[4 * q]), x0, VFMA(VB(P.planes[4 * q + 1]), x1, VMUL(VB(P.planes[4 * q + 2]), x2)));
        if (VANY_POSITIVE(VSUB(VB(P.planes[4 * q + 3]), n_dot_x)))
            return 1;
    }
    return 0;
}

/* Whether any lane of the NC vectors of a point's row (three coordinates, LANES apart) is below
 * any plane. */
static inline __attribute__((always_inline)) int SFX(row_below_a_plane)(const struct SFX(params) P, const real *xr)
{
    const int n_planes = (int)P.n_planes;
    for (int q = 0; q < n_planes; q++) {
        const V nx = VB(P.planes[4 * q]), ny = VB(P.planes[4 * q + 1]), nz = VB(P.planes[4 * q + 2]);
        const V off = VB(P.planes[4 * q + 3]);
        for (int k = 0; k < NC; k++) {
            const real *r = xr + k * W;
            if (VANY_POSITIVE(VSUB(off, VFMA(nx, VL(r), VFMA(ny, VL(r + LANES), VMUL(nz, VL(r + 2 * LANES)))))))
                return 1;
        }
    }
    return 0;
}

static inline __attribute__((always_inline)) V SFX(friction_cut)(const struct SFX(params) P, int q, V j, V tt)
{
#if FAST_RSQRT
    return VMIN(VB(1.0), VMUL(VMUL(VB((real)0.5 * P.friction[q]), j), SFX(rlen2)(VMAX(tt, VB(P.tiny)))));
#else
    return VMIN(VB(1.0), VDIV(VMUL(VB(P.friction[q]), j), VSQRT(VMAX(tt, VB(P.tiny)))));
#endif
}

static inline __attribute__((always_inline)) int SFX(project)(const struct SFX(params) P, V *x0, V *x1, V *x2, V *u0,
                                                              V *u1, V *u2)
{
    const int n_planes = (int)P.n_planes;
    int touched = 0;
    for (int q = 0; q < n_planes; q++) {
        const V off = VB(P.planes[4 * q + 3]);
        if (P.planes[4 * q] == 0 && P.planes[4 * q + 1] == 0) {
            /* A floor or a ceiling, n = (0, 0, +-1): the same operations without the products
             * by the normal's zeros (measured: it took a third off what tails resting on a floor cost). */
            const V nz = VB(P.planes[4 * q + 2]);
            const V depth = VFNMA(nz, *x2, off);
            if (!VANY_POSITIVE(depth))
                continue;
            touched = 1;
            *x2 = VFMA(VKEEP_POSITIVE(depth, depth), nz, *x2);
            const V j = VKEEP_POSITIVE(depth, VMAX(VMUL(VB(-P.planes[4 * q + 2]), *u2), VB(0.0)));
            *u2 = VFMA(j, nz, *u2);
            const V cut = SFX(friction_cut)(P, q, j, VFMA(*u0, *u0, VMUL(*u1, *u1)));
            const V hc = VMUL(VB(P.h), cut);
            *x0 = VFNMA(hc, *u0, *x0), *x1 = VFNMA(hc, *u1, *x1);
            *u0 = VFNMA(cut, *u0, *u0), *u1 = VFNMA(cut, *u1, *u1);
            continue;
        }
        const V nx = VB(P.planes[4 * q]), ny = VB(P.planes[4 * q + 1]), nz = VB(P.planes[4 * q + 2]);
        const V depth = VSUB(off, VFMA(nx, *x0, VFMA(ny, *x1, VMUL(nz, *x2))));
        if (!VANY_POSITIVE(depth))
            continue; /* no lane below this plane: the rest would change nothing */
        touched = 1;
        const V lift = VKEEP_POSITIVE(depth, depth);
        *x0 = VFMA(lift, nx, *x0), *x1 = VFMA(lift, ny, *x1), *x2 = VFMA(lift, nz, *x2);
        const V un = VFMA(nx, *u0, VFMA(ny, *u1, VMUL(nz, *u2)));
        const V j = VKEEP_POSITIVE(depth, VMAX(VSUB(VB(0.0), un), VB(0.0)));
        *u0 = VFMA(j, nx, *u0), *u1 = VFMA(j, ny, *u1), *u2 = VFMA(j, nz, *u2);
        const V un2 = VADD(un, j);
        const V t0 = VFNMA(un2, nx, *u0), t1 = VFNMA(un2, ny, *u1), t2 = VFNMA(un2, nz, *u2);
        const V cut = SFX(friction_cut)(P, q, j, VFMA(t0, t0, VFMA(t1, t1, VMUL(t2, t2))));
        *u0 = VFNMA(cut, t0, *u0), *u1 = VFNMA(cut, t1, *u1), *u2 = VFNMA(cut, t2, *u2);
        const V hc = VMUL(VB(P.h), cut); /* the step's move by the part of u friction took */
        *x0 = VFNMA(hc, t0, *x0), *x1 = VFNMA(hc, t1, *x1), *x2 = VFNMA(hc, t2, *x2);
    }
    return touched;
}
