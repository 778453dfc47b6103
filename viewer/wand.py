"""The wind wand: two rings that aim an arrow, the wind's direction; a slider its speed; wind traces.

In the CAVE a visitor pointed the wand and pressed a button to blow; here a magenta arrow
points where the wind blows, and only the two rings that change that direction are drawn:
the level ring (blue, drei's colour for a turn about z) turns the arrow's heading, the
upright ring (green, a turn about the arrow's own horizontal axis) tilts it up or down. A
turn about the arrow itself would change nothing, so there is no ring for it. The slider is
the speed (0 to 30 m/s); the arrow grows with it. The two rings are two nested viser
transform controls, ``/wand`` (heading, one ring) and ``/wand/tilt`` (tilt, one ring), the
arrow the local +x of the second. Sizes are chosen for the first camera (viewer/scene.py),
about 14 m away: rings of radius ``RING_RADIUS`` drawn ``LINE_PX`` wide and grabbed within a
band four times that (drei's PivotControls), on top of the kites; an arrow whose shaft is a
line ``ARROW_PX`` thick on the screen (unlit, so its colour stays its own), its head a cone.

Every change a person makes goes to ``kites/wind`` (the stored key every worker follows) at
most ``RATE_HZ`` times a second, the final pose always included (``viewer.throttle``), with
the client's name as its origin. Winds set by others (another viewer, a tool) turn the rings
and move the slider, and are never sent back: only a person's own drag or slide is put.

Wind traces, as in the paper's Fig. 9: a few hundred short yellow streaks drifting with the
wind through the CAVE, each living a second or two, drawn as one line-segments node.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np
import viser.transforms as tf

from viewer.scene import HALF, HIGH, LOW, inside
from viewer.throttle import Throttle

SPEED_MAX = 30.0  # m/s on the slider
RATE_HZ = 20.0  # wind puts per second at most
POSITION = (0.0, -HALF + 0.35, 1.25)  # where the wand stands: near the front wall, at hand height
SCALE = 1.6  # the transform controls' scale: drei draws each ring as a quarter circle of radius 0.65 * scale
RING_RADIUS = 0.65 * SCALE  # m
LINE_PX = 12.0  # the rings' width on the screen, px; drei's invisible grab band is 4 times as wide
# Magenta: no kite imagery (viewer/imagery), the traces' yellow, the rings' blue and green nor
# drei's hover yellow is near it.
ARROW_COLOUR = (200, 30, 210)
ARROW_PX = 10.0  # the shaft's thickness on the screen, px: unlit, the same at any distance
ARROW_HEAD = (0.18, 0.4)  # m, the head's (a cone's) radius and length
ARROW_LENGTH = (RING_RADIUS + 0.6, 0.04)  # m at no wind, and m more per m/s: its head past the rings
TRACES = 300
TRACE_COLOUR = (250, 204, 21)
STREAK_S = 0.05  # a streak is the path of this many seconds of wind
STREAK_MIN, STREAK_MAX = 0.03, 0.5  # m
LIFE_S = (0.6, 2.0)


def aim(direction, heading: float = 0.0) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """The two rings' orientations (wxyz) that point the arrow along ``direction`` (any length but zero).

    The heading ring turns about world z by the direction's azimuth, the tilt ring about its
    own y by minus its elevation (a turn about y takes +x down). A vertical direction has no
    azimuth: it keeps ``heading`` (rad), the one shown.
    """
    d = np.asarray(direction, float)
    d = d / np.linalg.norm(d)
    level = float(np.hypot(d[0], d[1]))
    yaw = float(np.arctan2(d[1], d[0])) if level > 1e-9 else heading
    tilt = -float(np.arctan2(d[2], level))
    return _wxyz(tf.SO3.from_z_radians(yaw)), _wxyz(tf.SO3.from_y_radians(tilt))


def aimed(heading_wxyz, tilt_wxyz) -> np.ndarray:
    """(3,) the arrow's direction in world coordinates: the tilt ring's +x, carried by the heading ring."""
    return (tf.SO3(np.asarray(heading_wxyz, float)) @ tf.SO3(np.asarray(tilt_wxyz, float))).as_matrix()[:, 0]


def heading_of(wxyz) -> float:
    """The azimuth (rad) of the heading ring's +x."""
    x = tf.SO3(np.asarray(wxyz, float)).as_matrix()[:, 0]
    return float(np.arctan2(x[1], x[0]))


def _wxyz(rotation: tf.SO3) -> tuple[float, ...]:
    return tuple(float(c) for c in rotation.wxyz)


class Wand:
    """The two rings, the arrow and the slider; ``send(velocity, origin)`` puts a wind."""

    def __init__(self, server, send: Callable[[tuple[float, float, float], str], None], client_name, rate_hz=RATE_HZ):
        self._send = send
        self._client_name = client_name  # ClientHandle -> its name in the key space
        self.throttle = Throttle(rate_hz, lambda wind: send(*wind))
        self.velocity = (0.0, 0.0, 0.0)
        self.by_person = False  # whether a person here set the wind (then only stored winds move the wand)
        self.note = ""  # where the wind shown came from, when it is not a stored one
        rings = dict(scale=SCALE, line_width=LINE_PX, disable_axes=True, disable_sliders=True, depth_test=False)
        # drei draws a ring for each pair of active axes: (x, y) the level ring, (x, z) the upright one.
        self.gizmo = server.scene.add_transform_controls("/wand", active_axes=(True, True, False),
                                                         position=POSITION, **rings)  # fmt: skip
        self.tilt = server.scene.add_transform_controls("/wand/tilt", active_axes=(True, False, True), **rings)
        self.shaft = server.scene.add_line_segments(
            "/wand/tilt/shaft", self._arrow_points(0.0, shaft=True), colors=ARROW_COLOUR, thickness=ARROW_PX,
            thickness_units="screen",
        )  # fmt: skip
        self.arrow = server.scene.add_arrows(
            "/wand/tilt/arrow", self._arrow_points(0.0), colors=ARROW_COLOUR, shaft_radius=0.02,
            head_radius=ARROW_HEAD[0], head_length=ARROW_HEAD[1],
        )  # fmt: skip
        self.slider = server.gui.add_slider("wind (m/s)", 0.0, SPEED_MAX, 0.1, 0.0, hint="the wand's wind speed")
        self.readout = server.gui.add_markdown(self._readout())
        self.gizmo.on_update(self._on_gizmo)
        self.tilt.on_update(self._on_gizmo)
        self.slider.on_update(self._on_slider)

    @staticmethod
    def _arrow_points(speed: float, shaft: bool = False) -> np.ndarray:
        """(1, 2, 3) the arrow from the wand's centre along its +x; ``shaft``: up to where the head begins."""
        length = ARROW_LENGTH[0] + ARROW_LENGTH[1] * speed - (ARROW_HEAD[1] if shaft else 0.0)
        return np.array([[[0.0, 0.0, 0.0], [length, 0.0, 0.0]]], np.float32)

    def direction(self) -> np.ndarray:
        """(3,) where the arrow points now."""
        return aimed(self.gizmo.wxyz, self.tilt.wxyz)

    def _readout(self) -> str:
        v = np.asarray(self.velocity)
        line = f"wind **{np.linalg.norm(v):.1f} m/s** toward ({v[0]:+.1f}, {v[1]:+.1f}, {v[2]:+.1f})"
        return f"{line} · {self.note}" if self.note else line

    def _show(self, speed: float) -> None:
        self.arrow.points = self._arrow_points(speed)
        self.shaft.points = self._arrow_points(speed, shaft=True)
        self.readout.content = self._readout()

    def _changed(self, client) -> None:
        """A person turned a ring or moved the slider: the new wind is theirs."""
        speed = float(self.slider.value)
        self.velocity = tuple(float(c) for c in speed * self.direction())
        self.by_person, self.note = True, ""
        self._show(speed)
        self.throttle.offer((self.velocity, self._client_name(client)), time.monotonic())

    async def _on_gizmo(self, event) -> None:
        if event.client is not None:
            self._changed(event.client)

    async def _on_slider(self, event) -> None:
        if event.client is not None:  # None: set from here (follow), not by a person
            self._changed(event.client)

    def follow(self, velocity, note: str = "") -> None:
        """Show a wind someone else set (or the workers fly in: ``note`` says so), without sending it back."""
        self.note = note
        v = np.asarray(velocity, float)
        speed = float(np.linalg.norm(v))
        self.velocity = tuple(float(c) for c in v)
        if speed > 1e-9:
            self.gizmo.wxyz, self.tilt.wxyz = aim(v, heading_of(self.gizmo.wxyz))
        self.slider.value = round(min(speed, SPEED_MAX), 1)
        self._show(speed)

    def poll(self, now: float) -> None:
        self.throttle.poll(now)


class Traces:
    """Short streaks drifting with the wind through the CAVE; ``step`` moves them and redraws."""

    def __init__(self, scene, n: int = TRACES, seed: int = 2002):
        self._rng = np.random.default_rng(seed)
        self.points = self._spawn(n)  # (n, 3) streak heads, m
        self.age = self._rng.uniform(0, LIFE_S[1], n)
        self.life = self._rng.uniform(*LIFE_S, n)
        self.handle = scene.add_line_segments(
            "/traces", self._segments(np.zeros(3)), colors=TRACE_COLOUR, thickness=2.0, thickness_units="screen",
            visible=False,
        )  # fmt: skip

    def _spawn(self, n: int) -> np.ndarray:
        return LOW + self._rng.uniform(0, 1, (n, 3)) * (HIGH - LOW)

    def _segments(self, wind: np.ndarray) -> np.ndarray:
        speed = float(np.linalg.norm(wind))
        length = np.clip(speed * STREAK_S, STREAK_MIN, STREAK_MAX)
        back = wind / speed * length if speed > 0 else np.zeros(3)
        return np.stack([self.points - back, self.points], axis=1).astype(np.float32)

    def step(self, dt: float, wind) -> None:
        w = np.asarray(wind, float)
        if np.linalg.norm(w) < 0.05:
            self.handle.visible = False
            return
        self.points += w * dt
        self.age += dt
        gone = (self.age > self.life) | ~inside(self.points)
        if gone.any():
            self.points[gone] = self._spawn(int(gone.sum()))
            self.age[gone] = 0.0
            self.life[gone] = self._rng.uniform(*LIFE_S, int(gone.sum()))
        self.handle.points = self._segments(w)
        self.handle.visible = True
