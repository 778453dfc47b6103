"""Every use of viser's private parts, for the one viser release they were written against.

viser's public API (``ViserServer``, its scene and GUI handles) does most of what the viewer
needs; a few things it does not offer, and for those Kites reaches into viser 1.1.1's
internals. They all live here, so that a new viser is one file to read and one test file
to run (``tests/viewer/test_viser_seam.py``, a test per touchpoint), and so that importing
this module with any other viser stops at once with one line naming the supported release,
instead of failing later somewhere inside viser.

The server side:

- ``send_vertices``: a mesh's new vertices as viser's own update message, without the
  handle setter's cast and two copies (the handle's ``_impl``, its props and its scene
  API's ``_queue_scene_message``); ``VerticesUpdate`` is that message, serialized without
  viser's walk over type hints; ``first_released`` says when viser holds no view of an
  array any more, so the array may be written again.
- ``server_with_page``: a ``ViserServer`` serving another copy of its client
  (``WebsockServer._http_server_root``, which viser sets to its own build folder).
- ``client_transports`` and ``abort``: each client's TCP connection, for the frozen-client
  watchdog (``_websock_server``'s ``_live_connections`` and ``_background_event_loop``).

The client side: a headless viser client, speaking the browser's half of viser's protocol
(``connect``: the ``viser-v<version>`` subprotocol and a first camera report; ``windows``:
what the server sends; ``WindowReader``: one received window's messages). The benchmarks'
probes and ``kites soak``'s and ``kites chaos``'s watch on the viewer are all this client.
"""

from __future__ import annotations

import sys
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import viser

SUPPORTED = "1.1.1"  # the viser release this module was written against (pyproject.toml pins it)


class UnsupportedViser(SystemExit):
    """Another viser than ``SUPPORTED`` is installed: the process stops with one line saying so."""


def check_version() -> None:
    """Raise ``UnsupportedViser`` unless the installed viser is ``SUPPORTED``."""
    installed = getattr(viser, "__version__", "unknown")
    if installed != SUPPORTED:
        raise UnsupportedViser(
            f"kites: viser {installed} is installed, but Kites works with viser {SUPPORTED} only "
            f"(viewer/viser_seam.py uses its private parts): pip install viser=={SUPPORTED}"
        )


check_version()  # before anything below touches viser's private parts

import msgspec  # noqa: E402 (viser's serializer; this and the rest after the check)
import zstandard  # noqa: E402
from viser import _messages, infra  # noqa: E402
from websockets.exceptions import WebSocketException  # noqa: E402
from websockets.sync.client import connect as open_websocket  # noqa: E402

# -- mesh vertices -------------------------------------------------------------------------------


@dataclass
class VerticesUpdate(_messages.SceneNodeUpdateMessage):
    """viser's ``SceneNodeUpdateMessage`` of one mesh's ``vertices``, serialized without viser's walk.

    viser's ``as_serializable_dict`` walks every field against its type hints (about 17 us a
    message, ten messages a frame); this one knows its shape and writes the same dict
    (``tests/viewer/test_viser_seam.py`` compares the two). On the wire it is a
    ``SceneNodeUpdateMessage``: the browser never sees this class's name.
    """

    def as_serializable_dict(self, binary_buffers: list | None = None) -> dict:
        vertices = self.updates["vertices"]
        if binary_buffers is None:
            data = vertices.data
        else:
            data = {"__binary_index": len(binary_buffers), "dtype": vertices.dtype.str}
            binary_buffers.append(vertices.data)
        return {"name": self.name, "updates": {"vertices": data}, "owner": self.owner,
                "type": "SceneNodeUpdateMessage"}  # fmt: skip


WIRE_DTYPES = (np.dtype(np.int16), np.dtype(np.float32))


def send_vertices(handle, vertices: np.ndarray) -> None:
    """``handle.vertices = vertices`` for a viser mesh handle, without casting or copying ``vertices``.

    ``vertices``: (V, 3) int16 or float32, C-contiguous, of the handle's current shape, owned
    by the caller and never written again while viser holds it (``first_released``): viser
    keeps it as the handle's state and as the update for clients that connect later.
    ``handle.vertices = ...`` queues the same ``SceneNodeUpdateMessage``, but casts
    ``vertices`` to float32, compares it with the current array, copies it into that array
    and copies it again for the message (a snapshot, in case the caller reuses its array),
    about 25 us a mesh of 4,000 vertices. The browser takes any typed array as a mesh's
    positions (viser's ``syncBufferGeometry`` reallocates the GL buffer when the type
    changes), so int16 millimetres under a mesh scale of 1/1000 draw like float32 metres at
    half the bytes. Unlike the setter it does not skip an unchanged array (the caller
    decides); like it, a removed handle raises. The message goes through the scene API's
    ``_queue_scene_message``, which stamps its owner (the scope it was added in).
    """
    impl = handle._impl
    if impl.removed:
        raise RuntimeError(f"Cannot assign to 'vertices' on a removed {type(handle).__name__}.")
    current = impl.props.vertices
    if current.shape != vertices.shape or vertices.dtype not in WIRE_DTYPES or not vertices.flags.c_contiguous:
        handle.vertices = vertices  # viser's own path (casts and copies)
        return
    impl.props.vertices = vertices
    impl.api._queue_scene_message(VerticesUpdate(impl.name, {"vertices": vertices}))


def first_released(pool: list[np.ndarray], rows: int) -> np.ndarray | None:
    """The first array of ``pool`` with ``rows`` rows that viser holds no view of any more, or None.

    viser keeps what ``send_vertices`` gives it as numpy views (the handle's props, the queued
    message, the latest update kept for clients that connect later) and serializes them later
    from its own thread; it never copies them. Every view holds a reference to its base array,
    so an array nothing else refers to has ``sys.getrefcount`` 3: the pool's reference, the
    loop's ``array`` and getrefcount's argument.
    """
    for array in pool:
        if array.shape[0] == rows and sys.getrefcount(array) <= 3:
            return array
    return None


# -- the page ------------------------------------------------------------------------------------


def client_build() -> Path:
    """The folder viser serves its built browser client from (the build is one ``index.html``)."""
    return Path(viser.__file__).resolve().parent / "client" / "build"


_page_lock = threading.Lock()  # one server built at a time while WebsockServer.start is wrapped


def server_with_page(root: Path, host: str, port: int, label: str | None = None,
                     verbose: bool = False) -> viser.ViserServer:  # fmt: skip
    """A ``viser.ViserServer`` whose web server serves the files of ``root`` instead of viser's build.

    viser 1.1.1 has no option for it: ``ViserServer`` makes its ``WebsockServer`` with its own
    build folder as ``_http_server_root`` and starts it within its constructor, and the server
    thread reads that path once, as it starts. So while the constructor runs,
    ``WebsockServer.start`` sets the path first (and is put back after, whatever happens).
    """
    start = infra.WebsockServer.start

    def start_on_root(websock) -> None:
        websock._http_server_root = root
        start(websock)

    with _page_lock:
        infra.WebsockServer.start = start_on_root
        try:
            return viser.ViserServer(host=host, port=port, label=label, verbose=verbose)
        finally:
            infra.WebsockServer.start = start


# -- the clients' connections --------------------------------------------------------------------


def client_transports(server: viser.ViserServer) -> dict:
    """Each connected client's id and the asyncio transport of its websocket (None once it closed).

    viser keeps the connections in its ``WebsockServer``'s ``_live_connections`` (from the
    handshake until the connection's teardown); asyncio's transport gives the socket and its
    write buffer.
    """
    return {client_id: connection.transport
            for client_id, connection in dict(server._websock_server._live_connections).items()}  # fmt: skip


def abort(server: viser.ViserServer, transport) -> None:
    """Abort ``transport`` (no closing handshake) in the thread of viser's event loop, which owns it.

    viser's own disconnect path then runs. Nothing happens if the loop is closed (the server stops).
    """
    try:
        server._websock_server._background_event_loop.call_soon_threadsafe(transport.abort)
    except RuntimeError:  # the loop is closed: the server is stopping anyway
        pass


# -- a headless client ---------------------------------------------------------------------------


@dataclass(frozen=True)
class ClientCamera:
    """What a page reports of its camera (viser's ``ViewerCameraMessage``): the pose in OpenCV axes."""

    wxyz: tuple[float, float, float, float]  # camera to world, +z forward, +y down
    position: tuple[float, float, float]  # m
    look_at: tuple[float, float, float]  # m
    fov: float  # rad, vertical
    width: int  # px
    height: int  # px
    near: float = 0.01  # m
    far: float = 1000.0  # m
    up: tuple[float, float, float] = (0.0, 0.0, 1.0)

    def report(self) -> bytes:
        """The message a page sends: msgpack of the message's dict, as viser's client encodes it."""
        message = _messages.ViewerCameraMessage(
            wxyz=self.wxyz, position=self.position, fov=self.fov, near=self.near, far=self.far,
            image_height=self.height, image_width=self.width, look_at=self.look_at, up_direction=self.up,
        )  # fmt: skip
        return msgspec.msgpack.encode(message.as_serializable_dict())


LOST = (OSError, WebSocketException, TimeoutError)  # what connecting or reading raises when the server is gone


def connect(url: str, camera: ClientCamera, open_timeout: float = 10.0):
    """A websocket client connection to the viser server at ``url`` (http:// or ws://) through viser's handshake.

    A page opens the websocket with the subprotocol ``viser-v<its viser version>`` (the server
    closes a connection of another version) and counts as a client once its first camera report
    arrives; this does both. Returns the ``websockets`` connection (use it in a ``with``).
    """
    ws = open_websocket(url.replace("http://", "ws://"), subprotocols=[f"viser-v{viser.__version__}"],
                        max_size=None, compression=None, open_timeout=open_timeout)  # fmt: skip
    try:
        ws.send(camera.report())
    except BaseException:
        ws.close()
        raise
    return ws


def windows(url: str, camera: ClientCamera, connected: Callable[[], object], stop: threading.Event,
            open_timeout: float = 10.0) -> Iterator[bytes]:  # fmt: skip
    """Connect as a page does (``connect``), call ``connected()``, then yield every message window
    received until ``stop`` is set. A lost connection raises one of ``LOST``."""
    with connect(url, camera, open_timeout) as ws:
        connected()
        while not stop.is_set():
            try:
                yield ws.recv(timeout=0.5)
            except TimeoutError:
                continue


@dataclass(frozen=True)
class Window:
    """The messages of one window a viser server sent, as dicts (arrays as placeholders)."""

    messages: list[dict]
    data: bytes  # the whole window as received
    buffers_at: int  # where its binary buffers begin in ``data``
    buffer_lengths: tuple[int, ...]  # bytes

    def vertex_updates(self) -> int:
        """How many of its messages update a scene node's vertices (a mesh moved)."""
        return sum(1 for m in self.messages
                   if m.get("type") == "SceneNodeUpdateMessage" and "vertices" in (m.get("updates") or {}))  # fmt: skip

    def array(self, placeholder: dict) -> np.ndarray:
        """The array a message's placeholder ``{"__binary_index": i, "dtype": ...}`` stands for (a view of ``data``)."""
        at = self.buffers_at
        for length in self.buffer_lengths[: placeholder["__binary_index"]]:
            at += (-at) % 8 + length
        at += (-at) % 8  # each buffer starts 8-byte aligned in the window
        dtype = np.dtype(placeholder["dtype"])
        return np.frombuffer(self.data, dtype, self.buffer_lengths[placeholder["__binary_index"]] // dtype.itemsize, at)


class WindowReader:
    """Decodes the windows a viser server sends: two little-endian uint64 (the message pack's size
    and its compressed size), the zstd-compressed msgpack of ``{"messages", "timestampSec",
    "binaryBufferLengths"}``, then the binary buffers, each 8-byte aligned."""

    def __init__(self):
        self._unzip = zstandard.ZstdDecompressor()

    def read(self, data: bytes) -> Window:
        """The window ``data``; raises on anything that is not one (a truncated or corrupt window)."""
        size, packed = int.from_bytes(data[:8], "little"), int.from_bytes(data[8:16], "little")
        window = msgspec.msgpack.decode(self._unzip.decompress(data[16 : 16 + packed], max_output_size=size))
        return Window(window.get("messages", []), data, 16 + packed, tuple(window.get("binaryBufferLengths", ())))
