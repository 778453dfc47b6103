"""The viewer in a real browser: a router, a `kites sim` worker flying scenes/igrid2002.toml,
`kites viewer`, and headless chromium driving the page with a real mouse.

One router, worker, viewer and browser serve the whole module (the worker needs 15 to 25 s
to fly); the main tab is the first client and keeps the viewer's first camera unless a test
says otherwise. What the page shows is read from its pixels; what the mouse does is read from
the key space (the stored wind, the frames, the liveliness tokens, the published cameras).

The mouse is aimed by projecting the gizmos' parts to pixels with the camera pose the viewer
publishes for the tab (``kites/display/<client>/camera``); their sizes are drei's
PivotControls geometry for the scales the viewer gives them (viewer/wand.py's ``SCALE``,
``GRAB_SCALE``). The wand is measured as a visitor meets it, from the first camera: its arrow's
thickness and its rings' extent in a screenshot, its rings' grab band by hovering beside them.
A gizmo is drawn on top of the kites (``depth_test=False``); the kites take no pointer events
(the viewer picks them from scene clicks), but the aim still avoids kite points between the
camera and the gizmo, so that what is pressed is plainly the gizmo. A kite is picked with a
click on one of its points, the wand's gizmo away from it (the gizmo would take the press).

A second chromium is frozen (SIGSTOP on all its processes) while the scene streams: the viewer
drops its client within 30 s and its memory stays within 10%. The last test restarts the viewer
under the main tab without focus (a kiosk's window): it reconnects and shows the kites.

On success the first test writes docs/viewer.png: the twelve kites in the viewer's first view.
"""

from __future__ import annotations

import functools
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import viser.transforms as tf
from PIL import Image
from playwright.sync_api import TimeoutError as PlaywrightTimeout

from kite import codec, keys
from kite.scene import Scene, load_scene
from piece.live import send_signal
from tests import rig
from tests.browser import screen
from tests.browser.screen import Cameras, Tab
from tests.sim import workers
from tests.sim.workers import Watch
from viewer import imagery, wand
from viewer.avatars import avatar_colour
from viewer.wand import POSITION as WAND_POSITION

SCENE = rig.ROOT / "scenes" / "igrid2002.toml"
DOCS_SHOT = rig.ROOT / "docs" / "viewer.png"
VIEWER_COMMAND = (sys.executable, "-m", "piece.cli", "viewer")
VIEWER_ID = "browser"
WORKER = "igrid"

# The gizmos, as viewer/wand.py and viewer/grab.py add them, and drei's PivotControls
# geometry: a rotation ring is a quarter circle of radius 0.65 * scale in its plane, from
# the plane's first axis to its second, drawn line_width px wide and grabbed within 4 times
# that; an axis arrow runs from the centre to ``scale``, its grip line to 0.8 * scale, and
# the plane sliders sit between 0.31 and 0.45 * scale. Its colours: the ring about z
# '#2080ff', about y '#20df80', hovered '#ffff40'.
GRAB_SCALE = 0.4
X, Y, Z = np.eye(3)
# The wand's two rings, the level one first: the tails follow a level wind's turn by metres,
# but hardly feel an updraft along them.
RINGS = ("heading", "tilt")
# As drawn (measured; drei's '#2080ff' and '#20df80' through the page's colour handling).
RING_COLOURS = {"heading": (54, 142, 226), "tilt": (120, 216, 155)}
# What a visitor needs, from the first camera at SIZE (issue 18): a grab target at least 40 px
# across, an arrow at least 6 px thick.
GRAB_PX = 40.0
ARROW_PX = 6.0
GRIP = 0.7 * GRAB_SCALE  # m up the grab gizmo's z arrow: on its grip line, above the plane sliders
TURN = np.radians(-75.0)  # how far along its ring the wand is dragged: the tails answer by metres
SPEED = 3.0  # m/s of the wind the tests set: enough to stream the tails away from the camera
CLEAR_PX = 12.0  # no kite point nearer the camera may project closer than this to where we press

DROP_S = 30.0  # s: a frozen browser is dropped within this
RSS_GROWTH = 0.10  # the viewer's resident memory while a browser is frozen grows at most this fraction

# What "kites are shown" means in pixels, at SIZE (measured: each saturated colour of the
# scene's imageries covers 700 to 20,000 pixels with the kites, at most about 110 without).
KITE_PIXELS = 300
EMPTY_PIXELS = 250


@functools.cache
def scene() -> Scene:
    return load_scene(SCENE)


def scene_kites() -> list[str]:
    return [k.name for k in scene().kites]


def scene_colours() -> list[str]:
    """Every colour of the imageries the scene's kites show."""
    return sorted({c for k in scene().kites for c in imagery.PALETTES[k.spec.imagery]})


def kites_drawn(counts: dict[str, int]) -> bool:
    """Nearly every imagery colour shows on enough pixels (one or two may be hidden by the view)."""
    return sum(n >= KITE_PIXELS for n in counts.values()) >= len(counts) - 2


def wait_for_kites(tab: Tab, timeout: float = 30.0) -> tuple[np.ndarray, dict[str, int]]:
    """The tab's picture once it shows the kites, and its colour counts; fails with the last counts."""
    colours = scene_colours()
    deadline = time.monotonic() + timeout
    while True:
        image = tab.shot()
        counts = screen.hue_counts(screen.scene_part(image), colours)
        if kites_drawn(counts):
            return image, counts
        if time.monotonic() > deadline:
            pytest.fail(f"the page did not show the kites within {timeout} s; imagery colour pixels: {counts}")
        time.sleep(0.3)


def head(frame: codec.Frame) -> np.ndarray:
    """(3,) the kite's head: the middle of its pinned head corners, m."""
    x = frame.positions.reshape(frame.rows, frame.cols, 3)
    return x[[0, -1], 0].mean(axis=0)


def tail_tips(watch: Watch) -> np.ndarray:
    """(3,) the mean over the kites of their tails' ends in their latest frames, m."""
    watch.poll()
    tips = []
    for kite in scene_kites():
        frame = watch.last(kite)
        assert frame is not None, f"no frame of {kite} arrived"
        tips.append(frame.positions.reshape(frame.rows, frame.cols, 3)[:, -1].mean(axis=0))
    return np.mean(tips, axis=0)


def kite_points(watch: Watch, but: str | None = None) -> np.ndarray:
    """(P, 3) the points of every kite (except ``but``) in their latest frames."""
    watch.poll()
    return np.concatenate([watch.last(k).positions for k in scene_kites() if k != but and watch.last(k) is not None])


def clearance(pixel, depth: float, points: np.ndarray, camera: codec.Camera) -> float:
    """Pixels from ``pixel`` to the nearest of ``points`` that is nearer the camera than ``depth`` (+0.3 m)."""
    pixels, depths = screen.project(points, camera)
    front = depths < depth + 0.3
    return float(np.min(np.linalg.norm(pixels[front] - pixel, axis=1))) if front.any() else np.inf


def away_from(camera: codec.Camera, turn_deg: float = 0.0) -> np.ndarray:
    """A horizontal wind of SPEED blowing the way the camera looks, turned by ``turn_deg`` about +z.

    Within about 45 degrees of the camera's own direction it streams the tails away from the camera.
    """
    look = np.asarray(camera.look_at) - np.asarray(camera.position)
    look[2] = 0.0
    return SPEED * tf.SO3.from_z_radians(np.radians(turn_deg)).as_matrix() @ (look / np.linalg.norm(look))


def ring_axes(ring: str, wind) -> tuple[np.ndarray, np.ndarray]:
    """(first axis, second axis) in the world of one of the wand's rings while it shows ``wind``.

    The heading ring runs in its gizmo's xy plane from the arrow's heading to 90 degrees left of
    it; the tilt ring in the tilt gizmo's zx plane, from its z to its x, the arrow.
    """
    heading, tilt = (tf.SO3(np.asarray(q)).as_matrix() for q in wand.aim(wind))
    if ring == "heading":
        return heading @ X, heading @ Y
    return heading @ tilt @ Z, heading @ tilt @ X


def ring_axis(ring: str, wind) -> np.ndarray:
    """(3,) the axis the ring turns the wind about."""
    return np.cross(*ring_axes(ring, wind))


def ring_points(ring: str, angles, wind) -> np.ndarray:
    """(N, 3) the points at ``angles`` (radians from its first axis) on one of the wand's rings, m."""
    e1, e2 = ring_axes(ring, wind)
    a = np.asarray(angles, float)[:, None]
    return np.asarray(WAND_POSITION) + wand.RING_RADIUS * (np.cos(a) * e1 + np.sin(a) * e2)


def arrow_points(wind, fractions) -> np.ndarray:
    """(N, 3) points on the wand's arrow at ``fractions`` of its length, m."""
    speed = float(np.linalg.norm(wind))
    length = wand.ARROW_LENGTH[0] + wand.ARROW_LENGTH[1] * speed
    direction = np.asarray(wind, float) / speed
    return np.asarray(WAND_POSITION) + length * np.asarray(fractions, float)[:, None] * direction


def across(mask: np.ndarray, pixel, normal, reach: float = 40.0) -> int:
    """How many pixels of ``mask`` (H, W) lie on the line through ``pixel`` along ``normal``, within ``reach``."""
    offsets = np.arange(-reach, reach + 1.0)
    xs, ys = (np.rint(pixel[i] + offsets * normal[i]).astype(int) for i in range(2))
    keep = (xs >= 0) & (xs < mask.shape[1]) & (ys >= 0) & (ys < mask.shape[0])
    return int(mask[ys[keep], xs[keep]].sum())


def colour_mask(image: np.ndarray, rgb, tolerance: float = 60.0) -> np.ndarray:
    return np.linalg.norm(image - np.asarray(rgb, float), axis=-1) < tolerance


def measure_wand(tab: Tab, camera: codec.Camera, wind) -> dict[str, float]:
    """The wand as the tab shows it while it shows ``wind``, px: the arrow's thickness (the median
    across its shaft), each ring's drawn extent (width x height of its pixels near its arc) and
    thickness, and how wide its grab band is (the ring turns the hover colour with the pointer
    this far either side of its middle; probed at GRAB_PX / 2)."""
    image = tab.shot()
    sizes: dict[str, float] = {}
    head_part = wand.ARROW_HEAD[1] / (wand.ARROW_LENGTH[0] + wand.ARROW_LENGTH[1] * float(np.linalg.norm(wind)))
    (start, end), _ = screen.project(arrow_points(wind, [0.0, 1.0]), camera)
    along = (end - start) / np.linalg.norm(end - start)
    normal = np.array([-along[1], along[0]])
    shaft, _ = screen.project(arrow_points(wind, np.linspace(0.15, 0.95 - head_part, 12)), camera)
    magenta = colour_mask(image, wand.ARROW_COLOUR)
    # The rings (drawn on top) and kites in front cross parts of it: its thickness where it shows whole.
    thickness = [across(magenta, px, normal) for px in shaft]
    sizes["arrow thickness"] = float(max(thickness))
    sizes["arrow shown"] = float(np.mean(np.asarray(thickness) > 0))
    sizes["arrow length"] = float(np.linalg.norm(end - start))
    for ring in RINGS:
        arc, _ = screen.project(ring_points(ring, np.linspace(0, np.pi / 2, 33), wind), camera)
        mask = colour_mask(image, RING_COLOURS[ring])
        ys, xs = np.nonzero(mask)
        near = np.min(np.linalg.norm(np.stack([xs, ys], 1)[:, None] - arc[None], axis=2), axis=1) < 2 * wand.LINE_PX
        sizes[f"{ring} ring width"] = float(np.ptp(xs[near]) + 1) if near.any() else 0.0
        sizes[f"{ring} ring height"] = float(np.ptp(ys[near]) + 1) if near.any() else 0.0
        tangent = (arc[20] - arc[12]) / np.linalg.norm(arc[20] - arc[12])
        sizes[f"{ring} ring thickness"] = float(across(mask, arc[16], [-tangent[1], tangent[0]], reach=30))
    return sizes


def grab_band(tab: Tab, camera: codec.Camera, wind, ring: str, half: float) -> list[bool]:
    """Whether the ring turns the hover colour with the pointer ``half`` px either side of its middle (45 deg)."""
    arc, _ = screen.project(ring_points(ring, np.radians([40.0, 45.0, 50.0]), wind), camera)
    tangent = (arc[2] - arc[0]) / np.linalg.norm(arc[2] - arc[0])
    normal = np.array([-tangent[1], tangent[0]])
    hovered = []
    for side in (-1.0, 1.0):
        tab.page.mouse.move(*(arc[1] + side * half * normal))
        tab.page.wait_for_timeout(600)  # a frame or two at SwiftShader's rate
        window = screen.window(tab.shot(), arc[1], half=(60, 60))
        hovered.append(int(hover_mask(window).sum()) >= 20)
    tab.page.mouse.move(20, screen.SIZE[1] - 20)  # away: over the floor, nothing to hover
    tab.page.wait_for_timeout(300)
    return hovered


def hover_mask(image: np.ndarray) -> np.ndarray:
    """(H, W) bool: drei's hover yellow ('#ffff40', paler as drawn), not the traces' (250, 204, 21) nor white."""
    r, g, b = (image[..., i] for i in range(3))
    return (r > 225) & (g > 225) & (b < 200)


def put_wind(session, velocity) -> None:
    session.put(keys.WIND, codec.encode_wind(velocity, origin="browser-test", time=time.time()))


def stored_wind(session) -> codec.Wind | None:
    stored = rig.get_all(session, keys.WIND)
    return codec.decode_wind(stored[keys.WIND]) if keys.WIND in stored else None


def alive_displays(session) -> set[str]:
    replies = session.liveliness().get(keys.ALIVE_DISPLAYS, timeout=2.0)
    return {keys.parse_alive_display(str(r.ok.key_expr)) for r in replies if r.ok is not None}


def drag(page, start, path, settle_ms: int = 150) -> None:
    """A real mouse drag: press at ``start``, move through ``path`` (pixels), release."""
    page.mouse.move(*start)
    page.mouse.down()
    for point in path:
        page.mouse.move(*point, steps=2)
    page.wait_for_timeout(settle_ms)  # the browser sends drag updates at most every 50 ms
    page.mouse.up()


class ViewerProcess:
    """`kites viewer` on one port, stopped and started again at will; its files in ``folder``."""

    def __init__(self, folder: Path, endpoint: str):
        self.folder, self.endpoint, self.port = folder, endpoint, rig.free_port()
        self.proc: subprocess.Popen | None = None
        self.starts = 0

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    @property
    def report(self) -> Path:
        return self.folder / f"viewer-{self.starts}.json"

    def start(self, timeout: float = 30.0) -> None:
        self.starts += 1
        out, err = self.folder / f"viewer-{self.starts}.out", self.folder / f"viewer-{self.starts}.err"
        command = [*VIEWER_COMMAND, "--connect", self.endpoint, "--host", "127.0.0.1", "--port", str(self.port),
                   "--viewer-id", VIEWER_ID, "--report", str(self.report)]  # fmt: skip
        with open(out, "wb") as stdout, open(err, "wb") as stderr:
            self.proc = subprocess.Popen(command, cwd=rig.ROOT, stdin=subprocess.DEVNULL, stdout=stdout,
                                         stderr=stderr)  # fmt: skip
        deadline = time.monotonic() + timeout
        try:
            while "viewer: http://" not in out.read_text():
                if self.proc.poll() is not None or time.monotonic() > deadline:
                    raise RuntimeError(f"kites viewer did not serve within {timeout} s:\n{err.read_text()[-3000:]}")
                time.sleep(0.05)
            served = out.read_text().split("viewer: ", 1)[1].split()[0]
            assert served == self.url, f"the viewer serves {served}, not {self.url} (port taken?)"
        except BaseException:
            self.stop()
            raise

    def stop(self) -> int | None:
        return rig.stop(self.proc, timeout=10.0) if self.proc is not None else None


# -- the stack, once per module ---------------------------------------------------------------------


@pytest.fixture(scope="module")
def folder(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("browser")


@pytest.fixture(scope="module")
def hub(folder):
    with rig.router_running(folder) as running:
        yield running


@pytest.fixture(scope="module")
def session(hub):
    with rig.client(hub.endpoint) as opened:
        yield opened


@pytest.fixture(scope="module")
def cameras(session):
    published = Cameras(session)
    try:
        yield published
    finally:
        published.close()


@pytest.fixture(scope="module")
def viewer(folder, hub):
    process = ViewerProcess(folder, hub.endpoint)
    process.start()
    try:
        yield process
    finally:
        process.stop()


@pytest.fixture(scope="module")
def browser():
    with screen.chromium() as chromium:
        yield chromium


@pytest.fixture(scope="module")
def tab(browser, viewer, cameras):
    """The main tab: the viewer's first client, at the viewer's first camera."""
    opened = screen.open_tab(browser, viewer.url, cameras)
    try:
        yield opened
    finally:
        opened.close()


@pytest.fixture(scope="module")
def empty_scene(tab) -> np.ndarray:
    """The main tab's picture before any worker flies: the room alone."""
    tab.page.wait_for_timeout(1500)
    return tab.shot()


@pytest.fixture(scope="module")
def worker(folder, hub, empty_scene):
    flying = workers.start_worker(folder, hub.endpoint, WORKER, SCENE)
    try:
        yield flying
    finally:
        rig.stop(flying.proc, timeout=10.0)


@pytest.fixture(scope="module")
def watch(hub, worker):
    with Watch(hub.endpoint, WORKER) as watching:

        def every_kite():
            watching.poll()
            return all(watching.last(kite) is not None for kite in scene_kites())

        rig.wait_until(every_kite, 10.0, 0.05)
        yield watching


# -- the tests ------------------------------------------------------------------------------------------


def test_the_canvas_shows_the_kites_in_their_imagery_colours(tab, session, empty_scene, worker):
    empty = screen.hue_counts(screen.scene_part(empty_scene), scene_colours())
    assert max(empty.values()) <= EMPTY_PIXELS, f"the empty room already shows imagery colours: {empty}"

    image, counts = wait_for_kites(tab)
    differs = screen.changed(screen.scene_part(image), screen.scene_part(empty_scene)).mean()
    assert differs > 0.04, f"only {differs:.1%} of the scene changed when the kites came"
    n = len(scene_kites())
    tab.page.wait_for_function(f"() => document.body.innerText.includes('{n} kites in')", timeout=15000)

    # No wind is stored yet: the wand shows the one the worker flies in, the scene's own.
    assert stored_wind(session) is None
    speed = f"wind {np.linalg.norm(scene().wind):.1f} m/s"
    tab.page.wait_for_function(f"() => document.body.innerText.includes('{speed}')", timeout=10000)
    assert "the scene's wind (none stored)" in tab.page.inner_text("body")

    # For the picture: the same wind, stored.
    put_wind(session, scene().wind)
    tab.page.wait_for_timeout(3000)
    tab.dismiss_notices()
    tab.page.wait_for_timeout(500)
    shot = tab.shot()
    assert kites_drawn(screen.hue_counts(screen.scene_part(shot), scene_colours()))
    Image.fromarray(shot.astype(np.uint8)).save(DOCS_SHOT)


def test_the_wand_is_plain_from_the_first_camera_and_dragging_its_ring_turns_the_stored_wind_and_the_kites(
    tab, session, cameras, watch
):
    camera = cameras.settled(tab.name)
    first = screen.project(WAND_POSITION, camera)[1][0]
    assert first > 12.0, f"the main tab's camera moved: the wand is {first:.1f} m away"
    # Not straight away from the camera: the arrow would point along the view, and the tilt
    # ring be seen edge-on.
    start = away_from(camera, -40.0)
    put_wind(session, start)
    tab.page.wait_for_function(f"() => document.body.innerText.includes('wind {SPEED:.1f} m/s')", timeout=10000)
    watch.wait_status(lambda s: np.allclose(s.wind, start, atol=1e-3), timeout=5.0)
    time.sleep(2.0)  # the tails swing into the new wind
    tips_a = tail_tips(watch)

    # What a visitor sees: an arrow, two rings, each grabbed within GRAB_PX across.
    sizes = measure_wand(tab, camera, start)
    bands = {ring: grab_band(tab, camera, start, ring, GRAB_PX / 2) for ring in RINGS}
    print("wand, px from the first camera:", {k: round(v, 1) for k, v in sizes.items()}, "grab band", bands)
    assert sizes["arrow thickness"] >= ARROW_PX, f"the wind's arrow is thin: {sizes}"
    for ring in RINGS:
        extent = max(sizes[f"{ring} ring width"], sizes[f"{ring} ring height"])
        assert extent >= GRAB_PX, f"the {ring} ring is small: {sizes}"
        assert all(bands[ring]), f"the {ring} ring is not grabbed {GRAB_PX / 2:.0f} px either side of it: {bands}"
    tips_b = tail_tips(watch)

    def ring_point(ring: str, angle: float) -> np.ndarray:
        return ring_points(ring, [angle], start)[0]

    def aims(camera: codec.Camera) -> list[tuple[float, float, str, float, np.ndarray]]:
        """(facing, clearance px, ring, start angle, pixel) where a press would take a ring, in TURNING order.

        ``facing`` is |cos| of the angle between the line of sight and the ring's axis: a ring
        seen nearly edge-on turns by wild amounts for a pixel of mouse.
        """
        points, found = kite_points(watch), []
        for ring in RINGS:
            axis = ring_axis(ring, start)
            for a0 in np.radians([45.0, 25.0, 65.0]):
                at = ring_point(ring, a0)
                pixel, depth = screen.project(at, camera)
                sight = (at - np.asarray(camera.position)) / np.linalg.norm(at - np.asarray(camera.position))
                facing, clear = abs(float(sight @ axis)), clearance(pixel[0], depth[0], points, camera)
                if screen.in_scene(pixel[0]) and facing > 0.2 and clear >= CLEAR_PX:
                    found.append((facing, clear, ring, a0, pixel[0]))
        return sorted(found, key=lambda f: (RINGS.index(f[2]), -f[1]))

    tried, wind = [], None
    for _attempt in range(3):
        camera = cameras.settled(tab.name)  # a press that missed the ring orbited the camera
        choices = [c for c in aims(camera) if (c[2], c[3]) not in [(t[0], t[1]) for t in tried]]
        assert choices, f"kites hide every ring of the wand, or it is seen edge-on; tried {tried}"
        facing, clear, ring, a0, pixel = choices[0]
        path, _ = screen.project(ring_points(ring, a0 + TURN * np.linspace(0.2, 1.0, 5), start), camera)
        drag(tab.page, pixel, path)
        tried.append((ring, a0, round(facing, 2), round(clear)))

        def moved():
            w = stored_wind(session)
            return w if w is not None and w.origin == tab.name else None

        try:
            wind = rig.wait_until(moved, 3.0, 0.1)
            break
        except TimeoutError:
            continue
    assert wind is not None, f"no drag on a ring put a wind; tried (ring, start, facing, clearance px): {tried}"
    ring = tried[-1][0]

    # The wind turned about the ring's axis, the way the mouse went, and kept its speed.
    velocity = np.asarray(wind.velocity)
    axis = ring_axis(ring, start)
    turned = np.degrees(np.arctan2(np.cross(start, velocity) @ axis, start @ velocity))
    assert np.linalg.norm(velocity) == pytest.approx(SPEED, abs=0.05)
    assert abs(velocity @ axis) < 0.05 * SPEED, f"the wind left the {ring} ring's plane: {velocity}"
    assert -120.0 < turned < -30.0, f"the wind turned {turned:.0f} degrees on the {ring} ring, not about -75"

    # The worker flies in it, and the tails swing toward the change.
    watch.wait_status(lambda s: np.allclose(s.wind, velocity, atol=1e-3), timeout=5.0)
    change = (velocity - start) * [1, 1, 0]  # a tail hangs along a vertical wind: only the level part moves it
    change /= np.linalg.norm(change)
    drift_before = abs(float((tips_b - tips_a) @ change))  # still swinging into the first wind

    def swung():
        shift = float((tail_tips(watch) - tips_b) @ change)
        return shift if shift > max(0.5, drift_before + 0.4) else None

    try:
        rig.wait_until(swung, 8.0, 0.2)
    except TimeoutError:
        shift = float((tail_tips(watch) - tips_b) @ change)
        pytest.fail(f"the tails moved {shift:.2f} m toward the wind's change (before it: {drift_before:.2f} m)")


def azimuth_turned(before: codec.Camera, after: codec.Camera) -> float:
    """The angle (rad, 0 to pi) the camera turned about the vertical through its look-at point."""
    a = np.subtract(before.position, before.look_at)[:2]
    b = np.subtract(after.position, after.look_at)[:2]
    return float(np.arccos(np.clip(np.dot(a, b) / (np.linalg.norm(a) * np.linalg.norm(b)), -1.0, 1.0)))


def test_two_pages_see_each_others_camera_avatars(browser, tab, viewer, session, cameras, watch):
    # In still air the tails hang below their heads, out of the sky where the cameras see each other.
    put_wind(session, (0.0, 0.0, 0.0))
    highest_head = max(k.head[2] for k in scene().kites)
    rig.wait_until(lambda: kite_points(watch)[:, 2].max() < highest_head + 0.1, 15.0, 0.2)
    tab.page.bring_to_front()
    alone = tab.shot()
    other = screen.open_tab(browser, viewer.url, cameras)
    try:
        assert {tab.name, other.name} <= alive_displays(session)
        assert {tab.name, other.name} <= set(cameras.latest), "both clients' cameras are published"

        # Orbit the other tab's camera half a turn (camera-controls: a drag across half the
        # canvas height turns it by pi), so that each camera looks at the other across the CAVE.
        # The turn is waited for, not a pause in the poses: a tab's camera moves in its animation
        # frames, which a loaded machine spaces out, and a fresh-clone run once took a pause
        # half way through the turn for its end (a quarter turn, the other camera off-screen).
        height = screen.SIZE[1]
        start = cameras.settled(other.name)
        other.page.bring_to_front()
        drag(other.page, (80, height - 60), [(80 + height / 2 * k / 8, height - 60) for k in range(1, 9)])

        def turn() -> float:
            cameras.poll()
            return azimuth_turned(start, cameras.latest[other.name])

        try:
            rig.wait_until(lambda: turn() > np.radians(170), 20.0, 0.1)
        except TimeoutError:
            pytest.fail(f"the drag turned the other camera {np.degrees(turn()):.0f} deg, not half a turn")
        mine, theirs = cameras.settled(tab.name), cameras.settled(other.name)
        assert azimuth_turned(start, theirs) > np.radians(170)
        assert np.linalg.norm(np.subtract(mine.position, theirs.position)) > 5.0, "the other camera did not move"
        other.page.wait_for_timeout(1000)  # avatars are drawn at 10 Hz

        seen = {}
        for viewer_tab, camera, shown in ((tab, mine, theirs), (other, theirs, mine)):
            pixel, depth = screen.project(shown.position, camera)
            assert depth[0] > 0 and screen.in_scene(pixel[0]), f"{viewer_tab.name} cannot see {shown}: {pixel[0]}"
            seen[viewer_tab.name] = (viewer_tab.shot(), pixel[0])

        picture, pixel = seen[tab.name]
        near = screen.window(picture, pixel)
        colour = screen.near_colour(near, avatar_colour(other.name))
        before = screen.near_colour(screen.window(alone, pixel), avatar_colour(other.name))
        assert colour >= 20 and before <= 5, f"{tab.name} shows no avatar of {other.name}: {colour} vs {before} px"
        assert screen.changed(near, screen.window(alone, pixel)).sum() >= 40

        picture, pixel = seen[other.name]
        colour = screen.near_colour(screen.window(picture, pixel), avatar_colour(tab.name))
        assert colour >= 20, f"{other.name} shows no avatar of {tab.name} where its camera is: {colour} px"
    finally:
        other.close()

    # The other client's token goes with its page, and so does its avatar.
    rig.wait_until(lambda: other.name not in alive_displays(session), 10.0, 0.2)
    tab.page.bring_to_front()
    tab.page.wait_for_timeout(1000)
    pixel = seen[tab.name][1]
    gone = screen.near_colour(screen.window(tab.shot(), pixel), avatar_colour(other.name))
    assert gone <= 5, f"the avatar of {other.name} stayed after its page closed: {gone} px"


def test_grabbing_a_kite_moves_its_head_in_the_frames(tab, session, cameras, watch):
    tab.page.bring_to_front()
    camera = cameras.settled(tab.name)
    wind = away_from(camera)
    put_wind(session, wind)
    time.sleep(2.0)  # the tails stream away from the camera

    # The kite whose grab arrow neither another kite nor the wand (its rings take the pointer too)
    # hides, and which has a point to click on far from every other kite and from the wand
    # (whose gizmo, drawn on top, would take the press): the best of both clearances. Of the
    # kite's points with room, the one that moves least: the tail's end flutters by more than
    # the pick radius between the frame we project and the one the viewer holds at the click.
    gizmo = np.concatenate([ring_points(ring, np.linspace(0, np.pi / 2, 12), wind) for ring in RINGS])
    earlier = {k: watch.last(k).positions for k in scene_kites()}
    time.sleep(0.3)
    options = []
    for kite in scene_kites():
        entry = codec.decode_map(rig.get_all(session, keys.scene(kite))[keys.scene(kite)])
        grip = np.asarray(entry["head"]) + GRIP * Z  # the viewer puts the gizmo at the entry's head
        pixel, depth = screen.project(grip, camera)
        if not screen.in_scene(pixel[0], margin=80):
            continue
        others = np.concatenate([kite_points(watch, but=kite), gizmo])
        pixels, depths = screen.project(watch.last(kite).positions, camera)
        moved = np.linalg.norm(pixels - screen.project(earlier[kite], camera)[0], axis=1)
        others_px, _ = screen.project(others, camera)
        room = np.array([np.min(np.linalg.norm(others_px - px, axis=1)) if screen.in_scene(px) and d > 0 else 0.0
                         for px, d in zip(pixels, depths, strict=True)])  # fmt: skip
        roomy = np.flatnonzero(room >= 2 * CLEAR_PX + moved)
        best = int(roomy[np.argmin(moved[roomy])]) if roomy.size else int(np.argmax(room))
        arrow = clearance(pixel[0], depth[0], others, camera)
        options.append((min(arrow, room[best]), arrow, room[best], kite, grip, best))
    assert options, "no kite's grab arrow is on the screen"
    clear, _, _, kite, grip, best = max(options, key=lambda o: o[0])
    ranked = [o[:4] for o in sorted(options, key=lambda o: -o[0])[:3]]
    assert clear >= CLEAR_PX, f"no kite has a clear grab arrow and a clear point (both, arrow, point, kite): {ranked}"
    picked = f"() => [...document.querySelectorAll('input')].some(i => i.value === '{kite}')"
    for attempt in range(3):  # each press at where the point is in the latest frame
        watch.poll()
        (point,), _ = screen.project(watch.last(kite).positions[best], camera)
        tab.page.mouse.click(*point)
        try:
            tab.page.wait_for_function(picked, timeout=4000)
            break
        except PlaywrightTimeout:
            if attempt == 2:
                pytest.fail(f"3 clicks on {kite}'s point {best} (last at {point}, clearances {ranked}) did not pick it")
    tab.page.wait_for_timeout(500)  # the gizmo appears at the kite's head
    before = head(watch.wait_frame(kite))

    # Drag the z arrow up the screen.
    (press, tip), _ = screen.project([grip, grip + 0.5 * Z], camera)
    upward = (tip - press) / np.linalg.norm(tip - press)
    drag(tab.page, press, [press + upward * d for d in (15, 35, 55, 70)])

    try:
        frame = watch.wait_frame(kite, lambda f: head(f)[2] > before[2] + 0.3, timeout=8.0)
    except TimeoutError:
        pytest.fail(f"{kite}'s head did not rise in its frames: {before} then {head(watch.last(kite))}")
    after = head(frame)
    assert np.linalg.norm(after[:2] - before[:2]) < 0.1, f"the z arrow moved {kite}'s head sideways: {before} {after}"
    assert watch.wait_status(timeout=3.0).anchors >= 1


def test_a_frozen_browser_is_dropped_within_30_s_and_the_viewer_memory_stays_flat(browser, tab, viewer, session,
                                                                                 cameras, watch):  # fmt: skip
    before = screen.chromium_roots()
    other = browser.browser_type.launch(executable_path=screen.CHROMIUM, headless=True, args=screen.ARGS)
    stopped: set[int] = set()
    try:
        frozen = screen.open_tab(other, viewer.url, cameras)  # connected: the scene streams to it
        frozen.page.wait_for_timeout(1000)
        (root,) = screen.chromium_roots() - before
        stopped = {root, *screen.descendants(root)}  # the whole second browser, as a frozen machine's
        samples = []
        for _ in range(5):
            samples.append(screen.rss_bytes(viewer.proc.pid))
            time.sleep(0.1)
        base = float(np.median(samples))
        for pid in stopped:
            os.kill(pid, signal.SIGSTOP)
        t0, peak = time.monotonic(), base
        while frozen.name in alive_displays(session):
            peak = max(peak, screen.rss_bytes(viewer.proc.pid))
            assert time.monotonic() - t0 < DROP_S, f"the frozen client {frozen.name} was not dropped in {DROP_S} s"
            time.sleep(0.5)
        dropped_s = time.monotonic() - t0
        assert peak <= base * (1 + RSS_GROWTH), f"the viewer grew from {base / 2**20:.0f} to {peak / 2**20:.0f} MB"
        assert tab.name in alive_displays(session), "the other page was dropped too"
        err = viewer.folder / f"viewer-{viewer.starts}.err"
        assert f"client {frozen.name} dropped: frozen" in err.read_text(), f"no drop line after {dropped_s:.1f} s"
        tab.page.bring_to_front()
        tab.page.wait_for_function("() => document.body.innerText.includes('1 dropped (frozen)')", timeout=10000)
    finally:
        for pid in stopped:
            send_signal(pid, signal.SIGCONT)
        other.close()


def test_a_restarted_viewer_is_found_again_by_a_page_without_focus(tab, viewer, session, cameras, worker):
    # A kiosk's window is not the active one: the page must reconnect without focus.
    front = tab.context.new_page()
    screen.unfocus(tab.page, front)
    assert not tab.page.evaluate("document.kitesHasFocus()"), "the page still has the focus"
    camera = cameras.settled(tab.name)
    assert tab.connected()
    assert viewer.stop() == 0
    report = json.loads(viewer.report.read_text())
    assert sorted(report["kites_seen"]) == sorted(scene_kites()) and report["frames_received"] > 0
    assert len(report["clients_dropped"]) == 1, f"one frozen client was dropped: {report['clients_dropped']}"

    # The page keeps its last picture, frozen, and its client's token goes with the viewer.
    tab.page.wait_for_selector(screen.CONNECTED, state="detached", timeout=10000)
    rig.wait_until(lambda: tab.name not in alive_displays(session), 5.0, 0.1)
    stale = screen.scene_part(tab.shot())
    time.sleep(0.5)
    still = screen.changed(screen.scene_part(tab.shot()), stale).mean()
    assert still < 0.001, f"{still:.2%} of the scene changed with no viewer: it is not the viewer drawing"
    put_wind(session, away_from(camera, 70.0))  # the kites fly on unseen, and swing into a new wind

    viewer.start()
    assert not tab.page.evaluate("document.kitesHasFocus()"), "the page got the focus back"
    tab.page.wait_for_selector(screen.CONNECTED, timeout=30000)
    rig.wait_until(lambda: any(n.startswith(f"{VIEWER_ID}-") for n in alive_displays(session)), 10.0, 0.2)
    first, _ = wait_for_kites(tab)
    time.sleep(0.5)
    now = screen.scene_part(tab.shot())
    moved = screen.changed(screen.scene_part(first), stale).mean()
    moving = screen.changed(now, screen.scene_part(first)).mean()
    assert moved > 0.02, f"the page shows the kites as they were: {moved:.2%} of the scene differs"
    assert moving > 0.01, f"only {moving:.2%} of the scene moved in 0.5 s after the restart: the kites are not live"
    n = len(scene_kites())
    tab.page.wait_for_function(f"() => document.body.innerText.includes('{n} kites in')", timeout=15000)
    front.close()
