"""A worker lowers the frame rate of kites no display sees, and of kites at rest: real router, worker, cameras.

The scene has two pairs of kites 40 m apart along y; the test's camera stands between them
looking at the "seen" pair, so the "hidden" pair is behind it. A camera counts only while
its client's liveliness token ``kites/alive/display/<client>`` is up, as a viewer holds one
per browser.
"""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest

from bench.e2e import Client
from kite import codec, keys
from piece.cli import main
from sim.frames import REST_FPS, REST_SPEED, UNSEEN_FPS
from sim.view import look_at_wxyz
from tests import rig
from tests.sim.workers import CALM, Watch, start_worker

FPS = 60.0
SEEN = ("seen-1", "seen-2")
HIDDEN = ("hidden-1", "hidden-2")
WINDOW = 2.0  # s over which frame rates are counted
CLIENT = "test-display-0"


def pairs_scene(tmp_path: Path) -> Path:
    kites = [(name, 20.0 + i) for i, name in enumerate(SEEN)] + [(name, -20.0 - i) for i, name in enumerate(HIDDEN)]
    body = "".join(f'[[kites]]\nname = "{n}"\nhead = [0.0, {y}, 2.5]\n\n' for n, y in kites)
    path = tmp_path / "pairs.toml"
    path.write_text(f'[scene]\nname = "pairs"\nfps = {FPS}\n\n[wind]\nvelocity = [0.0, 1.5, 0.0]\n\n{body}')
    return path


def camera_payload(position, target, fov: float = 1.0, aspect: float = 16 / 9) -> bytes:
    """A pose as a viewer publishes it for a browser at ``position`` looking at ``target``."""
    return codec.encode_camera(position, look_at_wxyz(position, target), fov, target, time=time.time(), aspect=aspect)


LOOK_AT_SEEN = camera_payload((4.0, 5.0, 3.0), (4.0, 20.0, 2.0))


def frame_rates(watch: Watch, seconds: float = WINDOW) -> dict[str, float]:
    """Frames per second of each kite that arrived over the next ``seconds``."""
    watch.poll()
    watch.frames.clear()
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        watch.poll()
        time.sleep(0.01)
    watch.poll()
    return {kite: len(frames) / seconds for kite, frames in watch.frames.items()}


def assert_full_rate(rates: dict[str, float], kites) -> None:
    for kite in kites:
        assert rates.get(kite, 0) >= 0.85 * FPS, rates


@pytest.fixture(scope="module")
def pairs(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("skip")
    router = rig.start_router(tmp)
    worker = start_worker(tmp, router.endpoint, "pairs", pairs_scene(tmp))
    try:
        with Watch(router.endpoint, "pairs") as watch, rig.client(router.endpoint) as display:
            yield router, watch, display
    finally:
        assert rig.stop(worker.proc) == 0, worker.output()
        rig.stop(router.proc)


def test_without_a_camera_every_kite_flies_at_the_full_rate(pairs):
    _, watch, _ = pairs
    status = watch.wait_status()
    assert status.cameras == () and status.kites_unseen == 0
    assert status.frame_rates == codec.FrameRates(FPS, UNSEEN_FPS, REST_FPS)
    assert_full_rate(frame_rates(watch), SEEN + HIDDEN)


def test_kites_behind_the_camera_slow_down_and_the_seen_ones_keep_the_full_rate(pairs):
    _, watch, display = pairs
    token = display.liveliness().declare_token(keys.alive_display(CLIENT))
    try:
        display.put(keys.camera(CLIENT), LOOK_AT_SEEN)
        status = watch.wait_status(lambda s: s.cameras == (CLIENT,) and s.kites_unseen == len(HIDDEN))
        physics = status.kite_steps_per_s
        rates = frame_rates(watch)
        assert_full_rate(rates, SEEN)
        for kite in HIDDEN:
            assert 0.5 * UNSEEN_FPS <= rates.get(kite, 0) <= 1.5 * UNSEEN_FPS, rates  # slow, not frozen
        after = watch.wait_status()
        assert after.frames_skipped > status.frames_skipped
        assert after.kite_steps_per_s >= 0.9 * physics  # the physics steps every kite all the same
        # The camera turns to the hidden pair: their next frame goes out at once, the others slow down.
        display.put(keys.camera(CLIENT), camera_payload((4.0, -5.0, 3.0), (4.0, -20.0, 2.0)))
        turned = time.monotonic()
        watch.wait_frame(HIDDEN[0], lambda f: True, timeout=2.0)
        assert time.monotonic() - turned < 0.2  # well under the 0.25 s between unseen frames, plus delivery
        watch.wait_status(lambda s: s.kites_unseen == len(SEEN))
        rates = frame_rates(watch)
        assert_full_rate(rates, HIDDEN)
        assert all(rates.get(kite, 0) <= 1.5 * UNSEEN_FPS for kite in SEEN), rates
    finally:
        token.undeclare()
    # The display's token went: its camera stops counting, every kite is back at the full rate.
    watch.wait_status(lambda s: s.cameras == () and s.kites_unseen == 0)
    assert_full_rate(frame_rates(watch), SEEN + HIDDEN)


def test_a_camera_without_a_live_display_does_not_count(pairs):
    _, watch, display = pairs
    display.put(keys.camera("never-alive"), LOOK_AT_SEEN)
    time.sleep(0.3)
    status = watch.wait_status()
    assert status.cameras == () and status.kites_unseen == 0


def test_a_malformed_camera_is_rejected_and_counted(pairs):
    _, watch, display = pairs
    before = watch.wait_status().rejected.get(keys.CAMERAS_ALL, {})
    good = msgpack.unpackb(LOOK_AT_SEEN)
    display.put(keys.camera("bad-display"), msgpack.packb({**good, "wxyz": [1.0, 1.0, 0.0, 0.0]}))
    display.put(keys.camera("bad-display"), msgpack.packb({**good, "fov": float("nan")}))
    display.put(keys.camera("bad-display"), b"\xc1 not msgpack")

    def counted(status: dict) -> bool:
        now = status.rejected.get(keys.CAMERAS_ALL, {})
        return all(now.get(r, 0) > before.get(r, 0) for r in ("range:wxyz", "non-finite:fov", "not-msgpack"))

    status = watch.wait_status(counted)
    assert status.cameras == () and status.kites_unseen == 0


def test_a_kite_at_rest_slows_down_and_a_moving_one_does_not(pairs, tmp_path):
    router, _, _ = pairs
    scene = tmp_path / "calm.toml"
    scene.write_text(CALM)
    worker = start_worker(tmp_path, router.endpoint, "calm", scene)
    try:
        with Watch(router.endpoint, "calm") as watch:
            watch.wait_status(lambda s: s.kites_at_rest == 1)  # with no display connected at all
            rates = frame_rates(watch)
            assert 0.7 * REST_FPS <= rates.get("calm-1", 0) <= 1.3 * REST_FPS, rates
            seqs = [f.seq for f in watch.frames["calm-1"]]
            assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))  # a skipped frame uses no seq: no gaps
            # Dragged (a new anchor about every frame), it moves: frames go out as often as it moves.
            watch.frames.clear()
            start = time.monotonic()
            for i in range(90):
                watch.session.put(keys.anchor("calm", "calm-1"), codec.encode_anchor((0.0, 60.0 + 0.01 * i, 2.5)))
                time.sleep(max(0.0, start + (i + 1) / FPS - time.monotonic()))
            watch.poll()
            moving = len(watch.frames.get("calm-1", ())) / (time.monotonic() - start)
            assert moving >= 2.5 * REST_FPS, moving
            last = watch.wait_frame("calm-1")
            assert np.isclose(last.positions[:, 1].mean(), 60.89, atol=0.005)  # the frames followed the head
            watch.wait_status(lambda s: s.kites_at_rest == 1)
    finally:
        assert rig.stop(worker.proc) == 0, worker.output()


def test_a_viewers_client_camera_reaches_the_worker_and_hides_what_it_does_not_see(pairs, tmp_path):
    """The whole chain: a real `kites viewer`, a client on its page speaking viser's protocol (bench.e2e's
    emulated page) looking at the seen pair; the viewer publishes the pose and the worker culls."""
    router, watch, _ = pairs
    port = rig.free_port()
    out, err = tmp_path / "viewer.out", tmp_path / "viewer.err"
    command = [sys.executable, "-m", "piece.cli", "viewer", "--connect", router.endpoint, "--port", str(port),
               "--viewer-id", "skiptest"]  # fmt: skip
    with open(out, "wb") as stdout, open(err, "wb") as stderr:
        viewer = subprocess.Popen(command, cwd=rig.ROOT, stdin=subprocess.DEVNULL, stdout=stdout, stderr=stderr)
    try:
        rig.wait_until(lambda: "viewer: http://" in out.read_text() or viewer.poll() is not None, 60.0)
        assert viewer.poll() is None, err.read_text()
        with Client(f"http://127.0.0.1:{port}", (4.0, 5.0, 3.0), (4.0, 20.0, 2.0)):
            status = watch.wait_status(lambda s: len(s.cameras) == 1 and s.kites_unseen == len(HIDDEN), 15.0)
            assert status.cameras[0].startswith("skiptest-")
            # A worker that starts while the camera stands still learns it too: the viewer repeats a still pose.
            scene = tmp_path / "late.toml"
            scene.write_text('[[kites]]\nname = "late-seen"\nhead = [0.0, 20.0, 2.5]\n\n'
                             '[[kites]]\nname = "late-hidden"\nhead = [0.0, -20.0, 2.5]\n')  # fmt: skip
            late = start_worker(tmp_path, router.endpoint, "late", scene)
            try:
                with Watch(router.endpoint, "late") as late_watch:
                    late_watch.wait_status(lambda s: s.cameras == status.cameras and s.kites_unseen == 1)
            finally:
                assert rig.stop(late.proc) == 0, late.output()
        # The page closed: the viewer drops its token, and everything goes out at the full rate again.
        watch.wait_status(lambda s: s.cameras == () and s.kites_unseen == 0, 10.0)
    finally:
        assert rig.stop(viewer) == 0, err.read_text()[-3000:]


@pytest.mark.parametrize("flag", ["--unseen-fps", "--rest-fps"])
@pytest.mark.parametrize("value", ["0", "-4", "nan", "2000"])
def test_bad_frame_rates_are_one_line_naming_the_option_and_status_2(flag, value, capsys):
    scene = rig.ROOT / "scenes" / "default.toml"
    assert main(["sim", "--scene", str(scene), "--name", "w", flag, value]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"kites sim: {flag}: must be a number of frames/s in (0, 1000]") and err.count("\n") == 1


def test_wire_md_gives_the_rates_the_worker_uses():
    text = (rig.ROOT / "docs" / "wire.md").read_text()
    section = text[text.index("### Frame rates\n") : text.index("### Status\n")]
    for name, rate in (("fps", FPS), ("rest", REST_FPS), ("unseen", UNSEEN_FPS)):
        assert f"| `{name}` | {rate:g} |" in section, name
    assert f"`rest_speed` ({REST_SPEED * 100:g} cm/s)" in section
