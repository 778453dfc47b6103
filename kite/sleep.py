"""When a kite has settled: the rule by which a flock (kite/flock.py) lets a kite sleep, and its
one compiled pass.

A kite has settled when none of its points has moved more than ``SETTLE_DISTANCE`` from where it
was ``SETTLE_S`` of sim time ago. Positions, not speeds: the velocity a kite at rest carries goes
nowhere (measured in float32: hanging in still air, 1 mm/s of round-off on average and 4 to 6
mm/s at its fastest point; lying on the floor, up to 17 mm/s, velocity Verlet's half kick h a / 2
that the floor takes back each step) while its points move 3 to 6 um in a second, and a tail
that still creeps towards its rest (the overdamped pendulum of a 20 1/s drag) moves
millimetres a second. 1 mm is the grid the frames
are sent on (kite/codec.py): a kite stopped within it of where it would be a second later looks
the same on every screen. What a creeping kite gives up by sleeping is its creep's remaining
travel, its speed (under 1 mm/s) times the creep's time constant (measured: 40 s for an iGrid
2002 tail sliding on the floor, so up to 4 cm; a tail hanging free settles in under 2 s).

The check is sampled: every ``CHECK_S`` of sim time (at the end of the step call that passes
it), each awake kite is compared with its reference positions; a kite that moved farther takes
its current positions as the new reference and starts its second again. Sampling every 0.1 s
costs a tenth of checking every frame, and no motion of a tail hides between samples: its drag
damps any oscillation at 20 1/s, so a tail that returns within 1 mm to the same place at ten
samples in a row is at rest.
"""

from __future__ import annotations

import math

from numba import njit

SETTLE_DISTANCE = 1e-3  # m: the frames' grid; a settled kite's points moved less in SETTLE_S
SETTLE_S = 1.0  # s of sim time
CHECK_S = 0.1  # s of sim time between two checks of a flock's awake kites


@njit(cache=True, nogil=True)
def still_for(X, reference, since, which, now, distance, out):
    """How long each kite ``which[w]`` has been still, in s of sim time, into ``out[w]``.

    X, reference: (K, 3, N) positions now and at the start of each kite's still time, m;
    since: (K,) sim time of that start, inf for a kite without a reference yet (woken, new).
    A kite with a point farther than ``distance`` from its reference (or without one) takes
    X as its reference and ``now`` as its start (still for 0 s). Walks each kite from its tail,
    which moves most, so a flying kite costs a few points and a copy. On the calling thread:
    the pass is microseconds a kite, less than starting a parallel region."""
    d2 = distance * distance
    n = X.shape[2]
    for w in range(which.shape[0]):
        k = which[w]
        x, r = X[k], reference[k]
        moved = not math.isfinite(since[k])
        i = n - 1
        while not moved and i >= 0:
            dx, dy, dz = x[0, i] - r[0, i], x[1, i] - r[1, i], x[2, i] - r[2, i]
            moved = float(dx) * dx + float(dy) * dy + float(dz) * dz > d2
            i -= 1
        if moved:
            r[:] = x
            since[k] = now
        out[w] = now - since[k]
