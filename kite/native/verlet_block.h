/* One block's velocity Verlet steps, for one precision: included by verlet_block.c once for
 * float and once for double, with `real`, the vector type V (W lanes of real) and its
 * operations defined. This is kernels._verlet_block and kernels._block_sweep, step for step;
 * see there (and ARCHITECTURE.md) for the method, the layout and why it sweeps points in
 * order.
 *
 * What differs from the numba kernel, and why it is faster (measured on this machine, float32,
 * 64 kites of 250 points: 0.9 against 1.7 us per kite step on one core):
 *  - The loops run over chunks of W lanes, chunk outermost: a chunk is W kites flown apart
 *    from the others, so point i's position and force stay in registers while its springs
 *    and triangles are summed, where numba reads and writes them once per spring.
 *  - float32 takes 1 / |d| from the AVX-512 estimate and one Newton step (relative error
 *    below 1e-8, under float32's rounding) instead of a square root and a division.
 */

static inline V SFX(rlen)(V l2)
{
#if FAST_RSQRT
    const V y = VRSQRT(l2);
    return VMUL(VMUL(VB(0.5), y), VFNMA(VMUL(l2, y), y, VB(3.0)));
#else
    return VDIV(VB(1.0), VSQRT(l2));
#endif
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
    const V wk = VB(wind_k);
    const V kick = mode == 0 ? hh : h; /* a call's first half kick; then the two halves in one */
    for (int64_t i = 0; i < n; i++) {
        const V xi0 = VL(AT(x, i, 0) + c), xi1 = VL(AT(x, i, 1) + c), xi2 = VL(AT(x, i, 2) + c);
        V a0 = VB(0.0), a1 = VB(0.0), a2 = VB(0.0); /* the force on i from here on, in registers */
        for (int64_t s = soff[i]; s < soff[i + 1]; s++) {
            const int64_t j = sj[s];
            real *aj0 = AT(an, j, 0) + c, *aj1 = AT(an, j, 1) + c, *aj2 = AT(an, j, 2) + c;
            const V dx = VSUB(VL(AT(x, j, 0) + c), xi0);
            const V dy = VSUB(VL(AT(x, j, 1) + c), xi1);
            const V dz = VSUB(VL(AT(x, j, 2) + c), xi2);
            /* k (|d| - rest) / |d| = k - k rest / |d| */
            const V fs = VFNMA(VB(ks[s] * rest[s]), SFX(rlen)(VFMA(dx, dx, VFMA(dy, dy, VMUL(dz, dz)))), VB(ks[s]));
            const V f0 = VMUL(fs, dx), f1 = VMUL(fs, dy), f2 = VMUL(fs, dz);
            a0 = VADD(a0, f0);
            a1 = VADD(a1, f1);
            a2 = VADD(a2, f2);
            VS(aj0, VSUB(VL(aj0), f0));
            VS(aj1, VSUB(VL(aj1), f1));
            VS(aj2, VSUB(VL(aj2), f2));
        }
        if (wind_k != 0) {
            for (int64_t t = toff[i]; t < toff[i + 1]; t++) {
                const int64_t corner[3] = {tris[3 * t], tris[3 * t + 1], tris[3 * t + 2]};
                const int64_t ia = corner[0], ib = corner[1], ic = corner[2];
                const V xa0 = VL(AT(x, ia, 0) + c), xa1 = VL(AT(x, ia, 1) + c), xa2 = VL(AT(x, ia, 2) + c);
                const V e0 = VSUB(VL(AT(x, ib, 0) + c), xa0), e1 = VSUB(VL(AT(x, ib, 1) + c), xa1),
                        e2 = VSUB(VL(AT(x, ib, 2) + c), xa2);
                const V g0 = VSUB(VL(AT(x, ic, 0) + c), xa0), g1 = VSUB(VL(AT(x, ic, 1) + c), xa1),
                        g2 = VSUB(VL(AT(x, ic, 2) + c), xa2);
                const V nx = VFNMA(e2, g1, VMUL(e1, g2)); /* (b - a) x (c - a): twice the area */
                const V ny = VFNMA(e0, g2, VMUL(e2, g0));
                const V nz = VFNMA(e1, g0, VMUL(e0, g1));
                const V rx = VFNMA(VADD(VADD(VL(AT(vp, ia, 0) + c), VL(AT(vp, ib, 0) + c)), VL(AT(vp, ic, 0) + c)), third, wx);
                const V ry = VFNMA(VADD(VADD(VL(AT(vp, ia, 1) + c), VL(AT(vp, ib, 1) + c)), VL(AT(vp, ic, 1) + c)), third, wy);
                const V rz = VFNMA(VADD(VADD(VL(AT(vp, ia, 2) + c), VL(AT(vp, ib, 2) + c)), VL(AT(vp, ic, 2) + c)), third, wz);
                const V nn2 = VFMA(nx, nx, VFMA(ny, ny, VMUL(nz, nz)));
                /* wk (n . r) / |n|, and no force from a triangle without area (as ``accelerations``) */
                const V sw = VKEEP_POSITIVE(nn2, VMUL(VMUL(wk, VFMA(nx, rx, VFMA(ny, ry, VMUL(nz, rz)))), SFX(rlen)(nn2)));
                const V f0 = VMUL(sw, nx), f1 = VMUL(sw, ny), f2 = VMUL(sw, nz);
                for (int q = 0; q < 3; q++) {
                    if (corner[q] == i) {
                        a0 = VADD(a0, f0);
                        a1 = VADD(a1, f1);
                        a2 = VADD(a2, f2);
                    } else {
                        real *q0 = AT(an, corner[q], 0) + c, *q1 = AT(an, corner[q], 1) + c,
                             *q2 = AT(an, corner[q], 2) + c;
                        VS(q0, VADD(VL(q0), f0));
                        VS(q1, VADD(VL(q1), f1));
                        VS(q2, VADD(VL(q2), f2));
                    }
                }
            }
        }
        /* No force on i is still to come: update it (``_block_sweep``'s last loop). */
        const V w = VB(inv_mass[i]);
        const V acc[3] = {a0, a1, a2};
        for (int d = 0; d < 3; d++) {
            real *xd = AT(x, i, d) + c, *xld = AT(xl, i, d) + c, *ud = AT(u, i, d) + c, *ad = AT(an, i, d) + c,
                 *vpd = AT(vp, i, d) + c;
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

/* ``_verlet_block``: n_steps verlet steps of one block, (n, 3, LANES) planes, u holding v on
 * entry and exit; n_steps + 1 sweeps, chunk by chunk. */
void SFX(kites_verlet_block)(int64_t n, real *x, real *xl, real *u, real *an, real *vp, int64_t n_steps,
                             const int64_t *soff, const int64_t *sj, const real *ks, const real *rest,
                             const int64_t *toff, const int64_t *tris, const real *mass, const real *inv_mass,
                             const real *p)
{
    for (int c = 0; c < LANES; c += W) {
        for (int64_t i = 0; i < n; i++)
            for (int d = 0; d < 3; d++) {
                const V v = VL(AT(u, i, d) + c);
                VS(AT(vp, i, d) + c, v);
                VS(AT(an, i, d) + c, VFNMA(VB(p[P_MU_D]), v, VB(mass[i] * p[P_G + d])));
            }
        SFX(sweep)(n, x, xl, u, an, vp, 0, soff, sj, ks, rest, toff, tris, mass, inv_mass, p, c);
        for (int64_t s = 0; s < n_steps - 1; s++)
            SFX(sweep)(n, x, xl, u, an, vp, 1, soff, sj, ks, rest, toff, tris, mass, inv_mass, p, c);
        SFX(sweep)(n, x, xl, u, an, vp, 2, soff, sj, ks, rest, toff, tris, mass, inv_mass, p, c);
    }
}
