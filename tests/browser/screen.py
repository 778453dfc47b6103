"""The viewer's page as a person sees it: chromium tabs, screenshots as pixels, world points as pixels.

Headless Debian chromium, driven by playwright, renders viser through SwiftShader (slowly:
test behaviour, not frame rates). Each ``Tab`` is a fresh browser context, so a fresh viser
client; its name in the key space (``<viewer id>-<client id>``) is learnt from the camera
pose the viewer publishes for it on ``kites/display/<name>/camera`` (``Cameras``), and that
pose, with the canvas size, is all ``project`` needs to aim the mouse at a point of the scene.
"""

from __future__ import annotations

import contextlib
import io
import os
import time
from dataclasses import dataclass
from pathlib import Path

import matplotlib.colors
import numpy as np
import pytest
import viser.transforms as tf
import zenoh
from PIL import Image

from kite import codec, keys
from tests import rig
from viewer.page import CHROMIUM, CHROMIUM_ARGS

ARGS = [*CHROMIUM_ARGS, "--disable-quic"]
SIZE = (1280, 800)  # px, the viewport: the canvas fills it, the GUI panel floats over its right side
PANEL_PX = 360  # the GUI panel's width and margin: pixels right of SIZE[0] - PANEL_PX are not the scene
CONNECTED = "svg.tabler-icon-cloud-check"  # viser's title bar icon while its websocket is connected
NOTICE_CLOSE = "button.mantine-Notification-closeButton"


class Cameras:
    """Every camera pose the viewers publish (``kites/display/*/camera``), by client name; call ``poll``."""

    def __init__(self, session: zenoh.Session):
        self._subscriber = session.declare_subscriber(keys.CAMERAS_ALL, zenoh.handlers.RingChannel(4096))
        self.latest: dict[str, codec.Camera] = {}
        self.arrived: dict[str, float] = {}  # name -> time.monotonic() of its last pose

    def poll(self) -> None:
        while (sample := self._subscriber.try_recv()) is not None:
            name = keys.parse_camera(str(sample.key_expr))
            self.latest[name] = codec.decode_camera(sample.payload.to_bytes())
            self.arrived[name] = time.monotonic()

    def settled(self, name: str, quiet_s: float = 0.7, timeout: float = 15.0) -> codec.Camera:
        """``name``'s pose once none has arrived for ``quiet_s`` (the viewer sends the last pose of a move)."""

        def still():
            self.poll()
            return name in self.arrived and time.monotonic() - self.arrived[name] > quiet_s

        rig.wait_until(still, timeout, 0.05)
        return self.latest[name]

    def close(self) -> None:
        self._subscriber.undeclare()


@dataclass
class Tab:
    """One browser context on the viewer: one viser client, called ``name`` in the key space."""

    context: object  # playwright BrowserContext
    page: object  # playwright Page
    name: str

    def shot(self) -> np.ndarray:
        """(H, W, 3) int the page as shown now."""
        return np.asarray(Image.open(io.BytesIO(self.page.screenshot())).convert("RGB")).astype(int)

    def dismiss_notices(self) -> None:
        """Close viser's notifications ("Software WebGL rendering detected"), by script: a playwright
        click waits for the page to stand still, seconds at SwiftShader's frame rate."""
        self.page.evaluate(f"document.querySelectorAll('{NOTICE_CLOSE}').forEach(b => b.click())")

    def connected(self) -> bool:
        return self.page.locator(CONNECTED).count() > 0

    def close(self) -> None:
        self.context.close()


def open_tab(browser, url: str, cameras: Cameras, timeout: float = 30.0, script: str | None = None) -> Tab:
    """A new client on ``url``: returns once the viewer published its first camera pose. ``script``, if
    given, runs in the page before viser's own."""
    cameras.poll()
    before = set(cameras.latest)
    context = browser.new_context(viewport={"width": SIZE[0], "height": SIZE[1]})
    try:
        if script is not None:
            context.add_init_script(script)
        page = context.new_page()
        page.set_default_timeout(timeout * 1000)
        page.goto(url)

        def new_name():
            cameras.poll()
            return next(iter(set(cameras.latest) - before), None)

        name = rig.wait_until(new_name, timeout, 0.05)
        page.wait_for_selector(CONNECTED)
        tab = Tab(context, page, name)
        tab.dismiss_notices()
        # CSS pixels: viser may draw at a lower resolution while the frame rate is low.
        boxes = page.evaluate("[...document.querySelectorAll('canvas')].map(c => c.getBoundingClientRect())")
        sizes = [[round(b["width"]), round(b["height"])] for b in boxes]
        assert list(SIZE) in sizes, f"no canvas fills the {SIZE} viewport: {sizes}"
        return tab
    except BaseException:
        context.close()
        raise


def project(points, camera: codec.Camera, size: tuple[int, int] = SIZE) -> tuple[np.ndarray, np.ndarray]:
    """((N, 2) pixels, (N,) depths in m) of world ``points`` (N, 3) seen by ``camera`` on a canvas of ``size``.

    viser's camera follows OpenCV: ``wxyz`` rotates camera to world, the camera looks along
    its +z with +y down, and ``fov`` is vertical.
    """
    width, height = size
    rotation = tf.SO3(np.asarray(camera.wxyz, float)).as_matrix()
    local = (np.atleast_2d(np.asarray(points, float)) - np.asarray(camera.position)) @ rotation
    focal = (height / 2) / np.tan(camera.fov / 2)
    pixels = np.stack([width / 2 + focal * local[:, 0] / local[:, 2], height / 2 + focal * local[:, 1] / local[:, 2]])
    return pixels.T, local[:, 2]


def in_scene(pixel, margin: float = 30.0, size: tuple[int, int] = SIZE) -> bool:
    """Whether ``pixel`` is on the canvas, clear of its edges and of the GUI panel."""
    x, y = pixel
    return margin <= x <= size[0] - PANEL_PX - margin and margin <= y <= size[1] - margin


def scene_part(image: np.ndarray) -> np.ndarray:
    """The pixels of ``image`` left of the GUI panel."""
    return image[:, : image.shape[1] - PANEL_PX]


def window(image: np.ndarray, pixel, half: tuple[int, int] = (45, 35)) -> np.ndarray:
    """The pixels of ``image`` within ``half`` (x, y) of ``pixel``."""
    x, y = int(round(pixel[0])), int(round(pixel[1]))
    return image[max(y - half[1], 0) : y + half[1], max(x - half[0], 0) : x + half[0]]


def hue_counts(image: np.ndarray, colours: list[str]) -> dict[str, int]:
    """How many pixels of ``image`` (H, W, 3) show each saturated colour of ``colours`` ('#rrggbb').

    The lights brighten and wash out a kite's colours but keep their hue, so a pixel counts
    for a colour when its hue is within 0.025 (of a turn) of the colour's and it is neither
    grey nor dark. Colours that are themselves nearly grey (paper white, black) are left out.
    """
    return {colour: int(mask.sum()) for colour, mask in hue_masks(image, colours).items()}


def hue_masks(image: np.ndarray, colours: list[str]) -> dict[str, np.ndarray]:
    """(H, W) bool for each saturated colour of ``colours``: the pixels that show it, as ``hue_counts`` counts them."""
    hsv = matplotlib.colors.rgb_to_hsv(np.clip(image, 0, 255) / 255.0)
    masks = {}
    for colour in colours:
        hue, saturation, _ = matplotlib.colors.rgb_to_hsv(np.array(matplotlib.colors.to_rgb(colour)))
        if saturation < 0.3:
            continue
        distance = np.abs(hsv[..., 0] - hue)
        distance = np.minimum(distance, 1 - distance)
        masks[colour] = (distance < 0.025) & (hsv[..., 1] > 0.25) & (hsv[..., 2] > 0.2)
    return masks


def near_colour(image: np.ndarray, rgb, tolerance: float = 60.0) -> int:
    """How many pixels of ``image`` are within ``tolerance`` (RGB distance) of ``rgb``."""
    return int((np.linalg.norm(image - np.asarray(rgb, float), axis=-1) < tolerance).sum())


def changed(a: np.ndarray, b: np.ndarray, threshold: int = 40) -> np.ndarray:
    """(H, W) bool: where two images of the same size differ by more than ``threshold`` in some channel."""
    return np.abs(a - b).max(axis=-1) > threshold


def launch(playwright):
    """Headless chromium (each ``Tab`` gets a fresh context); fails the test, never skips, if it cannot start."""
    if not Path(CHROMIUM).exists():
        pytest.fail(f"{CHROMIUM} is missing: the browser tests need Debian's chromium (apt-get install -y chromium)")
    try:
        return playwright.chromium.launch(executable_path=CHROMIUM, headless=True, args=ARGS)
    except Exception as error:
        pytest.fail(f"headless chromium ({CHROMIUM}) did not start: {error}")


@contextlib.contextmanager
def chromium():
    """``launch``'s browser under a playwright of its own, closed on leaving; fails the test without playwright."""
    try:
        from playwright.sync_api import sync_playwright
    except ImportError as error:
        pytest.fail(f"the browser tests need playwright (pip install playwright): {error}")
    with sync_playwright() as playwright:
        browser = launch(playwright)
        try:
            yield browser
        finally:
            browser.close()


def parents() -> dict[int, int]:
    """Every process's parent, from /proc."""
    out = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                out[int(entry.name)] = int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):  # gone meanwhile
                continue
    return out


def descendants(pid: int, parent: dict[int, int] | None = None) -> set[int]:
    """Every process below ``pid`` (children, theirs, ...)."""
    children: dict[int, list[int]] = {}
    for child, ppid in (parent or parents()).items():
        children.setdefault(ppid, []).append(child)
    found, todo = set(), [pid]
    while todo:
        for child in children.get(todo.pop(), []):
            found.add(child)
            todo.append(child)
    return found


def chromium_roots() -> set[int]:
    """The chromium browsers this test process started (through playwright's driver): their first processes."""
    parent = parents()
    roots = set()
    for pid in descendants(os.getpid(), parent):
        try:
            command = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")[0]
        except OSError:
            continue
        if command.endswith(b"chromium"):  # the browser itself; its helpers run chrome_crashpad_handler etc.
            roots.add(pid)
    return {pid for pid in roots if parent.get(pid) not in roots}


def rss_bytes(pid: int) -> int:
    """Resident memory of process ``pid``."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) * 1024
    raise RuntimeError(f"no VmRSS for process {pid}")


def unfocus(page, other) -> None:
    """Take the focus from ``page`` as a kiosk window loses it: playwright's focus emulation (which
    tells every page it has focus) off for it, and ``other``, a page of the same context (one of
    another context does not take it), brought to the front."""
    page.context.new_cdp_session(page).send("Emulation.setFocusEmulationEnabled", {"enabled": False})
    other.bring_to_front()
