"""The viewer's own status on ``kites/display/<viewer>/status``, from a real `kites viewer` drawing a
real stand-in worker's kites through a real `kites router`: what it draws, who watches, and its
last word as it stops. The HUD's viewer line is written from the same status."""

from __future__ import annotations

import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from kite import codec, keys
from tests import rig
from tests.fuzz import payloads
from viewer import viser_seam
from viewer.hud import viewer_line

VIEWER = "status-test"
KITES = 3  # over two stand-in workers: standin-0 flies two, standin-1 one
CAMERA = viser_seam.ClientCamera(wxyz=(1.0, 0.0, 0.0, 0.0), position=(7.5, -9.0, 5.0), look_at=(0.0, 0.0, 1.2),
                                 fov=1.0, width=1280, height=800)  # fmt: skip


class Statuses:
    """Every status put on ``keys.display_status(VIEWER)``, decoded, with its arrival (monotonic)."""

    def __init__(self, session):
        self.got: list[tuple[float, codec.DisplayStatus]] = []
        self._lock = threading.Lock()
        self._subscriber = session.declare_subscriber(keys.display_status(VIEWER), self._on)

    def _on(self, sample) -> None:
        status = codec.decode_display_status(sample.payload.to_bytes())  # a bad one fails the wait below
        with self._lock:
            self.got.append((time.monotonic(), status))

    def wait(self, predicate, timeout: float = 30.0, since: float | None = None) -> codec.DisplayStatus:
        """The first status that arrived after ``since`` (default: now) that ``predicate`` holds for."""
        since = time.monotonic() if since is None else since

        def found():
            return next((s for t, s in self.all() if t >= since and predicate(s)), None)

        return rig.wait_until(found, timeout)

    def all(self) -> list[tuple[float, codec.DisplayStatus]]:
        with self._lock:
            return list(self.got)

    def close(self) -> None:
        self._subscriber.undeclare()


def _spawn(argv: list[str], out: Path) -> subprocess.Popen:
    with open(out, "wb") as stdout, open(out.with_suffix(".err"), "wb") as stderr:
        return subprocess.Popen(argv, cwd=rig.ROOT, stdin=subprocess.DEVNULL, stdout=stdout, stderr=stderr)


def _wait_line(proc: subprocess.Popen, out: Path, text: str, timeout: float) -> str:
    rig.wait_until(lambda: text in out.read_text() or proc.poll() is not None, timeout)
    assert proc.poll() is None, out.with_suffix(".err").read_text()[-3000:]
    return next(line for line in out.read_text().splitlines() if text in line)


@pytest.fixture(scope="module")
def piece(tmp_path_factory):
    """A router, a viewer and a stand-in worker replaying KITES kites: (viewer proc, its url, stand-in proc,
    Statuses)."""
    tmp = tmp_path_factory.mktemp("status")
    router = rig.start_router(tmp)
    procs = [router.proc]
    try:
        viewer = _spawn([sys.executable, "-m", "piece.cli", "viewer", "--connect", router.endpoint, "--port",
                         str(rig.free_port()), "--viewer-id", VIEWER], tmp / "viewer.out")  # fmt: skip
        procs.append(viewer)
        standin = _spawn([sys.executable, "-m", "bench.standin", "--connect", router.endpoint, "--kites", str(KITES),
                          "--workers", "2", "--fps", "30"], tmp / "standin.out")  # fmt: skip
        procs.append(standin)
        url = _wait_line(viewer, tmp / "viewer.out", "viewer: http://", 90).split()[-1]
        _wait_line(standin, tmp / "standin.out", "kites of", 180)
        with rig.client(router.endpoint) as session:
            statuses = Statuses(session)
            try:
                yield viewer, url, standin, statuses
            finally:
                statuses.close()
    finally:
        for proc in reversed(procs):
            rig.stop(proc, timeout=15)


def test_the_viewer_reports_the_kites_the_stand_in_sends(piece):
    _, _, _, statuses = piece
    status = statuses.wait(lambda s: s.kites == KITES)
    assert status.viewer == VIEWER and not status.final
    assert status.workers == {"standin-0": codec.WorkerDrawn(2, "Chicago"),
                              "standin-1": codec.WorkerDrawn(1, "Vancouver")}  # fmt: skip
    assert status.meshes >= 1 and status.kites_seen == KITES
    assert status.viser == viser_seam.SUPPORTED and status.frame_versions == codec.FRAME_VERSIONS
    # The stand-in moves every kite 30 times a second: the viewer pushes about as many scene updates.
    moving = statuses.wait(lambda s: s.kites == KITES and s.draw_hz > 5)
    assert moving.draws > 0 and moving.frames_received >= moving.frames_decoded > 0
    assert 5 < moving.reception.fps < 3 * KITES * 30 and moving.reception.frames > 0
    assert moving.tick_hz > 10 and moving.decode_load >= 0 and moving.rejected_total == 0
    # Twice a second, as the HUD refreshes.
    later = statuses.wait(lambda s: s.t_send >= moving.t_send + 2.0, 10.0)
    assert later.uptime_s - moving.uptime_s == pytest.approx(later.t_send - moving.t_send, abs=0.2)
    sent = [s.t_send for _, s in statuses.all() if moving.t_send <= s.t_send <= later.t_send]
    assert 2 <= len(sent) - 1 <= 8, sent  # about 4 periods of 0.5 s in 2 s, on a busy machine


def test_clients_go_from_0_to_1_while_a_headless_client_is_connected(piece):
    _, url, _, statuses = piece
    assert statuses.wait(lambda s: True).clients == 0
    with viser_seam.connect(url, CAMERA):
        one = statuses.wait(lambda s: s.clients == 1, 15.0)
        assert len(one.client_names) == 1 and one.client_names[0].startswith(f"{VIEWER}-")
    none = statuses.wait(lambda s: s.clients == 0, 15.0)
    assert none.client_names == () and none.clients_dropped == 0


def test_a_stopped_worker_leaves_the_status_and_a_stopped_viewer_says_final(piece):
    viewer, _, standin, statuses = piece
    statuses.wait(lambda s: s.kites == KITES)
    assert rig.stop(standin, timeout=15) == 0
    gone = statuses.wait(lambda s: s.kites == 0, 15.0)
    assert gone.workers == {} and gone.meshes == 0 and gone.kites_seen == KITES
    stopping = time.monotonic()
    assert rig.stop(viewer, timeout=15) == 0
    last = statuses.wait(lambda s: s.final, 5.0, since=stopping)
    assert last.kites == 0 and last.uptime_s > 0
    assert statuses.all()[-1][1] == last  # nothing after it


def test_the_hud_line_is_written_from_the_status():
    line = viewer_line(payloads.DISPLAY_STATUS)
    s = payloads.DISPLAY_STATUS
    assert f"viewer **{s.viewer}** · {s.kites} kites in {s.meshes} meshes · drawing {s.draw_hz:.0f} Hz" in line
    assert f"{s.rejected_total} rejected · {s.clients} browsers" in line and "dropped" not in line
