"""Grab a kite: pick it (from the list or by clicking it), move its head with a gizmo, change its imagery.

A click picks the kite with a point within ``PICK_RADIUS`` of the click's ray (a click
elsewhere picks nothing). Clicks come from the whole scene, not from the kite meshes: a mesh
with a click handler would take every press in front of the wand's and the grab's gizmos.

The gizmo appears at the picked kite's head. Dragging it puts an anchor command,
``kites/sim/<worker>/<kite>/anchor`` (``codec.encode_anchor``), at most ``RATE_HZ`` times a
second with the final position always sent; the worker moves the kite's pinned points there
and the kite follows in the frames it sends: the viewer moves nothing itself. Choosing
another imagery puts ``kites/sim/<worker>/<kite>/imagery`` and shows it here at once (the
worker's updated scene entry tells every other viewer).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from viewer.throttle import Throttle

NONE = "(none)"
RATE_HZ = 20.0  # anchor puts per second at most
PICK_RADIUS = 0.25  # m from a click's ray to the nearest point of the kite it picks


@dataclass(frozen=True)
class Target:
    """What the grab needs to know of the picked kite."""

    kite: str
    worker: str
    head: tuple[float, float, float]  # m
    imagery: str


def nearest_kite(positions: np.ndarray, offsets: np.ndarray, origin, direction, within: float = np.inf) -> int | None:
    """The kite (index into ``offsets``) with the point nearest to the ray ``origin + t direction``, t >= 0,
    if that point is within ``within`` (m) of the ray; None otherwise.

    positions: (P, 3) the stacked kites' points; kite k owns ``positions[offsets[k]:offsets[k + 1]]``.
    """
    if len(offsets) < 2 or offsets[-1] == 0:
        return None
    o = np.asarray(origin, float)
    d = np.asarray(direction, float)
    d = d / np.linalg.norm(d)
    rel = positions.astype(float) - o
    t = np.maximum(rel @ d, 0.0)
    distance = np.linalg.norm(rel - t[:, None] * d, axis=1)
    point = int(np.argmin(distance))
    if distance[point] > within:
        return None
    return int(np.searchsorted(offsets, point, side="right") - 1)


class Grab:
    """The kite list, the imagery list and the grab gizmo.

    ``locate(kite) -> Target | None`` tells where a kite is; ``send_anchor(target, head, origin)``
    and ``send_imagery(target, imagery)`` reach its worker; ``client_name(client)`` names a browser.
    """

    def __init__(self, server, imageries, locate: Callable, send_anchor: Callable, send_imagery: Callable,
                 client_name: Callable, rate_hz: float = RATE_HZ):  # fmt: skip
        self._locate = locate
        self._send_imagery = send_imagery
        self._client_name = client_name
        self.throttle = Throttle(rate_hz, lambda anchor: send_anchor(*anchor))
        self.selected: Target | None = None
        gui = server.gui
        self.dropdown = gui.add_dropdown("kite", [NONE], hint="pick a kite (or click one) to grab its head")
        self.imagery = gui.add_dropdown("imagery", list(imageries), disabled=True, hint="what the picked kite shows")
        self.gizmo = server.scene.add_transform_controls(
            "/grab", scale=0.4, disable_rotations=True, depth_test=False, visible=False
        )
        self.dropdown.on_update(self._on_pick)
        self.imagery.on_update(self._on_imagery)
        self.gizmo.on_update(self._on_drag)

    def set_kites(self, names: list[str]) -> None:
        """The kites shown; a picked kite that went is let go."""
        options = (NONE, *names)
        if tuple(self.dropdown.options) != options:
            self.dropdown.options = options  # resets the value (and so the pick) if it is gone
        if self.selected is not None and self.selected.kite not in names:
            self.pick(None)

    def pick(self, kite: str | None) -> None:
        target = self._locate(kite) if kite else None
        self.selected = target
        if target is None:
            self.gizmo.visible = False
            self.imagery.disabled = True
            if self.dropdown.value != NONE:
                self.dropdown.value = NONE
            return
        self.gizmo.position = target.head
        self.gizmo.visible = True
        self.imagery.disabled = False
        if target.imagery in self.imagery.options:
            self.imagery.value = target.imagery
        if self.dropdown.value != target.kite:
            self.dropdown.value = target.kite

    async def _on_pick(self, event) -> None:
        value = self.dropdown.value
        kite = None if value == NONE else value
        if (self.selected.kite if self.selected else None) != kite:
            self.pick(kite)

    async def _on_imagery(self, event) -> None:
        if event.client is None or self.selected is None:
            return  # set from here when a kite was picked
        if self.imagery.value != self.selected.imagery:
            self.selected = Target(self.selected.kite, self.selected.worker, self.selected.head, self.imagery.value)
            self._send_imagery(self.selected, self.imagery.value)

    async def _on_drag(self, event) -> None:
        if event.client is None or self.selected is None:
            return
        head = tuple(float(c) for c in self.gizmo.position)
        self.throttle.offer((self.selected, head, self._client_name(event.client)), time.monotonic())

    def poll(self, now: float) -> None:
        self.throttle.poll(now)
