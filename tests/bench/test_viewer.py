"""`kites bench viewer`'s probe: a headless page in its own process that viser serves as a client."""

from __future__ import annotations

import time

import numpy as np
import viser

from bench.viewer import Probe
from tests import rig


def test_the_probe_counts_as_a_client_and_counts_every_byte_it_receives():
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    faces = np.array([[0, 1, 2], [1, 2, 3]], np.uint32)
    handle = server.scene.add_mesh_simple("/kites/colour-0", vertices=np.zeros((4000, 3), np.float32),
                                          faces=faces)  # fmt: skip
    try:
        with Probe(f"http://127.0.0.1:{server.get_port()}") as probe:
            rig.wait_until(lambda: len(server.get_clients()) == 1, 10.0)  # its camera report counted
            before = probe.bytes
            for step in range(1, 11):
                handle.vertices = np.full((4000, 3), step, np.float32)
                time.sleep(1 / 30)
            rig.wait_until(lambda: probe.bytes - before >= 10 * 4000 * 3 * 4 * 0.5, 10.0)  # most of 10 updates
    finally:
        server.stop()
