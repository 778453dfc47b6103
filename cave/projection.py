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
up has its image plane parallel to the screen, so the screen is an axis-aligned rectangle of its
picture: a symmetric frustum holding the whole screen (half extents ``W = max(|left|, |right|)``,
``H = max(|bottom|, |top|)``), rendered on a canvas larger than the window and shifted so the
screen's rectangle fills the window, is the off-axis projection exactly (``Crop``). This module is
the arithmetic of both, tested against each other; the wall pages (viewer/walls.py, viewer/wall.js)
use it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import viser.transforms as tf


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


@dataclass(frozen=True)
class Crop:
    """A symmetric camera at the eye, and the part of its picture that is the screen.

    The camera: at the eye, looking along the screen's ``-vn`` with ``vu`` up (``wxyz``, viser's and
    OpenCV's axes: +z forward, +x right, +y down), vertical field of view ``fov``. Its picture is
    ``canvas`` px (width, height, of the frustum's own aspect); the screen's rectangle is the part
    from ``offset`` (x, y px from the picture's top left) of ``pixels`` size, after the picture is
    stretched across by ``stretch`` (1 when the window has the screen's aspect).
    """

    position: tuple[float, float, float]
    wxyz: tuple[float, float, float, float]
    fov: float  # radians, vertical
    canvas: tuple[float, float]  # px
    offset: tuple[float, float]  # px
    stretch: float


def picture(e: Extents, pad: float = 0.0, step: float = 0.0) -> tuple[float, float]:
    """Half the width and half the height (m, in the screen's plane) of the symmetric camera's picture: the
    whole screen, ``pad`` of its half height past it on every side, each then rounded up to a multiple of
    ``step`` of the screen's height, so that a head moving a little keeps the picture's size in pixels."""
    reach = max(abs(e.bottom), abs(e.top))
    half_w, half_h = max(abs(e.left), abs(e.right)) + pad * reach, reach * (1 + pad)
    if step > 0:
        q = step * (e.top - e.bottom)
        half_w, half_h = math.ceil(half_w / q - 1e-9) * q, math.ceil(half_h / q - 1e-9) * q
    return half_w, half_h


def symmetric_fov(e: Extents, pad: float = 0.0, step: float = 0.0) -> float:
    """The vertical field of view (radians) of the symmetric camera at the eye holding ``picture``."""
    return 2 * math.atan(picture(e, pad, step)[1] / e.distance)


def crop(screen: Screen, eye, pixels: tuple[int, int], pad: float = 0.0, step: float = 0.0) -> Crop:
    """The symmetric camera and crop that draw ``screen`` (shown on a window of ``pixels``) from ``eye``; its
    picture is ``picture(pad, step)``."""
    e = extents(screen, eye)
    if e.distance <= 0:
        raise ValueError(f"the eye is behind screen {screen.name!r} (distance {e.distance:.3f} m)")
    fov = symmetric_fov(e, pad, step)
    half_w, half_h = picture(e, pad, step)
    sx, sy = pixels[0] / (e.right - e.left), pixels[1] / (e.top - e.bottom)  # px a metre on the screen
    vr, vu, vn = screen.axes()
    rotation = np.column_stack([vr, -vu, -vn])  # camera axes (right, down, forward) in scene coordinates
    return Crop(
        position=tuple(float(c) for c in np.asarray(eye, float)),
        wxyz=_wxyz(rotation),
        fov=fov,
        canvas=(2 * half_w * sy, 2 * half_h * sy),
        offset=((e.left + half_w) * sx, (half_h - e.top) * sy),
        stretch=sx / sy,
    )


def crop_pixel(c: Crop, point, pixels: tuple[int, int]) -> tuple[float, float]:
    """Where ``point`` lands in the window through ``c``: the symmetric camera's picture, stretched and shifted."""
    rotation = _matrix(c.wxyz)
    q = rotation.T @ (np.asarray(point, float) - np.asarray(c.position, float))  # camera coordinates
    focal = c.canvas[1] / 2 / math.tan(c.fov / 2)  # px
    u = c.canvas[0] / 2 + focal * q[0] / q[2]
    v = c.canvas[1] / 2 + focal * q[1] / q[2]
    return u * c.stretch - c.offset[0], v - c.offset[1]


def _wxyz(m: np.ndarray) -> tuple[float, float, float, float]:
    """A rotation matrix as a unit quaternion (w, x, y, z)."""
    return tuple(float(c) for c in tf.SO3.from_matrix(m).wxyz)


def _matrix(wxyz) -> np.ndarray:
    return tf.SO3(np.asarray(wxyz, float)).as_matrix()
