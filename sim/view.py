"""What the displays can see: the live clients' tracked cameras, and which kites fall in their views.

A worker lowers the frame rate of kites that no camera sees (``sim.frames``, "Skipping");
this module decides what is seen. ``Views`` keeps the last pose of every display client
(``kites/display/<client>/camera``) and which clients are alive (liveliness
``kites/alive/display/<client>``). Only a live client's camera counts, so a browser that
closes (its token goes) stops hiding kites at once; with no live camera, everything is seen,
so a plain subscriber or a viewer that publishes no camera gets every moving kite at the full
rate (kites at rest are slowed all the same: ``sim.frames`` decides that, not a view).

    views = Views()
    views.camera("v1-0", codec.decode_camera(payload))
    views.display("v1-0", alive=True)
    seen = views.visible(centres, radii)   # (K, 3) m and (K,) m: bounding spheres -> (K,) bool

Conventions (viser 1.1.1, which the viewer's cameras come from; checked in its source,
``CameraHandle.wxyz`` and ``CameraControls.tsx``): ``wxyz`` rotates camera coordinates to
world coordinates and the camera frame is OpenCV's: it looks along its +z, +x is right and
+y is down; ``fov`` is the vertical field of view in radians (three.js' ``fov``); ``aspect``
is width / height of the canvas. A camera without an aspect is taken to be
``DEFAULT_ASPECT`` wide, wider than any common screen, so a kite at the edge is not lost.

The test is generous on purpose: a kite counts as seen when its bounding sphere, grown by
``MARGIN`` (what a kite and the camera move between two camera reports, 0.1 s apart), cuts
the view pyramid widened by ``FOV_SLACK``. There is no far plane (the viewer draws to 200 m):
a kite beyond it is sent as if seen, which costs bytes but never hides a kite.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from kite import codec

DEFAULT_ASPECT = 2.4  # width / height assumed for a camera that does not say (21:9 screens)
MARGIN = 0.5  # m added to every kite's bounding sphere
FOV_SLACK = 1.1  # both fields of view are widened by this factor
MAX_CAMERAS = 256  # cameras remembered at once; more clients' poses are refused


def look_at_wxyz(position, target, up=(0.0, 0.0, 1.0)) -> tuple[float, float, float, float]:
    """The ``wxyz`` of a camera at ``position`` looking at ``target`` with ``up`` up, built as viser's
    ``CameraHandle`` builds it (camera +z towards the target, +y down), for tools that pose cameras."""
    position, target, up = (np.asarray(a, float) for a in (position, target, up))
    z = (target - position) / np.linalg.norm(target - position)
    y = -(up - (up @ z) * z)
    y /= np.linalg.norm(y)
    m = np.stack([np.cross(y, z), y, z], axis=1)  # columns: the camera's axes in the world
    # The unit quaternion of a rotation matrix, from its largest diagonal term (stable everywhere).
    trace = np.trace(m)
    if trace > 0:
        s = 2 * math.sqrt(1 + trace)
        q = (s / 4, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s)
    else:
        i = int(np.argmax(np.diag(m)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2 * math.sqrt(1 + m[i, i] - m[j, j] - m[k, k])
        v = [0.0, 0.0, 0.0]
        v[i], v[j], v[k] = s / 4, (m[j, i] + m[i, j]) / s, (m[k, i] + m[i, k]) / s
        q = ((m[k, j] - m[j, k]) / s, *v)
    return tuple(float(c) for c in q)


def frustum_planes(camera: codec.Camera) -> np.ndarray:
    """(5, 4) inward planes (unit normal n, offset d; n . p + d >= 0 inside) of ``camera``'s view pyramid:
    the plane through the eye facing forward, then left, right, top and bottom."""
    w, x, y, z = camera.wxyz
    # The rotation matrix of the unit quaternion (w, x, y, z): camera -> world.
    rotation = np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])  # fmt: skip
    right, down, forward = rotation[:, 0], rotation[:, 1], rotation[:, 2]
    half_v = min(FOV_SLACK * camera.fov / 2, math.radians(89.0))
    half_h = min(math.atan(math.tan(half_v) * (camera.aspect or DEFAULT_ASPECT)), math.radians(89.0))
    cv, sv, ch, sh = math.cos(half_v), math.sin(half_v), math.cos(half_h), math.sin(half_h)
    normals = np.array([
        forward,
        ch * right + sh * forward,  # left side: points right of it are inside
        -ch * right + sh * forward,
        cv * down + sv * forward,  # top side (+y is down)
        -cv * down + sv * forward,
    ])  # fmt: skip
    offsets = -normals @ np.asarray(camera.position, float)
    return np.column_stack([normals, offsets])


class Views:
    """The live displays' cameras; see the module docstring."""

    def __init__(self):
        self.cameras: dict[str, codec.Camera] = {}  # client -> its last pose, alive or not, oldest first
        self.alive: set[str] = set()  # display clients whose liveliness token is up
        self._planes: np.ndarray | None = None  # (C, 5, 4) of the cameras that count, cached

    def camera(self, client: str, camera: codec.Camera) -> None:
        """A client's new pose; codec.Rejected when ``MAX_CAMERAS`` live clients already have one.

        A gone client's pose is kept (it counts again if the token comes back, as after a
        router restart, when the viewer does not resend a camera that did not move) until
        room is needed: then the oldest gone client's pose is forgotten.
        """
        if client not in self.cameras and len(self.cameras) >= MAX_CAMERAS:
            gone = next((c for c in self.cameras if c not in self.alive), None)
            if gone is None:
                raise codec.Rejected("too-many-cameras", f"{MAX_CAMERAS} live clients already have one")
            del self.cameras[gone]
        self.cameras.pop(client, None)  # re-inserted last: the dict's order is the order of arrival
        self.cameras[client] = camera
        self._changed(client in self.alive)

    def display(self, client: str, alive: bool) -> None:
        """A client's liveliness token appeared (``alive``) or went: its camera counts, or stops counting."""
        if alive == (client in self.alive):
            return
        if alive:
            self.alive.add(client)
        else:
            self.alive.discard(client)
        self._changed(client in self.cameras)

    def _changed(self, counts: bool) -> None:
        if counts:
            self._planes = None

    @property
    def any(self) -> bool:
        """Whether some camera counts (else every kite is seen)."""
        return self._counted_planes().size > 0

    def _counted_planes(self) -> np.ndarray:
        """(C, 5, 4) the counted cameras' planes (``frustum_planes``), worked out again only after a change."""
        if self._planes is None:
            counted = self.counted
            self._planes = np.stack([frustum_planes(self.cameras[c]) for c in counted]) if counted else np.empty(0)
        return self._planes

    @property
    def counted(self) -> list[str]:
        """The clients whose camera counts: alive, with a pose."""
        return sorted(c for c in self.cameras if c in self.alive)

    def visible(self, centres: np.ndarray, radii: np.ndarray) -> np.ndarray:
        """(K,) bool: does a counted camera see each sphere (``centres`` (K, 3), ``radii`` (K,), m)? All without one."""
        planes = self._counted_planes()
        if planes.size == 0:
            return np.ones(len(radii), bool)
        distance = np.einsum("cpi,ki->cpk", planes[:, :, :3], centres) + planes[:, :, 3:4]  # (C, 5, K)
        inside = (distance >= -(np.asarray(radii) + MARGIN)).all(axis=1)  # (C, K)
        return inside.any(axis=0)


def bounding_spheres(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(centres (K, 3), radii (K,)) of the spheres about each kite's mean point holding all of ``x`` (K, N, 3), m."""
    centres = x.mean(axis=1)
    radii = np.sqrt(((x - centres[:, None, :]) ** 2).sum(axis=2).max(axis=1))
    return centres, radii


@numba.njit(cache=True, error_model="numpy")
def sweep(planes, previous, moved2, centres, radii, spheres: bool) -> None:  # pragma: no cover - compiled
    """One pass over a flock's positions each frame, compiled: 0.25 ms for 150 kites where numpy took 2.8 ms.

    ``planes``: (K, 3, N) positions, one plane per coordinate (``Flock.x.transpose(0, 2, 1)``), m;
    ``previous``: (K, 3, N) the last frame's, overwritten with these. Out: ``moved2`` (K,) the
    largest squared distance a point moved since then (m^2); with ``spheres``, ``centres``
    (K, 3) and ``radii`` (K,) as ``bounding_spheres`` gives them.
    """
    n_kites, _, n = planes.shape
    for k in range(n_kites):
        cx = cy = cz = 0.0
        most = 0.0
        for i in range(n):
            x, y, z = planes[k, 0, i], planes[k, 1, i], planes[k, 2, i]
            dx, dy, dz = x - previous[k, 0, i], y - previous[k, 1, i], z - previous[k, 2, i]
            most = max(most, dx * dx + dy * dy + dz * dz)
            previous[k, 0, i], previous[k, 1, i], previous[k, 2, i] = x, y, z
            cx += x
            cy += y
            cz += z
        moved2[k] = most
        if spheres:
            cx, cy, cz = cx / n, cy / n, cz / n
            far = 0.0
            for i in range(n):
                dx, dy, dz = planes[k, 0, i] - cx, planes[k, 1, i] - cy, planes[k, 2, i] - cz
                far = max(far, dx * dx + dy * dy + dz * dz)
            centres[k, 0], centres[k, 1], centres[k, 2] = cx, cy, cz
            radii[k] = math.sqrt(far)
