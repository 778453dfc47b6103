"""The floor and the water in a real browser: a router, a `kites sim` worker flying a pool (a floor at
z = 0, water 0.4 m deep with two waves, three small kites held still: two above the surface, one
under it), `kites viewer`, and headless chromium.

What the page draws is read where it reaches the GPU: a script run before viser's records every
float32 array the page uploads to a WebGL buffer, with the time (``Date.now()``) it went up. The
water's grid is the array of 3 * side^2 floats that ``viewer.world`` makes of the scene's entries,
the floor the 4 corners of the area's square; the water's heights are fitted to
``Water.height(x, y, t)``: they are the surface of one moment, within a second before the upload.
The picture is read for the water's blue and the kites' colours, and written as world.png in
the module's folder.
"""

from __future__ import annotations

import matplotlib.colors
import numpy as np
import pytest
from PIL import Image

from kite import codec, keys
from kite.scene import load_scene
from tests import rig
from tests.browser import screen
from tests.browser import test_viewer_browser as shared
from tests.sim import workers
from viewer import world

WORKER = "pool"
ROWS, COLS = 3, 12
PINNED = ", ".join(f"[{r}, {c}]" for r in range(ROWS) for c in range(COLS))  # every point: the kites stay put
POOL = f"""[scene]
name = "pool"

[wind]
velocity = [0.0, 0.0, 0.0]

[kite]
rows = {ROWS}
cols = {COLS}
width_m = 1.0
length_m = 4.0
imagery = "matisse-leaves"
pinned = [{PINNED}]

[[planes]]
point = [0.0, 0.0, 0.0]
normal = [0.0, 0.0, 1.0]

[water]
level = 0.4
current = [0.2, 0.0]

[[water.waves]]
amplitude = 0.12
wavelength = 4.0
direction = [1.0, 0.3]

[[water.waves]]
amplitude = 0.05
wavelength = 1.6
direction = [-0.4, 1.0]

[[kites]]
name = "above-1"
head = [1.0, -2.5, 1.8]
heading_deg = 60.0

[[kites]]
name = "above-2"
head = [2.5, 0.0, 1.1]
heading_deg = 150.0
imagery = "matisse-bands"

[[kites]]
name = "under-1"  # below the lowest trough, 0.4 - 0.17 m
head = [-1.0, 0.0, 0.15]
heading_deg = 280.0
"""

# Every float32 array uploaded to a WebGL buffer, the last 8 of each length, with its time.
UPLOADS = """(() => {
  const seen = (window.kitesUploads = { arrays: {}, counts: {} });
  const record = (data) => {
    if (!(data instanceof Float32Array)) return;
    const n = data.length;
    seen.counts[n] = (seen.counts[n] || 0) + 1;
    const list = (seen.arrays[n] = seen.arrays[n] || []);
    list.push({ t: Date.now(), data });
    if (list.length > 8) list.shift();
  };
  for (const proto of [WebGLRenderingContext.prototype, WebGL2RenderingContext.prototype]) {
    const data = proto.bufferData, sub = proto.bufferSubData;
    proto.bufferData = function (target, src, ...rest) { record(src); return data.call(this, target, src, ...rest); };
    proto.bufferSubData = function (target, offset, src, ...rest) {
      record(src);
      return sub.call(this, target, offset, src, ...rest);
    };
  }
})();"""

# The uploads of ``n`` floats whose first value is below ``below`` (a corner of the area, x = -half:
# positions, not the normals of the same length): [{t (s), data (every ``step``-th vertex)}], oldest first.
POSITIONS = """([n, below, step]) => (window.kitesUploads.arrays[n] || [])
  .filter((u) => u.data[0] < below)
  .map((u) => ({ t: u.t / 1000, data: Array.from(u.data.filter((_, i) => Math.floor(i / 3) % step === 0)) }))"""

STEP = 17  # every 17th vertex of the water is compared with Water.height
FIT_S = 6.0  # s before an upload in which the heights' time is looked for
# s: the heights an upload carries are of this recent a moment at the oldest. Software WebGL on a busy
# machine draws the page a frame or two a second, so the page uploads the water it has when it draws.
LAG_S = 4.0
WATER_HUE = float(matplotlib.colors.rgb_to_hsv(np.asarray(world.WATER_COLOUR) / 255.0)[0])
KITE_PIXELS = 300  # pixels of a colour that show a kite (tests/browser/test_viewer_browser.py measured)


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    return tmp_path_factory.mktemp("world")


# The router, a client session, the cameras the viewer publishes, `kites viewer` and chromium, once per
# module, as test_viewer_browser has them (each on this module's folder).
hub, session, cameras, viewer, browser = shared.hub, shared.session, shared.cameras, shared.viewer, shared.browser


@pytest.fixture(scope="module")
def scene_file(folder):
    path = folder / "pool.toml"
    path.write_text(POOL)
    return path


@pytest.fixture(scope="module")
def tab(browser, viewer, cameras):
    opened = screen.open_tab(browser, viewer.url, cameras, script=UPLOADS)
    try:
        opened.page.bring_to_front()
        yield opened
    finally:
        opened.close()


@pytest.fixture(scope="module")
def empty_room(tab) -> np.ndarray:
    """The tab's picture before the worker flies: the room alone, no entry saying anything."""
    tab.page.wait_for_timeout(1500)
    return tab.shot()


@pytest.fixture(scope="module")
def worker(folder, hub, scene_file, empty_room):
    flying = workers.start_worker(folder, hub.endpoint, WORKER, scene_file)
    try:
        yield flying
    finally:
        rig.stop(flying.proc, timeout=10.0)


@pytest.fixture(scope="module")
def entries(session, worker, scene_file) -> list[codec.SceneEntry]:
    """The kites' scene entries as the router stores them."""
    names = [k.name for k in load_scene(scene_file).kites]

    def stored():
        found = rig.get_all(session, keys.SCENE_ALL)
        return found if {keys.scene(n) for n in names} <= set(found) else None

    found = rig.wait_until(stored, 15.0, 0.1)
    return [codec.decode_scene_entry(found[keys.scene(n)], n) for n in names]


@pytest.fixture(scope="module")
def seen(entries) -> world.Sight:
    return world.sight(entries)


def water_uploads(tab, seen: world.Sight, timeout: float = 30.0, after: float = 0.0) -> list[dict]:
    """The water grid's uploads (positions), newest last, once one later than ``after`` (s) is there."""
    side = world.grid_side(seen.waters[0], seen.area.half)

    def found():
        got = tab.page.evaluate(POSITIONS, [3 * side * side, -seen.area.half + 0.5, STEP])
        return got if got and got[-1]["t"] > after else None

    return rig.wait_until(found, timeout, 0.2)


def fitted_time(upload: dict, seen: world.Sight) -> tuple[float, float]:
    """(t, the largest height error, m): the wave clock whose Water.height is nearest the upload's heights,
    looked for within FIT_S before it, at 2 ms and then 0.02 ms."""
    vertices = np.asarray(upload["data"], float).reshape(-1, 3)
    sea = seen.waters[0]
    # The swell over the mesh's origin (the level, WATER_SINK under): with the level, Water.height's.
    x, y, z = vertices.T + [[0.0], [0.0], [sea.level]]

    def error(t: float) -> float:
        return float(np.abs(sea.height(x, y, t) - z).max())

    coarse = np.arange(upload["t"] - FIT_S, upload["t"] + 0.05, 0.002)
    best = coarse[int(np.argmin([error(t) for t in coarse]))]
    fine = np.arange(best - 0.002, best + 0.002, 2e-5)
    errors = [error(t) for t in fine]
    return float(fine[int(np.argmin(errors))]), float(min(errors))


def test_the_entries_carry_the_scene_s_floor_and_water(entries, scene_file):
    scene = load_scene(scene_file)
    for entry in entries:
        assert entry.planes == scene.planes and entry.water == scene.water, entry.kite
    seen = world.sight(entries)
    assert seen.planes == scene.planes and seen.waters == (scene.water,)  # three kites, one world


def test_the_page_draws_the_floor_and_a_water_grid_that_resolves_the_shortest_wave(tab, seen):
    side = world.grid_side(seen.waters[0], seen.area.half)
    assert (2 * seen.area.half) / (side - 1) <= 1.6 / world.PER_WAVELENGTH + 1e-9
    uploads = water_uploads(tab, seen)
    grid = np.asarray(uploads[-1]["data"]).reshape(-1, 3)
    assert grid[:, :2].min() == pytest.approx(-seen.area.half) and grid[:, :2].max() == pytest.approx(seen.area.half)

    def floor_corners():
        return tab.page.evaluate("(window.kitesUploads.arrays[12] || []).map((u) => Array.from(u.data))")

    corners = [np.asarray(c).reshape(4, 3) for c in floor_corners()]  # from the floor's origin, (0, 0, -SINK)
    floors = [c for c in corners if np.allclose(c[:, 2], 0.0) and np.allclose(np.abs(c[:, :2]), seen.area.half)]
    assert floors, f"no 4-corner floor of the area's square went to the GPU; 12-float uploads: {corners}"


def test_the_water_s_vertices_move_and_are_the_surface_of_the_moment_they_were_sent(tab, seen):
    first = water_uploads(tab, seen)[-1]
    second = water_uploads(tab, seen, after=first["t"] + 0.5)[-1]
    moved = np.abs(np.asarray(second["data"]) - np.asarray(first["data"])).reshape(-1, 3)
    assert moved[:, :2].max() == 0.0 and moved[:, 2].max() > 0.02, "the water's heights did not move"
    counts = tab.page.evaluate("window.kitesUploads.counts")
    side = world.grid_side(seen.waters[0], seen.area.half)
    print(f"water grid {side} x {side}: {counts.get(str(3 * side * side))} uploads of its size")
    times = []
    for upload in (first, second):
        t, error = fitted_time(upload, seen)
        times.append(t)
        assert error < 1e-4, f"no moment within {FIT_S} s before the upload has these heights (off by {error} m)"
        assert 0.0 <= upload["t"] - t + 0.002 < LAG_S, f"the heights are of {upload['t'] - t:.3f} s before the upload"
    assert times[1] - times[0] > 0.4


def test_the_picture_shows_the_kites_above_and_through_the_translucent_water(tab, seen, empty_room, folder):
    water_uploads(tab, seen)
    tab.dismiss_notices()
    tab.page.wait_for_timeout(1000)
    image = tab.shot()
    Image.fromarray(image.astype(np.uint8)).save(folder / "world.png")
    print("picture:", folder / "world.png")
    scene_part, empty = screen.scene_part(image), screen.scene_part(empty_room)
    blue = water_mask(scene_part)
    assert water_mask(empty).mean() < 0.01, "the empty room is already blue"
    assert blue.mean() > 0.15, f"only {blue.mean():.1%} of the scene shows the water's blue"
    assert blue.mean() < 0.95, "the water hides everything"
    counts = screen.hue_counts(scene_part, ["#d9412b", "#f2c230", "#2f7d32"])
    assert sum(n >= KITE_PIXELS for n in counts.values()) >= 2, f"the kites' colours: {counts}"


def water_mask(image: np.ndarray) -> np.ndarray:
    """(H, W) bool: the pixels of the water's hue (translucent over the floor and the ground, the hue stays)."""
    hsv = matplotlib.colors.rgb_to_hsv(np.clip(image, 0, 255) / 255.0)
    return (np.abs(hsv[..., 0] - WATER_HUE) < 0.03) & (hsv[..., 1] > 0.15) & (hsv[..., 2] > 0.2)
