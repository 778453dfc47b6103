"""The tracked camera: each browser's pose goes out, and every other browser shows up as an avatar.

In the CAVE the head tracker told the renderer where the visitor stood. Here each browser
client is a visitor named ``<viewer id>-<client id>``: while it is connected it holds a
liveliness token ``kites/alive/display/<name>`` and its camera pose goes to
``kites/display/<name>/camera`` at most ``RATE_HZ`` times a second (the last pose always
sent, and again whenever it has been still for ``REPEAT_S``). Workers use the poses to send less of what
no one sees; viewers draw every *other* live client, wherever its
viewer runs, as a small camera frustum with a head and its name. An avatar goes when its
client's token goes.

Avatars are client-scoped scene nodes (each browser gets its own set, without itself, and without
those within ``NEAR_M`` of its own camera: they would fill its view, and a CAVE's walls all stand
at its one tracked eye).
"""

from __future__ import annotations

import hashlib
import time
from dataclasses import dataclass, field

import numpy as np
import zenoh

from kite import codec, keys
from viewer.throttle import Throttle

RATE_HZ = 10.0  # camera puts per second at most, per client
REPEAT_S = 2.0  # a camera still for this long is put again: a worker that starts later learns what is seen
NEAR_M = 0.5  # an avatar this close to a client's own camera is not drawn for it: the walls of a CAVE share one eye
COLOURS = [(29, 63, 143), (217, 65, 43), (47, 125, 50), (226, 54, 111), (15, 110, 140), (246, 165, 28)]


def avatar_colour(name: str) -> tuple[int, int, int]:
    return COLOURS[hashlib.blake2s(name.encode(), digest_size=2).digest()[0] % len(COLOURS)]


@dataclass
class _Local:
    """One browser connected to this viewer."""

    client: object  # viser ClientHandle
    name: str
    token: zenoh.LivelinessToken
    throttle: Throttle
    shown: dict[str, tuple[object, float]] = field(default_factory=dict)  # other client -> (frame handle, pose time)
    repeat_at: float = 0.0  # time.monotonic() of the next repeat of a still pose
    sent: int = 0  # throttle.sent when last looked at


class Avatars:
    def __init__(self, session: zenoh.Session, viewer_id: str, feed, rate_hz: float = RATE_HZ):
        self._session = session
        self.viewer_id = viewer_id
        self._feed = feed
        self._rate_hz = rate_hz
        self._local: dict[int, _Local] = {}

    def client_name(self, client) -> str:
        return keys.check_name(f"{self.viewer_id}-{client.client_id}", "client")

    @property
    def names(self) -> list[str]:
        """This viewer's clients' names."""
        return [local.name for local in list(self._local.values())]

    def _put(self, name: str, camera) -> None:
        width, height = camera.image_width, camera.image_height  # workers cull kites outside this view
        aspect = min(max(width / height, 1 / codec.MAX_ASPECT), codec.MAX_ASPECT) if width > 0 and height > 0 else None
        payload = codec.encode_camera(camera.position, camera.wxyz, camera.fov, camera.look_at, time=time.time(),
                                      aspect=aspect)  # fmt: skip
        self._session.put(keys.camera(name), payload)

    async def connect(self, client) -> None:
        name = self.client_name(client)
        token = self._session.liveliness().declare_token(keys.alive_display(name))
        local = _Local(client, name, token, Throttle(self._rate_hz, lambda camera: self._put(name, camera)))
        self._local[client.client_id] = local

        async def moved(camera) -> None:
            local.throttle.offer(camera, time.monotonic())

        client.camera.on_update(moved)
        local.throttle.offer(client.camera, time.monotonic())  # on_client_connect follows the first camera report

    async def disconnect(self, client) -> None:
        local = self._local.pop(client.client_id, None)
        if local is not None:
            local.token.undeclare()

    def poll(self, now: float) -> None:
        for local in list(self._local.values()):
            local.throttle.poll(now)
            if local.throttle.sent != local.sent:  # a pose went out: repeat it once it has been still a while
                local.sent, local.repeat_at = local.throttle.sent, now + REPEAT_S
            elif now >= local.repeat_at:
                local.throttle.offer(local.client.camera, now)

    def draw(self) -> None:
        """Add, move and remove each local client's avatars of the other live clients."""
        with self._feed.lock:
            cameras = {name: cam for name, cam in self._feed.cameras.items() if name in self._feed.displays}
        for local in list(self._local.values()):
            scene = local.client.scene
            own = np.asarray(local.client.camera.position, float)
            near = {name for name, cam in cameras.items() if np.linalg.norm(np.subtract(cam.position, own)) < NEAR_M}
            for name in list(local.shown):
                if name not in cameras or name in near:
                    handle, _ = local.shown.pop(name)
                    handle.remove()
            for name, cam in cameras.items():
                if name == local.name or name in near:
                    continue
                shown = local.shown.get(name)
                if shown is None:
                    local.shown[name] = (self._add(scene, name, cam), cam.time)
                elif shown[1] != cam.time:
                    handle = shown[0]
                    handle.position, handle.wxyz = cam.position, cam.wxyz
                    local.shown[name] = (handle, cam.time)

    @staticmethod
    def _add(scene, name: str, cam: codec.Camera):
        colour = avatar_colour(name)
        root = f"/avatars/{name}"
        frame = scene.add_frame(root, show_axes=False, position=cam.position, wxyz=cam.wxyz)
        scene.add_camera_frustum(f"{root}/frustum", fov=cam.fov, aspect=4 / 3, scale=0.3, color=colour,
                                 thickness=2.0, thickness_units="screen")  # fmt: skip
        scene.add_icosphere(f"{root}/head", radius=0.12, color=colour, position=(0.0, 0.0, -0.12))
        scene.add_label(f"{root}/label", name, position=(0.0, -0.28, 0.0), anchor="bottom-center")
        return frame

    def close(self) -> None:
        for local in list(self._local.values()):
            try:
                local.token.undeclare()
            except zenoh.ZError:
                pass
        self._local.clear()
