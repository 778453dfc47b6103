"""The world the kites fly in, as their scene entries say: the planes they rest on and the water they float in.

Each kite's scene entry carries its scene's planes and water (docs/wire.md, "Scene entry"). The
viewer draws the distinct ones of the kites it shows, and nothing when no entry says (a worker
older than the field, or a scene without them); ``viewer.scene.build_room``'s cube and grids stay.
Everything is drawn over one ``Area``: a square about the room, at least ``AREA_MIN`` m either
side of it and wide enough for every shown kite's head and tail, from the floor (or the lowest
floor or water) to above the highest head.

- A **plane** is one translucent polygon, where it crosses the area's box (the floor at z = 0:
  the square; a wall: a rectangle from the floor to the top), sunk ``SINK`` into its solid side
  so that a tail resting on the plane is drawn on it, not through it, and under the room's
  ground grid (2 mm down).
- The **water** is a translucent blue grid over the square, ending at the walls, its heights the
  surface ``Water.height(x, y, time.time())`` (the wave clock is Unix time: workers step the
  waves at wall-clock time) less ``WATER_SINK``, so that a floating tail is drawn on it, moved
  ``WAVES_HZ`` times a second through viser's own mesh update. Its
  spacing gives the shortest wave ``PER_WAVELENGTH`` vertices, with at most ``MAX_SIDE`` a side;
  a still sea is one flat quad, sent once and free afterwards. Measured for the largest grid
  (9,409 vertices, 4 waves, 30 updates a second, on a busy 2-core machine): 0.5 ms an update in
  the render loop (viser's setter compares and copies the array), 0.6 ms of the process's CPU
  without a browser and about 0.6 ms more per browser (viser's loop packs, compresses and sends
  113 kB): 2 % of a core, and 2 % more per browser, so viser's own path serves (the kites'
  ``VertexStream`` is not needed). The grid is coarse because a page without a GPU draws it
  slowly: in headless chromium's software WebGL a 76 x 76 grid took the page from about 30
  frames a second (a still sea's quad) to 2 to 6.

three.js draws translucent meshes far to near by their origins, so each mesh's origin is where it
lies (a plane's centre, the water's still level): seen from above, the floor is drawn first, the
ground grid over it, the water last.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from kite.codec import SceneEntry
from kite.planes import Plane
from kite.water import Water
from viewer.scene import CAVE

ROOT = "/world"
AREA_MIN = 10.0  # m: the half side of the square drawn, at the least (20 m about the room)
AREA_MAX = 100.0  # m: and at the most
AREA_STEP = 5.0  # m: the half side grows in steps, so that a kite moved a little rebuilds nothing
REACH = 1.0  # m beyond a kite's head and tail that the square still covers
HEADROOM = 1.0  # m above the highest head: the top of a wall
PER_WAVELENGTH = 4  # grid vertices along the shortest wave
MAX_SIDE = 97  # grid vertices along a side of the water at the most: 9,409 vertices, 113 kB an update
WAVES_HZ = 30.0  # water updates a second (the render loop runs at 60)
SINK = 0.004  # m: a plane is drawn this far into its solid side, under what rests on it
# m: the water is drawn this far under its surface, so that a tail floating on it (0.1 mm deep) is drawn
# on it, not half through it: the grid's straight cells stray up to 5 mm from the waves' curve (the
# shipped sea's), an update is up to 1/30 s old (3 mm of its rise), and the depth buffer resolves about
# 2 mm at 20 m.
WATER_SINK = 0.02
MAX_WATERS = 4  # distinct waters drawn at the most (kites of several scenes)
PLANE_COLOUR = (186, 172, 146)  # sand; saturation under 0.25, so no imagery colour is read from it
PLANE_OPACITY = 0.55
WATER_COLOUR = (16, 78, 160)
WATER_OPACITY = 0.6


@dataclass(frozen=True)
class Area:
    """The box everything is drawn in: x and y within +-``half`` m, z from ``bottom`` to ``top``."""

    half: float
    bottom: float
    top: float


@dataclass(frozen=True)
class Sight:
    """What the entries of the shown kites say to draw."""

    planes: tuple[Plane, ...]  # distinct by where they lie (normal and offset)
    waters: tuple[Water, ...]
    area: Area


def sight(entries: Iterable[SceneEntry]) -> Sight:
    """The distinct planes and waters of ``entries`` (in their order) and the area that holds their kites."""
    entries = list(entries)
    planes: dict[tuple, Plane] = {}
    waters: dict[Water, None] = {}
    for entry in entries:
        for plane in entry.planes or ():
            planes.setdefault((plane.normal, plane.offset), plane)
        if entry.water is not None and len(waters) < MAX_WATERS:
            waters[entry.water] = None
    return Sight(tuple(planes.values()), tuple(waters), area(entries, planes.values(), waters))


def area(entries: list[SceneEntry], planes: Iterable[Plane], waters: Iterable[Water]) -> Area:
    """The square about the room that holds every kite's head and tail, the floors and the heads' heights."""
    reach, top = 0.0, CAVE
    for entry in entries:
        if entry.head is None:
            continue
        length = entry.spec.get("length_m")
        length = float(length) if isinstance(length, (int, float)) and math.isfinite(length) else 0.0
        reach = max(reach, abs(entry.head[0]) + length, abs(entry.head[1]) + length)
        top = max(top, entry.head[2] + HEADROOM)
    half = min(max(AREA_MIN, AREA_STEP * math.ceil((reach + REACH) / AREA_STEP)), AREA_MAX)
    bottom = 0.0
    for plane in planes:
        if plane.normal[2] > 0.5:  # a floor: where it crosses the room's vertical
            bottom = min(bottom, plane.offset / plane.normal[2])
        elif plane.normal[2] < -0.5:  # a ceiling
            top = max(top, plane.offset / plane.normal[2])
    for sea in waters:
        bottom = min(bottom, sea.level - 1.0)
    return Area(half, max(bottom, -AREA_MAX), min(top, AREA_MAX))


# -- a plane: its polygon in the area's box ---------------------------------------------------------


def plane_polygon(plane: Plane, box: Area) -> np.ndarray:
    """(V, 3) the corners, in order, of where ``plane`` crosses ``box`` (V = 0 if it misses it), m."""
    n = np.asarray(plane.normal, float)
    centre = np.array([0.0, 0.0, (box.bottom + box.top) / 2])
    origin = centre + (plane.offset - n @ centre) * n  # the box's centre put on the plane
    u = np.cross(n, np.eye(3)[int(np.argmin(np.abs(n)))])
    u /= np.linalg.norm(u)
    v = np.cross(n, u)
    big = 2.0 * (2 * box.half + box.top - box.bottom)  # wider than the box's diagonal
    polygon = [origin + big * (a * u + b * v) for a, b in ((-1, -1), (1, -1), (1, 1), (-1, 1))]
    for axis, low, high in ((0, -box.half, box.half), (1, -box.half, box.half), (2, box.bottom, box.top)):
        polygon = _clip(polygon, axis, low, 1.0)
        polygon = _clip(polygon, axis, high, -1.0)
    return np.array(polygon, float).reshape(-1, 3)


def _clip(polygon: list[np.ndarray], axis: int, bound: float, side: float) -> list[np.ndarray]:
    """Sutherland-Hodgman: the part of the convex ``polygon`` where side * (p[axis] - bound) >= 0."""
    out = []
    for i, p in enumerate(polygon):
        q = polygon[(i + 1) % len(polygon)]
        dp, dq = side * (p[axis] - bound), side * (q[axis] - bound)
        if dp >= 0:
            out.append(p)
        if (dp >= 0) != (dq >= 0):
            out.append(p + (q - p) * (dp / (dp - dq)))
    return out


def plane_mesh(plane: Plane, box: Area) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """(origin (3,), vertices (V, 3) float32 from it, faces (V - 2, 3) uint32: a fan) of the plane's polygon sunk
    SINK into its solid side; None where it misses the box."""
    corners = plane_polygon(plane, box)
    if len(corners) < 3:
        return None
    corners = corners - SINK * np.asarray(plane.normal)
    origin = corners.mean(axis=0)
    fan = np.arange(1, len(corners) - 1, dtype=np.uint32)
    return origin, (corners - origin).astype(np.float32), np.stack([np.zeros_like(fan), fan, fan + 1], axis=1)


# -- the water: a grid whose heights follow the waves ------------------------------------------------


def grid_side(sea: Water, half: float) -> int:
    """Vertices along a side of ``sea``'s grid over a square of half side ``half``: 2 (a quad) without waves."""
    if not sea.waves:
        return 2
    spacing = min(w.wavelength for w in sea.waves) / PER_WAVELENGTH
    return int(min(max(math.ceil(2 * half / spacing) + 1, 2), MAX_SIDE))


def grid(side: int, half: float) -> tuple[np.ndarray, np.ndarray]:
    """(xy (side * side, 2) float64, faces (2 (side - 1)^2, 3) uint32): a square grid, its triangles
    counter-clockwise seen from above."""
    xs = np.linspace(-half, half, side)
    x, y = np.meshgrid(xs, xs, indexing="xy")  # vertex (row i, column j) at index i * side + j: y_i, x_j
    xy = np.stack([x.ravel(), y.ravel()], axis=1)
    corner = (np.arange(side - 1)[:, None] * side + np.arange(side - 1)[None, :]).ravel()
    a, b, c, d = corner, corner + 1, corner + side + 1, corner + side
    faces = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)]).astype(np.uint32)
    return xy, faces


def held_back(xy: np.ndarray, planes: Iterable[Plane]) -> np.ndarray:
    """(V, 2) the points ``xy`` (V, 2) with those behind a wall (a vertical plane) moved onto it: the water
    ends at the walls (a cell across one is squashed to end there, one wholly behind it to nothing)."""
    out = np.array(xy, float)
    for plane in planes:
        nx, ny, nz = plane.normal
        if abs(nz) > 1e-9:
            continue
        depth = plane.offset - (out[:, 0] * nx + out[:, 1] * ny)
        behind = depth > 0
        out[behind] += depth[behind, None] * np.array([nx, ny])
    return out


class WaterMesh:
    """One water's grid on a viser scene; ``update(t)`` moves its heights to ``Water.height`` at wave clock ``t``.

    ``Water.height`` takes a cosine per vertex and wave (4.5 ms for 16,641 vertices and 4 waves on
    this project's 2-core machine); with cos(s - w t) = cos s cos w t + sin s sin w t, each wave's
    A cos s and A sin s are taken once per grid (s = k d . (x, y) + phase), and an update is one
    product of those columns with each wave's cosine and sine of w t (0.05 ms for the largest
    grid). The heights agree with ``Water.height`` to float64's rounding of w t (1e-6 rad at Unix
    times).
    """

    def __init__(self, scene, name: str, sea: Water, half: float, t: float, walls: Iterable[Plane] = ()):
        self.sea = sea
        self.side = grid_side(sea, half)
        xy, faces = grid(self.side, half)
        self.xy = held_back(xy, walls)
        columns = []
        for w in sea.waves:
            s = w.k * (w.direction[0] * self.xy[:, 0] + w.direction[1] * self.xy[:, 1]) + w.phase
            columns += [w.amplitude * np.cos(s), w.amplitude * np.sin(s)]
        self._basis = np.stack(columns, axis=1) if columns else np.zeros((len(self.xy), 0))  # (V, 2 waves)
        self._vertices = np.empty((len(self.xy), 3), np.float32)
        self._vertices[:, :2] = self.xy
        self.time = t  # the wave clock of the heights drawn, s
        self.origin = sea.level - WATER_SINK  # m: the mesh's height; its vertices are the swell above it
        # A copy: the message that adds the mesh is serialized later, on viser's loop, and the buffer moves on.
        self.handle = scene.add_mesh_simple(name, vertices=self.vertices(t).copy(), faces=faces, color=WATER_COLOUR,
                                            opacity=WATER_OPACITY, side="double", cast_shadow=False,
                                            receive_shadow=False, position=(0.0, 0.0, self.origin))  # fmt: skip

    @property
    def moves(self) -> bool:
        return bool(self.sea.waves)

    def vertices(self, t: float) -> np.ndarray:
        """(V, 3) float32: the grid at the surface's height at wave clock ``t`` over the mesh's origin (the
        still level, WATER_SINK under); in one buffer reused: viser copies what it is given (into the mesh's
        state and the message)."""
        out = self._vertices
        out[:, 2] = self._swell(t)
        return out

    def heights(self, t: float) -> np.ndarray:
        """(V,) float64 the surface's height at each grid vertex at wave clock ``t``, m: ``Water.height``'s."""
        return self.sea.level + self._swell(t)

    def _swell(self, t: float) -> np.ndarray:
        clock = np.array([f(w.omega * t) for w in self.sea.waves for f in (math.cos, math.sin)])
        return self._basis @ clock

    def update(self, t: float) -> bool:
        """The heights at ``t``; False (nothing sent) for a still sea."""
        if not self.moves:
            return False
        self.handle.vertices = self.vertices(t)
        self.time = t
        return True

    def remove(self) -> None:
        self.handle.remove()


class World:
    """The planes and waters on ``server``'s scene under ``ROOT``: ``show`` what the entries say, ``draw`` each tick."""

    def __init__(self, server, hz: float = WAVES_HZ):
        self._scene = server.scene
        self._period = 1.0 / hz
        self.sight: Sight | None = None
        self.planes: list = []  # viser mesh handles
        self.waters: list[WaterMesh] = []
        self._drawn = -math.inf  # the wave clock of the last update, s

    def show(self, entries: Iterable[SceneEntry], t: float) -> bool:
        """Draw what ``entries`` (the shown kites') say, at wave clock ``t``; returns whether anything changed."""
        wanted = sight(entries)
        if wanted == self.sight:
            return False
        self.clear()
        self.sight = wanted
        for p, plane in enumerate(wanted.planes):
            mesh = plane_mesh(plane, wanted.area)
            if mesh is not None:
                self.planes.append(self._scene.add_mesh_simple(
                    f"{ROOT}/plane-{p}", vertices=mesh[1], faces=mesh[2], color=PLANE_COLOUR, opacity=PLANE_OPACITY,
                    side="double", cast_shadow=False, receive_shadow=False, position=tuple(mesh[0])))  # fmt: skip
        self.waters = [WaterMesh(self._scene, f"{ROOT}/water-{w}", sea, wanted.area.half, t, wanted.planes)
                       for w, sea in enumerate(wanted.waters)]  # fmt: skip
        self._drawn = t
        return True

    def draw(self, t: float) -> bool:
        """Move the waves to wave clock ``t`` if ``1 / hz`` has passed since the last time (within a tenth, for
        the render loop's ticks); whether anything went out."""
        if 0 <= t - self._drawn < 0.9 * self._period or not any(w.moves for w in self.waters):
            return False
        self._drawn = t
        for water in self.waters:
            water.update(t)
        return True

    def clear(self) -> None:
        for handle in self.planes:
            handle.remove()
        for water in self.waters:
            water.remove()
        self.planes, self.waters, self.sight = [], [], None


__all__ = [
    "Area",
    "Sight",
    "WaterMesh",
    "World",
    "grid",
    "grid_side",
    "held_back",
    "plane_mesh",
    "plane_polygon",
    "sight",
]
