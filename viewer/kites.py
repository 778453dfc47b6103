"""Every kite of every worker as a few merged meshes: one per colour, across all kites.

Measured (FACTS.md): updating a viser mesh's vertices costs about 27 us per mesh on the
server, and one merged mesh of 100 kites a fifth of the CPU of 100 separate meshes. Each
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

import sys
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from numba import njit
from viser import _messages

from kite.spec import KiteSpec
from kite.topology import build_topology
from viewer import imagery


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

    def index(self, name: str) -> int:
        return self.names.index(name)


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


@njit(cache=True, nogil=True)
def _gather_changed(positions, gather, bounds, last, out, changed):  # pragma: no cover - compiled
    """out = positions[gather], and changed[c]: whether mesh c's rows of out differ from last's."""
    for c in range(len(bounds) - 1):
        moved = False
        for i in range(bounds[c], bounds[c + 1]):
            p = gather[i]
            for j in range(3):
                v = positions[p, j]
                if v != last[i, j]:
                    moved = True
                out[i, j] = v
        changed[c] = moved


def send_vertices(handle, vertices: np.ndarray) -> None:
    """``handle.vertices = vertices`` for a viser 1.1 mesh handle, without copying ``vertices``.

    ``vertices``: (V, 3) float32 C-contiguous, of the handle's current shape, owned by the
    caller and never written again (viser keeps it as the handle's state and as the update
    for clients that connect later). ``handle.vertices = ...`` queues the same
    ``SceneNodeUpdateMessage``, but casts ``vertices``, compares it with the current array,
    copies it into that array and copies it again for the message (a snapshot, in case the
    caller reuses its array), about 25 us a mesh of 4,000 vertices. Unlike the setter it
    does not skip an unchanged array (``KiteMeshes.draw`` does); like it, a removed handle
    raises.
    """
    impl = handle._impl
    if impl.removed:
        raise RuntimeError(f"Cannot assign to 'vertices' on a removed {type(handle).__name__}.")
    current = impl.props.vertices
    if current.shape != vertices.shape or vertices.dtype != np.float32 or not vertices.flags.c_contiguous:
        handle.vertices = vertices  # viser's own path (casts and copies)
        return
    impl.props.vertices = vertices
    impl.api._queue_scene_message(_messages.SceneNodeUpdateMessage(impl.name, {"vertices": vertices}))


class KiteMeshes:
    """The viser side of a Layout: one ``add_mesh_simple`` per colour under ``/kites``.

    ``show`` replaces the meshes (a new set of kites or imageries); ``draw`` moves their
    vertices to ``P``, all meshes in one atomic update (``server.atomic``) so that the browser
    never shows a kite with some colours moved and others not, and viser's event loop is
    woken once a frame instead of once a mesh. ``on_click(mesh_index, event)`` is called for a
    click on any of them.
    """

    ROOT = "/kites"

    def __init__(self, server, on_click=None):
        self._server = server
        self._scene = server.scene
        self._on_click = on_click
        self._handles: list = []
        self.layout: Layout | None = None
        self._last: np.ndarray | None = None  # the vertices last drawn, every mesh's end to end
        self._pool: list[np.ndarray] = []  # see _frame_buffer

    def show(self, layout: Layout, positions: np.ndarray) -> None:
        for handle in self._handles:
            handle.remove()
        self._handles = []
        self.layout = layout
        every = np.take(positions, layout.gather_all, axis=0).astype(np.float32, copy=False)
        self._last = every
        if len(every):  # compile (or load) draw's kernel now rather than at the first draw
            _gather_changed(every[:1], layout.gather_all[:1] * 0, layout.bounds[:2] * 0, every[:1], every[:1].copy(),
                            np.empty(1, bool))  # fmt: skip
        for c, colour in enumerate(layout.colours):
            handle = self._scene.add_mesh_simple(
                f"{self.ROOT}/colour-{c}",
                vertices=every[layout.bounds[c] : layout.bounds[c + 1]],
                faces=layout.faces[c],
                color=tuple(int(x) for x in colour),
                side="double",
                cast_shadow=False,
                receive_shadow=False,
            )
            if self._on_click is not None:
                handle.on_click(self._click_callback(c))
            self._handles.append(handle)

    def _click_callback(self, c: int):
        async def clicked(event) -> None:
            self._on_click(c, event)

        return clicked

    def draw(self, positions: np.ndarray) -> None:
        """positions: (layout.n_points, 3) float32, the stacked kites.

        All meshes' vertices are one take (``np.take`` is 5x faster than ``positions[gather]``)
        into a float32 array of ``_frame_buffer``, and mesh c gets the C-contiguous row slice
        ``bounds[c]:bounds[c + 1]`` of it, which viser serializes without a copy. A mesh whose
        vertices did not change since the last draw is not sent (as viser's setter does, but
        compared during the gather, ``_gather_changed``, instead of one ``np.array_equal`` a
        mesh), and the others through ``send_vertices``.
        """
        layout = self.layout
        if not self._handles:
            return
        every = self._frame_buffer(len(layout.gather_all))
        bounds = layout.bounds
        last = self._last
        if last is None or last.shape != every.shape or positions.dtype != np.float32:
            np.take(positions, layout.gather_all, axis=0, out=every)
            changed = np.ones(len(self._handles), bool)
        else:
            changed = np.empty(len(self._handles), bool)
            _gather_changed(positions, layout.gather_all, bounds, last, every, changed)
        self._last = every
        with self._server.atomic():
            for c, handle in enumerate(self._handles):
                if changed[c]:
                    send_vertices(handle, every[bounds[c] : bounds[c + 1]])

    POOL = 4

    def _frame_buffer(self, n: int) -> np.ndarray:
        """A (n, 3) float32 array that nothing but this pool refers to, to write a frame into.

        Each frame's vertices must be a fresh array: viser keeps views of it (the handles'
        state, the queued update, the latest update kept for clients that connect later) and
        serializes them later from its own thread. But a fresh 500 kB array a frame is page
        faults on each first touch, and those cost more than the take. So the pool keeps
        ``POOL`` arrays, and one is reused only once no view of it is left anywhere: every
        numpy view holds a reference to its base array, so ``sys.getrefcount`` then counts
        only the pool's own reference (and the call's argument).
        """
        for buffer in self._pool:
            if buffer.shape[0] == n and sys.getrefcount(buffer) <= 3:  # the pool, `buffer`, the argument
                return buffer
        buffer = np.empty((n, 3), np.float32)
        self._pool = [b for b in self._pool if b.shape[0] == n][-(self.POOL - 1) :] + [buffer]
        return buffer

    def clear(self) -> None:
        for handle in self._handles:
            handle.remove()
        self._handles = []
        self.layout = None
        self._last = None
