"""The frozen-client watchdog on a real viser server: a websocket client that stops reading
while meshes stream is dropped after its stall time; one that reads is never dropped."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
import viser

from tests import rig
from viewer import viser_seam
from viewer.kites import KiteMeshes, build_layout, look
from viewer.watchdog import Watchdog

STALL_S = 1.0


@pytest.fixture
def streaming():
    """A viser server drawing 40 kites at 60 Hz (about 6 MB/s to each client), and its watchdog polled at 20 Hz."""
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    layout = build_layout([look(f"k{k}", 5, 50, "matisse-bands") for k in range(40)])
    positions = np.random.default_rng(0).normal(size=(layout.n_points, 3)).astype(np.float32)
    meshes = KiteMeshes(server)
    meshes.show(layout, positions)
    watchdog = Watchdog(server, lambda client_id: f"test-{client_id}", stall_s=STALL_S)
    stop = threading.Event()

    def loop() -> None:
        step = 0
        while not stop.wait(1 / 60):
            step += 1
            meshes.draw(positions + np.float32(0.001 * (step % 100)))
            watchdog.poll(time.monotonic())

    thread = threading.Thread(target=loop, daemon=True)
    thread.start()
    try:
        yield server, watchdog
    finally:
        stop.set()
        thread.join(5.0)
        server.stop()


def client(server):
    """A websocket client through viser's handshake (subprotocol and a first camera report)."""
    camera = viser_seam.ClientCamera(wxyz=(1.0, 0.0, 0.0, 0.0), position=(7.5, -9.0, 5.0), look_at=(0.0, 0.0, 1.2),
                                     fov=1.0, width=1280, height=800)  # fmt: skip
    return viser_seam.connect(f"ws://127.0.0.1:{server.get_port()}", camera)


def test_a_client_that_stops_reading_is_dropped_and_one_that_reads_is_not(streaming):
    server, watchdog = streaming
    reading, frozen = client(server), client(server)
    received = [0]
    done = threading.Event()

    def read() -> None:
        while not done.is_set():
            try:
                received[0] += len(reading.recv(timeout=0.5))
            except TimeoutError:
                continue
            except Exception:  # closed
                return

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    try:
        rig.wait_until(lambda: len(server.get_clients()) == 2, 10.0, 0.05)
        t0 = time.monotonic()
        rig.wait_until(lambda: len(server.get_clients()) == 1, 10.0 + STALL_S, 0.05)  # the frozen one goes
        assert time.monotonic() - t0 >= STALL_S
        assert len(watchdog.dropped) == 1
        dropped = watchdog.dropped[0]
        assert dropped.client_id not in server.get_clients() and dropped.name == f"test-{dropped.client_id}"
        assert dropped.waiting > 0 and dropped.stalled_s >= STALL_S
        before = received[0]
        time.sleep(3 * STALL_S)  # the reading client stays, and keeps receiving
        assert len(server.get_clients()) == 1 and len(watchdog.dropped) == 1
        assert received[0] - before > 1e6
        report = watchdog.as_list()
        assert report[0]["client"] == dropped.name and report[0]["unsent_bytes"] == dropped.waiting
    finally:
        done.set()
        reader.join(5.0)
        reading.close()
        frozen.close_socket()  # the server aborted it: no closing handshake to wait for
