"""viewer/viser_seam.py, a test per touchpoint of viser's private parts: each fails if the part
moved or behaves otherwise in another viser, and the version check stops any other viser."""

from __future__ import annotations

import re
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request

import numpy as np
import pytest
import viser
import websockets.asyncio.server
from viser import _messages, infra

from tests import rig
from viewer import viser_seam
from viewer.viser_seam import VertexStream, first_released

CAMERA = viser_seam.ClientCamera(wxyz=(1.0, 0.0, 0.0, 0.0), position=(7.5, -9.0, 5.0), look_at=(0.0, 0.0, 1.2),
                                 fov=1.0, width=1280, height=800)  # fmt: skip
FACES = np.array([[0, 1, 2], [1, 2, 3]], np.uint32)


@pytest.fixture
def server():
    s = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    yield s
    s.stop()


def mesh(server, name="/seam/mesh", points=4):
    return server.scene.add_mesh_simple(name, vertices=np.zeros((points, 3), np.float32), faces=FACES)


class Listener:
    """A seam client on ``server`` collecting every window it receives, in a thread."""

    def __init__(self, server):
        self.url = f"http://127.0.0.1:{server.get_port()}"
        self.windows: list[viser_seam.Window] = []
        self._stop, self._in = threading.Event(), threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        reader = viser_seam.WindowReader()
        for data in viser_seam.windows(self.url, CAMERA, self._in.set, self._stop):
            self.windows.append(reader.read(data))

    def __enter__(self) -> Listener:
        self._thread.start()
        assert self._in.wait(10.0)
        return self

    def __exit__(self, *_exc) -> None:
        self._stop.set()
        self._thread.join(5.0)

    def updates(self, name: str) -> list[tuple[viser_seam.Window, dict]]:
        """(window, message) of each vertex update of node ``name`` received."""
        return [(w, m) for w in list(self.windows) for m in w.messages
                if m.get("type") == "SceneNodeUpdateMessage" and m.get("name") == name
                and "vertices" in m.get("updates", {})]  # fmt: skip


# What names a private part of viser: its underscored modules, the attributes the seam uses, and
# viser.__version__ (the seam checks it, and the handshake sends it).
PRIVATE = re.compile(r"viser\._|from viser(\.\w+)* import _|\._impl\b|_queue_scene_message|_websock_server|"
                     r"_live_connections|_background_event_loop|_http_server_root|_insert_message")  # fmt: skip
SEAM = {"viewer/viser_seam.py", "tests/viewer/test_viser_seam.py"}


def test_no_file_outside_the_seam_names_a_private_part_of_viser():
    named = [f"{path.relative_to(rig.ROOT)}:{n}: {line.strip()}"
             for path in sorted(rig.ROOT.rglob("*.py")) if ".venv" not in path.parts
             and str(path.relative_to(rig.ROOT)) not in SEAM
             for n, line in enumerate(path.read_text().splitlines(), 1) if PRIVATE.search(line)]  # fmt: skip
    assert named == []


# -- the version check ---------------------------------------------------------------------------


def test_the_installed_viser_is_the_supported_one():
    assert viser.__version__ == viser_seam.SUPPORTED == "1.1.1"
    viser_seam.check_version()


def test_another_viser_stops_with_one_line_naming_the_supported_release(monkeypatch):
    monkeypatch.setattr(viser, "__version__", "1.2.0")
    with pytest.raises(viser_seam.UnsupportedViser) as stopped:
        viser_seam.check_version()
    line = str(stopped.value)
    assert "\n" not in line and "viser 1.2.0 is installed" in line and "viser 1.1.1 only" in line


def test_kites_viewer_with_another_viser_exits_1_with_that_one_line():
    code = "import sys, viser; viser.__version__ = '1.2.0'; from piece.cli import main; sys.exit(main(['viewer']))"
    done = subprocess.run([sys.executable, "-c", code], cwd=rig.ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 1
    assert done.stderr.strip().splitlines() == [
        "kites: viser 1.2.0 is installed, but Kites works with viser 1.1.1 only "
        "(viewer/viser_seam.py uses its private parts): pip install viser==1.1.1"
    ]


# -- mesh vertices -------------------------------------------------------------------------------


def streaming(server, *handles) -> VertexStream:
    stream = VertexStream(server)
    stream.created(list(handles))
    return stream


def test_a_stream_frame_s_messages_are_viser_s_own_update_serialized(server):
    handle = mesh(server, "/kites/colour-3")
    vertices = np.arange(12, dtype=np.int16).reshape(4, 3)
    frame = streaming(server, handle)._encode([handle._impl], [vertices])
    window = viser_seam.WindowReader().read(frame)
    theirs = _messages.SceneNodeUpdateMessage(handle.name, {"vertices": vertices})
    theirs.owner = handle._impl.api._owner_id  # as the scene API stamps it
    buffers: list = []
    assert window.messages == [theirs.as_serializable_dict(buffers)]
    assert window.buffer_lengths == (vertices.nbytes,) and buffers[0].nbytes == vertices.nbytes
    assert np.array_equal(window.array(window.messages[0]["updates"]["vertices"]).reshape(4, 3), vertices)


def test_a_stream_frame_reaches_a_client_as_one_message_like_the_setter_s_updates(server):
    a, b = mesh(server, "/seam/a"), mesh(server, "/seam/b", 4)
    stream = streaming(server, a, b)
    with Listener(server) as client:
        a.vertices = np.full((4, 3), 2.0, np.float32)  # viser's setter: its own message, owner stamped
        rig.wait_until(lambda: client.updates(a.name), 10.0, 0.02)
        ints, floats = np.arange(12, dtype=np.int16).reshape(4, 3), np.full((4, 3), -1.5, np.float32)
        stream.send([(a, ints), (b, floats)])
        assert a.vertices is ints and b.vertices is floats  # the handles' state, for a client that comes later
        rig.wait_until(lambda: len(client.updates(a.name)) == 2 and client.updates(b.name), 10.0, 0.02)
    (_, theirs), (window, ours) = client.updates(a.name)
    ((window_b, ours_b),) = client.updates(b.name)
    assert window_b is window and window.vertex_updates() == 2  # one websocket message for the frame
    assert {k: v for k, v in ours.items() if k != "updates"} == {k: v for k, v in theirs.items() if k != "updates"}
    assert np.array_equal(window.array(ours["updates"]["vertices"]).reshape(4, 3), ints)
    assert np.array_equal(window.array(ours_b["updates"]["vertices"]).reshape(4, 3), floats)


def test_a_stream_sends_nothing_between_replacing_and_created_nor_for_a_mesh_of_another_shape(server):
    handle = mesh(server)
    stream = VertexStream(server)
    with Listener(server) as client:
        stream.send([(handle, np.ones((4, 3), np.int16))])  # before created: the handle's state only
        stream.created([handle])
        stream.replacing()
        stream.send([(handle, np.full((4, 3), 2, np.int16))])
        stream.created([handle])
        stream.send([(handle, np.full((4, 3), 3, np.int16))])
        rig.wait_until(lambda: client.updates(handle.name), 10.0, 0.02)
        ((window, update),) = client.updates(handle.name)
        assert np.all(window.array(update["updates"]["vertices"]) == 3)
    with pytest.raises(ValueError, match="/seam/mesh: vertices \\(5, 3\\)"):
        stream.send([(handle, np.ones((5, 3), np.int16))])
    handle.remove()
    with pytest.raises(RuntimeError, match="removed"):
        stream.send([(handle, np.ones((4, 3), np.int16))])


def test_a_stream_frame_waits_for_a_client_to_have_the_mesh_and_a_late_client_gets_the_latest(server):
    stream = VertexStream(server)
    with Listener(server) as early:
        handle = mesh(server, "/seam/late")
        stream.created([handle])
        latest = np.full((4, 3), 7, np.int16)

        def frame_arrived():  # a frame made before the page has the mesh is not sent it: send again, as a loop
            stream.send([(handle, latest)])
            return early.updates(handle.name)

        rig.wait_until(frame_arrived, 10.0, 0.02)
        created = [i for i, w in enumerate(early.windows) for m in w.messages if m.get("name") == handle.name
                   and m.get("type") != "SceneNodeUpdateMessage"]  # fmt: skip
        moved = [i for i, w in enumerate(early.windows) if w.vertex_updates()]
        assert created and moved and created[0] < moved[0]  # the mesh reached the page before its frame
    with Listener(server) as late:  # a page that connects while nothing moves is sent the latest vertices

        def caught_up():
            stream.send([])  # nothing moved
            return late.updates(handle.name)

        ((window, update),) = rig.wait_until(caught_up, 10.0, 0.02)
        assert np.all(window.array(update["updates"]["vertices"]) == 7)
        time.sleep(0.3)
        stream.send([])
        time.sleep(0.1)
        assert len(late.updates(handle.name)) == 1  # once: it has them now


def test_an_array_is_released_once_viser_holds_no_view_of_it(server):
    handle = mesh(server)
    stream = streaming(server, handle)
    pool = [np.zeros((8, 3), np.int16), np.zeros((8, 3), np.int16)]
    assert first_released(pool, 8) is pool[0]
    stream.send([(handle, pool[0][:4])])  # a view: the handle holds it
    assert first_released(pool, 8) is pool[1]
    stream.send([(handle, pool[1][4:])])  # replaces the handle's state
    assert first_released(pool, 8) is pool[0]
    held = handle.vertices  # anyone's view counts
    stream.send([(handle, pool[0][4:])])
    assert first_released(pool, 8) is None
    del held
    assert first_released(pool, 8) is pool[1]
    assert first_released(pool, 5) is None  # no array of that length


def test_serialized_vertices_are_viser_s_own_update_recorded_at_the_serializer_s_clock(server):
    handle = mesh(server, "/kites/colour-3")
    serializer = server.get_scene_serializer()
    serializer.insert_sleep(0.5)
    vertices = np.arange(12, dtype=np.int16).reshape(4, 3)
    theirs = _messages.SceneNodeUpdateMessage(handle.name, {"vertices": vertices})
    theirs.owner = handle._impl.api._owner_id  # as the scene API stamps it
    buffers = list(serializer._binary_buffers)
    viser_seam.SerializedVertices(serializer).send([(handle, vertices)])
    assert serializer._messages[-1] == (0.5, theirs.as_serializable_dict(buffers))
    assert bytes(serializer._binary_buffers[-1]) == vertices.tobytes()  # int16 as given, not cast
    assert "window.__VISER_EMBED_DATA__=" in serializer.as_html()


# -- the page ------------------------------------------------------------------------------------


def test_a_server_serves_the_page_it_is_given_and_later_servers_viser_s_own(tmp_path):
    (tmp_path / "index.html").write_text("<html><head></head><body>the kites page</body></html>")
    start = infra.WebsockServer.start
    ours = viser_seam.server_with_page(tmp_path, "127.0.0.1", 0)
    try:
        assert infra.WebsockServer.start is start  # put back
        with urllib.request.urlopen(f"http://127.0.0.1:{ours.get_port()}/", timeout=10) as response:
            assert "the kites page" in response.read().decode()
        plain = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{plain.get_port()}/", timeout=10) as response:
                assert "Viser client" in response.read().decode()
        finally:
            plain.stop()
    finally:
        ours.stop()
    assert (viser_seam.client_build() / "index.html").is_file()


def test_a_page_at_a_path_without_a_suffix_is_served_as_html_and_its_clients_know_their_path(tmp_path):
    (tmp_path / "index.html").write_text("<html><head></head><body>the main page</body></html>")
    (tmp_path / "wall").mkdir()
    (tmp_path / "wall" / "front.html").write_text("<html><head></head><body>the front wall</body></html>")
    serve = websockets.asyncio.server.serve
    ours = viser_seam.server_with_page(tmp_path, "127.0.0.1", 0, pages={"/wall/front": "wall/front.html"})
    try:
        assert websockets.asyncio.server.serve is serve  # put back
        base = f"http://127.0.0.1:{ours.get_port()}"
        with urllib.request.urlopen(f"{base}/wall/front?x=1", timeout=10) as response:
            assert response.headers["Content-Type"].startswith("text/html")
            assert "the front wall" in response.read().decode()
        with urllib.request.urlopen(f"{base}/", timeout=10) as response:
            assert "the main page" in response.read().decode()
        with pytest.raises(urllib.error.HTTPError):
            urllib.request.urlopen(f"{base}/wall/back", timeout=10)
        with viser_seam.connect(f"{base}/wall/front?x=1", CAMERA), viser_seam.connect(base, CAMERA):
            rig.wait_until(lambda: len(ours.get_clients()) == 2, 10.0, 0.02)
            paths = sorted(viser_seam.client_path(ours, client_id) for client_id in ours.get_clients())
            assert paths == ["/", "/wall/front"]
        assert viser_seam.client_path(ours, 999) is None
    finally:
        ours.stop()


# -- the clients' connections --------------------------------------------------------------------


def test_each_client_s_transport_is_found_and_aborting_it_drops_the_client(server):
    with viser_seam.connect(f"http://127.0.0.1:{server.get_port()}", CAMERA):
        rig.wait_until(lambda: len(server.get_clients()) == 1, 10.0, 0.02)
        (client_id,) = server.get_clients()
        transports = viser_seam.client_transports(server)
        assert list(transports) == [client_id]
        transport = transports[client_id]
        assert transport.get_extra_info("socket") is not None and not transport.is_closing()
        viser_seam.abort(server, transport)
        rig.wait_until(lambda: not server.get_clients() and not viser_seam.client_transports(server), 10.0, 0.02)


def test_aborting_on_a_stopped_server_does_nothing():
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    with viser_seam.connect(f"http://127.0.0.1:{server.get_port()}", CAMERA):
        rig.wait_until(lambda: len(server.get_clients()) == 1, 10.0, 0.02)
        transport = next(iter(viser_seam.client_transports(server).values()))
        server.stop()
        viser_seam.abort(server, transport)


# -- the headless client -------------------------------------------------------------------------


def test_the_client_counts_as_a_page_with_its_camera(server):
    with viser_seam.connect(f"ws://127.0.0.1:{server.get_port()}", CAMERA):
        rig.wait_until(lambda: len(server.get_clients()) == 1, 10.0, 0.02)
        camera = next(iter(server.get_clients().values())).camera
        assert np.allclose(camera.position, CAMERA.position) and np.allclose(camera.look_at, CAMERA.look_at)
        assert camera.fov == CAMERA.fov and camera.image_width == CAMERA.width


def test_windows_are_read_into_their_vertex_updates(server):
    markdown = server.gui.add_markdown("nothing yet")
    handle = mesh(server)
    with Listener(server) as client:
        markdown.content = "12 kites in 3 meshes"  # a GUI update in the same stream is not a vertex update
        handle.vertices = np.ones((4, 3), np.float32)
        rig.wait_until(lambda: sum(w.vertex_updates() for w in client.windows) == 1, 10.0, 0.02)
        assert any(m.get("type") == "GuiUpdateMessage" for w in client.windows for m in w.messages)


def test_a_broken_window_raises_and_a_lost_server_is_one_of_lost():
    reader = viser_seam.WindowReader()
    with pytest.raises(Exception):  # noqa: B017 (zstandard's or msgspec's error, whichever notices first)
        reader.read(b"\x10" + bytes(40))
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    port = server.get_port()
    server.stop()
    with pytest.raises(viser_seam.LOST):
        viser_seam.connect(f"ws://127.0.0.1:{port}", CAMERA, open_timeout=2.0)
