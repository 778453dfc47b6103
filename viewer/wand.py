"""The wind wand: a gizmo whose orientation is the wind's direction, a slider its speed, and wind traces.

In the CAVE a visitor pointed the wand and pressed a button to blow; here the gizmo's local
+x axis is the wind's direction and the slider its speed (0 to 30 m/s). An arrow on the
gizmo shows it. Every change a person makes goes to ``kites/wind`` (the stored key every
worker follows) at most ``RATE_HZ`` times a second, the final pose always included
(``viewer.throttle``), with the client's name as its origin. Winds set by others (another
viewer, a tool) turn the gizmo and move the slider, and are never sent back: only a
person's own drag or slide is put.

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
TRACES = 300
TRACE_COLOUR = (250, 204, 21)
STREAK_S = 0.05  # a streak is the path of this many seconds of wind
STREAK_MIN, STREAK_MAX = 0.03, 0.5  # m
LIFE_S = (0.6, 2.0)


def direction_wxyz(direction) -> tuple[float, float, float, float]:
    """The shortest rotation taking +x to ``direction`` (any length but zero), as wxyz."""
    d = np.asarray(direction, float)
    d = d / np.linalg.norm(d)
    x = np.array([1.0, 0.0, 0.0])
    dot = float(x @ d)
    if dot < -1 + 1e-9:
        return (0.0, 0.0, 0.0, 1.0)  # half a turn about z
    q = np.concatenate([[1.0 + dot], np.cross(x, d)])
    q /= np.linalg.norm(q)
    return tuple(float(c) for c in q)


def wxyz_direction(wxyz) -> np.ndarray:
    """(3,) the local +x axis of orientation ``wxyz``, in world coordinates."""
    return tf.SO3(np.asarray(wxyz, float)).as_matrix()[:, 0]


class Wand:
    """The gizmo, the arrow and the slider; ``send(velocity, origin)`` puts a wind."""

    def __init__(self, server, send: Callable[[tuple[float, float, float], str], None], client_name, rate_hz=RATE_HZ):
        self._send = send
        self._client_name = client_name  # ClientHandle -> its name in the key space
        self.throttle = Throttle(rate_hz, lambda wind: send(*wind))
        self.velocity = (0.0, 0.0, 0.0)
        self.by_person = False  # whether a person here set the wind (then only stored winds move the wand)
        self.note = ""  # where the wind shown came from, when it is not a stored one
        self.gizmo = server.scene.add_transform_controls(
            "/wand", scale=0.9, disable_axes=True, disable_sliders=True, depth_test=False, position=POSITION
        )
        self.arrow = server.scene.add_arrows(
            "/wand/arrow", self._arrow_points(0.0), colors=TRACE_COLOUR, shaft_radius=0.015, head_radius=0.045,
            head_length=0.12, visible=False,
        )  # fmt: skip
        self.slider = server.gui.add_slider("wind (m/s)", 0.0, SPEED_MAX, 0.1, 0.0, hint="the wand's wind speed")
        self.readout = server.gui.add_markdown(self._readout())
        self.gizmo.on_update(self._on_gizmo)
        self.slider.on_update(self._on_slider)

    @staticmethod
    def _arrow_points(speed: float) -> np.ndarray:
        return np.array([[[0.0, 0.0, 0.0], [0.25 + 0.04 * speed, 0.0, 0.0]]], np.float32)

    def _readout(self) -> str:
        v = np.asarray(self.velocity)
        line = f"wind **{np.linalg.norm(v):.1f} m/s** toward ({v[0]:+.1f}, {v[1]:+.1f}, {v[2]:+.1f})"
        return f"{line} · {self.note}" if self.note else line

    def _show(self, speed: float) -> None:
        self.arrow.points = self._arrow_points(speed)
        self.arrow.visible = speed > 0
        self.readout.content = self._readout()

    def _changed(self, client) -> None:
        """A person moved the gizmo or the slider: the new wind is theirs."""
        speed = float(self.slider.value)
        direction = wxyz_direction(self.gizmo.wxyz)
        self.velocity = tuple(float(c) for c in speed * direction)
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
            self.gizmo.wxyz = direction_wxyz(v)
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
