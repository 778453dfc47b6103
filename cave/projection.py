"""Drawing a screen from a tracked head: the generalized perspective projection, and the same as a
symmetric camera whose picture is cropped, which is what a viser page can show.

Kooima's "Generalized Perspective Projection" (2008): a screen is a rectangle in the scene given by
three corners, lower left ``pa``, lower right ``pb`` and upper left ``pc``; its axes are ``vr``
(right), ``vu`` (up) and ``vn = vr x vu`` (its normal, towards the viewer). For an eye at ``pe`` the
screen's edges, measured in the screen's plane from the foot of the eye's perpendicular, are
``left = vr . (pa - pe)``, ``right = vr . (pb - pe)``, ``bottom = vu . (pa - pe)``,
``top = vu . (pc - pe)``, at the distance ``d = -vn . (pa - pe)``. Every point of the scene is drawn
where the line from the eye through it meets the screen: ``screen_pixel``.

viser has no message for a projection matrix, and its camera is a symmetric frustum (a vertical
field of view and the canvas's aspect). But a camera at the eye looking along ``-vn`` with ``vu``
up is Kooima's ``M @ T`` (its axes are the screen's, its origin the eye), so a wall page is viser's
camera put there by the viewer and drawn through Kooima's ``P`` by the page's script
(viewer/walls.py, viewer/wall.js): the screen's edges scaled to the near plane, which is what
``off_axis_matrix`` builds here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Screen:
    """A projection screen: its name and its corners in scene coordinates (m)."""

    name: str
    lower_left: tuple[float, float, float]
    lower_right: tuple[float, float, float]
    upper_left: tuple[float, float, float]

    def axes(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(vr, vu, vn): the screen's right, up and normal (towards the viewer) unit vectors."""
        pa, pb, pc = (np.asarray(p, float) for p in (self.lower_left, self.lower_right, self.upper_left))
        vr = (pb - pa) / np.linalg.norm(pb - pa)
        vu = (pc - pa) / np.linalg.norm(pc - pa)
        vn = np.cross(vr, vu)
        return vr, vu, vn / np.linalg.norm(vn)

    @property
    def size(self) -> tuple[float, float]:
        """(width, height), m."""
        pa, pb, pc = (np.asarray(p, float) for p in (self.lower_left, self.lower_right, self.upper_left))
        return float(np.linalg.norm(pb - pa)), float(np.linalg.norm(pc - pa))


@dataclass(frozen=True)
class Extents:
    """The screen's edges seen from an eye, in its plane from the foot of the eye's perpendicular (m)."""

    left: float
    right: float
    bottom: float
    top: float
    distance: float  # from the eye to the screen's plane; > 0 when the eye is in front of it


def extents(screen: Screen, eye) -> Extents:
    vr, vu, vn = screen.axes()
    pe = np.asarray(eye, float)
    va = np.asarray(screen.lower_left, float) - pe
    vb = np.asarray(screen.lower_right, float) - pe
    vc = np.asarray(screen.upper_left, float) - pe
    return Extents(float(vr @ va), float(vr @ vb), float(vu @ va), float(vu @ vc), float(-(vn @ va)))


def off_axis_matrix(screen: Screen, eye, near: float = 0.05, far: float = 200.0) -> np.ndarray:
    """(4, 4) Kooima's projection: P @ M @ T, OpenGL clip coordinates of homogeneous scene points."""
    e = extents(screen, eye)
    if e.distance <= 0:
        raise ValueError(f"the eye is behind screen {screen.name!r} (distance {e.distance:.3f} m)")
    k = near / e.distance
    l, r, b, t = e.left * k, e.right * k, e.bottom * k, e.top * k
    P = np.array([[2 * near / (r - l), 0, (r + l) / (r - l), 0], [0, 2 * near / (t - b), (t + b) / (t - b), 0],
                  [0, 0, -(far + near) / (far - near), -2 * far * near / (far - near)], [0, 0, -1, 0]])  # fmt: skip
    vr, vu, vn = screen.axes()
    M = np.eye(4)
    M[0, :3], M[1, :3], M[2, :3] = vr, vu, vn
    T = np.eye(4)
    T[:3, 3] = -np.asarray(eye, float)
    return P @ M @ T


def screen_pixel(screen: Screen, eye, point, pixels: tuple[int, int]) -> tuple[float, float]:
    """Where ``point`` is drawn on ``screen`` of ``pixels`` (width, height), as (x right, y down) px from
    its top left corner: the line from the eye through the point meets the screen there."""
    clip = off_axis_matrix(screen, eye) @ np.append(np.asarray(point, float), 1.0)
    x, y = clip[0] / clip[3], clip[1] / clip[3]  # normalised device coordinates, -1..1 across the screen
    return (x + 1) / 2 * pixels[0], (1 - y) / 2 * pixels[1]


def screen_fov(e: Extents) -> float:
    """The vertical field of view (radians) of a symmetric camera as far from the screen as the eye and
    holding the screen's height: drawn on a canvas as high as the screen's picture, it has Kooima's
    focal length (px), so what a page sizes by its camera's field of view (viser's points) is sized
    as the off-axis frustum draws the rest."""
    return 2 * math.atan((e.top - e.bottom) / 2 / e.distance)
