"""Kites that touch: contacts between kites, and of a kite with itself, at a thickness.

A kite is a coarse sheet (the default 5 x 50 tail has cells of 15 x 19 cm) and its thickness
(``KiteSpec.thickness``, 1 cm) is a tenth of that, so points alone cannot keep two sheets apart
(particle-particle contacts, Mueller's "Ten Minute Physics" cloth, need points closer than the
thickness): a contact here is a **point against a triangle** of another kite, or of its own kite
beyond the point's grid neighbourhood (``NEIGHBOURHOOD``, 2: the bend springs' span), and an
**edge of a kite's rim against an edge** of another kite (or of its own, beyond the neighbourhood):
two sheets can pass through each other with no point through a face, one's rim through the
other's rim, as a tail swung over a neighbour's head does.

    sets = [Bodies.of_flock(flock) for flock in flocks]
    contacts = Contacts(sets, frame_s)         # once a frame: the broad phase over every pair of sets
    if contacts.select(h):                     # every SELECT_EVERY steps: the candidates in reach
        flock.step(1); contacts.resolve(h)     # then after every step: the narrow phase

sim.fleet.Fleet.step drives it. The method (measured against the alternatives in
docs/bench/notes.md, "Collisions"):

- **Broad phase, once a frame** (Mueller's: built once, reused across the frame's steps). Each
  strip's travel in the frame (two columns of a kite, ``Edges``' strips) is bounded by its top
  speed relative to the sets' mean velocity (``SPEED_ROOM`` times it plus ``SPEED_FLOOR``; a tail's
  head moves with the crowd, its tip whips). Kites whose grown boxes meet go on; of each such pair,
  the strips whose grown boxes meet the other kite's box; of those, the pairs of strips whose boxes
  meet; and of each of those, every point and rim edge of one strip against every triangle of the
  other. Contacts are few and local, so this looks at tens of pairs where they are and none
  elsewhere: the hashed grid of every triangle grown by each kite's fastest point, this module's
  first broad phase, cost 2.3 to 9 times as much on the same frames (docs/bench/notes.md,
  "Collisions"). A kite that nowhere turns back on itself by more than ``FOLD_DEG`` is not looked
  at against itself. Each candidate keeps the side of its triangle the point is on; each rim
  edge's, the sign of its triple product with the edge (``edge_side``).
- **Narrow phase, by velocity, after every step while candidates are in reach**: for the
  triangle's closest point (Ericson's regions), a pair may close by its gap over the next step
  and no more, and inside the thickness it parts at ``RECOVER`` of the depth a step, by an
  impulse shared between the point and the triangle's corners by inverse mass (0 pinned) and
  barycentric weight, with Coulomb friction (``FRICTION``) on the sliding part. A point that went
  through a face since the last pick is known by its side and sent back. Velocities and not
  positions: a projection of 1 cm on a 1 g point held by 1000 N/m springs is a 10 m/s kick. Every
  step and not a few times a frame: the stiff springs undo a contact between two looks. Nothing
  is added to the forces, so ``dt = "auto"`` is unchanged.
- **Edges, the same way** (``resolve_edges``): where a rim edge's and an edge's closest points lie
  inside both (at an end, a point's contact has it), along the normal of both on the side they
  were on; a pair whose triple product changed sign through each other (``_edges_crossed``) is
  sent back, one that went round an end takes its new side. Only rims: for two sheets to pass
  through each other, a rim must go through the other first (or a point through a face); two
  interior edges crossing (two folds' ridges) are not contacts.

Kites of other workers (sim.contacts) come as received, carried on by their velocities
(``carry``), and are never moved here (``Bodies.movable`` False). In ``async`` the same kernels
touch them one-sided (inverse mass 0). In ``sync`` (``Bodies.shared``) both workers start the
frame from the same states but neither knows how the other's kites move in it: two computations
of one contact part within a frame, and a pair that starts a frame crossed stays so (two fleets
in lockstep, each touching the other's kites both ways, penetrated in 46 % of frames of the
crowd). So each pair in reach gets a plane between its two sides at the frame's start, that both
workers compute alike (``resolve_halves``, ``_plane``): shared by the sides' masses, moving along
its normal as little as it can, and each worker keeps its own side behind it by its share of
the thickness. One plane, two sides: they cannot cross however the other's kites move (the same
lockstep: 0 frames penetrating; docs/bench/notes.md, "Sync by planes").

Everything is float64 inside the kernels, whatever the flocks' dtype.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass

import numpy as np
from numba import njit

COLLISION_MODES = ("off", "async", "sync")  # between workers: none, one-sided on what arrived, in lockstep
FRICTION = 0.3  # Coulomb's coefficient between two kites' sheets
RECOVER = 0.5  # the share of a depth inside the thickness a pair parts by over the next interval
HOLD = 0.7  # a pair pressed closer than this share of the thickness is put back to it (positions, a few mm)
ITERATIONS = 1  # Gauss-Seidel sweeps over the candidates in each narrow phase
# A kite's speed in a frame: at most SPEED_ROOM times its speed at the start, plus SPEED_FLOOR (m/s).
SPEED_ROOM, SPEED_FLOOR = 1.5, 0.3
SELECT_EVERY = 8  # narrow phases between two picks of the candidates in reach
MAX_PASSES = 64  # narrow phases a frame at most
FOLD_DEG = 120.0  # a kite turning back on itself by more than this may touch itself (kite_folds)
FOLD_COS = math.cos(math.radians(FOLD_DEG))
# m/s a pair in lockstep parts at, at most, once past its plane: one side alone pushes the other's
# share too, and its points near a pinned one swing by many times the push (resolve_halves)
PART_MAX = 1.0
# A side whose share of a lockstep pair's plane is under SHARE_MIN (its point near a pinned one)
# gives the whole gap and thickness to the other (measured in the crowd: better than keeping it at
# SHARE_MIN, or keeping it from crossing the plane); a contact point whose weighted inverse mass is
# under LEVER_MIN of its lightest point's is not pushed on that side (its free points would swing
# round the pinned one by many times the push).
SHARE_MIN, LEVER_MIN = 0.25, 0.25
# A lockstep pair pressed closer than its share of the thickness is put back to all of it: its
# other side cannot be pushed from here (0.7 of it, as within a worker, left a tail draped over a
# neighbour's head 3 mm from its pinned point, the springs pulling it back each step)
HOLD_HALVES = 1.0
SWEEPS_HALVES = 3  # Gauss-Seidel sweeps over the lockstep pairs each narrow phase
NEIGHBOURHOOD = 2  # a point never touches its own kite's triangles within this grid distance (the bend springs' span)
_TOUCHED = 1


@dataclass(frozen=True)
class Collisions:
    """A scene's ``[collisions]``: ``mode`` between workers (COLLISION_MODES), and whether the kites of
    one worker touch (``within``)."""

    mode: str = "off"
    within: bool = True


@dataclass
class Bodies:
    """K kites of one topology in the kernels' layout: x, v (K, 3, N) (a flock's own arrays or a
    copy of another worker's), each point's inverse mass (N,) (0 where pinned), the triangles
    (M, 3), each point's (row, col) (N, 2), the thickness, m, and whether contacts move them."""

    x: np.ndarray
    v: np.ndarray
    inv_mass: np.ndarray
    triangles: np.ndarray
    grid: np.ndarray
    thickness: float
    movable: bool = True
    owner: int = 0  # whose: 0 this worker's, from 1 other workers' (Contacts)
    flock: object = None  # the Flock they belong to, to wake the kites a contact moves
    # Another worker's in lockstep (sync): both workers start the frame from these states, and a
    # contact with them keeps to the pair's plane (resolve_halves).
    shared: bool = False

    @property
    def edges(self) -> Edges:
        """Its topology's edges (edge_tables)."""
        return edge_tables(self.triangles, self.grid)

    @classmethod
    def of_flock(cls, flock, owner: int = 0) -> Bodies:
        topo = flock.topology
        return cls(flock._x, flock._v, grid_inverse_mass(topo), topo.triangles, grid_of(topo.rows, topo.cols),
                   flock.spec.thickness, True, owner, flock)  # fmt: skip


_GRIDS: dict[tuple[int, int], np.ndarray] = {}


def grid_of(rows: int, cols: int) -> np.ndarray:
    """(N, 2) int32: each point's (row, col); cached per shape."""
    g = _GRIDS.get((rows, cols))
    if g is None:
        r, c = np.meshgrid(np.arange(rows), np.arange(cols), indexing="ij")
        g = _GRIDS[(rows, cols)] = np.stack([r.ravel(), c.ravel()], 1).astype(np.int32)
    return g


@dataclass(frozen=True)
class Edges:
    """A topology's edges: ``ends`` (E, 2) int64 the points of each, ``of_triangle`` (M, 3) int64 each
    triangle's three, ``boundary`` (B,) int64 the ones on the sheet's rim (along its first or last row
    or column): an edge-edge contact is a rim edge against any edge of another kite (two sheets that
    pass through each other with no point through a face: one's rim goes through the other's).

    And its strips, for the broad phase (find_candidates): strip s is the cells between columns s and
    s + 1 (S = cols - 1 of them). Each lists, as (S + 1,) starts into its items: its points
    (``strip_points``: column s, and the last column in the last strip: every point once), its
    triangles (``strip_triangles``: those whose lowest column is s) and its rim edges (``strip_rim``:
    those whose lowest end's column is s, the last column's in the last strip). And each point's,
    triangle's and edge's strip (``point_strip`` (N,), ``triangle_strip`` (M,), ``edge_strip`` (E,)):
    the one whose columns hold all its points, whose speed (Contacts) bounds theirs."""

    ends: np.ndarray
    of_triangle: np.ndarray
    boundary: np.ndarray
    strip_points: tuple[np.ndarray, np.ndarray]
    strip_triangles: tuple[np.ndarray, np.ndarray]
    strip_rim: tuple[np.ndarray, np.ndarray]
    point_strip: np.ndarray
    triangle_strip: np.ndarray
    edge_strip: np.ndarray


def _lists(strip_of: np.ndarray, n_strips: int) -> tuple[np.ndarray, np.ndarray]:
    """(starts (S + 1,), items): the ids of each strip in ``strip_of`` (one strip per id), in order."""
    items = np.argsort(strip_of, kind="stable").astype(np.int64)
    starts = np.searchsorted(strip_of[items], np.arange(n_strips + 1)).astype(np.int64)
    return starts, items


_EDGES: dict[bytes, Edges] = {}
NO_EDGES = np.zeros(0, np.int64)


def edge_tables(triangles: np.ndarray, grid: np.ndarray) -> Edges:
    """The Edges of the triangles (M, 3) over the grid (N, 2) of each point's (row, col); cached."""
    key = triangles.tobytes() + grid.tobytes()
    found = _EDGES.get(key)
    if found is not None:
        return found
    index: dict[tuple[int, int], int] = {}
    of_triangle = np.empty((len(triangles), 3), np.int64)
    for t, (a, b, c) in enumerate(triangles.tolist()):
        for k, (i, j) in enumerate(((a, b), (b, c), (c, a))):
            of_triangle[t, k] = index.setdefault((min(i, j), max(i, j)), len(index))
    ends = np.array(list(index), np.int64).reshape(-1, 2)
    rows, cols = int(grid[:, 0].max()) + 1, int(grid[:, 1].max()) + 1
    r, c = grid[ends, 0], grid[ends, 1]
    along = (r[:, 0] == r[:, 1]) & np.isin(r[:, 0], (0, rows - 1))  # on the first or last row
    across = (c[:, 0] == c[:, 1]) & np.isin(c[:, 0], (0, cols - 1))  # on the first or last column
    rim = np.flatnonzero(along | across).astype(np.int64)
    n_strips = max(cols - 1, 1)
    strip = np.minimum(grid[:, 1].astype(np.int64), n_strips - 1)  # a point's: its column's, the last's the one before
    of_triangles, of_edges = strip[triangles].min(axis=1), strip[ends].min(axis=1)
    by_rim = _lists(of_edges[rim], n_strips)
    found = _EDGES[key] = Edges(ends, of_triangle, rim, _lists(strip, n_strips), _lists(of_triangles, n_strips),
                                (by_rim[0], rim[by_rim[1]]), strip, of_triangles, of_edges)  # fmt: skip
    return found


def grid_inverse_mass(topo) -> np.ndarray:
    """(N,) float64: 1 / mass, 0 for pinned points (the topology's own array)."""
    return np.ascontiguousarray(topo.inv_mass, np.float64)


# -- the kernels ---------------------------------------------------------------------------


@njit(cache=True, nogil=True)
def kite_boxes(x, out):
    """out (K, 6): each kite's box, min x y z then max x y z, m."""
    for k in range(x.shape[0]):
        for d in range(3):
            lo = hi = x[k, d, 0]
            for i in range(1, x.shape[2]):
                value = x[k, d, i]
                lo = min(lo, value)
                hi = max(hi, value)
            out[k, d] = lo
            out[k, 3 + d] = hi


@njit(cache=True, nogil=True)
def _overlaps(box, lo, hi, grow):
    return not (box[0] - grow > hi[0] or box[1] - grow > hi[1] or box[2] - grow > hi[2]
                or box[3] + grow < lo[0] or box[4] + grow < lo[1] or box[5] + grow < lo[2])  # fmt: skip


@njit(cache=True, nogil=True)
def strip_speeds(v, c, grid, out):
    """out (K, S): each strip's fastest point's speed (the points of columns s and s + 1) relative to
    the velocity c (3,), m/s: two points' speeds relative to one velocity bound how fast they close.
    A tail's strips differ: the head's move with the crowd, the tip's whip."""
    n_strips = out.shape[1]
    for k in range(v.shape[0]):
        for st in range(n_strips):
            out[k, st] = 0.0
        for i in range(v.shape[2]):
            dx, dy, dz = v[k, 0, i] - c[0], v[k, 1, i] - c[1], v[k, 2, i] - c[2]
            top = dx * dx + dy * dy + dz * dz
            col = np.int64(grid[i, 1])
            for st in range(max(col - 1, 0), min(col, n_strips - 1) + 1):
                out[k, st] = max(out[k, st], top)
        for st in range(n_strips):
            out[k, st] = math.sqrt(out[k, st])


@njit(cache=True, nogil=True)
def kite_folds(x, rows, cols, out):
    """out (K,) True where a kite may touch itself: somewhere it turns back on itself, two of its
    grid's steps along its length (between column centres) or across its width (within a column)
    more than FOLD_DEG apart. To touch itself beyond its neighbourhood a sheet must face itself:
    two parts of it nearly opposite (a hairpin, a U, a loop); one that turns less everywhere is
    not looked at against itself by the broad phase (a tail curling in a turning wind turns by
    90 degrees and more without coming near itself)."""
    tan = np.zeros((cols - 1, 3))
    for k in range(x.shape[0]):
        folded = False
        for c in range(cols - 1):
            norm = 0.0
            for d in range(3):
                acc = 0.0
                for r in range(rows):
                    acc += x[k, d, r * cols + c + 1] - x[k, d, r * cols + c]
                tan[c, d] = acc
                norm += acc * acc
            norm = math.sqrt(norm)
            for d in range(3):
                tan[c, d] = tan[c, d] / norm if norm > 0.0 else 0.0
        for c in range(cols - 1):
            for c2 in range(c + 1, cols - 1):
                if tan[c, 0] * tan[c2, 0] + tan[c, 1] * tan[c2, 1] + tan[c, 2] * tan[c2, 2] < FOLD_COS:
                    folded = True
                    break
            if folded:
                break
        if not folded and rows > 2:
            for c in range(cols):
                for r in range(rows - 1):
                    i, j = r * cols + c, (r + 1) * cols + c
                    ax, ay, az = x[k, 0, j] - x[k, 0, i], x[k, 1, j] - x[k, 1, i], x[k, 2, j] - x[k, 2, i]
                    for r2 in range(r + 1, rows - 1):
                        i2, j2 = r2 * cols + c, (r2 + 1) * cols + c
                        bx, by, bz = x[k, 0, j2] - x[k, 0, i2], x[k, 1, j2] - x[k, 1, i2], x[k, 2, j2] - x[k, 2, i2]
                        norms = math.sqrt((ax * ax + ay * ay + az * az) * (bx * bx + by * by + bz * bz))
                        if ax * bx + ay * by + az * bz < FOLD_COS * norms:
                            folded = True
        out[k] = folded


@njit(cache=True, nogil=True)
def _strip_boxes(x, grid, grow, boxes):
    """boxes (K, S, 6): each kite's strips (the points of columns s and s + 1; S = cols - 1),
    each grown by its grow[k, s]."""
    n_strips = boxes.shape[1]
    for k in range(x.shape[0]):
        for st in range(n_strips):
            for d in range(3):
                boxes[k, st, d] = np.inf
                boxes[k, st, 3 + d] = -np.inf
        for i in range(x.shape[2]):
            c = np.int64(grid[i, 1])
            for st in range(max(c - 1, 0), min(c, n_strips - 1) + 1):
                for d in range(3):
                    boxes[k, st, d] = min(boxes[k, st, d], x[k, d, i])
                    boxes[k, st, 3 + d] = max(boxes[k, st, 3 + d], x[k, d, i])
        for st in range(n_strips):
            g = grow[k, st]
            for d in range(3):
                boxes[k, st, d] -= g
                boxes[k, st, 3 + d] += g


@njit(cache=True, nogil=True, inline="always")
def _neighbours(grid, i, j):
    """Whether points i and j of one kite are within NEIGHBOURHOOD of each other on its grid."""
    return abs(grid[i, 0] - grid[j, 0]) <= NEIGHBOURHOOD and abs(grid[i, 1] - grid[j, 1]) <= NEIGHBOURHOOD


@njit(cache=True, nogil=True, inline="always")
def _segment_meets(x, a, i, j, lox, loy, loz, hix, hiy, hiz):
    """Whether the box of kite a's segment from point i to j meets the box lo..hi."""
    return not (lox > max(x[a, 0, i], x[a, 0, j]) or hix < min(x[a, 0, i], x[a, 0, j])
                or loy > max(x[a, 1, i], x[a, 1, j]) or hiy < min(x[a, 1, i], x[a, 1, j])
                or loz > max(x[a, 2, i], x[a, 2, j]) or hiz < min(x[a, 2, i], x[a, 2, j]))  # fmt: skip


@njit(cache=True, nogil=True, inline="always")
def _near_box(lox, loy, loz, hix, hiy, hiz, xt, a, i0, i1, i2, reach):
    """Whether the box lo..hi meets the box of kite a's points i0, i1, i2 grown by ``reach``: nothing
    farther apart than that is within it, and this is a dozen comparisons where a closest point is
    a few dozen operations (the select kernels' first test)."""
    return not (lox - reach > max(xt[a, 0, i0], xt[a, 0, i1], xt[a, 0, i2])
                or hix + reach < min(xt[a, 0, i0], xt[a, 0, i1], xt[a, 0, i2])
                or loy - reach > max(xt[a, 1, i0], xt[a, 1, i1], xt[a, 1, i2])
                or hiy + reach < min(xt[a, 1, i0], xt[a, 1, i1], xt[a, 1, i2])
                or loz - reach > max(xt[a, 2, i0], xt[a, 2, i1], xt[a, 2, i2])
                or hiz + reach < min(xt[a, 2, i0], xt[a, 2, i1], xt[a, 2, i2]))  # fmt: skip


@njit(cache=True, nogil=True, inline="always")
def _box_reaches(b, lox, loy, loz, hix, hiy, hiz, grow):
    """Whether box b (min x y z, max x y z) meets the box lo..hi grown by ``grow``."""
    return not (b[0] > hix + grow or lox - grow > b[3] or b[1] > hiy + grow or loy - grow > b[4]
                or b[2] > hiz + grow or loz - grow > b[5])  # fmt: skip


@njit(cache=True, nogil=True, inline="always")
def _boxes_meet(p, q):
    """Whether boxes p and q (min x y z, max x y z) meet."""
    return _box_reaches(p, q[0], q[1], q[2], q[3], q[4], q[5], 0.0)


@njit(cache=True, nogil=True)
def _strips_near(strips, box, grow, out):
    """out[:n] = the strips (S, 6) whose boxes meet ``box`` grown by ``grow``; returns n."""
    n = 0
    for s in range(strips.shape[0]):
        if _box_reaches(strips[s], box[0], box[1], box[2], box[3], box[4], box[5], grow):
            out[n] = s
            n += 1
    return n


@njit(cache=True, nogil=True)
def find_candidates(xp, boxes_p, grid_p, grow_p, points_of, rim_of, edges_p, xt, boxes_t, tris, grid_t, grow_t,
                    triangles_of, tri_edges, edges_t, same, folded, out, out_e):  # fmt: skip
    """The broad phase between a set of points (xp: (Kp, 3, Np)) and a set of triangles (xt:
    (Kt, 3, Nt), tris (M, 3)), the same set when ``same`` (then a kite's points skip its own
    triangles within NEIGHBOURHOOD of them). A candidate is a point of kite kp inside a triangle's
    box (of kite a) grown by grow_p[kp, s] + grow_t[a, t] (each strip's travel in the frame, the
    triangles' with the thickness: (K, S), s the point's strip, t the triangle's); out (C, 5) int64
    rows (point kite, point, triangle kite, triangle, side), side +1 or -1 the side of the
    triangle's plane the point is on now. The same for the rims' edges (edges_p (E, 2), the points'
    kites' edges) against the triangles' kites' edges (edges_t, each triangle's in tri_edges
    (M, 3)), an edge near a rim edge through either of its triangles (grown by that triangle's
    strip's growth): out_e rows (kite, rim edge, kite, edge, side), side the sign of the two
    edges' triple product (edge_side). Returns the numbers found
    (points, edges); where one is more than its out's rows, only those that fit were written: call
    again with a larger out.

    By strips (Edges: points_of, rim_of the points' topology's strips' points and rim edges,
    triangles_of the triangles' topology's strips' triangles, each (starts, items)): the kites
    whose grown boxes meet; of each such pair, the strips whose grown boxes meet the other kite's;
    of those, the pairs of strips whose boxes meet; and of each such pair, every point and rim
    edge of the one against every triangle of the other. Contacts are few and local (a crowd of 64
    kites has hundreds of candidates in thousands of points), and a strip's points against a
    strip's triangles are tens of box tests. With ``same``, a kite not ``folded`` (K,) is not looked
    at against itself, and a folded one's strips within NEIGHBOURHOOD + 1 of each other are not."""
    kp_n, kt_n = xp.shape[0], xt.shape[0]
    pt_start, pt_items = points_of
    rm_start, rm_items = rim_of
    tr_start, tr_items = triangles_of
    sp_n, st_n = pt_start.shape[0] - 1, tr_start.shape[0] - 1
    if kp_n == 0 or kt_n == 0 or tris.shape[0] == 0 or sp_n < 1 or st_n < 1:
        return 0, 0
    bp = np.empty((kp_n, sp_n, 6))
    _strip_boxes(xp, grid_p, grow_p, bp)
    bt = np.empty((kt_n, st_n, 6))
    _strip_boxes(xt, grid_t, grow_t, bt)
    top_p, top_t = np.empty(kp_n), np.empty(kt_n)  # each kite's most grown strip: its box's growth
    for k in range(kp_n):
        top_p[k] = grow_p[k].max()
    for k in range(kt_n):
        top_t[k] = grow_t[k].max()
    near_p = np.empty(sp_n, np.int64)  # the points' kite's strips near the other kite
    near_t = np.empty(st_n, np.int64)
    hot = np.empty(st_n, np.int64)  # the other kite's strips whose boxes meet one strip's
    key_t, sorted_key, sorted_t = np.empty(st_n), np.empty(st_n), np.empty(st_n, np.int64)
    n_edges_t = edges_t.shape[0]
    seen_e = np.full(kt_n * n_edges_t, -1, np.int64)  # the last rim edge that took each edge (via another triangle)
    rows, rows_e = out.shape[0], out_e.shape[0]
    found = found_e = 0
    for kp in range(kp_n):
        for a in range(kt_n):
            own = same and a == kp
            if own and not folded[kp]:
                continue
            if not _overlaps(boxes_t[a], boxes_p[kp, :3], boxes_p[kp, 3:], top_t[a] + top_p[kp]):
                continue
            n_p = _strips_near(bp[kp], boxes_t[a], top_t[a], near_p)
            if n_p == 0:
                continue
            n_t = _strips_near(bt[a], boxes_p[kp], top_p[kp], near_t)
            # the other kite's near strips in order along the axis its box is longest on: each strip
            # of this one looks at the run of them that can reach it (a tail's strips are in a row)
            axis = np.int64(np.argmax(boxes_t[a, 3:] - boxes_t[a, :3]))
            reach = 0.0
            for qt in range(n_t):
                t = near_t[qt]
                key_t[qt] = bt[a, t, axis]
                reach = max(reach, bt[a, t, 3 + axis] - bt[a, t, axis])
            order = np.argsort(key_t[:n_t])
            for qt in range(n_t):
                sorted_t[qt] = near_t[order[qt]]
                sorted_key[qt] = key_t[order[qt]]
            for qs in range(n_p):
                s = near_p[qs]
                box_s = bp[kp, s]
                gp = grow_p[kp, s]
                n_hot = 0
                w = np.int64(np.searchsorted(sorted_key[:n_t], box_s[axis] - reach))
                while w < n_t and sorted_key[w] <= box_s[3 + axis]:
                    t = sorted_t[w]
                    w += 1
                    if own and abs(s - t) <= NEIGHBOURHOOD + 1:
                        continue
                    if _boxes_meet(box_s, bt[a, t]):
                        hot[n_hot] = t
                        n_hot += 1
                if n_hot == 0:
                    continue
                # the strip's points against the hot strips' triangles
                for qi in range(pt_start[s], pt_start[s + 1]):
                    i = pt_items[qi]
                    px, py, pz = xp[kp, 0, i], xp[kp, 1, i], xp[kp, 2, i]
                    r, c = grid_p[i, 0], grid_p[i, 1]
                    for h in range(n_hot):
                        t = hot[h]
                        # the strip's box (grown by its growth) against the point grown by its own, first
                        if not _box_reaches(bt[a, t], px, py, pz, px, py, pz, gp):
                            continue
                        g = gp + grow_t[a, t]
                        for qq in range(tr_start[t], tr_start[t + 1]):
                            tri = tr_items[qq]
                            i0, i1, i2 = tris[tri, 0], tris[tri, 1], tris[tri, 2]
                            if not _near_box(px, py, pz, px, py, pz, xt, a, i0, i1, i2, g):
                                continue
                            ax, ay, az = xt[a, 0, i0], xt[a, 1, i0], xt[a, 2, i0]
                            bx, by, bz = xt[a, 0, i1], xt[a, 1, i1], xt[a, 2, i1]
                            cx, cy, cz = xt[a, 0, i2], xt[a, 1, i2], xt[a, 2, i2]
                            if own:
                                near = False
                                for j in (i0, i1, i2):
                                    near = near or (abs(grid_t[j, 0] - r) <= NEIGHBOURHOOD
                                                    and abs(grid_t[j, 1] - c) <= NEIGHBOURHOOD)  # fmt: skip
                                if near:
                                    continue
                            ux, uy, uz = bx - ax, by - ay, bz - az
                            wx, wy, wz = cx - ax, cy - ay, cz - az
                            nx, ny, nz = uy * wz - uz * wy, uz * wx - ux * wz, ux * wy - uy * wx
                            if found < rows:
                                out[found, 0] = kp
                                out[found, 1] = i
                                out[found, 2] = a
                                out[found, 3] = tri
                                out[found, 4] = 1 if (px - ax) * nx + (py - ay) * ny + (pz - az) * nz >= 0 else -1
                            found += 1
                # the strip's rim edges against the hot strips' triangles' edges, each edge once
                for qe in range(rm_start[s], rm_start[s + 1]):
                    eid = rm_items[qe]
                    me = kp * edges_p.shape[0] + eid
                    j0, j1 = edges_p[eid, 0], edges_p[eid, 1]
                    lox, hix = min(xp[kp, 0, j0], xp[kp, 0, j1]), max(xp[kp, 0, j0], xp[kp, 0, j1])
                    loy, hiy = min(xp[kp, 1, j0], xp[kp, 1, j1]), max(xp[kp, 1, j0], xp[kp, 1, j1])
                    loz, hiz = min(xp[kp, 2, j0], xp[kp, 2, j1]), max(xp[kp, 2, j0], xp[kp, 2, j1])
                    for h in range(n_hot):
                        t = hot[h]
                        if not _box_reaches(bt[a, t], lox, loy, loz, hix, hiy, hiz, gp):  # as the points
                            continue
                        g = gp + grow_t[a, t]
                        for qq in range(tr_start[t], tr_start[t + 1]):
                            tri = tr_items[qq]
                            if not _near_box(lox, loy, loz, hix, hiy, hiz, xt, a, tris[tri, 0], tris[tri, 1],
                                             tris[tri, 2], g):  # fmt: skip
                                continue
                            for k in range(3):
                                f = tri_edges[tri, k]
                                if seen_e[a * n_edges_t + f] == me:  # found through its other triangle
                                    continue
                                q0, q1 = edges_t[f, 0], edges_t[f, 1]
                                if own and (_neighbours(grid_p, j0, q0) or _neighbours(grid_p, j0, q1)
                                            or _neighbours(grid_p, j1, q0) or _neighbours(grid_p, j1, q1)):  # fmt: skip
                                    continue
                                if not _segment_meets(xt, a, q0, q1, lox - g, loy - g, loz - g, hix + g, hiy + g,
                                                      hiz + g):  # fmt: skip
                                    continue  # (its other triangle, of another strip, may grow it more)
                                seen_e[a * n_edges_t + f] = me
                                if found_e < rows_e:
                                    out_e[found_e, 0] = kp
                                    out_e[found_e, 1] = eid
                                    out_e[found_e, 2] = a
                                    out_e[found_e, 3] = f
                                    out_e[found_e, 4] = 1 if edge_side(xp, xt, kp, j0, j1, a, q0, q1) >= 0.0 else -1
                                found_e += 1
    return found, found_e


@njit(cache=True, nogil=True)
def _closest(px, py, pz, ax, ay, az, bx, by, bz, cx, cy, cz):
    """The closest point of triangle abc to p as barycentric weights (u, v, w) of a, b, c, and
    whether it is inside the face (not on an edge or corner): Ericson, Real-Time Collision
    Detection, 5.1.5."""
    abx, aby, abz = bx - ax, by - ay, bz - az
    acx, acy, acz = cx - ax, cy - ay, cz - az
    apx, apy, apz = px - ax, py - ay, pz - az
    d1 = abx * apx + aby * apy + abz * apz
    d2 = acx * apx + acy * apy + acz * apz
    if d1 <= 0 and d2 <= 0:
        return 1.0, 0.0, 0.0, False
    bpx, bpy, bpz = px - bx, py - by, pz - bz
    d3 = abx * bpx + aby * bpy + abz * bpz
    d4 = acx * bpx + acy * bpy + acz * bpz
    if d3 >= 0 and d4 <= d3:
        return 0.0, 1.0, 0.0, False
    vc = d1 * d4 - d3 * d2
    if vc <= 0 and d1 >= 0 and d3 <= 0:
        s = d1 / (d1 - d3)
        return 1.0 - s, s, 0.0, False
    cpx, cpy, cpz = px - cx, py - cy, pz - cz
    d5 = abx * cpx + aby * cpy + abz * cpz
    d6 = acx * cpx + acy * cpy + acz * cpz
    if d6 >= 0 and d5 <= d6:
        return 0.0, 0.0, 1.0, False
    vb = d5 * d2 - d1 * d6
    if vb <= 0 and d2 >= 0 and d6 <= 0:
        s = d2 / (d2 - d6)
        return 1.0 - s, 0.0, s, False
    va = d3 * d6 - d5 * d4
    if va <= 0 and (d4 - d3) >= 0 and (d5 - d6) >= 0:
        s = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        return 0.0, 1.0 - s, s, False
    denom = 1.0 / (va + vb + vc)
    v = vb * denom
    w = vc * denom
    return 1.0 - v - w, v, w, True


@njit(cache=True, nogil=True)
def _crossed(xp, xp0, xt, xt0, kp, i, a, i0, i1, i2):
    """Whether point i of kite kp went through the face of triangle (i0, i1, i2) of kite a between
    the reference positions (xp0, xt0) and now, everything moving in straight lines: at the moment
    its signed distance to the plane is zero (interpolated), it lies inside the triangle."""
    s = np.empty(2)
    for m in range(2):
        src_p = xp0 if m == 0 else xp
        src_t = xt0 if m == 0 else xt
        ax, ay, az = src_t[a, 0, i0], src_t[a, 1, i0], src_t[a, 2, i0]
        ux, uy, uz = src_t[a, 0, i1] - ax, src_t[a, 1, i1] - ay, src_t[a, 2, i1] - az
        vx, vy, vz = src_t[a, 0, i2] - ax, src_t[a, 1, i2] - ay, src_t[a, 2, i2] - az
        nx, ny, nz = uy * vz - uz * vy, uz * vx - ux * vz, ux * vy - uy * vx
        s[m] = (src_p[kp, 0, i] - ax) * nx + (src_p[kp, 1, i] - ay) * ny + (src_p[kp, 2, i] - az) * nz
    if (s[0] > 0) == (s[1] > 0):
        return False
    tau = s[0] / (s[0] - s[1])
    q = np.empty((4, 3))
    for d in range(3):
        q[0, d] = xp0[kp, d, i] + tau * (xp[kp, d, i] - xp0[kp, d, i])
        for c, j in ((1, i0), (2, i1), (3, i2)):
            q[c, d] = xt0[a, d, j] + tau * (xt[a, d, j] - xt0[a, d, j])
    u, v, w, face = _closest(q[0, 0], q[0, 1], q[0, 2], q[1, 0], q[1, 1], q[1, 2], q[2, 0], q[2, 1], q[2, 2],
                             q[3, 0], q[3, 1], q[3, 2])  # fmt: skip
    return face


@njit(cache=True, nogil=True, inline="always")
def _add(x, k, i, f, dx, dy, dz):
    """Point i of kite k in x (K, 3, N), a position or a velocity, moved by f times (dx, dy, dz)."""
    x[k, 0, i] += f * dx
    x[k, 1, i] += f * dy
    x[k, 2, i] += f * dz


@njit(cache=True, nogil=True, inline="always")
def _impulse(rx, ry, rz, nx, ny, nz, vn, least, denom, friction):
    """A contact's impulse (over the pair's inverse masses, ``denom``): the relative velocity r's
    normal part vn along n raised to ``least``, and Coulomb's friction on the sliding part, at most
    all of it."""
    dvn = least - vn
    tx, ty, tz = rx - vn * nx, ry - vn * ny, rz - vn * nz
    vt_len = math.sqrt(tx * tx + ty * ty + tz * tz)
    cut = min(1.0, friction * dvn / vt_len) if vt_len > 0.0 else 0.0
    return (dvn * nx - cut * tx) / denom, (dvn * ny - cut * ty) / denom, (dvn * nz - cut * tz) / denom


@njit(cache=True, nogil=True, inline="always")
def _segments(px, py, pz, ux, uy, uz, qx, qy, qz, wx, wy, wz):
    """The closest points of segments p + s u and q + t w (s, t in [0, 1]): (s, t). Ericson, Real-Time
    Collision Detection, 5.1.9."""
    rx, ry, rz = px - qx, py - qy, pz - qz
    a = ux * ux + uy * uy + uz * uz
    e = wx * wx + wy * wy + wz * wz
    f = wx * rx + wy * ry + wz * rz
    if a <= 1e-18 and e <= 1e-18:
        return 0.0, 0.0
    if a <= 1e-18:
        return 0.0, min(max(f / e, 0.0), 1.0)
    c = ux * rx + uy * ry + uz * rz
    if e <= 1e-18:
        return min(max(-c / a, 0.0), 1.0), 0.0
    b = ux * wx + uy * wy + uz * wz
    denom = a * e - b * b
    s = min(max((b * f - c * e) / denom, 0.0), 1.0) if denom > 0.0 else 0.0
    t = (b * s + f) / e
    if t < 0.0:
        return min(max(-c / a, 0.0), 1.0), 0.0
    if t > 1.0:
        return min(max((b - c) / a, 0.0), 1.0), 1.0
    return s, t


@njit(cache=True, nogil=True)
def edge_side(xp, xt, kp, i0, i1, a, j0, j1):
    """The triple product (p0 - q0) . (u x w) of edge p0 p1 (points i0, i1 of kite kp) and edge
    q0 q1 (j0, j1 of kite a), u = p1 - p0, w = q1 - q0: six times the volume of their tetrahedron,
    whose sign changes when the edges pass through each other."""
    ux, uy, uz = xp[kp, 0, i1] - xp[kp, 0, i0], xp[kp, 1, i1] - xp[kp, 1, i0], xp[kp, 2, i1] - xp[kp, 2, i0]
    wx, wy, wz = xt[a, 0, j1] - xt[a, 0, j0], xt[a, 1, j1] - xt[a, 1, j0], xt[a, 2, j1] - xt[a, 2, j0]
    nx, ny, nz = uy * wz - uz * wy, uz * wx - ux * wz, ux * wy - uy * wx
    return ((xp[kp, 0, i0] - xt[a, 0, j0]) * nx + (xp[kp, 1, i0] - xt[a, 1, j0]) * ny
            + (xp[kp, 2, i0] - xt[a, 2, j0]) * nz)  # fmt: skip


@njit(cache=True, nogil=True)
def _edges_apart(xp, xt, kp, i0, i1, a, j0, j1):
    """Edge i0 i1 of kite kp against edge j0 j1 of kite a: the closest points' parameters (s, t) and
    their squared distance."""
    px, py, pz = xp[kp, 0, i0], xp[kp, 1, i0], xp[kp, 2, i0]
    ux, uy, uz = xp[kp, 0, i1] - px, xp[kp, 1, i1] - py, xp[kp, 2, i1] - pz
    qx, qy, qz = xt[a, 0, j0], xt[a, 1, j0], xt[a, 2, j0]
    wx, wy, wz = xt[a, 0, j1] - qx, xt[a, 1, j1] - qy, xt[a, 2, j1] - qz
    s, t = _segments(px, py, pz, ux, uy, uz, qx, qy, qz, wx, wy, wz)
    dx = px + s * ux - qx - t * wx
    dy = py + s * uy - qy - t * wy
    dz = pz + s * uz - qz - t * wz
    return s, t, dx * dx + dy * dy + dz * dz


@njit(cache=True, nogil=True)
def _edges_crossed(xp, xp0, xt, xt0, kp, i0, i1, a, j0, j1):
    """Whether edge i0 i1 of kite kp went through edge j0 j1 of kite a between the reference positions
    (xp0, xt0) and now, everything moving in straight lines: at the moment their triple product is
    zero (interpolated), the segments' closest points lie inside both."""
    s0 = edge_side(xp0, xt0, kp, i0, i1, a, j0, j1)
    s1 = edge_side(xp, xt, kp, i0, i1, a, j0, j1)
    if (s0 > 0) == (s1 > 0):
        return False
    tau = s0 / (s0 - s1)
    q = np.empty((4, 3))
    for d in range(3):
        q[0, d] = xp0[kp, d, i0] + tau * (xp[kp, d, i0] - xp0[kp, d, i0])
        q[1, d] = xp0[kp, d, i1] + tau * (xp[kp, d, i1] - xp0[kp, d, i1])
        q[2, d] = xt0[a, d, j0] + tau * (xt[a, d, j0] - xt0[a, d, j0])
        q[3, d] = xt0[a, d, j1] + tau * (xt[a, d, j1] - xt0[a, d, j1])
    s, t = _segments(q[0, 0], q[0, 1], q[0, 2], q[1, 0] - q[0, 0], q[1, 1] - q[0, 1], q[1, 2] - q[0, 2],
                     q[2, 0], q[2, 1], q[2, 2], q[3, 0] - q[2, 0], q[3, 1] - q[2, 1], q[3, 2] - q[2, 2])  # fmt: skip
    return 0.0 < s < 1.0 and 0.0 < t < 1.0


@njit(cache=True, nogil=True)
def select_edges(xp, xt, edges_p, edges_t, cand, n_cand, thickness, speed_p, strip_p, speed_t, strip_t, span, rows):
    """``select`` for the edge-edge candidates: rows[:n] the ones whose edges are within the thickness
    plus what the pair can close in ``span`` s (strip_p, strip_t: each edge's strip); returns n."""
    n = 0
    for q in range(n_cand):
        kp, e, a, f = cand[q, 0], cand[q, 1], cand[q, 2], cand[q, 3]
        reach = thickness + (speed_p[kp, strip_p[e]] + speed_t[a, strip_t[f]]) * span
        i0, i1, j0, j1 = edges_p[e, 0], edges_p[e, 1], edges_t[f, 0], edges_t[f, 1]
        if not _near_box(min(xp[kp, 0, i0], xp[kp, 0, i1]), min(xp[kp, 1, i0], xp[kp, 1, i1]),
                         min(xp[kp, 2, i0], xp[kp, 2, i1]), max(xp[kp, 0, i0], xp[kp, 0, i1]),
                         max(xp[kp, 1, i0], xp[kp, 1, i1]), max(xp[kp, 2, i0], xp[kp, 2, i1]), xt, a, j0, j1, j1,
                         reach):  # fmt: skip
            continue
        _, _, d2 = _edges_apart(xp, xt, kp, i0, i1, a, j0, j1)
        if d2 < reach * reach:
            rows[n] = q
            n += 1
    return n


@njit(cache=True, nogil=True, inline="always")
def _edge_pair(xp, xt, edges_p, edges_t, cand, q):
    """Edge-edge candidate q: its kites and points (kp, a, i0, i1, j0, j1), the closest points'
    parameters now (s, t), and whether they lie inside both edges."""
    kp, e, a, f = cand[q, 0], cand[q, 1], cand[q, 2], cand[q, 3]
    i0, i1, j0, j1 = edges_p[e, 0], edges_p[e, 1], edges_t[f, 0], edges_t[f, 1]
    s, t, _ = _edges_apart(xp, xt, kp, i0, i1, a, j0, j1)
    return kp, a, i0, i1, j0, j1, s, t, 0.0 < s < 1.0 and 0.0 < t < 1.0


@njit(cache=True, nogil=True)
def resolve_edges(xp, vp, wp, xt, vt, wt, xp0, xt0, edges_p, edges_t, cand, rows, n_rows, thickness, interval,
                  recover, hold, friction, moved_p, moved_t):  # fmt: skip
    """The narrow phase of the edge-edge candidates (find_candidates' out_e rows), as ``resolve`` does
    for a point and a triangle: where the two edges' closest points lie inside both (at an end, a
    point's contact has it), the pair may close by its gap over the interval and no more, along the
    normal of both edges on the side they were on (cand's side; a pair that went round each other's
    ends takes its new side), and inside the thickness it parts at ``recover`` of the depth.
    Returns the contacts resolved."""
    contacts = 0
    for r in range(n_rows):
        q = rows[r]
        kp, a, i0, i1, j0, j1, s, t, inside = _edge_pair(xp, xt, edges_p, edges_t, cand, q)
        if not inside:
            continue
        ux, uy, uz = xp[kp, 0, i1] - xp[kp, 0, i0], xp[kp, 1, i1] - xp[kp, 1, i0], xp[kp, 2, i1] - xp[kp, 2, i0]
        wx, wy, wz = xt[a, 0, j1] - xt[a, 0, j0], xt[a, 1, j1] - xt[a, 1, j0], xt[a, 2, j1] - xt[a, 2, j0]
        nx, ny, nz = uy * wz - uz * wy, uz * wx - ux * wz, ux * wy - uy * wx
        norm = math.sqrt(nx * nx + ny * ny + nz * nz)
        if norm <= 1e-6 * math.sqrt((ux * ux + uy * uy + uz * uz) * (wx * wx + wy * wy + wz * wz)):
            continue  # parallel: the points' contacts hold them
        nx, ny, nz = nx / norm, ny / norm, nz / norm
        dx = xp[kp, 0, i0] + s * ux - xt[a, 0, j0] - t * wx
        dy = xp[kp, 1, i0] + s * uy - xt[a, 1, j0] - t * wy
        dz = xp[kp, 2, i0] + s * uz - xt[a, 2, j0] - t * wz
        signed = dx * nx + dy * ny + dz * nz
        if (signed >= 0) != (cand[q, 4] > 0) and not _edges_crossed(xp, xp0, xt, xt0, kp, i0, i1, a, j0, j1):
            cand[q, 4] = 1 if signed >= 0 else -1  # round an end: that side is its own now
        side = cand[q, 4]
        nx, ny, nz = side * nx, side * ny, side * nz
        dist = side * signed
        w0, w1, w2, w3 = wp[i0], wp[i1], wt[j0], wt[j1]
        denom = (1.0 - s) ** 2 * w0 + s * s * w1 + (1.0 - t) ** 2 * w2 + t * t * w3
        if denom <= 0.0:
            continue
        if 0.0 <= dist < hold * thickness:  # pressed deeper than ``hold``: put back to it (as resolve)
            lam = (hold * thickness - dist) / denom
            for j, b, wj in ((i0, 1.0 - s, w0), (i1, s, w1)):
                _add(xp, kp, j, lam * b * wj, nx, ny, nz)
            for j, b, wj in ((j0, 1.0 - t, w2), (j1, t, w3)):
                _add(xt, a, j, -lam * b * wj, nx, ny, nz)
            dist = hold * thickness
        gap = dist - thickness
        least = -gap / interval if gap >= 0.0 else -recover * gap / interval
        rx = ((1.0 - s) * vp[kp, 0, i0] + s * vp[kp, 0, i1]) - ((1.0 - t) * vt[a, 0, j0] + t * vt[a, 0, j1])
        ry = ((1.0 - s) * vp[kp, 1, i0] + s * vp[kp, 1, i1]) - ((1.0 - t) * vt[a, 1, j0] + t * vt[a, 1, j1])
        rz = ((1.0 - s) * vp[kp, 2, i0] + s * vp[kp, 2, i1]) - ((1.0 - t) * vt[a, 2, j0] + t * vt[a, 2, j1])
        vn = rx * nx + ry * ny + rz * nz
        if vn >= least:
            continue
        contacts += 1
        jx, jy, jz = _impulse(rx, ry, rz, nx, ny, nz, vn, least, denom, friction)
        for j, b, wj in ((i0, 1.0 - s, w0), (i1, s, w1)):
            _add(vp, kp, j, b * wj, jx, jy, jz)
        for j, b, wj in ((j0, 1.0 - t, w2), (j1, t, w3)):
            _add(vt, a, j, -b * wj, jx, jy, jz)
        moved_p[kp] = _TOUCHED
        moved_t[a] = _TOUCHED
    return contacts


@njit(cache=True, nogil=True)
def resolve(
    xp,
    vp,
    wp,
    xt,
    vt,
    wt,
    xp0,
    xt0,
    tris,
    cand,
    rows,
    n_rows,
    thickness,
    interval,
    recover,
    hold,
    iterations,
    friction,
    moved_p,
    moved_t,
):
    """The narrow phase: every candidate (find_candidates' rows) closer than ``thickness``, or that
    went through its triangle's face since the reference positions (xp0, xt0: the last narrow
    phase's), put back at the thickness on its side (see the module docstring), in place. A point
    that is on the other side of the plane without having gone through the face (around an edge)
    takes that side as its own (cand's side is updated). wp, wt: (N,) inverse masses (0: not
    moved by a contact); moved_p (Kp,), moved_t (Kt,) uint8 set for every kite a contact moved.
    Returns the number of contacts resolved in the last sweep."""
    contacts = 0
    for sweep in range(iterations):
        contacts = 0
        for r in range(n_rows):
            q = rows[r]
            kp, i, a, t = cand[q, 0], cand[q, 1], cand[q, 2], cand[q, 3]
            i0, i1, i2 = tris[t, 0], tris[t, 1], tris[t, 2]
            px, py, pz = xp[kp, 0, i], xp[kp, 1, i], xp[kp, 2, i]
            ax, ay, az = xt[a, 0, i0], xt[a, 1, i0], xt[a, 2, i0]
            bx, by, bz = xt[a, 0, i1], xt[a, 1, i1], xt[a, 2, i1]
            cx, cy, cz = xt[a, 0, i2], xt[a, 1, i2], xt[a, 2, i2]
            u, v, w, face = _closest(px, py, pz, ax, ay, az, bx, by, bz, cx, cy, cz)
            ux, uy, uz = bx - ax, by - ay, bz - az
            vx, vy, vz = cx - ax, cy - ay, cz - az
            nx, ny, nz = uy * vz - uz * vy, uz * vx - ux * vz, ux * vy - uy * vx
            norm = math.sqrt(nx * nx + ny * ny + nz * nz)
            if norm == 0.0:
                continue
            nx, ny, nz = nx / norm, ny / norm, nz / norm
            signed = (px - ax) * nx + (py - ay) * ny + (pz - az) * nz
            if (signed >= 0) != (cand[q, 4] > 0):
                if sweep == 0 and not _crossed(xp, xp0, xt, xt0, kp, i, a, i0, i1, i2):
                    cand[q, 4] = 1 if signed >= 0 else -1  # around an edge: that side is its own now
            side = cand[q, 4]
            held = True  # in contact now (not one the motion would bring)
            if face:
                nx, ny, nz = side * nx, side * ny, side * nz
                dist = side * signed
                if dist >= thickness:
                    continue
            else:
                qx = u * ax + v * bx + w * cx
                qy = u * ay + v * by + w * cy
                qz = u * az + v * bz + w * cz
                ex, ey, ez = px - qx, py - qy, pz - qz
                dist = math.sqrt(ex * ex + ey * ey + ez * ez)
                if dist < thickness and dist > 0.0:
                    nx, ny, nz = ex / dist, ey / dist, ez / dist  # beside an edge or a corner, close
                else:
                    held = False
                    # Beside the face now: does the pair's relative motion carry the point over the face
                    # before the next look? Then it is the face's contact already (speculative).
                    rx = vp[kp, 0, i] - (u * vt[a, 0, i0] + v * vt[a, 0, i1] + w * vt[a, 0, i2])
                    ry = vp[kp, 1, i] - (u * vt[a, 1, i0] + v * vt[a, 1, i1] + w * vt[a, 1, i2])
                    rz = vp[kp, 2, i] - (u * vt[a, 2, i0] + v * vt[a, 2, i1] + w * vt[a, 2, i2])
                    sx, sy, sz = side * nx, side * ny, side * nz
                    above = side * signed
                    closing = -(rx * sx + ry * sy + rz * sz)
                    if above <= 0.0 or closing <= 0.0:
                        continue
                    tau = min(interval, above / closing)
                    qx, qy, qz = px + rx * tau, py + ry * tau, pz + rz * tau
                    u, v, w, face = _closest(qx, qy, qz, ax, ay, az, bx, by, bz, cx, cy, cz)
                    if not face:
                        continue
                    nx, ny, nz = sx, sy, sz
                    dist = above
            w_p, w0, w1, w2 = wp[i], wt[i0], wt[i1], wt[i2]
            denom = w_p + u * u * w0 + v * v * w1 + w * w * w2
            if denom <= 0.0:
                continue
            if held and 0.0 <= dist < hold * thickness:
                # Pressed deeper than ``hold`` of the thickness (the springs pushing harder than the
                # parting undoes a step): put back to it, a step's push at most (a few mm).
                lam = (hold * thickness - dist) / denom
                _add(xp, kp, i, lam * w_p, nx, ny, nz)
                for j, b, wj in ((i0, u, w0), (i1, v, w1), (i2, w, w2)):
                    _add(xt, a, j, -lam * b * wj, nx, ny, nz)
                dist = hold * thickness
            # The pair may close by its gap over the interval, and no more; inside the thickness it
            # must part at a share of the depth a interval (a projection of positions would shock the
            # springs: 1 cm on a 1 g point held by 1000 N/m is 10 m/s).
            gap = dist - thickness
            least = -gap / interval if gap >= 0.0 else -recover * gap / interval
            rx = vp[kp, 0, i] - (u * vt[a, 0, i0] + v * vt[a, 0, i1] + w * vt[a, 0, i2])
            ry = vp[kp, 1, i] - (u * vt[a, 1, i0] + v * vt[a, 1, i1] + w * vt[a, 1, i2])
            rz = vp[kp, 2, i] - (u * vt[a, 2, i0] + v * vt[a, 2, i1] + w * vt[a, 2, i2])
            vn = rx * nx + ry * ny + rz * nz
            if vn >= least:
                continue
            contacts += 1
            jx, jy, jz = _impulse(rx, ry, rz, nx, ny, nz, vn, least, denom, friction)
            _add(vp, kp, i, w_p, jx, jy, jz)
            for j, b, wj in ((i0, u, w0), (i1, v, w1), (i2, w, w2)):
                _add(vt, a, j, -b * wj, jx, jy, jz)
            moved_p[kp] = _TOUCHED
            moved_t[a] = _TOUCHED
    return contacts


# -- between workers in lockstep: each pair's plane ------------------------------------------


@njit(cache=True, nogil=True, inline="always")
def _toward(ex, ey, ez, fx, fy, fz):
    """(e / |e|, |e|), or (f, 0) where e is too short to have a direction."""
    d = math.sqrt(ex * ex + ey * ey + ez * ez)
    if d > 1e-9:
        return ex / d, ey / d, ez / d, d
    return fx, fy, fz, 0.0


@njit(cache=True, nogil=True, inline="always")
def _keep_behind(x, v, k, js, bs, ws, dist, rx, ry, rz, nx, ny, nz, need, interval, recover, hold, friction):
    """Points js (weights bs, inverse masses ws) of kite k, whose weighted point c is ``dist`` =
    (m - c) . n behind a moving plane m (n from c toward it; r the plane's velocity relative to c),
    kept at least ``need`` behind it: a step's push back to ``hold`` of it, then the velocity that
    closes no more than the gap over the interval (inside it, parts at ``recover`` of the depth),
    with friction. True if it acted."""
    denom = heaviest = 0.0
    for q in range(len(js)):
        denom += bs[q] * bs[q] * ws[q]
        heaviest = max(heaviest, ws[q])
    if need <= 0.0 or denom <= LEVER_MIN * heaviest:
        # Nearer a pinned point than the free ones: the free ones would swing round it by many times
        # the push (an edge's point at s of its way to a pinned end takes 1 / (1 - s) of it)
        return False
    if 0.0 <= dist < hold * need:
        lam = (hold * need - dist) / denom
        for q in range(len(js)):
            _add(x, k, js[q], -lam * bs[q] * ws[q], nx, ny, nz)
        dist = hold * need
    gap = dist - need
    least = -gap / interval if gap >= 0.0 else min(-recover * gap / interval, PART_MAX)
    vn = rx * nx + ry * ny + rz * nz
    if vn >= least:
        return False
    jx, jy, jz = _impulse(rx, ry, rz, nx, ny, nz, vn, least, denom, friction)
    for q in range(len(js)):
        _add(v, k, js[q], -bs[q] * ws[q], jx, jy, jz)
    return True


@njit(cache=True, nogil=True, inline="always")
def _plane(p, vp_, q, vq, n, w_p, w_q, elapsed, out):
    """The plane between a pair's two sides at the frame's start (points p, q, velocities vp_, vq,
    n from q toward p), shared by their inverse masses (effective, at the contact: w_p, w_q): the
    lighter side takes the larger share of the gap and of the thickness. Along n it moves as little
    as it can and still part them (its speed is the one of the two sides' speeds along n nearest
    0: a side held by its pinned head is never pushed by the other's momentum, which would drive
    it into its anchor for the whole frame); across n, with their centre of mass (the friction's
    reference). out[:3] where it is ``elapsed`` s on, out[3:] its velocity; returns the points'
    side's share of the thickness (the other's is 1 minus it), or -1 if neither side can move."""
    if w_p + w_q <= 0.0:
        return -1.0
    share = w_p / (w_p + w_q)
    if share < SHARE_MIN:  # the points' side is all but held (by a pinned point): the gap is the other's
        share = 0.0
    elif share > 1.0 - SHARE_MIN:
        share = 1.0
    mean = 0.0
    for d in range(3):
        out[3 + d] = (1.0 - share) * vp_[d] + share * vq[d]
        mean += out[3 + d] * n[d]
    sp = vp_[0] * n[0] + vp_[1] * n[1] + vp_[2] * n[2]
    sq = vq[0] * n[0] + vq[1] * n[1] + vq[2] * n[2]
    along = min(max(0.0, min(sp, sq)), max(sp, sq))
    for d in range(3):
        out[3 + d] += (along - mean) * n[d]
        out[d] = p[d] - share * (p[d] - q[d]) + elapsed * out[3 + d]
    return share


@njit(cache=True, nogil=True, inline="always")
def _scratch(n):
    """The lockstep kernels' scratch: n points' indices, weights and inverse masses; two points,
    their velocities and a normal (3); a plane (6: where, how fast)."""
    return (np.empty(n, np.int64), np.empty(n), np.empty(n), np.empty(3), np.empty(3), np.empty(3), np.empty(3),
            np.empty(3), np.empty(6))  # fmt: skip


@njit(cache=True, nogil=True, inline="always")
def _face_at(xp, xt, kp, i, a, i0, i1, i2):
    """Point i of kite kp against triangle (i0, i1, i2) of kite a: its closest point's weights
    (u, v, w), and the triangle's unit normal and its length before (0: no normal)."""
    ax, ay, az = xt[a, 0, i0], xt[a, 1, i0], xt[a, 2, i0]
    bx, by, bz = xt[a, 0, i1], xt[a, 1, i1], xt[a, 2, i1]
    cx, cy, cz = xt[a, 0, i2], xt[a, 1, i2], xt[a, 2, i2]
    u, v, w, _ = _closest(xp[kp, 0, i], xp[kp, 1, i], xp[kp, 2, i], ax, ay, az, bx, by, bz, cx, cy, cz)
    ux, uy, uz = bx - ax, by - ay, bz - az
    wx, wy, wz = cx - ax, cy - ay, cz - az
    nx, ny, nz, norm = _toward(uy * wz - uz * wy, uz * wx - ux * wz, ux * wy - uy * wx, 0.0, 0.0, 0.0)
    return u, v, w, nx, ny, nz, norm


@njit(cache=True, nogil=True)
def resolve_halves(xp, vp, wp, xt, vt, wt, xp0, vp0, xt0, vt0, tris, cand, rows, n_rows, thickness, elapsed,
                   interval, recover, hold, friction, ours_p, moved_p, moved_t):  # fmt: skip
    """The narrow phase between this worker's kites and another's in lockstep (sync): both workers
    start the frame from the same states (xp0, vp0, xt0, vt0) and neither knows how the other's
    kites move in it, so each pair gets a plane between its point and the triangle's closest point
    at the frame's start (``_plane``: shared by their masses, moving along its normal as little as
    it can),
    and each worker keeps its own side behind it by that side's share of the thickness (``ours_p``:
    the points are ours, else the triangles). The two sides keep to one plane that both workers
    compute alike, so they cannot cross however the other's kites move. wp, wt: both sides' inverse
    masses (N,); ``elapsed``: s since the frame's start. The other's kites are not moved (their
    worker does that). Returns the contacts resolved."""
    contacts = 0
    js, bs, ws, p0, q0, pv, qv, nrm, m = _scratch(3)
    for r in range(n_rows):
        q = rows[r]
        kp, i, a, t = cand[q, 0], cand[q, 1], cand[q, 2], cand[q, 3]
        i0, i1, i2 = tris[t, 0], tris[t, 1], tris[t, 2]
        # the plane, from the frame's start
        u, v, w, nx, ny, nz, norm = _face_at(xp0, xt0, kp, i, a, i0, i1, i2)
        if norm == 0.0:
            continue
        px, py, pz = xp0[kp, 0, i], xp0[kp, 1, i], xp0[kp, 2, i]
        side = cand[q, 4]
        nx, ny, nz = side * nx, side * ny, side * nz
        for d in range(3):
            p0[d], pv[d] = xp0[kp, d, i], vp0[kp, d, i]
            q0[d] = u * xt0[a, d, i0] + v * xt0[a, d, i1] + w * xt0[a, d, i2]
            qv[d] = u * vt0[a, d, i0] + v * vt0[a, d, i1] + w * vt0[a, d, i2]
        # apart along the line between them (beside an edge or a corner, the face's normal is not it)
        nx, ny, nz, _ = _toward(px - q0[0], py - q0[1], pz - q0[2], nx, ny, nz)
        nrm[0], nrm[1], nrm[2] = nx, ny, nz
        share = _plane(p0, pv, q0, qv, nrm, wp[i], u * u * wt[i0] + v * v * wt[i1] + w * w * wt[i2], elapsed, m)
        if share < 0.0:
            continue
        if ours_p:  # our point ahead of the plane: behind it along -n
            js[0], bs[0], ws[0] = i, 1.0, wp[i]
            dist = (xp[kp, 0, i] - m[0]) * nx + (xp[kp, 1, i] - m[1]) * ny + (xp[kp, 2, i] - m[2]) * nz
            rx, ry, rz = m[3] - vp[kp, 0, i], m[4] - vp[kp, 1, i], m[5] - vp[kp, 2, i]
            if _keep_behind(xp, vp, kp, js[:1], bs[:1], ws[:1], dist, rx, ry, rz, -nx, -ny, -nz, share * thickness,
                            interval, recover, hold, friction):  # fmt: skip
                contacts += 1
                moved_p[kp] = _TOUCHED
        else:  # our triangle, where it is nearest their point now, behind the plane
            u, v, w, _ = _closest(xp[kp, 0, i], xp[kp, 1, i], xp[kp, 2, i], xt[a, 0, i0], xt[a, 1, i0], xt[a, 2, i0],
                                  xt[a, 0, i1], xt[a, 1, i1], xt[a, 2, i1], xt[a, 0, i2], xt[a, 1, i2],
                                  xt[a, 2, i2])  # fmt: skip
            js[0], js[1], js[2] = i0, i1, i2
            bs[0], bs[1], bs[2] = u, v, w
            ws[0], ws[1], ws[2] = wt[i0], wt[i1], wt[i2]
            cx = u * xt[a, 0, i0] + v * xt[a, 0, i1] + w * xt[a, 0, i2]
            cy = u * xt[a, 1, i0] + v * xt[a, 1, i1] + w * xt[a, 1, i2]
            cz = u * xt[a, 2, i0] + v * xt[a, 2, i1] + w * xt[a, 2, i2]
            dist = (m[0] - cx) * nx + (m[1] - cy) * ny + (m[2] - cz) * nz
            rx = m[3] - (u * vt[a, 0, i0] + v * vt[a, 0, i1] + w * vt[a, 0, i2])
            ry = m[4] - (u * vt[a, 1, i0] + v * vt[a, 1, i1] + w * vt[a, 1, i2])
            rz = m[5] - (u * vt[a, 2, i0] + v * vt[a, 2, i1] + w * vt[a, 2, i2])
            if _keep_behind(xt, vt, a, js, bs, ws, dist, rx, ry, rz, nx, ny, nz, (1.0 - share) * thickness,
                            interval, recover, hold, friction):  # fmt: skip
                contacts += 1
                moved_t[a] = _TOUCHED
    return contacts


@njit(cache=True, nogil=True, inline="always")
def _edge_behind(x, v, k, js, bs, ws, m, nx, ny, nz, need, interval, recover, hold, friction):
    """Our edge's point (points js, weights bs) kept ``need`` behind the plane through m[:3] moving
    at m[3:] (n from the edge toward it): _keep_behind."""
    cx = bs[0] * x[k, 0, js[0]] + bs[1] * x[k, 0, js[1]]
    cy = bs[0] * x[k, 1, js[0]] + bs[1] * x[k, 1, js[1]]
    cz = bs[0] * x[k, 2, js[0]] + bs[1] * x[k, 2, js[1]]
    dist = (m[0] - cx) * nx + (m[1] - cy) * ny + (m[2] - cz) * nz
    rx = m[3] - (bs[0] * v[k, 0, js[0]] + bs[1] * v[k, 0, js[1]])
    ry = m[4] - (bs[0] * v[k, 1, js[0]] + bs[1] * v[k, 1, js[1]])
    rz = m[5] - (bs[0] * v[k, 2, js[0]] + bs[1] * v[k, 2, js[1]])
    return _keep_behind(x, v, k, js, bs, ws, dist, rx, ry, rz, nx, ny, nz, need, interval, recover, hold, friction)


@njit(cache=True, nogil=True)
def resolve_halves_edges(xp, vp, wp, xt, vt, wt, xp0, vp0, xt0, vt0, edges_p, edges_t, cand, rows, n_rows,
                         thickness, elapsed, interval, recover, hold, friction, ours_p, moved_p, moved_t):  # fmt: skip
    """``resolve_halves`` for a rim edge against an edge: the plane between the two edges' closest
    points at the frame's start, along the normal of both on the side they were on, and each
    worker keeps its own edge behind it where the closest points lie inside both, then and now."""
    contacts = 0
    js, bs, ws, p0, q0, pv, qv, nrm, m = _scratch(2)
    for r in range(n_rows):
        q = rows[r]
        kp, a, i0, i1, j0, j1, s, t, inside = _edge_pair(xp, xt, edges_p, edges_t, cand, q)
        if not inside:
            continue
        s0, t0, _ = _edges_apart(xp0, xt0, kp, i0, i1, a, j0, j1)
        if not (0.0 < s0 < 1.0 and 0.0 < t0 < 1.0):
            continue  # apart at an end at the frame's start: no normal of both (the points' contacts hold them)
        ux, uy, uz = xp0[kp, 0, i1] - xp0[kp, 0, i0], xp0[kp, 1, i1] - xp0[kp, 1, i0], xp0[kp, 2, i1] - xp0[kp, 2, i0]
        wx, wy, wz = xt0[a, 0, j1] - xt0[a, 0, j0], xt0[a, 1, j1] - xt0[a, 1, j0], xt0[a, 2, j1] - xt0[a, 2, j0]
        nx, ny, nz, norm = _toward(uy * wz - uz * wy, uz * wx - ux * wz, ux * wy - uy * wx, 0.0, 0.0, 0.0)
        if norm <= 1e-6 * math.sqrt((ux * ux + uy * uy + uz * uz) * (wx * wx + wy * wy + wz * wz)):
            continue  # parallel: the points' contacts hold them
        side = cand[q, 4]
        nx, ny, nz = side * nx, side * ny, side * nz
        for d in range(3):
            p0[d] = (1.0 - s0) * xp0[kp, d, i0] + s0 * xp0[kp, d, i1]
            pv[d] = (1.0 - s0) * vp0[kp, d, i0] + s0 * vp0[kp, d, i1]
            q0[d] = (1.0 - t0) * xt0[a, d, j0] + t0 * xt0[a, d, j1]
            qv[d] = (1.0 - t0) * vt0[a, d, j0] + t0 * vt0[a, d, j1]
        # apart along the line between their closest points: near an end of either, the normal of
        # both is not the way they part (two edges of a corner would push one edge up and down)
        nx, ny, nz, _ = _toward(p0[0] - q0[0], p0[1] - q0[1], p0[2] - q0[2], nx, ny, nz)
        w_p = (1.0 - s0) ** 2 * wp[i0] + s0 * s0 * wp[i1]
        w_q = (1.0 - t0) ** 2 * wt[j0] + t0 * t0 * wt[j1]
        nrm[0], nrm[1], nrm[2] = nx, ny, nz
        share = _plane(p0, pv, q0, qv, nrm, w_p, w_q, elapsed, m)
        if share < 0.0:
            continue
        if ours_p:
            js[0], js[1], bs[0], bs[1], ws[0], ws[1] = i0, i1, 1.0 - s, s, wp[i0], wp[i1]
            if _edge_behind(xp, vp, kp, js, bs, ws, m, -nx, -ny, -nz, share * thickness, interval, recover, hold,
                            friction):  # fmt: skip
                contacts += 1
                moved_p[kp] = _TOUCHED
        else:
            js[0], js[1], bs[0], bs[1], ws[0], ws[1] = j0, j1, 1.0 - t, t, wt[j0], wt[j1]
            if _edge_behind(xt, vt, a, js, bs, ws, m, nx, ny, nz, (1.0 - share) * thickness, interval, recover,
                            hold, friction):  # fmt: skip
                contacts += 1
                moved_t[a] = _TOUCHED
    return contacts


@njit(cache=True, nogil=True)
def _where(xp, xt, kp, i, a, i0, i1, i2):
    """Point i of kite kp against triangle (i0, i1, i2) of kite a: the squared distance to its
    closest point, whether that is inside the face, and the signed distance to its plane."""
    px, py, pz = xp[kp, 0, i], xp[kp, 1, i], xp[kp, 2, i]
    ax, ay, az = xt[a, 0, i0], xt[a, 1, i0], xt[a, 2, i0]
    bx, by, bz = xt[a, 0, i1], xt[a, 1, i1], xt[a, 2, i1]
    cx, cy, cz = xt[a, 0, i2], xt[a, 1, i2], xt[a, 2, i2]
    u, v, w, face = _closest(px, py, pz, ax, ay, az, bx, by, bz, cx, cy, cz)
    dx = px - (u * ax + v * bx + w * cx)
    dy = py - (u * ay + v * by + w * cy)
    dz = pz - (u * az + v * bz + w * cz)
    ux, uy, uz = bx - ax, by - ay, bz - az
    vx, vy, vz = cx - ax, cy - ay, cz - az
    nx, ny, nz = uy * vz - uz * vy, uz * vx - ux * vz, ux * vy - uy * vx
    norm = math.sqrt(nx * nx + ny * ny + nz * nz)
    signed = ((px - ax) * nx + (py - ay) * ny + (pz - az) * nz) / norm if norm > 0.0 else 0.0
    return dx * dx + dy * dy + dz * dz, face, signed


@njit(cache=True, nogil=True)
def select(xp, xt, tris, cand, n_cand, thickness, speed_p, strip_p, speed_t, strip_t, span, rows):
    """rows[:n] = the candidates whose point is within the thickness plus what the pair can close
    in ``span`` s at their strips' top speeds (speed_p, speed_t: (K, S), m/s; strip_p (N,) each
    point's strip, strip_t (M,) each triangle's) of its triangle now (the ones the next few narrow
    phases can find in contact); returns n."""
    n = 0
    for q in range(n_cand):
        kp, i, a, t = cand[q, 0], cand[q, 1], cand[q, 2], cand[q, 3]
        reach = thickness + (speed_p[kp, strip_p[i]] + speed_t[a, strip_t[t]]) * span
        i0, i1, i2 = tris[t, 0], tris[t, 1], tris[t, 2]
        if not _near_box(xp[kp, 0, i], xp[kp, 1, i], xp[kp, 2, i], xp[kp, 0, i], xp[kp, 1, i], xp[kp, 2, i],
                         xt, a, i0, i1, i2, reach):  # fmt: skip
            continue  # out of the triangle's box grown by the reach: out of reach, without its closest point
        d2, _, _ = _where(xp, xt, kp, i, a, i0, i1, i2)
        if d2 < reach * reach:
            rows[n] = q
            n += 1
    return n


@njit(cache=True, nogil=True)
def penetrating(xp, x0p, xt, x0t, tris, cand, n_cand, half, depth, out):
    """The measure (not the response): out[q] = 1 for every candidate whose point is within
    ``half`` (half the thickness) of its triangle now, or crossed its face between x0 (the last
    frame) and x: its side of the plane changed while its projection lay inside the face at both,
    within ``depth`` of it. Returns how many distinct points penetrate (candidates of one point
    counted once, by their order: find_candidates writes a point's candidates together)."""
    count = 0
    last_kp, last_i = -1, -1
    for q in range(n_cand):
        kp, i, a, t = cand[q, 0], cand[q, 1], cand[q, 2], cand[q, 3]
        i0, i1, i2 = tris[t, 0], tris[t, 1], tris[t, 2]
        d2, face, s_now = _where(xp, xt, kp, i, a, i0, i1, i2)
        hit = d2 < half * half
        if not hit and face and abs(s_now) <= depth:
            _, face_then, s_then = _where(x0p, x0t, kp, i, a, i0, i1, i2)
            hit = face_then and abs(s_then) <= depth and (s_then > 0) != (s_now > 0)
        out[q] = hit
        if hit and (kp != last_kp or i != last_i):
            count += 1
            last_kp, last_i = kp, i
    return count


# -- a frame's contacts ----------------------------------------------------------------------


@dataclass
class Pair:
    """Two sets (or one set and itself), their candidates for this frame, and the ones in reach now."""

    points: Bodies
    tris: Bodies
    a: int  # the points' set, in Contacts.sets
    b: int  # the triangles'
    thickness: float
    cand: np.ndarray
    wp: np.ndarray  # the inverse masses the contacts move them by (0 where not movable)
    wt: np.ndarray
    rows: np.ndarray  # (C,) the candidates in reach, the first n_rows of them
    cand_e: np.ndarray  # the rims' edges against the other's edges (find_candidates' out_e)
    rows_e: np.ndarray
    n_rows: int = 0
    n_rows_e: int = 0
    halves: bool = False  # one set is ``shared`` (lockstep): each side keeps behind the pair's plane


def _boxes(b: Bodies) -> np.ndarray:
    out = np.empty((b.x.shape[0], 6))
    kite_boxes(b.x, out)
    return out


def folds(b: Bodies) -> np.ndarray:
    """(K,) bool: the kites that may touch themselves (kite_folds)."""
    out = np.zeros(b.x.shape[0], np.bool_)
    rows, cols = int(b.grid[-1, 0]) + 1, int(b.grid[-1, 1]) + 1
    kite_folds(b.x, rows, cols, out)
    return out


def candidates(points: Bodies, tris: Bodies, same: bool, grow_p, grow_t, boxes_p=None, boxes_t=None,
               edges: bool = False):  # fmt: skip
    """(C, 5) candidates of ``points`` against ``tris`` (find_candidates), grown until all fit;
    grow_p, grow_t: each strip's growth, m, a number for all, (K,) one per kite or (K, S). With
    ``edges``, also the (Ce, 5) candidates of the points' kites' rims against the triangles' kites'
    edges: (cand, cand_e)."""
    boxes_p = _boxes(points) if boxes_p is None else boxes_p
    boxes_t = boxes_p if same else (_boxes(tris) if boxes_t is None else boxes_t)
    grow_p, grow_t = _per_strip(points, grow_p), _per_strip(tris, grow_t)
    folded = folds(points) if same else np.zeros(points.x.shape[0], np.bool_)
    ep, et = points.edges, tris.edges
    rim = ep.strip_rim if edges else (np.zeros(len(ep.strip_rim[0]), np.int64), NO_EDGES)
    key = (points.x.shape, tris.x.shape, same)
    hint_n, hint_e = _FOUND.get(key, (0, 0))  # what the last call found: room for it and more, one call
    out = np.empty((max(1024, 2 * hint_n), 5), np.int64)
    out_e = np.empty((max(1024, 2 * hint_e), 5), np.int64)
    while True:
        n, n_e = find_candidates(points.x, boxes_p, points.grid, grow_p, ep.strip_points, rim, ep.ends, tris.x,
                                 boxes_t, tris.triangles, tris.grid, grow_t, et.strip_triangles, et.of_triangle,
                                 et.ends, same, folded, out, out_e)  # fmt: skip
        _FOUND[key] = (n, n_e)
        if n <= len(out) and n_e <= len(out_e):
            return (out[:n], out_e[:n_e]) if edges else out[:n]
        if n > len(out):
            out = np.empty((2 * n, 5), np.int64)
        if n_e > len(out_e):
            out_e = np.empty((2 * n_e, 5), np.int64)


_FOUND: dict[tuple, tuple[int, int]] = {}  # (shapes, same) -> the candidates the last broad phase found


def _n_strips(b: Bodies) -> int:
    return len(b.edges.strip_points[0]) - 1


def _per_strip(b: Bodies, value) -> np.ndarray:
    """(K, S) float64 from a number, (K,) a number per kite, or (K, S)."""
    value = np.asarray(value, np.float64)
    shape = (b.x.shape[0], _n_strips(b))
    if value.ndim == 1:
        value = value[:, None]
    return np.ascontiguousarray(np.broadcast_to(value, shape))


def speeds(b: Bodies, common=(0.0, 0.0, 0.0)) -> np.ndarray:
    """(K, S) each strip's fastest point's speed relative to ``common``, m/s (strip_speeds)."""
    out = np.empty((b.x.shape[0], _n_strips(b)))
    strip_speeds(b.v, np.asarray(common, np.float64), b.grid, out)
    return out


class Contacts:
    """One frame's contacts among ``sets`` (Bodies): the broad phase at construction, the narrow
    phase at each ``resolve``. ``frame_s``: the frame's length, s, over which the points travel.
    Owner 0 is this worker's: its sets touch each other and themselves when ``within``, and touch
    every other owner's (other workers' kites, sim.contacts); two other owners' sets do not touch
    here (their workers see to it).

    The narrow phase runs after every step (a contact resolved less often lets the stiff springs
    undo it: docs/bench/notes.md, "Collisions"), over the candidates in reach: every
    ``SELECT_EVERY`` steps (``select``), the ones whose point is within the thickness plus what the
    pair can close in that many steps are picked out of the frame's; with none in reach, those
    steps need no narrow phase and go in one call (sim.fleet).

    ``seconds`` sums the time spent in the broad and narrow phases, for the benchmarks and status."""

    def __init__(self, sets: list[Bodies], frame_s: float, within: bool = True, iterations: int = ITERATIONS):
        t0 = time.perf_counter()
        self.sets = sets
        self.iterations = iterations
        # (K, S) each strip's top speed at the frame's start, with room to speed up in the frame, m/s
        # relative to the sets' mean velocity (a crowd carried by one wind closes slowly)
        moving = [s.v for s in sets if s.v.size]
        common = np.mean([v.mean(axis=(0, 2)) for v in moving], axis=0) if moving else np.zeros(3)
        self.speeds = [SPEED_ROOM * speeds(s, common) + SPEED_FLOOR for s in sets]
        boxes = [_boxes(s) for s in sets]
        self.pairs: list[Pair] = []
        for a, sa in enumerate(sets):
            for b, sb in enumerate(sets):
                if b < a or (sa.owner != 0 and sb.owner != 0) or not (sa.movable or sb.movable):
                    continue
                if sa.owner == sb.owner and not within:
                    continue
                thick = 0.5 * (sa.thickness + sb.thickness)
                for pa, pb in ((a, b), (b, a)):
                    pts, tri = sets[pa], sets[pb]
                    grow_p, grow_t = self.speeds[pa] * frame_s, thick + self.speeds[pb] * frame_s
                    cand, cand_e = candidates(pts, tri, a == b, grow_p, grow_t, boxes[pa], boxes[pb], edges=True)
                    if len(cand) or len(cand_e):
                        wp = pts.inv_mass if pts.movable else np.zeros_like(pts.inv_mass)
                        wt = tri.inv_mass if tri.movable else np.zeros_like(tri.inv_mass)
                        rows, rows_e = np.empty(len(cand), np.int64), np.empty(len(cand_e), np.int64)
                        self.pairs.append(Pair(pts, tri, pa, pb, thick, cand, wp, wt, rows, cand_e, rows_e,
                                               halves=pts.shared or tri.shared))  # fmt: skip
                    if a == b:
                        break
        self.moved = [np.zeros(s.x.shape[0], np.uint8) for s in sets]
        self.ref = [s.x.copy() for s in sets]  # the positions at the last selection (or the frame's start)
        # With a set in lockstep: every set's states at the frame's start (the half-way planes'), and
        # the time since it (``carry``)
        self.halves = [p for p in self.pairs if p.halves]
        self.start = [(s.x.copy(), s.v.copy()) for s in sets] if self.halves else []
        self.elapsed = 0.0
        self.contacts = 0  # resolved, summed over this frame's narrow phases
        self.seconds = time.perf_counter() - t0

    @property
    def n_candidates(self) -> int:
        return sum(len(p.cand) + len(p.cand_e) for p in self.pairs)

    @property
    def n_active(self) -> int:
        return sum(p.n_rows + p.n_rows_e for p in self.pairs)

    def carry(self, seconds: float) -> None:
        """Move the other workers' kites (sets of no flock) on by their velocities, as they were
        received: what this worker knows of where they are while it steps its own."""
        for s in self.sets:
            if s.flock is None and s.x.size:
                s.x += (seconds * s.v).astype(s.x.dtype)
        self.elapsed += seconds

    def select(self, interval: float) -> int:
        """Pick the candidates in reach of the next SELECT_EVERY narrow phases, ``interval`` s apart,
        out of the frame's; the positions now become the reference a crossing is told by. Returns
        how many are in reach (none: the next SELECT_EVERY steps need no narrow phase)."""
        t0 = time.perf_counter()
        for p in self.pairs:
            ep, et = p.points.edges, p.tris.edges
            p.n_rows = select(p.points.x, p.tris.x, p.tris.triangles, p.cand, len(p.cand), p.thickness,
                              self.speeds[p.a], ep.point_strip, self.speeds[p.b], et.triangle_strip,
                              interval * SELECT_EVERY, p.rows)  # fmt: skip
            if len(p.cand_e):
                p.n_rows_e = select_edges(p.points.x, p.tris.x, ep.ends, et.ends, p.cand_e, len(p.cand_e), p.thickness,
                                          self.speeds[p.a], ep.edge_strip, self.speeds[p.b], et.edge_strip,
                                          interval * SELECT_EVERY, p.rows_e)  # fmt: skip
        for ref, s in zip(self.ref, self.sets, strict=True):
            np.copyto(ref, s.x)
        self.seconds += time.perf_counter() - t0
        return self.n_active

    def resolve(self, interval: float) -> int:
        """The narrow phase over the candidates in reach (``select``) at the sets' current positions,
        ``interval`` s before the next; wakes every sleeping kite of a flock a contact moved. Returns
        the contacts resolved."""
        t0 = time.perf_counter()
        total = 0
        for p in self.pairs:
            if p.halves:
                continue
            if p.n_rows:
                total += resolve(p.points.x, p.points.v, p.wp, p.tris.x, p.tris.v, p.wt, self.ref[p.a], self.ref[p.b],
                                 p.tris.triangles, p.cand, p.rows, p.n_rows, p.thickness, interval, RECOVER, HOLD,
                                 self.iterations, FRICTION, self.moved[p.a], self.moved[p.b])  # fmt: skip
            if p.n_rows_e:
                total += resolve_edges(p.points.x, p.points.v, p.wp, p.tris.x, p.tris.v, p.wt, self.ref[p.a],
                                       self.ref[p.b], p.points.edges.ends, p.tris.edges.ends, p.cand_e, p.rows_e,
                                       p.n_rows_e, p.thickness, interval, RECOVER, HOLD, FRICTION,
                                       self.moved[p.a], self.moved[p.b])  # fmt: skip
        halves = self.halves
        for sweep in range(SWEEPS_HALVES if halves else 0):
            # Gauss-Seidel over every pair in lockstep: a sheet draped over a kite's head is kept
            # from the pinned point by one pair and from the triangles beside it by others
            last = sum(self._resolve_halves(p, interval) for p in halves)
            total += last if sweep == SWEEPS_HALVES - 1 else 0
        if total:
            for s, m in zip(self.sets, self.moved, strict=True):
                if s.flock is not None and m.any():
                    touched = np.flatnonzero(m)
                    s.flock.wake(touched[s.flock._asleep[touched]])
                    m[:] = 0
        self.contacts += total
        self.seconds += time.perf_counter() - t0
        return total

    def _resolve_halves(self, p: Pair, interval: float) -> int:
        (xp0, vp0), (xt0, vt0) = self.start[p.a], self.start[p.b]
        ours_p = p.points.owner == 0  # else the triangles are ours: each side moves only its own
        wp, wt = p.points.inv_mass, p.tris.inv_mass  # both sides' masses share the plane
        total = 0
        if p.n_rows:
            total += resolve_halves(p.points.x, p.points.v, wp, p.tris.x, p.tris.v, wt, xp0, vp0, xt0, vt0,
                                    p.tris.triangles, p.cand, p.rows, p.n_rows, p.thickness, self.elapsed, interval,
                                    RECOVER, HOLD_HALVES, FRICTION, ours_p, self.moved[p.a],
                                    self.moved[p.b])  # fmt: skip
        if p.n_rows_e:
            total += resolve_halves_edges(p.points.x, p.points.v, wp, p.tris.x, p.tris.v, wt, xp0, vp0, xt0, vt0,
                                          p.points.edges.ends, p.tris.edges.ends, p.cand_e, p.rows_e, p.n_rows_e,
                                          p.thickness, self.elapsed, interval, RECOVER, HOLD_HALVES, FRICTION, ours_p,
                                          self.moved[p.a], self.moved[p.b])  # fmt: skip
        return total


def count_penetrating(sets_now: list[Bodies], sets_then: list[np.ndarray], cross_only: bool = True) -> int:
    """The benchmarks' measure: how many points of one kite are within half the pair's thickness of
    another kite's surface in ``sets_now``, or crossed a face of it since ``sets_then`` (each set's
    x at the last frame, (K, 3, N)). Between kites only (a kite against itself is not counted);
    ``cross_only``: only between sets of different owners, else also between kites of one set."""
    travel = 2.0 * max((float(np.abs(s.x - then).max()) for s, then in zip(sets_now, sets_then, strict=True)
                        if s.x.size), default=0.0)  # fmt: skip
    total = 0
    for a, sa in enumerate(sets_now):
        for b, sb in enumerate(sets_now):
            if cross_only and sa.owner == sb.owner:
                continue
            if a == b and sa.x.shape[0] < 2:
                continue
            thick = 0.5 * (sa.thickness + sb.thickness)
            cand = candidates(sa, sb, a == b, 0.0, thick + travel)
            if a == b:  # another kite of the same set only
                cand = cand[cand[:, 0] != cand[:, 2]]
            if not len(cand):
                continue
            out = np.zeros(len(cand), np.uint8)
            total += penetrating(sa.x, sets_then[a], sb.x, sets_then[b], sb.triangles, cand, len(cand), 0.5 * thick,
                                 thick + travel, out)  # fmt: skip
    return total


def compile_kernels(flock_type, dtype=np.float32) -> None:
    """Compile (or load from numba's cache) every contact kernel for flocks of ``dtype``: two tiny
    kites, one just over the other, through a frame's phases and the measure. ``flock_type``:
    kite.flock.Flock (passed in: this module does not import the flocks)."""
    from kite.spec import KiteSpec

    flock = flock_type(KiteSpec(rows=2, cols=3, width_m=0.2, length_m=0.2, pinned="none"),
                       heads=[(0.0, 0.0, 1.0), (0.02, 0.01, 1.004)], dtype=dtype, sleep=False)  # fmt: skip
    flock._v[1, 2] = -0.1
    flock._v[0, 2, 0] = 1.0  # a fold of the first: its self-check path too
    sets = [Bodies.of_flock(flock)]
    remote = Bodies(flock._x.copy(), flock._v.copy(), sets[0].inv_mass, sets[0].triangles, sets[0].grid, 0.01,
                    False, 1, None)  # fmt: skip
    # sync's kernels too: compiled at a worker's first contact in lockstep, they stalled it for 40 s
    # (its peer forgot it 21 times)
    shared = dataclasses.replace(remote, x=remote.x.copy(), shared=True)
    for group in (sets, [*sets, remote], [*sets, shared]):
        contacts = Contacts(group, 1.0 / 60)
        contacts.select(1e-3)
        contacts.resolve(1e-3)
        contacts.carry(1e-3)
        count_penetrating(group, [s.x.copy() for s in group], cross_only=False)
