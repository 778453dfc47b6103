/* The fast tier: velocity Verlet for a block of LANES kites side by side, for one precision.
 * Included by verlet_block.c once for float and once for double, with `real`, the vector type
 * V (W lanes of real) and its operations defined, after model.h (written by kite/model.py).
 *
 * The block's planes, (n, 3, LANES) each: x the positions, xl their compensation terms, u the
 * half-kicked velocities v + h/2 a, an the force being summed, vp the velocity it is evaluated
 * at. Points are in the kernel's order (across the width first: geometry.perm), springs and
 * triangles grouped by their lowest point (soff, toff). One sweep is one step: walking the
 * points in order, it adds the forces of the springs and triangles that start at point i,
 * after which no force on i is still to come, and updates i at once. Point i's new position is
 * only read by springs and triangles whose lowest point is i or later, which is what the next
 * sweep needs, so the working set is the window of points a sweep is at, in L1.
 *
 * Carrying u = v + h/2 a instead of v and a saves a plane: x += h u is velocity Verlet's
 * x += h v + h^2/2 a, and the forces are evaluated at vp = u + h/2 a = v + h a, the
 * Euler-predicted velocity of kite/integrators.py's ``step_verlet``. A call's first sweep
 * gives half a kick (u holds v on entry), the last the closing half kick (u is v again).
 *
 * Why it is fast (measured, see docs/bench/notes.md):
 *  - the loops run over the lanes of one cache line of each row at a time (16 float32 or 8
 *    float64 lanes: NC vectors of W), that line outermost, so point i's position and force
 *    stay in registers while its springs and triangles are summed; with 256-bit vectors the
 *    NC = 2 vectors of a line are independent work for the out-of-order core;
 *  - a point's rows are one address plus constant displacements (ROW);
 *  - the caller (native.work_planes) starts the five planes at different offsets modulo 4 KB,
 *    since equal offsets make loads wait on stores to other planes (4K aliasing);
 *  - a partly used block steps only the cache lines of lanes it uses. */

/* Vectors of W lanes a pass: one 64-byte cache line of each row. */
#define NC (64 / (W * (int)sizeof(real)))
/* Lanes a cache line of a row holds: a block steps its lanes a line at a time. */
#define LINE (64 / (int)sizeof(real))

#define P_SCALAR(name) real name;
#define P_VECTOR(name, size) real name[size];
struct SFX(params) {
    KITES_PARAMS(P_SCALAR, P_VECTOR)
};
#define G_COUNT(name) int64_t name;
#define G_INDEX(name) const int64_t *name;
#define G_REAL(name) const real *name;
struct SFX(geometry) {
    KITES_GEOMETRY(G_COUNT, G_INDEX, G_REAL)
};
/* The flock's state, (K, 3, n) each, and its anchors, (K, n_pinned, 3). */
struct SFX(flock) {
    real *x, *xl, *v;
    const real *anchors;
};

#include "forces.h"

/* The layout check's report: each param's offset in reals, then the geometry's fields'
 * offsets in bytes, in the tables' order; -1 past the end. */
#define P_SCALAR_OFF(name) (int64_t)(offsetof(struct SFX(params), name) / sizeof(real)),
#define P_VECTOR_OFF(name, size) P_SCALAR_OFF(name)
#define G_OFF(name) (int64_t)offsetof(struct SFX(geometry), name),
#define G_OFF_INDEX(name) G_OFF(name)
int64_t SFX(kites_layout)(int64_t what, int64_t i)
{
    const int64_t params[] = {KITES_PARAMS(P_SCALAR_OFF, P_VECTOR_OFF)};
    const int64_t geometry[] = {KITES_GEOMETRY(G_OFF, G_OFF_INDEX, G_OFF)};
    const int64_t n_params = sizeof params / sizeof params[0], n_geometry = sizeof geometry / sizeof geometry[0];
    if (what == 0)
        return i >= 0 && i < n_params ? params[i] : -1;
    if (what == 1)
        return i >= 0 && i < n_geometry ? geometry[i] : -1;
    if (what == 2)
        return (int64_t)(sizeof(struct SFX(params)) / sizeof(real));
    return (int64_t)sizeof(struct SFX(geometry));
}

/* row += f and row -= f, for the three rows of a point (ROW) from one lane on */
static inline void SFX(add_row)(real *row, V f0, V f1, V f2)
{
    VS(row, VADD(VL(row), f0));
    VS(row + LANES, VADD(VL(row + LANES), f1));
    VS(row + 2 * LANES, VADD(VL(row + 2 * LANES), f2));
}

static inline void SFX(sub_row)(real *row, V f0, V f1, V f2)
{
    VS(row, VSUB(VL(row), f0));
    VS(row + LANES, VSUB(VL(row + LANES), f1));
    VS(row + 2 * LANES, VSUB(VL(row + 2 * LANES), f2));
}

/* One sweep over the cache line of lanes from lane c; mode 0 starts a call (half a kick),
 * 1 is a whole step, 2 ends a call (the closing half kick). Inlined into ``sweep`` with
 * ``damped``, ``skin`` and ``planes`` constants, so a sweep without them has no trace of them
 * (the planes' path alone, never taken, cost 8 % of a step without planes: measured against the
 * sweep of before the planes, which the sweep without them now matches). */
/* The water's force on point i of NC vectors of lanes (its rows of x, vp and an, from this pass's
 * first lane), added into its force row. */
static inline __attribute__((always_inline)) void SFX(add_water)(const struct SFX(params) P, real mass, real tau,
                                                                 const real *xr, const real *vr, real *ar)
{
    /* above the highest crest in every lane (a sea below the kites): one compare a vector */
    const V crest = VB(P.crest);
    int below = 0;
    for (int k = 0; k < NC; k++)
        below |= VANY_POSITIVE(VSUB(crest, VL(xr + k * W + 2 * LANES)));
    if (!below)
        return;
    for (int k = 0; k < NC; k++) {
        const real *xk = xr + k * W, *vk = vr + k * W;
        real *ak = ar + k * W;
        V f0, f1, f2;
        if (SFX(water_forces)(P, mass, tau, VL(xk), VL(xk + LANES), VL(xk + 2 * LANES), VL(vk), VL(vk + LANES),
                              VL(vk + 2 * LANES), &f0, &f1, &f2))
            SFX(add_row)(ak, f0, f1, f2);
    }
}

static inline __attribute__((always_inline)) void SFX(sweep_body)(
    const struct SFX(params) *restrict params, const struct SFX(geometry) *restrict geometry, real *restrict x,
    real *restrict xl, real *restrict u, real *restrict an, real *restrict vp, int mode, int c, real tau,
    const int damped, const int skin, const int planes, const int water)
{
    /* Values, not pointers (see forces.h): their fields stay in registers. */
    const struct SFX(params) P = *params;
    const struct SFX(geometry) G = *geometry;
    const int64_t n = G.n, *restrict soff = G.soff, *restrict sj = G.sj, *restrict toff = G.toff, *restrict tris = G.tris;
    const real *restrict inv_mass = G.inv_mass;
    const struct SFX(air) air = SFX(air)(P);
    const V h = VB(P.h), hh = VB(P.half_h);
    const V kick = mode == 0 ? hh : h; /* a call's first half kick; then the two halves in one */
    const int triangles = SFX(triangles_used)(P);
    /* Each plane from this pass's first lane on: point j's row d is ROW(plane, j) + d * LANES. */
    x += c, xl += c, u += c, an += c, vp += c;
#define ROW(a, j) ((a) + (j) * (3 * LANES))
#define LD(row, d) VL((row) + (d) * LANES)
    for (int64_t i = 0; i < n; i++) {
        const real *xi = ROW(x, i), *vi = ROW(vp, i);
        V xi0[NC], xi1[NC], xi2[NC], a0[NC], a1[NC], a2[NC]; /* a: the force on i from here on */
        V vi0[NC], vi1[NC], vi2[NC];
        for (int k = 0; k < NC; k++) {
            xi0[k] = LD(xi + k * W, 0), xi1[k] = LD(xi + k * W, 1), xi2[k] = LD(xi + k * W, 2);
            a0[k] = VB(0.0), a1[k] = VB(0.0), a2[k] = VB(0.0);
            if (damped)
                vi0[k] = LD(vi + k * W, 0), vi1[k] = LD(vi + k * W, 1), vi2[k] = LD(vi + k * W, 2);
        }
        /* The bounds in registers: a vector store may alias anything (GCC's __m256 is
         * may_alias), so a bound read in the loop's test is read again after every store. */
        const int64_t s_end = soff[i + 1], t_end = triangles ? toff[i + 1] : 0;
        for (int64_t s = soff[i]; s < s_end; s++) {
            const real *xj = ROW(x, sj[s]), *vj = ROW(vp, sj[s]);
            real *aj = ROW(an, sj[s]);
            const struct SFX(spring) spring = SFX(spring_of)(G, s, damped);
            for (int k = 0; k < NC; k++) {
                const real *xo = xj + k * W, *vo = vj + k * W;
                V f0, f1, f2;
                SFX(spring_forces)(&spring, damped, VSUB(VL(xo), xi0[k]), VSUB(LD(xo, 1), xi1[k]),
                                   VSUB(LD(xo, 2), xi2[k]), damped ? VSUB(VL(vo), vi0[k]) : VB(0.0),
                                   damped ? VSUB(LD(vo, 1), vi1[k]) : VB(0.0),
                                   damped ? VSUB(LD(vo, 2), vi2[k]) : VB(0.0), &f0, &f1, &f2);
                a0[k] = VADD(a0[k], f0);
                a1[k] = VADD(a1[k], f1);
                a2[k] = VADD(a2[k], f2);
                SFX(sub_row)(aj + k * W, f0, f1, f2);
            }
        }
        if (triangles) {
            for (int64_t t = toff[i]; t < t_end; t++) {
                const int64_t ia = tris[3 * t], ib = tris[3 * t + 1], ic = tris[3 * t + 2];
                /* i is one of the corners (a triangle is listed under its lowest point): its
                 * share stays in registers, the other two corners' go to memory */
                const int64_t oa = ia == i ? ib : ia, ob = ic == i ? ib : ic;
                const real *xa = ROW(x, ia), *xb = ROW(x, ib), *xc = ROW(x, ic);
                const real *va = ROW(vp, ia), *vb = ROW(vp, ib), *vc = ROW(vp, ic);
                real *qa = ROW(an, oa), *qb = ROW(an, ob);
                for (int k = 0; k < NC; k++) {
                    const int o = k * W;
                    const real *xa_ = xa + o, *xb_ = xb + o, *xc_ = xc + o;
                    const real *va_ = va + o, *vb_ = vb + o, *vc_ = vc + o;
                    const V xa0 = VL(xa_), xa1 = LD(xa_, 1), xa2 = LD(xa_, 2);
                    V f0, f1, f2;
                    SFX(triangle_forces)(&air, skin, VSUB(VL(xb_), xa0), VSUB(LD(xb_, 1), xa1), VSUB(LD(xb_, 2), xa2),
                                    VSUB(VL(xc_), xa0), VSUB(LD(xc_, 1), xa1), VSUB(LD(xc_, 2), xa2),
                                    VADD(VADD(VL(va_), VL(vb_)), VL(vc_)), VADD(VADD(LD(va_, 1), LD(vb_, 1)), LD(vc_, 1)),
                                    VADD(VADD(LD(va_, 2), LD(vb_, 2)), LD(vc_, 2)), &f0, &f1, &f2);
                    a0[k] = VADD(a0[k], f0);
                    a1[k] = VADD(a1[k], f1);
                    a2[k] = VADD(a2[k], f2);
                    SFX(add_row)(qa + o, f0, f1, f2);
                    SFX(add_row)(qb + o, f0, f1, f2);
                }
            }
        }
        /* No force on i is still to come: update it. A free point among planes is projected
         * after its move (a pinned one moves as its anchor does). */
        const V w = VB(inv_mass[i]);
        const int project = planes && mode != 2 && inv_mass[i] != 0;
        for (int k = 0; k < NC; k++) {
            const V acc[3] = {a0[k], a1[k], a2[k]};
            for (int d = 0; d < 3; d++) {
                const int64_t r = i * (3 * LANES) + d * LANES + k * W;
                real *xd = x + r, *xld = xl + r, *ud = u + r, *ad = an + r, *vpd = vp + r;
                const V a_new = VMUL(VADD(VL(ad), acc[d]), w);
                if (mode == 2) {
                    VS(ud, VFMA(hh, a_new, VL(ud))); /* the closing half kick: u is v again */
                    continue;
                }
                const V u_new = VFMA(kick, a_new, VL(ud));
                VS(ud, u_new);
                const V v_pred = VFMA(hh, a_new, u_new);
                VS(vpd, v_pred);
                const V x_old = VL(xd);
                const V y = VFMA(h, u_new, VL(xld)); /* the compensated move of integrators._move */
                const V moved = VADD(x_old, y);
                VS(xld, VSUB(y, VSUB(moved, x_old)));
                VS(xd, moved);
                VS(ad, SFX(point_forces)(G, P, &air, i, d, v_pred));
            }
        }
        /* Among planes, a free point is checked from the rows just written (its NC vectors
         * together: checked vector by vector inside the loop above, it cost 13 % of a step where
         * nothing touched, now 2 %) and, where a lane is below a plane, projected and written
         * again. The projection changes u by du, so the predicted velocity by du and the
         * point's force, linear in it, by -mu_d du. */
        if (project && SFX(row_below_a_plane)(P, x + i * (3 * LANES)))
            for (int k = 0; k < NC; k++) {
                const int64_t r0 = i * (3 * LANES) + k * W;
                real *xr = x + r0, *ur = u + r0, *vr = vp + r0, *ar = an + r0;
                V p0 = VL(xr), p1 = VL(xr + LANES), p2 = VL(xr + 2 * LANES);
                const V o0 = VL(ur), o1 = VL(ur + LANES), o2 = VL(ur + 2 * LANES);
                V q0 = o0, q1 = o1, q2 = o2;
                if (!SFX(project)(P, &p0, &p1, &p2, &q0, &q1, &q2))
                    continue;
                const V du[3] = {VSUB(q0, o0), VSUB(q1, o1), VSUB(q2, o2)};
                const V pk[3] = {p0, p1, p2}, qk[3] = {q0, q1, q2};
                for (int d = 0; d < 3; d++) {
                    const int64_t o = d * LANES;
                    VS(xr + o, pk[d]);
                    VS(ur + o, qk[d]);
                    VS(vr + o, VADD(VL(vr + o), du[d]));
                    VS(ar + o, VFNMA(air.mu_d, du[d], VL(ar + o)));
                }
            }
        /* In water, a free point's force for the next sweep gains the water's at its new position
         * and predicted velocity (after the planes), tau into the call. */
        if (water && mode != 2 && inv_mass[i] != 0)
            SFX(add_water)(P, G.mass[i], tau, x + i * (3 * LANES), vp + i * (3 * LANES), an + i * (3 * LANES));
    }
#undef ROW
#undef LD
}

/* The sweep compiled for each combination of spring damping (d), skin friction (s), planes (p)
 * and water (w): sweep_0000 ... sweep_1111. */
#define SWEEP(d, s, p, w)                                                                                          \
    static __attribute__((noinline)) void SFX(sweep_##d##s##p##w)(const struct SFX(params) *P,                    \
                                                                 const struct SFX(geometry) *G, real *x,          \
                                                                 real *xl, real *u, real *an, real *vp, int mode, \
                                                                 int c, real tau)                                 \
    {                                                                                                              \
        SFX(sweep_body)(P, G, x, xl, u, an, vp, mode, c, tau, d, s, p, w);                                         \
    }
#define SWEEPS(d, s) SWEEP(d, s, 0, 0) SWEEP(d, s, 0, 1) SWEEP(d, s, 1, 0) SWEEP(d, s, 1, 1)
SWEEPS(0, 0)
SWEEPS(0, 1)
SWEEPS(1, 0)
SWEEPS(1, 1)
#undef SWEEPS
#undef SWEEP

typedef void (*SFX(sweep_fn))(const struct SFX(params) *, const struct SFX(geometry) *, real *, real *, real *, real *,
                              real *, int, int, real);

static inline void SFX(sweep)(const struct SFX(params) *P, const struct SFX(geometry) *G, real *x, real *xl, real *u,
                              real *an, real *vp, int mode, int c, real tau)
{
#define SWEEPS(d, s) SFX(sweep_##d##s##00), SFX(sweep_##d##s##01), SFX(sweep_##d##s##10), SFX(sweep_##d##s##11)
    static const SFX(sweep_fn) by_kind[16] = {SWEEPS(0, 0), SWEEPS(0, 1), SWEEPS(1, 0), SWEEPS(1, 1)};
#undef SWEEPS
    const int kind = 8 * (P->damped != 0) + 4 * (P->skin_k != 0) + 2 * (P->n_planes != 0) + (P->water != 0);
    by_kind[kind](P, G, x, xl, u, an, vp, mode, c, tau);
}

/* n_steps verlet steps of one block, u holding v on entry and exit: n_steps + 1 sweeps, a
 * cache line of lanes at a time, of the first ``active`` lanes (a multiple of a line's). */
static void SFX(verlet_block)(const struct SFX(params) *P, const struct SFX(geometry) *G, int active, real *x,
                              real *xl, real *u, real *an, real *vp, int64_t n_steps)
{
    const struct SFX(air) air = SFX(air)(*P);
    for (int c = 0; c < active; c += NC * W) {
        for (int64_t i = 0; i < G->n; i++)
            for (int d = 0; d < 3; d++)
                for (int k = c; k < c + NC * W; k += W) {
                    const int64_t r = (i * 3 + d) * LANES + k;
                    const V v = VL(u + r);
                    VS(vp + r, v);
                    VS(an + r, SFX(point_forces)(*G, *P, &air, i, d, v));
                }
        if (P->water != 0)
            for (int64_t i = 0; i < G->n; i++)
                if (G->inv_mass[i] != 0)
                    SFX(add_water)(*P, G->mass[i], 0, x + c + i * (3 * LANES), vp + c + i * (3 * LANES),
                                   an + c + i * (3 * LANES));
        /* Sweep j evaluates the forces at the positions of step j + 1: (j + 1) h into the call. */
        const double h = P->h;
        SFX(sweep)(P, G, x, xl, u, an, vp, 0, c, (real)h);
        for (int64_t s = 0; s < n_steps - 1; s++)
            SFX(sweep)(P, G, x, xl, u, an, vp, 1, c, (real)(h * (double)(s + 2)));
        SFX(sweep)(P, G, x, xl, u, an, vp, 2, c, 0);
    }
}

/* The flock's X, XL, V into the block's planes x, xl, u for the lanes' kites, in the kernel's
 * point order; the pinned points get the velocity that carries them onto their anchors in the
 * call (divided in double, as the reference tier does: its span is float64). */
static void SFX(load)(const struct SFX(params) *P, const struct SFX(geometry) *G, const struct SFX(flock) *F,
                      int active, const int64_t *kites, int64_t n_steps, real *x, real *xl, real *u)
{
    const int64_t n = G->n;
    for (int b = 0; b < active; b++)
        for (int d = 0; d < 3; d++) {
            const int64_t row = (kites[b] * 3 + d) * n;
            for (int64_t i = 0; i < n; i++) {
                const int64_t src = row + G->perm[i], r = (i * 3 + d) * LANES + b;
                x[r] = F->x[src];
                xl[r] = F->xl[src];
                u[r] = F->v[src];
            }
        }
    const double span = (double)P->h * (double)n_steps;
    for (int b = 0; b < active; b++)
        for (int64_t q = 0; q < G->n_pinned; q++)
            for (int d = 0; d < 3; d++) {
                const int64_t k = kites[b], pq = G->pk[q];
                const real gap = F->anchors[(k * G->n_pinned + q) * 3 + d] - F->x[(k * 3 + d) * n + G->perm[pq]];
                u[(pq * 3 + d) * LANES + b] = (real)((double)gap / span);
            }
}

/* The blow-up check of kernels.kite_ok for the first ``active`` lanes: ok[b] = 1 if lane b is
 * finite, no point is faster than P->speed and no spring longer than P->stretch rest lengths,
 * else 0. Compiled without contraction, as numba compiles ``kite_ok`` (without fast math), so
 * that the same kites pass. */
__attribute__((optimize("fp-contract=off"))) static void SFX(check)(const struct SFX(params) *P,
                                                                     const struct SFX(geometry) *G, int active,
                                                                     const real *x, const real *u, uint8_t *ok)
{
    const real stretch = P->stretch, speed = P->speed;
    const real speed2 = speed * speed;
    for (int b = 0; b < LANES; b++)
        ok[b] = 1;
    for (int64_t i = 0; i < G->n; i++) {
        const real *xi = x + i * 3 * LANES, *vi = u + i * 3 * LANES;
        for (int b = 0; b < active; b++) {
            const real v0 = vi[b], v1 = vi[LANES + b], v2 = vi[2 * LANES + b];
            /* x - x is 0 for a finite x, NaN for an infinite or NaN one; NaN compares false */
            const int finite = (xi[b] - xi[b] == 0) & (xi[LANES + b] - xi[LANES + b] == 0) &
                               (xi[2 * LANES + b] - xi[2 * LANES + b] == 0);
            ok[b] &= finite & (v0 * v0 + v1 * v1 + v2 * v2 <= speed2);
        }
        for (int64_t s = G->soff[i]; s < G->soff[i + 1]; s++) {
            const real *xj = x + G->sj[s] * 3 * LANES;
            const real lim = stretch * G->rest[s];
            const real lim2 = lim * lim;
            for (int b = 0; b < active; b++) {
                const real dx = xj[b] - xi[b], dy = xj[LANES + b] - xi[LANES + b],
                           dz = xj[2 * LANES + b] - xi[2 * LANES + b];
                ok[b] &= dx * dx + dy * dy + dz * dz <= lim2;
            }
        }
    }
}

/* Lanes b < used whose ok[b] is set go back to kite kites[b]. */
static void SFX(store)(const struct SFX(geometry) *G, const struct SFX(flock) *F, const int64_t *kites,
                       int64_t used, const uint8_t *ok, const real *x, const real *xl, const real *u)
{
    const int64_t n = G->n;
    for (int b = 0; b < used; b++)
        for (int d = 0; ok[b] && d < 3; d++) {
            const int64_t row = (kites[b] * 3 + d) * n;
            for (int64_t i = 0; i < n; i++) {
                const int64_t dst = row + G->perm[i], r = (i * 3 + d) * LANES + b;
                F->x[dst] = x[r];
                F->xl[dst] = xl[r];
                F->v[dst] = u[r];
            }
        }
}

/* One block of ``kernels.advance_blocks``: its LANES kites (kites[b]; lanes from ``used`` on
 * repeat the last kite and are not written back) gathered from the flock, n_steps verlet
 * steps, the pinned points put onto their anchors, every lane checked (ok) and the lanes that
 * pass written back; a lane that fails is left as it was before the call. ``work``: the
 * block's five planes x, xl, u, an, vp. */
void SFX(kites_advance_block)(const struct SFX(params) *P, const struct SFX(geometry) *G, const struct SFX(flock) *F,
                              real *const *work, const int64_t *kites, int64_t used, int64_t n_steps, uint8_t *ok)
{
    real *x = work[0], *xl = work[1], *u = work[2], *an = work[3], *vp = work[4];
    /* Only the cache lines of lanes that hold a kite to step: a block's last lanes may not. */
    const int active = (int)((used + LINE - 1) / LINE) * LINE;
    SFX(load)(P, G, F, active, kites, n_steps, x, xl, u);
    SFX(verlet_block)(P, G, active, x, xl, u, an, vp, n_steps);
    for (int b = 0; b < used; b++)
        for (int64_t q = 0; q < G->n_pinned; q++)
            for (int d = 0; d < 3; d++) {
                const int64_t r = (G->pk[q] * 3 + d) * LANES + b;
                x[r] = F->anchors[(kites[b] * G->n_pinned + q) * 3 + d];
                xl[r] = 0;
                u[r] = 0;
            }
    SFX(check)(P, G, active, x, u, ok);
    SFX(store)(G, F, kites, used, ok, x, xl, u);
}

/* The check alone, on all LANES lanes of a block's planes x and u, for the tests. */
void SFX(kites_check_block)(const struct SFX(params) *P, const struct SFX(geometry) *G, const real *x, const real *u,
                            uint8_t *ok)
{
    SFX(check)(P, G, LANES, x, u, ok);
}

#undef P_SCALAR
#undef P_VECTOR
#undef G_COUNT
#undef G_INDEX
#undef G_REAL
#undef P_SCALAR_OFF
#undef P_VECTOR_OFF
#undef G_OFF
#undef G_OFF_INDEX
#undef LINE
#undef NC
