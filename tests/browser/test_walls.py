"""The CAVE's wall pages in real chromium (`kites viewer --cave --calibrate`, a real router): each page
draws the scene from the tracked head with the off-axis projection, the walls meet at their seams,
a head pose of any source moves them, and the head page walks the head with the keyboard.

The measuring is bench/cave.py's (``kites bench cave`` runs the same with more poses and reports
the latency): a marker's distance from the pixel Kooima's projection predicts, and the seam line's
height on the front wall against its height on the left wall.
"""

from __future__ import annotations

import subprocess
import sys
import time

import numpy as np
import pytest
import viser.transforms as tf

from bench import cave as bench
from cave import installation as rooms
from kite import codec, keys
from tests import rig
from viewer import walls


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    running = bench.Stack(tmp_path_factory.mktemp("walls"))
    try:
        yield running
    finally:
        running.close()


@pytest.fixture(scope="module")
def rows(stack):
    """Markers and the seam at the three heads (centred, off to one side, crouching), every wall, 600 x 600 px."""
    return bench.geometry(stack, bench.QUICK, None)


@pytest.mark.parametrize("head", [name for name, _ in bench.HEADS])
def test_every_wall_draws_its_markers_where_the_off_axis_projection_puts_them(rows, head):
    mine = [r for r in rows if r["head"] == head]
    assert {r["screen"] for r in mine} == {s.name for s in rooms.DEFAULT.screens}
    assert sum(r["markers"] for r in mine) >= 20, mine  # enough of the calibration in view to mean something
    for r in mine:
        assert r["markers"] >= 1, r  # (a wall 0.6 m from the eye shows few markers whole and apart)
        assert r["missing"] == 0, r  # none predicted in the window and not drawn there
        assert r["hidden"] <= 2, r  # the wand hides one or two from some heads
        assert r["max_error_px"] <= bench.FLOOR_PX, r


@pytest.mark.parametrize("head", [name for name, _ in bench.HEADS])
def test_a_line_from_the_front_wall_to_the_left_wall_meets_itself_at_the_seam(rows, head):
    seam = next(r["seam"] for r in rows if r["head"] == head and r["screen"] == "front")
    assert seam is not None and seam["front_row"] is not None and seam["left_row"] is not None, seam
    assert seam["gap_px"] <= bench.FLOOR_PX, seam
    assert abs(seam["front_row"] - seam["predicted_row"]) <= bench.FLOOR_PX, seam  # and where it should be


def test_a_window_not_of_the_screens_shape_is_stretched_to_it(stack):
    (row,) = bench.geometry(stack, bench.Plan(poses=0, pose_hz=1.0, heads=bench.HEADS[1:2]), None,
                            bench.STRETCHED, screens=["front"])  # fmt: skip
    seen = {k: row[k] for k in ("markers", "missing", "hidden", "max_error_px")}
    assert row["markers"] >= 5 and row["missing"] == 0 and row["max_error_px"] <= bench.FLOOR_PX, seen


def test_a_malformed_head_pose_changes_no_wall_and_the_next_good_one_does(stack):
    pages = bench.WallPages(stack.url, stack.session, ["left"])
    try:
        before = pages.pages["left"].evaluate("window.kitesWall.applied")
        key = keys.head(rooms.DEFAULT.name)
        for bad in (b"\x00", codec.encode_head((float("nan"), 0, 1.6), walls.IDENTITY),
                    codec.encode_head((0, 0, 1.6), (2.0, 0, 0, 0)), codec.encode_head((5e3, 0, 1.6), walls.IDENTITY)):
            stack.session.put(key, bad)
        time.sleep(1.0)
        assert pages.pages["left"].evaluate("window.kitesWall.applied") == before
        pages.aim((-0.4, 0.2, 1.5))  # waits for the page to draw it
        extents = pages.pages["left"].evaluate("window.kitesWall.extents")
        assert extents["distance"] == pytest.approx(1.524 - 0.4)  # the left wall at x = -1.524
    finally:
        pages.close()


def test_the_head_page_walks_the_head_with_the_keyboard_and_the_walls_follow(stack):
    heads = []
    def heard(sample) -> None:
        heads.append(codec.decode_head(sample.payload.to_bytes()))

    subscriber = stack.session.declare_subscriber(keys.head(rooms.DEFAULT.name), heard)
    pages = bench.WallPages(stack.url, stack.session, ["front"])
    try:
        start = (0.0, -20.0, 1.6)  # far out of the room's open side, facing the front wall 21.5 m away
        pages.aim(start)
        page = pages.browser.new_context(viewport={"width": 640, "height": 480}).new_page()
        page.goto(stack.url + walls.HEAD_PATH)
        page.wait_for_selector("canvas", timeout=60_000)
        page.wait_for_timeout(3000)
        page.mouse.click(320, 240)  # the canvas takes the keys once it has been clicked
        heads.clear()
        page.keyboard.down("w")  # forward: along the head's +y, towards the front wall
        try:  # held until the head has walked 0.3 m (viser walks metres a second: a busy machine overshoots)
            rig.wait_until(lambda: any(h.origin == walls.ORIGIN and h.position[1] - start[1] > 0.3 for h in heads),
                           20.0)  # fmt: skip
        finally:
            page.keyboard.up("w")
        page.wait_for_timeout(1000)
        walked = [h for h in heads if h.origin == walls.ORIGIN]
        last = walked[-1].position
        assert 0.3 < last[1] - start[1] < 21.0 and abs(last[0] - start[0]) < 0.1 and abs(last[2] - start[2]) < 0.1, last
        forward = tf.SO3(np.asarray(walked[-1].wxyz)).as_matrix()[:, 1]  # the head looks along its +y
        assert forward == pytest.approx((0.0, 1.0, 0.0), abs=1e-3)
        pages.pages["front"].bring_to_front()
        try:
            rig.wait_until(lambda: pages.pages["front"].evaluate("window.kitesWall.extents.distance")
                           == pytest.approx(1.524 - last[1], abs=0.05), 10.0)  # fmt: skip
        except TimeoutError:
            raise AssertionError(f"the front wall is at {pages.pages['front'].evaluate('window.kitesWall.extents')}, "
                                 f"the head walked to {last}") from None
    finally:
        pages.close()
        subscriber.undeclare()
        time.sleep(0.5)
        pages.put_head(bench.HEADS[0][1])  # the head back in the room for the tests after


def test_the_stereo_page_draws_each_eye_from_its_own_place_side_by_side(stack):
    from io import BytesIO

    from PIL import Image

    pages = bench.WallPages(stack.url, stack.session, ["front"])
    try:
        head = (0.3, -0.4, 1.5)  # upright, looking along +y: the right ear towards +x
        pages.aim(head)
        page = pages.browser.new_context(viewport={"width": 1200, "height": 600}).new_page()
        page.goto(f"{stack.url}{walls.WALL_PATH}front/{walls.STEREO}")
        eyes = {eye: next(f for f in page.frames if f.url.endswith(f"/front/{eye}")) for eye in ("left", "right")}
        for frame in eyes.values():
            frame.wait_for_function("window.kitesWall && window.kitesWall.log.length > 0", timeout=60_000)
        page.wait_for_timeout(1000)
        for frame in eyes.values():  # each eye's page has drawn again since (software WebGL is slow)
            frame.evaluate("new Promise(r => requestAnimationFrame(() => requestAnimationFrame(r)))")
        image = np.asarray(Image.open(BytesIO(page.screenshot())).convert("RGB"))
        halves = {"left": image[:, :600], "right": image[:, 600:]}
        half = walls.EYE_SEPARATION / 2
        at = {"left": (head[0] - half, head[1], head[2]), "right": (head[0] + half, head[1], head[2])}
        front = rooms.DEFAULT.screen("front")
        for eye in eyes:
            errors, missing, _ = bench.marker_errors(halves[eye], front, at[eye])
            assert len(errors) >= 5 and missing == 0 and max(errors) <= bench.FLOOR_PX, (eye, errors, missing)
        # and the two pictures differ as the eyes' places do: against the other eye, markers are off
        crossed, _, _ = bench.marker_errors(halves["left"], front, at["right"])
        assert not crossed or max(crossed) > bench.FLOOR_PX
    finally:
        pages.close()


@pytest.mark.parametrize(("argv", "says"), [
    (["viewer", "--cave", "{bad}"], "kites viewer: --cave: {bad}: screens[0]: missing upper_left"),
    (["viewer", "--calibrate"], "kites viewer: --calibrate is for the walls: give --cave too"),
    (["up", "--cave", "{bad}"], "kites up: --cave: {bad}: screens[0]: missing upper_left"),
    (["up", "--cave", "--no-viewer"], "kites up: --cave: the walls are the viewer's pages: not with --no-viewer"),
])  # fmt: skip
def test_a_bad_cave_option_is_refused_before_anything_starts(tmp_path, argv, says):
    bad = tmp_path / "room.toml"
    bad.write_text('[[screens]]\nname = "wall"\nlower_left = [0.0, 3.0, 0.0]\nlower_right = [1.0, 3.0, 0.0]\n')
    argv = [a.format(bad=bad) for a in argv]
    done = subprocess.run([sys.executable, "-m", "piece.cli", *argv, "--connect", "tcp/127.0.0.1:9"],
                          cwd=rig.ROOT, capture_output=True, text=True, timeout=60)  # fmt: skip
    assert done.returncode == 2, done.stderr
    assert says.format(bad=bad) in done.stderr
    assert "Traceback" not in done.stderr

