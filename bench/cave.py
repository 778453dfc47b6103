"""`kites bench cave`: the CAVE's wall pages in headless chromium, measured against the projection.

A real router and a real `kites viewer --cave --calibrate` (the 10 ft CAVE: front, left, right
and floor), each wall page in its own chromium window of ``WINDOW`` px (the screens are square, so
the window has the screen's aspect; ``--stretch`` adds a window of another aspect). Three
measurements:

- **markers**: for each head position (``HEADS``: centred, off to one side, crouching), every
  calibration marker (viewer/walls.py: the screens' corners and centres and a lattice in the room)
  that the generalized perspective projection (cave/projection.py, Kooima's matrix) puts inside a
  window, away from its border and from other markers, is found in the page's screenshot (the
  centroid of its colour around the predicted pixel) and its distance from the prediction taken.
  Floor: at most 3 px, at every head.
- **the seam**: the calibration's straight line across the edge the front wall shares with the left
  wall, fitted on each page near that edge and carried to it: where it meets the edge on the front
  page against where it meets it on the left page. Floor: within 3 px, at every head.
- **head to redraw**: head poses put at ``pose_hz`` (stamped with the time of the put) along a
  small circle while one wall page is in front, once it has settled (drawn its first pose, compiled
  its shaders, lit its scene: the page's start, a second or more in software); the page notes when
  each pose's screen edges arrived and the animation frames after it. viser's page applies a message
  batch in an animation frame and draws in the same frame, so a pose is drawn once the next frame
  starts; unless its canvas had to be resized (only a window resized does that), which the page
  draws a frame later. Latency: that frame's time minus the pose's stamp (one clock: the same machine).
  Floor: p99 <= 50 ms on loopback. Headless chromium draws WebGL in software here, with SwiftShader
  (what the browser tests use) and with Mesa's llvmpipe; both are reported, and the table says
  what arrived at the page (the system's part) apart from the drawing (the renderer's).

    kites bench cave [--quick] [--json PATH] [--plot PATH]
"""

from __future__ import annotations

import argparse
import math
import time
from contextlib import ExitStack
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import zenoh

import fabric
from bench import release
from bench.network import Processes, _kites
from bench.viewer import _spawn, _wait_line
from cave import installation as rooms
from cave.projection import Screen, extents, screen_pixel
from kite import codec, keys
from viewer import walls
from viewer.page import CHROMIUM, CHROMIUM_ARGS

HEADS = (("centred", (0.0, 0.0, 1.6)), ("aside", (0.9, -0.6, 1.6)), ("crouching", (0.2, 0.3, 0.9)))
WINDOW = (600, 600)  # px, a square wall's page
STRETCHED = (800, 500)  # px: a projector whose picture is not the screen's shape
MARGIN = 8  # px: markers whose edge is nearer a window's border than this are not measured (cut by it)
APART = 16  # px: nor markers whose edge is this close to another one's
LOOK = 8  # px: a marker's colour is looked for this far past its drawn radius
DRAWN = 2.0  # viser draws a point of point_size about this many times point_size across (measured)
SEAM_FIT = (2, 30)  # px from the seam: the columns the seam line is fitted over
# How headless chromium draws WebGL here (no GPU): SwiftShader (what the browser tests use: --disable-gpu)
# or Mesa's llvmpipe through ANGLE's EGL back end (a multithreaded software rasterizer, usually faster).
GL_ARGS = {
    "swiftshader": CHROMIUM_ARGS,
    "llvmpipe": [a for a in CHROMIUM_ARGS if a != "--disable-gpu"]
    + ["--use-gl=angle", "--use-angle=gl-egl", "--ignore-gpu-blocklist"],
}
FLOOR_PX = 3.0
FLOOR_LATENCY_MS = 50.0


@dataclass(frozen=True)
class Plan:
    poses: int  # head poses put for the latency
    pose_hz: float
    heads: tuple = HEADS


SMOKE = Plan(poses=20, pose_hz=20.0, heads=HEADS[:1])
QUICK = Plan(poses=150, pose_hz=20.0)
FULL = Plan(poses=600, pose_hz=20.0)


# -- what the projection predicts, what the page shows -----------------------------------------------


def predicted_markers(screen: Screen, eye, pixels: tuple[int, int]) -> list[tuple[tuple[float, float], float]]:
    """The calibration markers ``screen`` shows from ``eye``: each one's predicted pixel and its radius (px),
    for those in front of the eye, inside the window by ``MARGIN`` past their radius, and ``APART`` from
    every other marker's edge."""
    e = extents(screen, eye)
    _, _, vn = screen.axes()
    scale = pixels[1] / (e.top - e.bottom) * e.distance  # px a metre at 1 m in front of the eye
    out = []
    for point in walls.calibration_points(rooms.DEFAULT):
        depth = float(-(vn @ (point - np.asarray(eye, float))))  # along the camera's view
        if depth < 0.1:
            continue
        x, y = screen_pixel(screen, eye, point, pixels)
        radius = DRAWN * walls.MARKER_SIZE / 2 * scale / depth
        if -radius - APART < x < pixels[0] + radius + APART and -radius - APART < y < pixels[1] + radius + APART:
            out.append(((x, y), radius))
    keep = []
    for i, ((x, y), r) in enumerate(out):
        inside = all(r + MARGIN <= c <= size - r - MARGIN for c, size in ((x, pixels[0]), (y, pixels[1])))
        alone = all(math.hypot(x - u, y - v) >= r + q + APART for j, ((u, v), q) in enumerate(out) if j != i)
        if inside and alone:
            keep.append(((x, y), r))
    return keep


def colour_mask(image: np.ndarray, rgb, tolerance: float = 70.0) -> np.ndarray:
    return np.linalg.norm(image[..., :3].astype(float) - np.asarray(rgb, float), axis=-1) < tolerance


def marker_errors(image: np.ndarray, screen: Screen, eye) -> tuple[list[float], int, int]:
    """(the distance in px of each whole predicted marker from the centre of its disc, markers not seen,
    markers partly hidden by something nearer: the wand, most often).

    A marker is whole when its colour around the predicted pixel is a disc (an ellipse as wide as the
    window stretches the screen's picture): its box that shape within 2 px, pi / 4 of it filled (within 0.1)."""
    pixels = (image.shape[1], image.shape[0])
    e = extents(screen, eye)
    stretch = pixels[0] / (e.right - e.left) / (pixels[1] / (e.top - e.bottom))
    mask = colour_mask(image, walls.MARKER_RGB)
    errors, missing, hidden = [], 0, 0
    for (x, y), radius in predicted_markers(screen, eye, pixels):
        look_y = int(math.ceil(radius + LOOK))
        look_x = int(math.ceil(radius * max(stretch, 1.0) + LOOK))
        x0, y0 = max(int(round(x)) - look_x, 0), max(int(round(y)) - look_y, 0)
        ys, xs = np.nonzero(mask[y0 : int(round(y)) + look_y + 1, x0 : int(round(x)) + look_x + 1])
        if len(xs) < 4:
            missing += 1
            continue
        width, height = xs.max() - xs.min() + 1, ys.max() - ys.min() + 1
        if abs(width - height * stretch) > 2 + stretch or abs(len(xs) / (width * height) - math.pi / 4) > 0.1:
            hidden += 1
            continue
        errors.append(math.hypot(xs.mean() + x0 + 0.5 - x, ys.mean() + y0 + 0.5 - y))
    return errors, missing, hidden


def seam_crossing(front: Screen, left: Screen, eye) -> tuple[np.ndarray, float] | None:
    """Where the calibration's line across the front and left walls' shared edge crosses it as seen from
    ``eye`` (the point, and its height up the edge from the lower corner, m); None if it does not."""
    a, b = np.asarray(front.lower_left, float), np.asarray(front.upper_left, float)  # the shared edge
    e = np.asarray(eye, float)
    normal = np.cross(a - e, b - e)  # the plane of the eye and the edge
    for p0, p1 in walls.seam_lines(rooms.DEFAULT):
        denominator = normal @ (p1 - p0)
        if abs(denominator) < 1e-12:
            continue
        t = normal @ (e - p0) / denominator
        point = p0 + t * (p1 - p0)
        if 0 <= t <= 1 and (point - e) @ (-front.axes()[2]) > 0 and (point - e) @ (-left.axes()[2]) > 0:
            # the crossing's height on the edge: where the ray from the eye through it meets the edge
            up = (b - a) / np.linalg.norm(b - a)
            height = _ray_on_edge(e, point, a, up)
            if 0 < height < np.linalg.norm(b - a):
                return point, height
    return None


def _ray_on_edge(eye: np.ndarray, point: np.ndarray, a: np.ndarray, up: np.ndarray) -> float:
    """How far up the edge (from ``a`` along ``up``) the line from ``eye`` through ``point`` meets it."""
    d = point - eye
    # eye + s d = a + h up, solved in the least-squares sense (the two lines meet: the point is in their plane)
    (s, h), *_ = np.linalg.lstsq(np.column_stack([d, -up]), a - eye, rcond=None)
    return float(h)


def seam_row(image: np.ndarray, at_left_edge: bool, near_row: float) -> float | None:
    """The row at which the seam line meets the window's left (or right) edge: a straight fit of the line's
    colour over ``SEAM_FIT`` px from that edge, within 60 px of ``near_row``; None if the line is not there."""
    height, width = image.shape[:2]
    mask = colour_mask(image, walls.SEAM_RGB, 100.0)  # lines are drawn a little lighter, (70, 199, 36)
    lo, hi = max(int(near_row) - 60, 0), min(int(near_row) + 60, height)
    xs, ys = [], []
    for d in range(*SEAM_FIT):
        column = d if at_left_edge else width - 1 - d
        rows = np.nonzero(mask[lo:hi, column])[0]
        if len(rows):
            xs.append(column + 0.5)
            ys.append(rows.mean() + lo + 0.5)
    if len(xs) < (SEAM_FIT[1] - SEAM_FIT[0]) // 2:
        return None
    slope, intercept = np.polyfit(xs, ys, 1)
    return float(intercept + slope * (0.0 if at_left_edge else width))


# -- the pages ------------------------------------------------------------------------------------------


class WallPages:
    """A chromium window per wall page, each its own browser context (so each draws: a page behind others in
    one window gets no animation frames). ``aim`` puts a head pose and waits until every page has drawn it."""

    def __init__(self, url: str, session: zenoh.Session, screens: list[str], window: tuple[int, int] = WINDOW,
                 gl: str = "swiftshader"):  # fmt: skip
        from playwright.sync_api import sync_playwright

        self._stack = ExitStack()
        self.session = session
        try:
            self._open(sync_playwright, url, screens, window, gl)
        except BaseException:
            self._stack.close()  # a playwright left running would refuse the next one in this process
            raise

    def _open(self, sync_playwright, url: str, screens: list[str], window: tuple[int, int], gl: str) -> None:
        playwright = self._stack.enter_context(sync_playwright())
        self.browser = playwright.chromium.launch(executable_path=CHROMIUM, args=GL_ARGS[gl])
        self._stack.callback(self.browser.close)
        self.pages = {}
        for name in screens:
            context = self.browser.new_context(viewport={"width": window[0], "height": window[1]})
            page = context.new_page()
            page.goto(f"{url}{walls.WALL_PATH}{name}")
            self.pages[name] = page
        for page in self.pages.values():
            page.bring_to_front()
            page.wait_for_function("window.kitesWall && window.kitesWall.log.length > 0", timeout=60_000)

    def close(self) -> None:
        self._stack.close()

    def put_head(self, eye, stamp: float | None = None) -> float:
        stamp = time.time() if stamp is None else stamp
        self.session.put(keys.head(rooms.DEFAULT.name), codec.encode_head(eye, walls.IDENTITY, "bench", stamp))
        return stamp

    def aim(self, eye, timeout: float = 30.0) -> None:
        stamp = self.put_head(eye)
        for page in self.pages.values():
            page.bring_to_front()
            page.wait_for_function(f"window.kitesWall.log.some(e => e[0] >= {stamp - 1e-6})", timeout=timeout * 1e3)

    def settle(self, name: str, quiet_s: float = 1.0, timeout: float = 60.0) -> None:
        """Wait until ``name``'s page has had animation frames for ``quiet_s`` with none more than 100 ms after
        the one before: a page just opened compiles its shaders and lights its scene from the environment map
        once it draws its first pose (in software, a second or more here), which is its start, not its latency."""
        page = self.pages[name]
        page.bring_to_front()
        page.evaluate(
            """([quiet, timeout]) => new Promise((done, fail) => {
            const start = performance.now(); let calm = start, last = start;
            const tick = (t) => { if (t - last > 100) calm = t; last = t;
                if (t - calm >= quiet) done();
                else if (t - start > timeout) fail(new Error("the wall page never settled"));
                else requestAnimationFrame(tick); };
            requestAnimationFrame(tick); })""",
            [quiet_s * 1e3, timeout * 1e3],
        )

    def shot(self, name: str) -> np.ndarray:
        from io import BytesIO

        from PIL import Image

        page = self.pages[name]
        page.bring_to_front()
        # the canvas resized to its box and stretched as the page asked (viser's page does it a frame or more
        # after the box changed; its drawing buffer may be smaller: viser lowers the resolution when frames
        # are slow), then two frames drawn since
        page.wait_for_function("""() => { const box = document.querySelector('.kites-wall-box');
            const canvas = box && [...box.querySelectorAll('canvas')].reduce((a, b) => b.width * b.height >
                a.width * a.height ? b : a, {width: 0, height: 0, style: {}});
            return canvas && canvas.width > 0 && canvas.style.transform === window.kitesWall.transform
                && Math.abs(parseFloat(canvas.style.width) - parseFloat(box.style.width)) <= 1
                && Math.abs(parseFloat(canvas.style.height) - parseFloat(box.style.height)) <= 1; }""",
                               polling=100, timeout=30_000)  # fmt: skip
        # then until the calibration's markers stand still in two shots in a row (viser's page may ease its
        # camera to a new pose over a few frames; the wand's traces move always)
        last = None
        for _ in range(8):
            page.evaluate("new Promise(r => requestAnimationFrame(() => requestAnimationFrame(r)))")
            image = np.asarray(Image.open(BytesIO(page.screenshot())).convert("RGB"))
            mask = colour_mask(image, walls.MARKER_RGB)
            if last is not None and np.count_nonzero(mask != last) <= 0.001 * mask.size:
                break
            last = mask
            page.wait_for_timeout(200)
        return image

    def log(self, name: str) -> list[list[float]]:
        return self.pages[name].evaluate("window.kitesWall.log")

    def renderer(self, name: str) -> str:
        """The WebGL renderer the page draws with (SwiftShader, llvmpipe, a GPU)."""
        return self.pages[name].evaluate("""() => { const gl = document.createElement('canvas').getContext('webgl2');
            const e = gl && gl.getExtension('WEBGL_debug_renderer_info');
            return gl ? gl.getParameter(e ? e.UNMASKED_RENDERER_WEBGL : gl.RENDERER) : 'no WebGL 2'; }""")

    def frame_rate(self, name: str, seconds: float = 2.0) -> float:
        """The animation frames a second the page gets while nothing changes: how fast the browser draws it."""
        page = self.pages[name]
        page.bring_to_front()
        return page.evaluate(
            """(seconds) => new Promise(done => {
            let frames = 0; const start = performance.now();
            const tick = () => { frames += 1;
                if (performance.now() - start < seconds * 1000) requestAnimationFrame(tick);
                else done(frames / ((performance.now() - start) / 1000)); };
            requestAnimationFrame(tick); })""",
            seconds,
        )


class Stack:
    """A router and `kites viewer --cave --calibrate` on loopback, and a client session; stopped on exit."""

    def __init__(self, folder: Path):
        self._stack = ExitStack()
        self.procs = self._stack.enter_context(Processes(folder))
        self.endpoint = self.procs.router()
        port = fabric.free_port()
        out = folder / "viewer.out"
        argv = [*_kites("viewer"), "--connect", self.endpoint, "--port", str(port), "--cave", "--calibrate"]
        self.procs.procs["viewer"] = _spawn(argv, out)
        _wait_line(out, "walk the head", self.procs.procs["viewer"], 60)
        self.url = f"http://127.0.0.1:{port}"
        conf = fabric.config("client", self.endpoint)
        self.session = self._stack.enter_context(zenoh.open(conf))

    def close(self) -> None:
        self._stack.close()


# -- the measurements -----------------------------------------------------------------------------------


def geometry(stack: Stack, plan: Plan, progress, window: tuple[int, int] = WINDOW, screens=None) -> list[dict]:
    """Markers and the seam at each head: a row per (head, screen)."""
    names = screens or [s.name for s in rooms.DEFAULT.screens]
    pages = WallPages(stack.url, stack.session, names, window)
    rows = []
    try:
        task = (
            progress.add_task(f"wall pages at {window[0]} x {window[1]} px", total=len(plan.heads))
            if progress
            else None
        )
        for head, eye in plan.heads:
            pages.aim(eye)
            shots = {name: pages.shot(name) for name in names}
            front, left = rooms.DEFAULT.screen("front"), rooms.DEFAULT.screen("left")
            crossing = seam_crossing(front, left, eye)
            seam = None
            if crossing is not None and "front" in shots and "left" in shots:
                point, _ = crossing
                predicted = screen_pixel(front, eye, point, window)[1]
                on_front = seam_row(shots["front"], True, predicted)
                on_left = seam_row(shots["left"], False, screen_pixel(left, eye, point, window)[1])
                seam = {"front_row": on_front, "left_row": on_left, "predicted_row": predicted,
                        "gap_px": None if on_front is None or on_left is None else abs(on_front - on_left),
                        "rows": window[1]}  # fmt: skip
            for name in names:
                errors, missing, hidden = marker_errors(shots[name], rooms.DEFAULT.screen(name), eye)
                rows.append({"head": head, "eye": list(eye), "screen": name, "window": list(window),
                             "markers": len(errors), "missing": missing, "hidden": hidden,
                             "max_error_px": max(errors) if errors else None,
                             "mean_error_px": float(np.mean(errors)) if errors else None,
                             "seam": seam if name == "front" else None})  # fmt: skip
            if progress:
                progress.advance(task)
    finally:
        pages.close()
    return rows


def latency(stack: Stack, plan: Plan, progress, gl: str) -> dict:
    """Head poses at ``plan.pose_hz`` along a small circle, the front page in front: head to redraw, ms."""
    pages = WallPages(stack.url, stack.session, ["front"], gl=gl)
    try:
        pages.aim(HEADS[0][1])
        pages.settle("front")
        task = progress.add_task(f"head to redraw, {plan.poses} poses, {gl}", total=plan.poses)
        stamps = []
        next_at = time.monotonic()
        for i in range(plan.poses):
            angle = 2 * math.pi * i / 60
            stamps.append(pages.put_head((0.3 * math.cos(angle), 0.3 * math.sin(angle), 1.6)))
            progress.advance(task)
            next_at += 1 / plan.pose_hz
            time.sleep(max(next_at - time.monotonic(), 0.0))
        time.sleep(1.0)
        sent = set(stamps)
        entries = [e for e in pages.log("front") if e[0] in sent]
        fps = pages.frame_rate("front")
        renderer = pages.renderer("front")
    finally:
        pages.close()
    arrived = 1e3 * np.array([e[3] - e[0] for e in entries])
    first = 1e3 * np.array([e[1] - e[0] for e in entries])
    redrawn = 1e3 * np.array([(e[2] if e[4] else e[1]) - e[0] for e in entries])  # a resized canvas: next frame
    out = {"gl": gl, "renderer": renderer, "poses": plan.poses, "pose_hz": plan.pose_hz, "drawn": len(entries),
           "resized": sum(1 for e in entries if e[4]), "window": list(WINDOW), "page_fps": fps}  # fmt: skip
    for name, values in (("arrived_ms", arrived), ("first_frame_ms", first), ("redrawn_ms", redrawn)):
        out[name] = ({"p50": float(np.percentile(values, 50)), "p99": float(np.percentile(values, 99)),
                      "max": float(values.max())} if len(values) else None)  # fmt: skip
    out["_redrawn"] = redrawn
    return out


def measure(plan: Plan, progress, folder: Path, stretch: bool) -> dict:
    stack = Stack(folder)
    try:
        rows = geometry(stack, plan, progress)
        if stretch:
            rows += geometry(stack, plan, progress, STRETCHED, screens=["front"])
        timing = {gl: latency(stack, plan, progress, gl) for gl in GL_ARGS}
    finally:
        stack.close()
    errors = [r["max_error_px"] for r in rows if r["max_error_px"] is not None]
    gaps = [r["seam"]["gap_px"] for r in rows if r["seam"] is not None]
    redrawn = timing["llvmpipe"]["redrawn_ms"]
    floors = {
        "markers_within_3_px": bool(errors) and max(errors) <= FLOOR_PX
        and all(r["markers"] >= 1 for r in rows) and len({r["head"] for r in rows}) >= min(3, len(plan.heads)),
        "seam_within_3_px": len(gaps) == len(plan.heads) and all(g is not None and g <= FLOOR_PX for g in gaps),
        "head_to_redraw_p99_within_50_ms": redrawn is not None and redrawn["p99"] <= FLOOR_LATENCY_MS,
    }  # fmt: skip
    return {"rows": rows, "latency": timing, "floors": floors}


def plot(result: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4.2))
    rows = [r for r in result["rows"] if r["max_error_px"] is not None]
    labels = [f"{r['head']}\n{r['screen']}" + ("" if r["window"] == list(WINDOW) else "\n(stretched)") for r in rows]
    a.bar(range(len(rows)), [r["max_error_px"] for r in rows], color="#1d3f8f", label="worst marker")
    a.bar(range(len(rows)), [r["mean_error_px"] for r in rows], color="#f6a51c", width=0.5, label="mean")
    a.axhline(FLOOR_PX, color="#d9412b", linestyle="--", label="floor (3 px)")
    a.set_xticks(range(len(rows)), labels, fontsize=6)
    a.set_ylabel("marker's distance from the projection (px)")
    a.set_title("wall pages against Kooima's projection")
    a.legend(fontsize=8)
    for (gl, timing), colour in zip(result["latency"].items(), ("#9aa0aa", "#2f7d32"), strict=False):
        redrawn = timing.pop("_redrawn", np.array([]))
        if len(redrawn):
            b.hist(redrawn, bins=40, color=colour, alpha=0.8, label=f"{gl} (p99 {np.percentile(redrawn, 99):.0f} ms)")
    b.axvline(FLOOR_LATENCY_MS, color="#d9412b", linestyle="--", label="floor p99 (50 ms)")
    b.legend(fontsize=8)
    b.set_xlabel("head pose put to the wall page redrawn (ms)")
    b.set_ylabel("poses")
    b.set_title(f"head to redraw, headless chromium (software WebGL), {WINDOW[0]} x {WINDOW[1]} px")
    release.save_figure(fig, path)


def print_tables(result: dict) -> None:
    t = release.table("the CAVE's wall pages in headless chromium, against the off-axis projection",
                      "head", "screen", "window px", "markers", "missing", "hidden", "worst px", "mean px",
                      "seam gap px")  # fmt: skip
    for r in result["rows"]:
        seam = r["seam"]
        t.add_row(r["head"], r["screen"], "x".join(map(str, r["window"])), str(r["markers"]), str(r["missing"]),
                  str(r["hidden"]),
                  release.fmt(r["max_error_px"]), release.fmt(r["mean_error_px"]),
                  release.fmt(seam["gap_px"]) if seam else "")  # fmt: skip
    release.console.print(t)
    t = release.table("head pose put -> wall page redrawn, loopback", "WebGL", "poses", "drawn", "resized", "idle fps",
                      "at the page p50/p99 ms", "first frame p50/p99 ms", "redrawn p50/p99/max ms")  # fmt: skip

    def pair(d):
        return f"{release.fmt(d['p50'])} / {release.fmt(d['p99'])}" if d else ""

    for gl, lat in result["latency"].items():
        r = lat["redrawn_ms"]
        t.add_row(gl, str(lat["poses"]), str(lat["drawn"]), str(lat["resized"]), release.fmt(lat["page_fps"]),
                  pair(lat["arrived_ms"]),
                  pair(lat["first_frame_ms"]), f"{pair(r)} / {release.fmt(r['max'])}" if r else "")  # fmt: skip
    release.console.print(t)
    failed = [k for k, ok in result["floors"].items() if not ok]
    release.console.print("floors: " + ("all met" if not failed else "NOT met: " + ", ".join(failed)))


def add_arguments(parser: argparse.ArgumentParser) -> None:
    release.add_common_arguments(parser, f"{QUICK.poses} head poses instead of {FULL.poses}")
    parser.add_argument("--plot", type=Path, metavar="PATH", help="write the errors and the latencies as a PNG")
    stretched = f"{STRETCHED[0]} x {STRETCHED[1]}"
    parser.add_argument("--stretch", action="store_true", help=f"also a front page of {stretched} px, not square")


def run(args: argparse.Namespace) -> int:
    import tempfile

    def note(plan: Plan) -> str:
        return f"; the 10 ft CAVE's walls at {len(plan.heads)} heads, {plan.poses} head poses at {plan.pose_hz:g} Hz"

    def tables(result: dict) -> None:
        if args.plot:
            plot(result, args.plot)
        for timing in result["latency"].values():
            timing.pop("_redrawn", None)
        print_tables(result)

    with tempfile.TemporaryDirectory(prefix="kites-bench-cave-") as folder:

        def measured(plan: Plan, progress) -> dict:
            return measure(plan, progress, Path(folder), args.stretch)

        return release.run_planned(args, (SMOKE, QUICK, FULL), measured, tables, note)
