"""piece.live.ViewerWatch on a plain viser server: it reads the HUD count and the mesh updates a
page would get, and reconnects by itself when the server comes back on its port."""

from __future__ import annotations

import numpy as np
import viser

from piece.live import ViewerWatch
from tests import rig

FACES = np.array([[0, 1, 2], [1, 2, 3]], np.uint32)


def serve(port: int):
    server = viser.ViserServer(host="127.0.0.1", port=port, verbose=False)
    hud = server.gui.add_markdown("starting")
    handle = server.scene.add_mesh_simple("/kites/colour-0", vertices=np.zeros((4, 3), np.float32), faces=FACES)
    return server, hud, handle


def test_the_watch_reads_the_hud_count_and_vertex_updates_and_reconnects_after_a_restart():
    port = rig.free_port()
    server, hud, handle = serve(port)
    try:
        with ViewerWatch(f"http://127.0.0.1:{port}") as watch:
            hud.content = "viewer **v** · 10 kites in 3 meshes · drawing 60 Hz"
            handle.vertices = np.ones((4, 3), np.float32)
            rig.wait_until(lambda: watch.kites_in == 10 and watch.vertex_updates == 1, 10.0)
            assert watch.connects == 1 and watch.last_vertices > 0 and watch.bytes > 0
            assert [count for _, count in watch.history] == [10]
            server.stop()
            server, hud, handle = serve(port)
            assert server.get_port() == port  # viser takes the next free port if this one is still taken
            rig.wait_until(lambda: watch.connects == 2, 15.0)
            hud.content = "viewer **v** · 4 kites in 2 meshes"
            rig.wait_until(lambda: watch.kites_in == 4, 10.0)
            assert [count for _, count in watch.history] == [10, 4]
            assert watch.count_at_most(4, since=0.0) is not None
    finally:
        server.stop()
