"""Every kite of every worker as a few merged meshes: one per colour, across all kites.

Measured (FACTS.md): updating a viser mesh's vertices costs about 27 us per mesh on the
server, and one merged mesh of 100 kites a fifth of the CPU of 100 separate meshes. Each
triangle has one colour (``viewer.imagery``), so the triangles of all kites are grouped by
colour, and each colour's mesh holds only the points its triangles use. A point on the
border of two colours is in both meshes.

``Layout`` is built once per set of kites and imageries: the kites' latest positions are
stacked into one array ``P`` (kite k's points at ``offsets[k]:offsets[k + 1]``), and each
colour's vertices are one gather from it, ``P[gather[c]]``; ``faces[c]`` index those
vertices. A frame then costs one copy per kite into ``P`` and one take per colour.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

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
    return Layout(tuple(k.name for k in kites), offsets, table.astype(np.uint8), tuple(gather), tuple(faces),
                  tuple(owner))  # fmt: skip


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

    def show(self, layout: Layout, positions: np.ndarray) -> None:
        for handle in self._handles:
            handle.remove()
        self._handles = []
        self.layout = layout
        for c, colour in enumerate(layout.colours):
            handle = self._scene.add_mesh_simple(
                f"{self.ROOT}/colour-{c}",
                vertices=np.take(positions, layout.gather[c], axis=0),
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
        """positions: (layout.n_points, 3) float32, the stacked kites."""
        layout = self.layout
        with self._server.atomic():
            for handle, gather in zip(self._handles, layout.gather, strict=True):
                handle.vertices = np.take(positions, gather, axis=0)  # 5x faster than positions[gather]

    def clear(self) -> None:
        for handle in self._handles:
            handle.remove()
        self._handles = []
        self.layout = None
