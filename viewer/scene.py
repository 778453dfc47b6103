"""The room: a CAVE-like 10 ft cube outlined, its floor, the lights, and where a visitor first stands.

The 2002 piece flew in a CAVE, a cube of projection walls 10 ft (3.048 m) on a side. Here it
is centred on the origin in x and y with its floor at z = 0 (z up), as in the shipped
scenes; the 9 m tails fly in and out of it.
"""

from __future__ import annotations

import itertools

import numpy as np

CAVE = 3.048  # m: 10 ft
HALF = CAVE / 2
LOW = np.array([-HALF, -HALF, 0.0])
HIGH = np.array([HALF, HALF, CAVE])
CENTRE = (LOW + HIGH) / 2

# The first view: outside the open front wall, a little above head height, the cube and the
# tails around it in view.
CAMERA_POSITION = (9.0, -11.0, 5.0)
CAMERA_LOOK_AT = (0.0, 0.0, 0.3)
CAMERA_FOV = np.radians(55.0)


def cube_edges(low: np.ndarray = LOW, high: np.ndarray = HIGH) -> np.ndarray:
    """(12, 2, 3) the edges of the box from ``low`` to ``high``."""
    corners = np.array(list(itertools.product(*zip(low, high, strict=True))))
    edges = [(i, j) for i, j in itertools.combinations(range(8), 2) if np.count_nonzero(corners[i] != corners[j]) == 1]
    return corners[np.array(edges)]


def inside(points: np.ndarray, low: np.ndarray = LOW, high: np.ndarray = HIGH) -> np.ndarray:
    """(N,) bool: which of (N, 3) ``points`` lie in the cube."""
    return np.all((points >= low) & (points <= high), axis=-1)


def build_room(server) -> None:
    """Add the room, the lights and the initial camera to a viser server."""
    scene = server.scene
    scene.add_line_segments(
        "/room/edges", cube_edges(), colors=(150, 160, 175), thickness=2.0, thickness_units="screen"
    )
    scene.add_grid(
        "/room/floor",
        width=CAVE,
        height=CAVE,
        cell_size=CAVE / 10,
        section_size=CAVE / 2,
        cell_color=(205, 208, 214),
        section_color=(150, 160, 175),
        plane_color=(236, 234, 228),
        plane_opacity=0.55,
        position=(0.0, 0.0, 0.0),
    )
    scene.add_grid(
        "/room/ground",
        infinite_grid=True,
        cell_size=1.0,
        section_size=5.0,
        cell_color=(225, 225, 225),
        section_color=(200, 200, 200),
        fade_distance=60.0,
        position=(0.0, 0.0, -0.002),
    )
    scene.configure_default_lights(enabled=True, cast_shadow=False)
    scene.add_light_ambient("/lights/ambient", intensity=0.6)
    scene.add_light_directional("/lights/sun", intensity=1.2, wxyz=_look_down(), position=(3.0, -4.0, 8.0))
    camera = server.initial_camera
    camera.position = CAMERA_POSITION
    camera.look_at = CAMERA_LOOK_AT
    camera.fov = float(CAMERA_FOV)
    camera.far = 200.0


def _look_down() -> tuple[float, float, float, float]:
    """A light pointing mostly down and a little across the room."""
    import viser.transforms as tf

    return tuple(float(c) for c in (tf.SO3.from_x_radians(np.radians(35)) @ tf.SO3.from_y_radians(0.3)).wxyz)
