"""The compiled calls that step a flock: the reference tier per kite, the fast tier in blocks.

    X, V: (K, 3, N)  positions (m) and velocities (m/s) of K kites of N points, one plane
                     per coordinate (structure of arrays, so that loops over points vectorize)
    XL: (K, 3, N)    the rounding left over from each position update (integrators._move)
    which: (W,) int64 the kites to advance in this call
    anchors: (K, P, 3) where each kite's P pinned points must be at the end of the call
    p: (model.N_PARAMS,) the call's params in the batch's dtype (model.pack_params)
    g: model.Geometry

One call steps W kites by n steps, with the whole step loop compiled: Python is touched once
per display frame, not once per step. In parallel over kites (numba ``prange``) when there
are several and more than one thread, on the calling thread otherwise (starting a parallel
region for one kite cost milliseconds on a loaded machine).

Pinned points are kinematic: at the start of a call each gets the constant velocity that
carries it to its anchor by the call's end, and zero acceleration (inverse mass 0), so every
integrator moves it along the same straight line; at the end it is snapped onto the anchor.
Both tiers do this, and both end a call with the blow-up check (``kite_ok``).
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from kite.forces import FAST, accelerations, spring_vector
from kite.integrators import (
    EULER,
    MIDPOINT,
    RK4,
    SYMPLECTIC_EULER,
    VERLET,
    WORKSPACE,
    project_planes,
    step_euler,
    step_implicit_euler,
    step_midpoint,
    step_rk4,
    step_symplectic_euler,
    step_verlet,
)
from kite.model import LANES, P_H, P_N_PLANES, P_SPEED, P_STRETCH


@njit(cache=True, nogil=True)
def kite_ok(x, v, g, p):
    """The kite is finite everywhere, no spring exceeds P_STRETCH rest lengths and no point
    moves faster than P_SPEED. Compiled without fastmath, which would let the compiler assume
    that NaN never occurs; inlined into the fast kernels, it keeps its own flags."""
    si, sj, rest = g.si, g.sj, g.rest
    stretch, speed = p[P_STRETCH], p[P_SPEED]
    speed2 = speed * speed
    for i in range(x.shape[1]):
        for d in range(3):
            if not (np.isfinite(x[d, i]) and np.isfinite(v[d, i])):
                return False
        if v[0, i] * v[0, i] + v[1, i] * v[1, i] + v[2, i] * v[2, i] > speed2:
            return False
    for s in range(si.shape[0]):
        dx, dy, dz = spring_vector(x, si[s], sj[s])
        lim = stretch * rest[s]
        if dx * dx + dy * dy + dz * dz > lim * lim:
            return False
    return True


@njit(**FAST)
def _steps(method, x, xl, v, n_steps, g, p, max_iter, cg):
    """``n_steps`` steps of integrator ``method`` (its record's ``code``, integrators.METHODS):
    the one place the compiled side turns a record into its step."""
    n = x.shape[1]
    nst = max(g.si.shape[0], g.tris.shape[0])
    ws = np.zeros((WORKSPACE, 3, n), x.dtype)
    f = np.zeros((3, nst), x.dtype)
    planes = p[P_N_PLANES] != 0  # velocity Verlet projects inside its step, the others after it
    h = p[P_H]
    # Each step is given its start from the call's (the waves' clock), summed in the batch's
    # dtype: s * h would be float64 for a float32 batch, and so would every wave's phase.
    t = h - h
    if method == EULER:
        for _ in range(n_steps):
            step_euler(x, xl, v, ws, f, g, p, t)
            t += h
            if planes:
                project_planes(x, v, g, p)
    elif method == SYMPLECTIC_EULER:
        for _ in range(n_steps):
            step_symplectic_euler(x, xl, v, ws, f, g, p, t)
            t += h
            if planes:
                project_planes(x, v, g, p)
    elif method == MIDPOINT:
        for _ in range(n_steps):
            step_midpoint(x, xl, v, ws, f, g, p, t)
            t += h
            if planes:
                project_planes(x, v, g, p)
    elif method == VERLET:
        accelerations(x, v, ws[0], f, g, p, t)  # the acceleration velocity Verlet carries
        for _ in range(n_steps):
            step_verlet(x, xl, v, ws, f, g, p, t)
            t += h
    elif method == RK4:
        for _ in range(n_steps):
            step_rk4(x, xl, v, ws, f, g, p, t)
            t += h
            if planes:
                project_planes(x, v, g, p)
    else:
        jac = np.zeros((3, 6, max(n, nst)), x.dtype)
        for _ in range(n_steps):
            iters = step_implicit_euler(x, xl, v, ws, f, g, p, jac, max_iter, t)
            t += h
            cg[0] += iters
            if iters >= max_iter:
                cg[1] += 1
            if planes:
                project_planes(x, v, g, p)


@njit(**FAST)
def _advance_kite(x, xl, v, anchors, method, n_steps, g, p, max_iter, cg):
    """One kite (x, xl, v: (3, N); anchors: (P, 3)) by ``n_steps`` steps of ``method``; True if
    the kite passes the blow-up check afterwards.

    cg: (2,) int64, incremented by the CG iterations and the solves that hit ``max_iter``.
    """
    pinned = g.pinned
    span = p[P_H] * n_steps
    for q in range(pinned.shape[0]):
        i = pinned[q]
        for d in range(3):
            v[d, i] = (anchors[q, d] - x[d, i]) / span
    _steps(method, x, xl, v, n_steps, g, p, max_iter, cg)
    for q in range(pinned.shape[0]):
        i = pinned[q]
        for d in range(3):
            x[d, i] = anchors[q, d]
            xl[d, i] = 0
            v[d, i] = 0
    return kite_ok(x, v, g, p)


@njit(parallel=True, **FAST)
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


@njit(**FAST)
def advance_serial(X, XL, V, which, method, n_steps, anchors, g, p, max_iter, cg, ok):
    """``advance`` on the calling thread: for one kite, where starting a parallel region costs
    more than the work (milliseconds on a loaded machine, against microseconds of stepping)."""
    for w in range(which.shape[0]):
        k = which[w]
        ok[w] = _advance_kite(X[k], XL[k], V[k], anchors[k], method, n_steps, g, p, max_iter, cg[k])


@njit(parallel=True, **FAST)
def advance_blocks(block_step, p, geometry, flock, work, which, n_steps, lane_flags, lane_kites, ok):
    """``advance`` for velocity Verlet in the fast tier: kite/native's C block step
    (``native.block_step``, its ctypes function for the flock's dtype), which gathers ``LANES``
    kites of ``which``, steps, checks and writes back one block, called for the blocks in
    parallel. p: the params (their array is ``struct params``); geometry: the address of
    ``struct geometry`` (model.BlockGeometry); flock: (4,) uint64, the addresses of X, XL, V
    and anchors; work: (B, 5) uint64, each block's five work planes (native.work_planes);
    lane_flags (B, LANES) uint8 and lane_kites (B, LANES) int64 scratch; ok[w] for which[w]."""
    n_which = which.shape[0]
    n_blocks = (n_which + LANES - 1) // LANES
    for t in prange(n_blocks):
        # The last block may be partial, and the C step does only the lanes it uses. The
        # threads get equal runs of t, the first ones the longer runs when they cannot be equal
        # (OpenMP's static schedule): last block first puts the short block in a longer run
        # (measured, 520 kites on 2 threads: 1.40 us a kite step in order, 1.17 last first).
        blk = n_blocks - 1 - t
        kites, flags = lane_kites[blk], lane_flags[blk]
        for b in range(LANES):
            kites[b] = which[min(blk * LANES + b, n_which - 1)]
        used = min(LANES, n_which - blk * LANES)
        block_step(
            p.ctypes.data, geometry, flock.ctypes.data, work[blk].ctypes.data, kites.ctypes.data, used, n_steps,
            flags.ctypes.data,
        )  # fmt: skip
        for b in range(used):
            ok[blk * LANES + b] = flags[b] != 0
