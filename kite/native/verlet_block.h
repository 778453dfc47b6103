/* One block's velocity Verlet steps, for one precision: included by verlet_block.c once for
 * float and once for double, with `real`, the vector type V (W lanes of real) and its
 * operations defined. This is kernels._verlet_block and kernels._block_sweep, step for step;
 * see there (and ARCHITECTURE.md) for the method, the layout and why it sweeps points in
 * order.
 *
 * What differs from the numba kernel, and why it is faster:
 *  - The loops run over the lanes of one cache line of each row at a time (16 float32 or 8
 *    float64 lanes: NC vectors of W), that line outermost: those lanes are kites flown apart
 *    from the others, so point i's position and force stay in registers while its springs
 *    and triangles are summed, where numba reads and writes them once per spring. With
 *    256-bit vectors the NC = 2 vectors of a line are independent work for the out-of-order
 *    core (measured on a Zen 2: 10% faster than one vector a pass; four: slower).
 *  - A point's rows are one address plus constant displacements (ROW), which keeps the
 *    address arithmetic out of the inner loops (7% on that Zen 2).
 *  - float32 takes 1 / |d| from the hardware estimate and one Newton step instead of a square
 *    root and a division: AVX-512's has 14 bits (after the step, relative error below 1e-8),
 *    AVX2's 12 (1.8e-7 after the step, measured over 1e-4 to 1e3; float32 rounds to 6e-8).
 *  - The caller (native.work_planes) starts the five planes at different offsets modulo 4 KB:
 *    equal offsets make loads wait on stores to other planes (4K aliasing; 1.2x on Zen 2).
 *  - The gather from the flock, the check and the write-back are here too (kites_advance_block),
 *    one kite at a time, and a partly used block steps only the cache lines of lanes it uses.
 *    (Copying 16 kites' rows a line at a time was 2x slower: gcc gathers them.)
 */

/* Vectors of W lanes a pass: one 64-byte cache line of each row. */
#define NC (64 / (W * (int)sizeof(real)))

/* 2 / sqrt(l2): twice the inverse length, which saves the Newton step's multiplication by
 * 1/2 (the callers halve their constants instead; exact, as scaling by 2 is). */
static inline V SFX(rlen2)(V l2)
{
#if FAST_RSQRT
    const V y = VRSQRT(l2);
    return VMUL(y, VFNMA(VMUL(l2, y), y, VB(3.0)));
#else
    return VDIV(VB(2.0), VSQRT(l2));
#endif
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

static void SFX(sweep)(int64_t n, real *restrict x, real *restrict xl, real *restrict u, real *restrict an,
                       real *restrict vp, int mode, const int64_t *restrict soff, const int64_t *restrict sj,
                       const real *restrict ks, const real *restrict rest, const int64_t *restrict toff,
                       const int64_t *restrict tris, const real *restrict mass, const real *restrict inv_mass,
                       const real *restrict p, int c)
{
    const V h = VB(p[P_H]), hh = VB(p[P_HALF_H]), mu_d = VB(p[P_MU_D]), third = VB(p[P_THIRD]);
    const V wx = VB(p[P_WIND]), wy = VB(p[P_WIND + 1]), wz = VB(p[P_WIND + 2]);
    const real wind_k = p[P_WIND_K];
    const V wk_half = VB((real)0.5 * wind_k);
    const V kick = mode == 0 ? hh : h; /* a call's first half kick; then the two halves in one */
    /* Each plane from this pass's first lane on: point j's row d is ROW(plane, j) + d * LANES. */
    x += c, xl += c, u += c, an += c, vp += c;
#define ROW(a, j) ((a) + (j) * (3 * LANES))
#define LD(row, d) VL((row) + (d) * LANES)
    for (int64_t i = 0; i < n; i++) {
        const real *xi = ROW(x, i);
        V xi0[NC], xi1[NC], xi2[NC], a0[NC], a1[NC], a2[NC]; /* a: the force on i from here on */
        for (int k = 0; k < NC; k++) {
            xi0[k] = LD(xi + k * W, 0), xi1[k] = LD(xi + k * W, 1), xi2[k] = LD(xi + k * W, 2);
            a0[k] = VB(0.0), a1[k] = VB(0.0), a2[k] = VB(0.0);
        }
        for (int64_t s = soff[i]; s < soff[i + 1]; s++) {
            const real *xj = ROW(x, sj[s]);
            real *aj = ROW(an, sj[s]);
            /* k (|d| - rest) / |d| = k - (k rest / 2) (2 / |d|) */
            const V kr = VB((real)0.5 * (ks[s] * rest[s])), kk = VB(ks[s]);
            for (int k = 0; k < NC; k++) {
                const real *xo = xj + k * W;
                const V dx = VSUB(VL(xo), xi0[k]), dy = VSUB(LD(xo, 1), xi1[k]), dz = VSUB(LD(xo, 2), xi2[k]);
                const V fs = VFNMA(kr, SFX(rlen2)(VFMA(dx, dx, VFMA(dy, dy, VMUL(dz, dz)))), kk);
                const V f0 = VMUL(fs, dx), f1 = VMUL(fs, dy), f2 = VMUL(fs, dz);
                a0[k] = VADD(a0[k], f0);
                a1[k] = VADD(a1[k], f1);
                a2[k] = VADD(a2[k], f2);
                SFX(sub_row)(aj + k * W, f0, f1, f2);
            }
        }
        if (wind_k != 0) {
            for (int64_t t = toff[i]; t < toff[i + 1]; t++) {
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
                    const V e0 = VSUB(VL(xb_), xa0), e1 = VSUB(LD(xb_, 1), xa1), e2 = VSUB(LD(xb_, 2), xa2);
                    const V g0 = VSUB(VL(xc_), xa0), g1 = VSUB(LD(xc_, 1), xa1), g2 = VSUB(LD(xc_, 2), xa2);
                    const V nx = VFNMA(e2, g1, VMUL(e1, g2)); /* (b - a) x (c - a): twice the area */
                    const V ny = VFNMA(e0, g2, VMUL(e2, g0));
                    const V nz = VFNMA(e1, g0, VMUL(e0, g1));
                    const V rx = VFNMA(VADD(VADD(VL(va_), VL(vb_)), VL(vc_)), third, wx);
                    const V ry = VFNMA(VADD(VADD(LD(va_, 1), LD(vb_, 1)), LD(vc_, 1)), third, wy);
                    const V rz = VFNMA(VADD(VADD(LD(va_, 2), LD(vb_, 2)), LD(vc_, 2)), third, wz);
                    const V nn2 = VFMA(nx, nx, VFMA(ny, ny, VMUL(nz, nz)));
                    /* wk (n . r) / |n|, and no force from a triangle without area (as ``accelerations``) */
                    const V n_dot_r = VFMA(nx, rx, VFMA(ny, ry, VMUL(nz, rz)));
                    const V sw = VKEEP_POSITIVE(nn2, VMUL(VMUL(wk_half, n_dot_r), SFX(rlen2)(nn2)));
                    const V f0 = VMUL(sw, nx), f1 = VMUL(sw, ny), f2 = VMUL(sw, nz);
                    a0[k] = VADD(a0[k], f0);
                    a1[k] = VADD(a1[k], f1);
                    a2[k] = VADD(a2[k], f2);
                    SFX(add_row)(qa + o, f0, f1, f2);
                    SFX(add_row)(qb + o, f0, f1, f2);
                }
            }
        }
        /* No force on i is still to come: update it (``_block_sweep``'s last loop). */
        const V w = VB(inv_mass[i]);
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
                const V y = VFMA(h, u_new, VL(xld)); /* the compensated move of ``_move`` */
                const V moved = VADD(x_old, y);
                VS(xld, VSUB(y, VSUB(moved, x_old)));
                VS(xd, moved);
                VS(ad, VFNMA(mu_d, v_pred, VB(mass[i] * p[P_G + d])));
            }
        }
    }
#undef ROW
#undef LD
}

/* ``_verlet_block``: n_steps verlet steps of one block, (n, 3, LANES) planes, u holding v on
 * entry and exit; n_steps + 1 sweeps, a cache line of lanes at a time, of the first ``active``
 * lanes (a multiple of a line's). */
static void SFX(verlet_block)(int64_t n, int active, real *x, real *xl, real *u, real *an, real *vp, int64_t n_steps,
                             const int64_t *soff, const int64_t *sj, const real *ks, const real *rest,
                             const int64_t *toff, const int64_t *tris, const real *mass, const real *inv_mass,
                             const real *p)
{
    for (int c = 0; c < active; c += NC * W) {
        for (int64_t i = 0; i < n; i++)
            for (int d = 0; d < 3; d++)
                for (int k = c; k < c + NC * W; k += W) {
                    const V v = VL(AT(u, i, d) + k);
                    VS(AT(vp, i, d) + k, v);
                    VS(AT(an, i, d) + k, VFNMA(VB(p[P_MU_D]), v, VB(mass[i] * p[P_G + d])));
                }
        SFX(sweep)(n, x, xl, u, an, vp, 0, soff, sj, ks, rest, toff, tris, mass, inv_mass, p, c);
        for (int64_t s = 0; s < n_steps - 1; s++)
            SFX(sweep)(n, x, xl, u, an, vp, 1, soff, sj, ks, rest, toff, tris, mass, inv_mass, p, c);
        SFX(sweep)(n, x, xl, u, an, vp, 2, soff, sj, ks, rest, toff, tris, mass, inv_mass, p, c);
    }
}

/* Lanes a cache line of a row holds: a block steps its lanes a line at a time. */
#define LINE (64 / (int)sizeof(real))

/* ``_load_block`` with the lanes' kites given: the flock's X, XL, V, (K, 3, n) each, into the
 * block's planes x, xl, u in the kernel's point order (kernel point i is kite point perm[i]);
 * the pinned points (pk, in the kernel's order) get the velocity that carries them onto their
 * anchors, (K, P, 3), in the call (divided in double, as numba does: its span is float64). */
static void SFX(load)(int64_t n, int active, const real *X, const real *XL, const real *V, const int64_t *kites,
                      const int64_t *perm, int64_t n_pinned, const int64_t *pk, const real *anchors, real h,
                      int64_t n_steps, real *x, real *xl, real *u)
{
    for (int b = 0; b < active; b++)
        for (int d = 0; d < 3; d++) {
            const int64_t row = (kites[b] * 3 + d) * n;
            for (int64_t i = 0; i < n; i++) {
                const int64_t src = row + perm[i], r = (i * 3 + d) * LANES + b;
                x[r] = X[src];
                xl[r] = XL[src];
                u[r] = V[src];
            }
        }
    const double span = (double)h * (double)n_steps;
    for (int b = 0; b < active; b++)
        for (int64_t q = 0; q < n_pinned; q++)
            for (int d = 0; d < 3; d++) {
                const int64_t k = kites[b];
                const real gap = anchors[(k * n_pinned + q) * 3 + d] - X[(k * 3 + d) * n + perm[pk[q]]];
                u[(pk[q] * 3 + d) * LANES + b] = (real)((double)gap / span);
            }
}

/* ``_block_ok`` for the first ``active`` lanes: ok[b] = 1 if lane b is finite, no point is
 * faster than p[P_SPEED] and no spring longer than p[P_STRETCH] rest lengths, else 0.
 * Compiled without contraction, as numba compiles ``_block_ok`` (without fast math), so that
 * the same lanes pass. */
__attribute__((optimize("fp-contract=off"))) static void SFX(check)(int64_t n, int active, const real *x, const real *u,
                                                                     const int64_t *soff, const int64_t *sj,
                                                                     const real *rest, const real *p, uint8_t *ok)
{
    const real stretch = p[P_STRETCH], speed = p[P_SPEED];
    const real speed2 = speed * speed;
    for (int b = 0; b < LANES; b++)
        ok[b] = 1;
    for (int64_t i = 0; i < n; i++) {
        const real *xi = x + i * 3 * LANES, *vi = u + i * 3 * LANES;
        for (int b = 0; b < active; b++) {
            const real v0 = vi[b], v1 = vi[LANES + b], v2 = vi[2 * LANES + b];
            /* x - x is 0 for a finite x, NaN for an infinite or NaN one; NaN compares false */
            const int finite = (xi[b] - xi[b] == 0) & (xi[LANES + b] - xi[LANES + b] == 0) &
                               (xi[2 * LANES + b] - xi[2 * LANES + b] == 0);
            ok[b] &= finite & (v0 * v0 + v1 * v1 + v2 * v2 <= speed2);
        }
        for (int64_t s = soff[i]; s < soff[i + 1]; s++) {
            const real *xj = x + sj[s] * 3 * LANES;
            const real lim = stretch * rest[s];
            const real lim2 = lim * lim;
            for (int b = 0; b < active; b++) {
                const real dx = xj[b] - xi[b], dy = xj[LANES + b] - xi[LANES + b],
                           dz = xj[2 * LANES + b] - xi[2 * LANES + b];
                ok[b] &= dx * dx + dy * dy + dz * dz <= lim2;
            }
        }
    }
}

/* ``_store_block``'s write-back: lanes b < used whose ok[b] is set go back to kite kites[b]. */
static void SFX(store)(int64_t n, real *X, real *XL, real *V, const int64_t *kites, int64_t used, const uint8_t *ok,
                       const int64_t *perm, const real *x, const real *xl, const real *u)
{
    for (int b = 0; b < used; b++)
        for (int d = 0; ok[b] && d < 3; d++) {
            const int64_t row = (kites[b] * 3 + d) * n;
            for (int64_t i = 0; i < n; i++) {
                const int64_t dst = row + perm[i], r = (i * 3 + d) * LANES + b;
                X[dst] = x[r];
                XL[dst] = xl[r];
                V[dst] = u[r];
            }
        }
}

/* One block of ``kernels.advance_native_blocks``: its LANES kites (kites[b]; lanes from used
 * on repeat the last kite and are not written back) gathered from the flock, n_steps verlet
 * steps, the pinned points put onto their anchors, every lane checked (ok) and the lanes that
 * pass written back. What numba's ``_load_block``, ``_verlet_block`` and ``_store_block`` do. */
void SFX(kites_advance_block)(int64_t n, real *X, real *XL, real *V, const int64_t *kites, int64_t used,
                              const int64_t *perm, int64_t n_pinned, const int64_t *pk, const real *anchors,
                              int64_t n_steps, real *x, real *xl, real *u, real *an, real *vp,
                              const int64_t *soff, const int64_t *sj, const real *ks, const real *rest,
                              const int64_t *toff, const int64_t *tris, const real *mass, const real *inv_mass,
                              const real *p, uint8_t *ok)
{
    /* Only the cache lines of lanes that hold a kite to step: a block's last lanes may not. */
    const int active = (int)((used + LINE - 1) / LINE) * LINE;
    SFX(load)(n, active, X, XL, V, kites, perm, n_pinned, pk, anchors, p[P_H], n_steps, x, xl, u);
    SFX(verlet_block)(n, active, x, xl, u, an, vp, n_steps, soff, sj, ks, rest, toff, tris, mass, inv_mass, p);
    for (int b = 0; b < used; b++)
        for (int64_t q = 0; q < n_pinned; q++)
            for (int d = 0; d < 3; d++) {
                const int64_t r = (pk[q] * 3 + d) * LANES + b;
                x[r] = anchors[(kites[b] * n_pinned + q) * 3 + d];
                xl[r] = 0;
                u[r] = 0;
            }
    SFX(check)(n, active, x, u, soff, sj, rest, p, ok);
    SFX(store)(n, X, XL, V, kites, used, ok, perm, x, xl, u);
}

/* The check alone, on all LANES lanes of a block's planes, for tests against ``_block_ok``. */
void SFX(kites_check_block)(int64_t n, const real *x, const real *u, const int64_t *soff, const int64_t *sj,
                            const real *rest, const real *p, uint8_t *ok)
{
    SFX(check)(n, LANES, x, u, soff, sj, rest, p, ok);
}
#undef LINE
#undef NC
