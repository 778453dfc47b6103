"""piece.live.ViewerWatch on a plain viser server: it counts the mesh updates a page would get, and
reconnects by itself when the server comes back on its port."""

from __future__ import annotations

import numpy as np
import viser

from piece.live import ViewerWatch
from tests import rig

FACES = np.array([[0, 1, 2], [1, 2, 3]], np.uint32)


def serve(port: int):
    server = viser.ViserServer(host="127.0.0.1", port=port, verbose=False)
    handle = server.scene.add_mesh_simple("/kites/colour-0", vertices=np.zeros((4, 3), np.float32), faces=FACES)
    return server, handle


def test_the_watch_counts_vertex_updates_and_reconnects_after_a_restart():
    port = rig.free_port()
    server, handle = serve(port)
    try:
        with ViewerWatch(f"http://127.0.0.1:{port}") as watch:
            handle.vertices = np.ones((4, 3), np.float32)
            rig.wait_until(lambda: watch.vertex_updates == 1, 10.0)
            assert watch.connects == 1 and watch.last_vertices > 0 and watch.bytes > 0
            server.stop()
            server, handle = serve(port)
            assert server.get_port() == port  # viser takes the next free port if this one is still taken
            rig.wait_until(lambda: watch.connects == 2, 15.0)
            before = watch.last_vertices
            handle.vertices = np.full((4, 3), 2.0, np.float32)
            rig.wait_until(lambda: watch.vertex_updates == 2 and watch.last_vertices > before, 10.0)
    finally:
        server.stop()
