"""Every kite of every worker as a few merged meshes: one per colour, across all kites.

Measured on this project's machines (before the merged meshes; `kites bench viewer` measures what
runs now): updating a viser mesh's vertices cost about 27 us per mesh on the server, and one merged
mesh of 100 kites a fifth of the CPU of 100 separate meshes. Each
triangle has one colour (``viewer.imagery``), so the triangles of all kites are grouped by
colour, and each colour's mesh holds only the points its triangles use. A point on the
border of two colours is in both meshes.

``Layout`` is built once per set of kites and imageries: the kites' latest positions are
stacked into one array ``P`` (kite k's points at ``offsets[k]:offsets[k + 1]``), and each
colour's vertices are one gather from it, ``P[gather[c]]``; ``faces[c]`` index those
vertices. A frame then costs one copy per kite into ``P`` and one take for all colours
(``gather_all``: the colours' gathers end to end, mesh c's rows at ``bounds[c]:bounds[c + 1]``).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from numba import njit

from kite.spec import KiteSpec
from kite.topology import build_topology
from viewer import imagery
from viewer.viser_seam import VertexStream, first_released


@dataclass(frozen=True)
class KiteLook:
    """What the mesh needs of one kite: its points, its triangles and their colours."""

    name: str
    n_points: int
    triangles: np.ndarray  # (T, 3) int: point indices of the kite
    colours: np.ndarray  # (T, 3) uint8: each triangle's colour


@lru_cache(maxsize=256)
def _triangles_and_colours(rows: int, cols: int, imagery_name: str) -> tuple[np.ndarray, np.ndarray]:
    topo = build_topology(KiteSpec(rows=rows, cols=cols))
    return topo.triangles, imagery.triangle_colours(imagery_name, topo.uv, topo.triangles)


def look(name: str, rows: int, cols: int, imagery_name: str) -> KiteLook:
    """A rows x cols kite called ``name`` showing ``imagery_name`` (computed once per shape and imagery)."""
    triangles, colours = _triangles_and_colours(rows, cols, imagery_name)
    return KiteLook(name, rows * cols, triangles, colours)


@dataclass(frozen=True, eq=False)
class Layout:
    names: tuple[str, ...]
    offsets: np.ndarray  # (K + 1,) int64: kite k's points are P[offsets[k]:offsets[k + 1]]
    colours: np.ndarray  # (C, 3) uint8: one per mesh
    gather: tuple[np.ndarray, ...]  # C arrays (V_c,) int64: mesh c's vertices are P[gather[c]]
    faces: tuple[np.ndarray, ...]  # C arrays (F_c, 3) uint32 into mesh c's vertices
    owner: tuple[np.ndarray, ...]  # C arrays (V_c,) int32: the kite each vertex belongs to
    gather_all: np.ndarray  # (sum V_c,) int64: the gathers end to end
    bounds: np.ndarray  # (C + 1,) int64: mesh c's vertices are gather_all[bounds[c]:bounds[c + 1]]

    @property
    def n_points(self) -> int:
        return int(self.offsets[-1])

    def span(self, name: str) -> slice:
        """Kite ``name``'s rows of the stack, ``P[span]``: a dict of slices of plain ints, built once
        (the render loop asks for every fresh kite, 6,000 a second at 100 kites; slicing with
        numpy's int64 offsets costs half as much again)."""
        return self._spans[name]

    @functools.cached_property
    def _spans(self) -> dict[str, slice]:
        bounds = self.offsets.tolist()
        return {name: slice(bounds[k], bounds[k + 1]) for k, name in enumerate(self.names)}


def build_layout(kites: list[KiteLook]) -> Layout:
    """The merged meshes of ``kites`` (in that order); see the module docstring."""
    offsets = np.zeros(len(kites) + 1, np.int64)
    offsets[1:] = np.cumsum([k.n_points for k in kites])
    if kites:
        table, codes = np.unique(np.concatenate([k.colours for k in kites]), axis=0, return_inverse=True)
        codes = codes.reshape(-1)
    else:
        table, codes = np.zeros((0, 3), np.uint8), np.zeros(0, np.int64)
    starts = np.zeros(len(kites) + 1, np.int64)
    starts[1:] = np.cumsum([len(k.triangles) for k in kites])
    gather, faces, owner = [], [], []
    for c in range(len(table)):
        g_parts, f_parts, o_parts, count = [], [], [], 0
        for k, kite in enumerate(kites):
            tris = np.asarray(kite.triangles)[codes[starts[k] : starts[k + 1]] == c]
            if not len(tris):
                continue
            used, local = np.unique(tris, return_inverse=True)
            g_parts.append(offsets[k] + used)
            f_parts.append(local.reshape(-1, 3) + count)
            o_parts.append(np.full(len(used), k, np.int32))
            count += len(used)
        gather.append(np.concatenate(g_parts).astype(np.int64))
        faces.append(np.concatenate(f_parts).astype(np.uint32))
        owner.append(np.concatenate(o_parts))
    bounds = np.zeros(len(gather) + 1, np.int64)
    bounds[1:] = np.cumsum([len(g) for g in gather])
    gather_all = np.concatenate(gather) if gather else np.zeros(0, np.int64)
    return Layout(tuple(k.name for k in kites), offsets, table.astype(np.uint8), tuple(gather), tuple(faces),
                  tuple(owner), gather_all, bounds)  # fmt: skip


MM = 1000.0  # vertices travel as int16 millimetres: the meshes are scaled by 1 / MM
MM_LIMIT = 32767.0  # mm: the int16 range; a mesh with a point farther out goes as float32 millimetres
LIMIT = np.float32(MM_LIMIT)


@njit(cache=True, nogil=True, fastmath=True)
def _quantize(flat, q, limit):  # pragma: no cover - compiled
    """q = round(flat * MM) clipped to +-limit, as int16; returns whether a value was clipped.

    flat: (3P,) float32, m. One straight loop, so LLVM vectorizes it (about 20 ns a point).
    """
    outside = False
    for i in range(len(flat)):
        v = flat[i] * np.float32(MM)
        outside |= (v > limit) | (v < -limit)
        v = min(max(v, -limit), limit)
        q[i] = np.int16(np.int32(v + np.float32(32768.5)) - 32768)  # round half up, without a libm call
    return outside


@njit(cache=True, nogil=True, fastmath=True)
def _frame(flat, q, last, offsets, members, changed, gather, out, limit):  # pragma: no cover - compiled
    """One frame's work in one call: ``q`` = ``flat`` (3P,) float32 m as int16 mm (``_quantize``);
    ``changed[c]``: whether mesh c draws a kite whose points (rows offsets[k]:offsets[k + 1])
    differ from ``last``'s (``members`` (C, K) says which kites mesh c draws); and, if any did,
    ``out`` = the (P, 3) points of ``q`` at ``gather`` (every mesh's vertices end to end).
    Returns (whether a value was clipped, whether any mesh changed).

    One call rather than three because at 60 Hz each call starts cold: between frames the
    thread sleeps and the caches go to others, and then a call costs 10 to 30 times what it
    costs in a tight loop (measured: the three calls and an ``any`` 117 to 143 us a frame of 12
    kites, this one 40 to 92 us).
    """
    clipped = _quantize(flat, q, limit)
    changed[:] = False
    moved = False
    for k in range(len(offsets) - 1):
        for i in range(offsets[k] * 3, offsets[k + 1] * 3):
            if q[i] != last[i]:  # a flying kite differs at its first coordinate
                for c in range(members.shape[0]):
                    changed[c] |= members[c, k]
                moved = True
                break
    if moved:
        for i in range(len(gather)):  # a row is 6 bytes: three scalar copies beat np.take's row copy
            p = gather[i] * 3
            out[i, 0] = q[p]
            out[i, 1] = q[p + 1]
            out[i, 2] = q[p + 2]
    return clipped, moved


class KiteMeshes:
    """The viser side of a Layout: one ``add_mesh_simple`` per colour under ``/kites``.

    ``show`` replaces the meshes (a new set of kites or imageries); ``draw`` moves their
    vertices to ``P``, all meshes in one websocket message a frame (``viser_seam.VertexStream``),
    so that the browser never shows a kite with some colours moved and others not. The meshes
    take no pointer events: in the browser a node with a click handler is hit-tested and stops
    the press, so a kite in front of a gizmo would take it; the viewer picks kites from
    scene-level clicks instead.

    Vertices are millimetres (each mesh is scaled by 1 / MM), sent as int16: frames arrive on
    a 1 mm grid (``kite.codec``'s dpcm8), so nothing is lost, and a frame of 100 kites is
    248 kB instead of 497 kB. A mesh with a point more than 32.767 m from the origin goes as
    float32 millimetres for that frame.

    The frames go out on ``stream``: a ``VertexStream`` to the server's pages by default, or one
    with its ``replacing``, ``created`` and ``send`` (``viser_seam.SerializedVertices``: into a
    scene serializer, for ``kites export``).
    """

    ROOT = "/kites"

    def __init__(self, server, stream=None):
        self._server = server
        self._scene = server.scene
        self._handles: list = []
        self.layout: Layout | None = None
        self._members = np.zeros((0, 0), bool)  # (C, K): whether mesh c draws some of kite k
        self._changed = self._narrow = np.zeros(0, bool)  # (C,)
        self._q = np.zeros(0, np.int16)  # (3P,) the stacked kites in mm as last drawn
        self._q_next = np.zeros(0, np.int16)  # (3P,) the next frame's, swapped with _q
        self._pool: list[np.ndarray] = []  # see _frame_buffer
        self._stream = stream if stream is not None else VertexStream(server)

    def show(self, layout: Layout, positions: np.ndarray) -> None:
        self._stream.replacing()
        for handle in self._handles:
            handle.remove()
        self._handles = []
        self.layout = layout
        positions = np.ascontiguousarray(positions, np.float32)
        self._members = np.zeros((len(layout.colours), len(layout.names)), bool)
        for c, owner in enumerate(layout.owner):
            self._members[c, owner] = True
        self._changed = np.zeros(len(layout.colours), bool)  # written by each draw
        self._narrow = np.zeros(len(layout.colours), bool)  # no mesh has a point beyond int16
        self._q = np.empty(3 * layout.n_points, np.int16)
        self._q_next = np.empty_like(self._q)
        _quantize(positions.reshape(-1), self._q, LIMIT)
        for c, colour in enumerate(layout.colours):
            handle = self._scene.add_mesh_simple(
                f"{self.ROOT}/colour-{c}",
                vertices=np.take(positions, layout.gather[c], axis=0) * np.float32(MM),
                faces=layout.faces[c],
                color=tuple(int(x) for x in colour),
                side="double",
                scale=1.0 / MM,
                cast_shadow=False,
                receive_shadow=False,
            )
            self._handles.append(handle)
        self._stream.created(self._handles)

    def draw(self, positions: np.ndarray) -> bool:
        """positions: (layout.n_points, 3) float32, the stacked kites, m. Returns whether an update went out.

        One compiled call (``_frame``): the points to int16 mm, which meshes draw a kite that
        moved since the last draw, and every mesh's vertices gathered end to end into an array of
        ``_frame_buffer``. Mesh c gets the C-contiguous row slice
        ``bounds[c]:bounds[c + 1]`` of it, and the stream sends the slices of the meshes that
        changed as one message; a mesh none of whose kites moved is not sent (as viser's setter
        skips an equal array, but decided per kite instead of one ``np.array_equal`` a mesh).
        """
        layout = self.layout
        if not self._handles:
            return False
        positions = np.ascontiguousarray(positions, np.float32)
        q, last, changed = self._q_next, self._q, self._changed
        every = self._frame_buffer(len(layout.gather_all))
        clipped, moved = _frame(positions.reshape(-1), q, last, layout.offsets, self._members, changed,
                                layout.gather_all, every, LIMIT)  # fmt: skip
        self._q, self._q_next = q, last
        wide = self._narrow
        if clipped:
            far = np.maximum.reduceat(np.abs(positions).max(axis=1), layout.offsets[:-1]) * MM > MM_LIMIT
            wide = (self._members & far).any(axis=1)
        updates = []
        if moved or wide.any():
            bounds = layout.bounds.tolist()
            for c, handle in enumerate(self._handles):
                if wide[c]:
                    updates.append((handle, np.take(positions, layout.gather[c], axis=0) * np.float32(MM)))
                elif changed[c]:
                    updates.append((handle, every[bounds[c] : bounds[c + 1]]))
        self._stream.send(updates)  # also when nothing moved: a page that just connected is sent every mesh
        return bool(updates)

    POOL = 4

    def _frame_buffer(self, n: int) -> np.ndarray:
        """A (n, 3) int16 array that nothing but this pool refers to, to write a frame into.

        Each frame's vertices must be a fresh array: viser keeps views of it as the meshes'
        state, and serializes them from its own thread for a client that connects. But a fresh
        array a frame is page faults on each first touch, and those cost more than the gather. So
        the pool keeps ``POOL`` arrays, and one is reused only once viser holds no view of it
        (``viser_seam.first_released``).
        """
        buffer = first_released(self._pool, n)
        if buffer is not None:
            return buffer
        buffer = np.empty((n, 3), np.int16)
        self._pool = [b for b in self._pool if b.shape[0] == n][-(self.POOL - 1) :] + [buffer]
        return buffer

    def clear(self) -> None:
        self._stream.replacing()
        for handle in self._handles:
            handle.remove()
        self._handles = []
        self.layout = None
