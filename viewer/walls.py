"""The CAVE's walls: a page per screen, drawn from the tracked head (``kites viewer --cave FILE``).

In the CAVE each rear-projected wall showed the scene "from the user's point of view": the
picture on a wall is where the lines from the tracked eye through the scene meet that wall (the
generalized perspective projection, cave/projection.py). Here each screen of the installation is
a page of viser's client at ``/wall/<screen>``, opened full screen by the browser of the projector
that shows it; pages on several machines, each at its own viewer, make one room.

viser's camera is a symmetric frustum, and viser has no message for a projection matrix, so a wall is
drawn in two halves that meet in the page:

- here, at every head pose (``kites/display/<cave>/head``): the page's camera goes to the eye,
  looking straight at the screen's plane (along its ``-normal``, its ``up`` up), with the vertical
  field of view of a symmetric camera as far from the screen as the eye and as high as it (so that
  what viser sizes by it, points, is sized as on the screen); then the screen's edges as seen from
  the eye go to the page (viser's localStorage message, in the same batch as the camera's, so in the
  same frame);
- in the page (``viewer/wall.js``): three.js draws that camera through the frustum those edges make
  (Kooima's, ``projection.off_axis_matrix``) on a canvas of the window's size and the screen's shape.

For a 3D projector, ``/wall/<screen>/stereo`` holds the screen's left eye's page and its right
eye's side by side, each half the window's width (squeezed, as side-by-side 3D is sent); an eye's page
(``/wall/<screen>/left``, ``/right``) is drawn from half the eye separation along the head's right ear.
Until a head pose arrives the walls are drawn from the installation's ``eye``. A pose behind a
screen (the eye outside the room) leaves that wall as it was, with a line in the log. ``/head`` is
a page whose own camera is the head: walk it with viser's keys (W A S D, Q and E down and up, the
mouse to turn), and its pose is put as the CAVE's head, for a room without a tracker. Walls and head
pages are otherwise clients like any other: each has its avatar token and publishes its camera, so
the workers send full rate what the walls see.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import viser.transforms as tf
import zenoh

from cave.installation import Installation
from cave.projection import Screen, extents, screen_fov
from kite import codec, keys
from kite.codec import Rejected
from viewer import viser_seam
from viewer.throttle import Throttle

log = logging.getLogger("kites.viewer.walls")

WALL_PATH = "/wall/"  # + the screen's name
HEAD_PATH = "/head"
STORE_KEY = "kites-wall"  # viewer/wall.js reads it (with viser's prefix)
HEAD_RATE_HZ = 60.0  # a head page's poses, at most
REDRAW_WAIT_S = 0.5  # a wall page not heard from this long after a pose is sent the next one anyway
PLACED_M = 1e-3  # a page's camera this close to the viewer's initial camera was put there by viser's page
ORIGIN = "head-page"
IDENTITY = (1.0, 0.0, 0.0, 0.0)
# The head's axes (right, forward, up: +x, +y, +z at identity) in a viser camera's (+x right, +y down, +z forward).
HEAD_IN_CAMERA = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


def wall_page() -> str:
    """What goes into a wall page's head after the kiosk script (viewer/page.py)."""
    return "<script>" + Path(__file__).with_name("wall.js").read_text() + "</script>"


EYES = {"left": -1.0, "right": 1.0}  # each eye's page, /wall/<screen>/<eye>: half the separation along the right ear
STEREO = "stereo"  # /wall/<screen>/stereo: both eyes side by side in one window, for a 3D projector
EYE_SEPARATION = 0.065  # m, between the pupils


def pages(installation: Installation) -> dict[str, str]:
    """The viser pages a viewer with ``installation`` serves besides its own: a wall per screen (and one per
    eye of it), and the head."""
    script = wall_page()
    walls = {}
    for s in installation.screens:
        walls[WALL_PATH + s.name] = script
        walls.update({f"{WALL_PATH}{s.name}/{eye}": script for eye in EYES})
    return {**walls, HEAD_PATH: ""}


def documents(installation: Installation) -> dict[str, str]:
    """The plain pages: each screen's stereo page, its left eye's page beside its right eye's (side by side,
    each squeezed to half the width, as a 3D projector takes them)."""
    frame = ('<!doctype html><html><head><meta charset="utf-8"><title>Kites: {name} in stereo</title>'
             "<style>html,body{{margin:0;height:100%;overflow:hidden;background:#000}}"
             "iframe{{border:0;width:50%;height:100%;float:left}}</style></head><body>"
             '<iframe src="left"></iframe><iframe src="right"></iframe></body></html>')  # fmt: skip
    return {f"{WALL_PATH}{s.name}/{STEREO}": frame.format(name=s.name) for s in installation.screens}


def head_of_camera(wxyz) -> tuple[float, float, float, float]:
    """A head pose's orientation (looking along its +y, +z up) from a viser camera's (looking along +z, +y down)."""
    rotation = tf.SO3(np.asarray(wxyz, float)).as_matrix() @ HEAD_IN_CAMERA
    return tuple(float(c) for c in tf.SO3.from_matrix(rotation).wxyz)


class Walls:
    """The wall and head pages of one viewer."""

    def __init__(self, session: zenoh.Session, server, installation: Installation, rejections,
                 eye_separation: float = EYE_SEPARATION):  # fmt: skip
        self.installation = installation
        self.server = server
        self._session = session
        self._rejections = rejections
        self._screens = {WALL_PATH + s.name: (s, 0.0) for s in installation.screens}  # path -> (screen, eye offset)
        for s in installation.screens:
            self._screens.update({f"{WALL_PATH}{s.name}/{eye}": (s, side * eye_separation / 2)
                                  for eye, side in EYES.items()})  # fmt: skip
        self._key = keys.head(installation.name)
        self._lock = threading.Lock()
        self._pose = codec.HeadPose(installation.eye, IDENTITY, "installation", 0.0)
        self._walls: dict[int, _Wall] = {}  # client id -> its wall
        self._heads: dict[int, tuple[object, Throttle]] = {}  # client id -> (client, its poses' rate limit)
        self._behind: set[str] = set()  # screens told once that the eye is behind them
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="kites-viewer-walls", daemon=True)
        self._subscriber = session.declare_subscriber(self._key, self._on_head)
        server.on_client_connect(self._connect)
        server.on_client_disconnect(self._disconnect)
        self._thread.start()

    @property
    def pose(self) -> codec.HeadPose:
        with self._lock:
            return self._pose

    def close(self) -> None:
        self._stop.set()
        self._wake.set()
        self._thread.join(timeout=5.0)
        try:
            self._subscriber.undeclare()
        except zenoh.ZError:
            pass

    # -- the head ---------------------------------------------------------------------------------

    def _on_head(self, sample: zenoh.Sample) -> None:
        if sample.kind != zenoh.SampleKind.PUT:
            return
        try:
            pose = codec.decode_head(sample.payload.to_bytes())
        except Rejected as e:
            self._rejections.add(self._key, e)
            return
        with self._lock:
            self._pose = pose
        self._wake.set()

    def _put_head(self, camera) -> None:
        self._session.put(self._key, codec.encode_head(camera.position, head_of_camera(camera.wxyz), ORIGIN,
                                                       time=time.time()))  # fmt: skip

    def _at_initial(self, position) -> bool:
        """Whether a page's camera is at the viewer's initial one: where viser's page puts it as its controls
        mount, which can come after this aimed it (under load: flaky tests found it, a head page walking from
        there and a wall page drawing from there)."""
        return bool(np.linalg.norm(np.asarray(position, float) - self.server.initial_camera.position) < PLACED_M)

    @staticmethod
    def _place(client, pose: codec.HeadPose) -> None:
        forward = tf.SO3(np.asarray(pose.wxyz, float)).as_matrix()
        try:
            with client.atomic():
                client.camera.position = pose.position
                client.camera.look_at = np.asarray(pose.position) + forward[:, 1]
                client.camera.up_direction = forward[:, 2]
        except (ValueError, RuntimeError) as error:  # a client gone meanwhile
            log.debug("walls: could not place head client %s: %s", client.client_id, error)

    # -- the pages --------------------------------------------------------------------------------

    def _connect(self, client) -> None:
        path = viser_seam.client_path(self.server, client.client_id)
        if path in self._screens:
            wall = _Wall(client, *self._screens[path])
            client.camera.on_update(lambda camera: self._drawn(wall, camera))
            with self._lock:
                self._walls[client.client_id] = wall
            self._wake.set()
        elif path == HEAD_PATH:
            throttle = Throttle(HEAD_RATE_HZ, self._put_head)
            self._place(client, self.pose)
            with self._lock:
                self._heads[client.client_id] = (client, throttle)

            def moved(camera) -> None:
                # a camera at the viewer's initial one is not a head: it is put back at the head, unpublished
                if self._at_initial(camera.position):
                    self._place(client, self.pose)
                else:
                    throttle.offer(camera, time.monotonic())

            client.camera.on_update(moved)

    def _disconnect(self, client) -> None:
        with self._lock:
            self._walls.pop(client.client_id, None)
            self._heads.pop(client.client_id, None)

    def _drawn(self, wall: _Wall, camera) -> None:
        """A wall's page reported its camera: if it is where the last pose put it, the page has drawn that pose."""
        position = np.asarray(camera.position, float)
        reset = self._at_initial(position)
        with self._lock:
            drawn = wall.sent_eye is not None and np.linalg.norm(position - wall.sent_eye) < 1e-4
            wall.drawn = wall.drawn or drawn
            if reset and not drawn and wall.sent_eye is not None:  # its page put the camera back (see _connect)
                wall.pose, wall.drawn = None, True  # aimed again at the next turn of the loop
        if drawn or reset:
            self._wake.set()

    def _aim(self, wall: _Wall, pose: codec.HeadPose, now: float) -> None:
        """Point the wall's camera at its screen from the eye of ``pose``, and give its page the screen's edges."""
        client, screen = wall.client, wall.screen
        wall.pose = pose
        eye = np.asarray(pose.position, float)
        if wall.offset:  # an eye's page: along the head's right ear
            eye = eye + wall.offset * tf.SO3(np.asarray(pose.wxyz, float)).as_matrix()[:, 0]
        e = extents(screen, eye)
        if e.distance <= 1e-3:
            if screen.name not in self._behind:
                self._behind.add(screen.name)
                log.warning("walls: the head at %s is behind screen %r: it keeps its last picture",
                            [round(c, 3) for c in pose.position], screen.name)  # fmt: skip
            return
        self._behind.discard(screen.name)
        _, vu, vn = screen.axes()
        fov = screen_fov(e)
        edges = {"left": e.left, "right": e.right, "bottom": e.bottom, "top": e.top, "distance": e.distance,
                "fov": fov, "time": pose.time, "screen": screen.name}  # fmt: skip
        with self._lock:
            wall.sent_eye, wall.sent_at, wall.drawn = eye, now, False
        try:
            with client.atomic():
                client.camera.position = eye
                client.camera.look_at = eye - vn
                client.camera.up_direction = vu
                client.camera.fov = fov
                client.local_storage.set_item(STORE_KEY, json.dumps(edges))
            client.flush()  # now, not at the end of viser's 1/60 s window
        except (ValueError, RuntimeError) as error:  # a client gone meanwhile, or a degenerate pose
            log.debug("walls: could not aim client %s: %s", client.client_id, error)

    def _loop(self) -> None:
        """Each wall gets the newest pose once its page has drawn the one before (its camera came back where
        it was put), or ``REDRAW_WAIT_S`` after it was sent: a page drawing slower than the tracker measures
        skips poses instead of falling ever further behind."""
        while not self._stop.is_set():
            self._wake.wait(1.0 / HEAD_RATE_HZ)
            self._wake.clear()
            now = time.monotonic()
            with self._lock:
                pose = self._pose
                due = [w for w in self._walls.values()
                       if w.pose is not pose and (w.drawn or now - w.sent_at > REDRAW_WAIT_S)]  # fmt: skip
                heads = list(self._heads.values())
            for _, throttle in heads:
                throttle.poll(now)
            for wall in due:
                self._aim(wall, pose, now)


@dataclass(eq=False)
class _Wall:
    """One wall page: its client, its screen, and the pose it was last sent."""

    client: object
    screen: Screen
    offset: float = 0.0  # m along the head's right ear: an eye's page (stereo), 0 for the head's own
    pose: codec.HeadPose | None = None  # the pose last sent (or found behind the screen)
    sent_eye: np.ndarray | None = None
    sent_at: float = -1e9  # time.monotonic()
    drawn: bool = True  # its page reported the camera of the pose last sent


def describe(installation: Installation, base: str) -> list[str]:
    """One line per page: what a technician opens where."""
    lines = [f"viewer: wall {s.name!r} ({s.size[0]:.2f} x {s.size[1]:.2f} m) at {base}{WALL_PATH}{s.name}"
             for s in installation.screens]  # fmt: skip
    lines.append(f"viewer: in stereo (side by side, for a 3D projector) at {base}{WALL_PATH}<screen>/{STEREO}")
    lines.append(f"viewer: walk the head of CAVE {installation.name!r} with the keyboard at {base}{HEAD_PATH}")
    return lines


MARKER_RGB = (255, 128, 0)  # the calibration's points: a colour nothing else in the room has
SEAM_RGB = (0, 190, 0)  # its lines across the seams between screens
MARKER_SIZE = 0.04  # m across
SCATTER = 60  # points in the room, anywhere in the middle 70% of the screens' bounding box (not its centre)
LIFT = 0.01  # m: the screens' own markers stand this far in front of them (on a screen, a floor hides them)


def calibration_points(installation: Installation) -> np.ndarray:
    """(N, 3) points to align projectors by: each screen's corners and centre, and a scatter in the room."""
    corners = []
    for s in installation.screens:
        pa, pb, pc = (np.asarray(p, float) for p in (s.lower_left, s.lower_right, s.upper_left))
        lift = LIFT * s.axes()[2]
        corners += [p + lift for p in (pa, pb, pc, pb + pc - pa, (pb + pc) / 2)]
    corners = np.array(corners)
    low, high = corners.min(axis=0), corners.max(axis=0)
    # a fixed scatter, so that no two points line up from the room's middle (a lattice would, on its diagonals)
    fractions = np.random.default_rng(2002).uniform(0.15, 0.85, (SCATTER, 3))
    far = np.linalg.norm(fractions - 0.5, axis=1) > 0.12
    return np.vstack([corners, low + (high - low) * fractions[far]])


def seam_lines(installation: Installation) -> np.ndarray:
    """(M, 2, 3) a straight line across each edge that two screens share, slanted, in front of both."""
    def corners(s: Screen) -> list[np.ndarray]:
        pa, pb, pc = (np.asarray(p, float) for p in (s.lower_left, s.lower_right, s.upper_left))
        return [pa, pb, pb + pc - pa, pc]

    def centre(s: Screen) -> np.ndarray:
        return np.mean(corners(s), axis=0)

    room = np.mean([centre(s) for s in installation.screens], axis=0)
    lines = []
    screens = installation.screens
    for i, a in enumerate(screens):
        for b in screens[i + 1:]:
            shared = [p for p in corners(a) if any(np.allclose(p, q, atol=1e-6) for q in corners(b))]
            if len(shared) != 2:
                continue
            m, along = (shared[0] + shared[1]) / 2, shared[1] - shared[0]
            inner = m + 0.35 * (room - m)
            lines.append([inner + 0.6 * (centre(a) - m) + 0.15 * along, inner + 0.6 * (centre(b) - m) - 0.15 * along])
    return np.array(lines).reshape(-1, 2, 3)


def draw_calibration(server, installation: Installation) -> None:
    """The calibration pattern (``--calibrate``): markers to align each projector to its screen, and lines
    that cross from screen to screen, which are straight across a seam only when the walls and the head agree."""
    points = calibration_points(installation)
    server.scene.add_point_cloud("/calibration/points", points.astype(np.float32),
                                 colors=np.tile(np.array(MARKER_RGB, np.uint8), (len(points), 1)),
                                 point_size=MARKER_SIZE, point_shape="circle", precision="float32",
                                 point_shading="flat")  # fmt: skip
    lines = seam_lines(installation)
    if len(lines):
        server.scene.add_line_segments("/calibration/seams", lines.astype(np.float32), colors=SEAM_RGB,
                                       thickness=3.0, thickness_units="screen")  # fmt: skip
