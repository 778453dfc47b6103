"""Every use of viser's private parts, for the one viser release they were written against.

viser's public API (``ViserServer``, its scene and GUI handles) does most of what the viewer
needs; a few things it does not offer, and for those Kites reaches into viser 1.1.1's
internals. They all live here, so that a new viser is one file to read and one test file
to run (``tests/viewer/test_viser_seam.py``, a test per touchpoint), and so that importing
this module with any other viser stops at once with one line naming the supported release,
instead of failing later somewhere inside viser.

The server side:

- ``VertexStream``: the meshes' new vertices, a frame's worth as one websocket message in
  viser's wire format, written by viser's event loop to each client's connection (the
  handle's ``_impl`` and props, the scene API's owner id, the ``WebsockServer``'s broadcast
  buffer cursors, live connections and event loop); ``first_released`` says when viser
  holds no view of an array any more, so the array may be written again.
- ``SerializedVertices``: the same frames recorded into viser's scene serializer instead
  (``StateSerializer._insert_message``), for ``kites export``'s page.
- ``server_with_page``: a ``ViserServer`` serving another copy of its client
  (``WebsockServer._http_server_root``, which viser sets to its own build folder), and pages at
  paths without a suffix (the ``process_request`` that ``WebsockServer.start`` hands websockets);
  ``client_path``: the page a client is (its connection's request path).
- ``client_transports`` and ``abort``: each client's TCP connection, for the frozen-client
  watchdog (``_websock_server``'s ``_live_connections`` and ``_background_event_loop``).

The client side: a headless viser client, speaking the browser's half of viser's protocol
(``connect``: the ``viser-v<version>`` subprotocol and a first camera report; ``windows``:
what the server sends; ``WindowReader``: one received window's messages). The benchmarks'
probes and ``kites soak``'s and ``kites chaos``'s watch on the viewer are all this client.
"""

from __future__ import annotations

import struct
import sys
import threading
import time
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
import websockets.asyncio.server  # noqa: E402
import zstandard  # noqa: E402
from viser import _messages, infra  # noqa: E402
from websockets.exceptions import WebSocketException  # noqa: E402
from websockets.http11 import Request  # noqa: E402
from websockets.sync.client import connect as open_websocket  # noqa: E402

# -- mesh vertices -------------------------------------------------------------------------------


WIRE_DTYPES = (np.dtype(np.int16), np.dtype(np.float32))  # what a page takes as a mesh's positions


def first_released(pool: list[np.ndarray], rows: int) -> np.ndarray | None:
    """The first array of ``pool`` with ``rows`` rows that viser holds no view of any more, or None.

    viser keeps what ``VertexStream.send`` gives it as numpy views (the handle's props) and
    serializes them from its own thread for a client that connects; it never copies them.
    Every view holds a reference to its base array, so an array nothing else refers to has
    ``sys.getrefcount`` 3: the pool's reference, the loop's ``array`` and getrefcount's argument.
    """
    for array in pool:
        if array.shape[0] == rows and sys.getrefcount(array) <= 3:
            return array
    return None


TIMESTAMP = 1.2345678901234567e300  # stands for a frame's timestampSec in a template, where it is found again


class _FrameTemplate:
    """What every frame of one set of mesh updates shares, so that a frame is two joins.

    A frame's message pack differs only in ``timestampSec`` (float64 in msgpack: 0xcb and eight
    big-endian bytes), and its binary part only in the arrays' bytes. The pack goes out as a
    zstd frame of one raw (stored) block: any zstd decoder reads it (RFC 8878, Raw_Block), it
    has a fixed length, so every offset after it is fixed too, and it costs nothing to make
    (a ~700 byte pack barely compresses, and compressing it cold, every 1/60 s, took 50 us).
    """

    def __init__(self, impls: list, arrays: list[np.ndarray]):
        messages = [{"name": impl.name, "owner": impl.api._owner_id, "type": "SceneNodeUpdateMessage",
                     "updates": {"vertices": {"__binary_index": i, "dtype": vertices.dtype.str}}}
                    for i, (impl, vertices) in enumerate(zip(impls, arrays, strict=True))]  # fmt: skip
        lengths = [vertices.nbytes for vertices in arrays]
        packed = msgspec.msgpack.encode({"messages": messages, "timestampSec": TIMESTAMP,
                                         "binaryBufferLengths": lengths})  # fmt: skip
        self._before, self._after = packed.split(b"\xcb" + struct.pack(">d", TIMESTAMP))
        size = len(packed)
        stored = b"\x28\xb5\x2f\xfd\xa0" + size.to_bytes(4, "little") + (1 | size << 3).to_bytes(3, "little")
        self._head = size.to_bytes(8, "little") + (len(stored) + size).to_bytes(8, "little") + stored + self._before
        offset = 16 + len(stored) + size
        self._pads = []
        for length in lengths:
            self._pads.append(bytes(-offset % 8))
            offset += -offset % 8 + length

    def frame(self, arrays: list[np.ndarray]) -> bytes:
        parts = [self._head + b"\xcb" + struct.pack(">d", time.perf_counter()) + self._after]
        for pad, vertices in zip(self._pads, arrays, strict=True):
            if pad:
                parts.append(pad)
            parts.append(vertices)
        return b"".join(parts)


class VertexStream:
    """Mesh vertex updates written straight to each client's websocket: one message a frame.

    viser's own path for an update (``handle.vertices = ...``: a message pushed into its
    broadcast buffer, viser's event loop woken, the message windowed on a 1/60 s timer,
    serialized and sent by that buffer's producer for each client) has a fixed cost a message
    and a window that, at 60 frames a second of ten meshes, was most of the viewer's server
    CPU (and the setter casts and copies the array twice). ``send``
    builds the frame's updates as one websocket message in viser's wire format (what
    ``_message_producer`` sends: 16 bytes of sizes, zstd msgpack of ``SceneNodeUpdateMessage``
    dicts as viser serializes them, then the vertex arrays 8-byte aligned), in the
    caller's thread, and hands it to viser's event loop, which writes it to each client that

    - has been sent the meshes' creation: its cursor in the broadcast buffer
      (``generator_cursors``) is past ``created``'s mark, so no update reaches a page before
      the mesh it moves;
    - has no frame of this stream still being written: a slow or frozen client skips frames
      instead of queueing them (its websocket's ``send`` waits while its buffer is full), and
      the watchdog (``client_transports``) still sees its bytes wait.

    A frame carries only the meshes that moved, so a client that has not had every frame since
    the meshes were created (one that just connected or just skipped one) is sent the current
    vertices of every mesh instead (the handles' props, which ``send`` keeps: viser sends a
    client that connects later the vertices a mesh was created with). ``replacing`` (before the
    meshes are removed) stops the frames until ``created`` (after the new ones were added): a
    frame made for the old meshes is dropped unwritten, so a reused name never gets another
    mesh's vertices.
    """

    CATCH_UP_S = 0.1  # with nothing moving, how often a client that has not got every mesh is looked for

    def __init__(self, server: viser.ViserServer):
        self._websock = server._websock_server
        self._loop = self._websock._background_event_loop
        self._templates: dict[tuple, _FrameTemplate] = {}  # by the frame's (mesh, dtype); the shapes are the meshes'
        self._handles: list = []
        self._mark: int | None = None  # the broadcast buffer's last message id of the meshes' creation
        self._generation = 0
        self._dispatched = 0.0  # time.monotonic() of the last frame handed to the loop
        # the loop's thread only:
        self._busy: set[int] = set()  # clients with a frame of ours being written
        self._current: set[int] = set()  # clients sent every frame of ``_current_generation``
        self._current_generation = -1

    def replacing(self) -> None:
        """Call before the meshes are removed or replaced: no frame goes out until ``created``."""
        self._mark = None
        self._generation += 1

    def created(self, handles: list) -> None:
        """Call after the meshes (``handles``) were added: frames go to a client once it was sent them."""
        self._handles = list(handles)
        self._templates.clear()
        self._generation += 1
        self._mark = self._websock._broadcast_buffer.message_counter - 1

    def send(self, updates: list[tuple[object, np.ndarray]]) -> None:
        """One frame: each (mesh handle, (V, 3) int16 or float32 C-contiguous vertices of its shape).

        Call it every frame, with ``[]`` when nothing moved (a client that connected meanwhile is
        then sent every mesh, at most every ``CATCH_UP_S``). The arrays are the handles' state
        afterwards: the caller must not write them again while viser may hold them
        (``first_released``).
        """
        for handle, vertices in updates:
            impl = handle._impl
            if impl.removed:
                raise RuntimeError(f"Cannot assign to 'vertices' on a removed {type(handle).__name__}.")
            current = impl.props.vertices
            if current.shape != vertices.shape or vertices.dtype not in WIRE_DTYPES or not vertices.flags.c_contiguous:
                raise ValueError(f"{impl.name}: vertices {vertices.shape} {vertices.dtype} for a mesh of "
                                 f"{current.shape}: a frame carries int16 or float32 of the mesh's shape")  # fmt: skip
        for handle, vertices in updates:
            handle._impl.props.vertices = vertices
        if self._mark is None:
            return
        now = time.monotonic()
        if updates:
            frame = self._encode([handle._impl for handle, _ in updates], [vertices for _, vertices in updates])
        elif now - self._dispatched < self.CATCH_UP_S:
            return
        else:
            frame = None  # nothing moved: only a client that has not got every mesh is sent them
        self._dispatched = now
        _call_soon(self._loop, self._dispatch, frame, self._generation, self._mark)

    def _encode(self, impls: list, arrays: list[np.ndarray]) -> bytes:
        """One websocket message in viser's wire format: each mesh's ``SceneNodeUpdateMessage`` of ``arrays``."""
        key = tuple((impl.name, vertices.dtype.char) for impl, vertices in zip(impls, arrays, strict=True))
        template = self._templates.get(key)
        if template is None:
            template = self._templates[key] = _FrameTemplate(impls, arrays)
        return template.frame(arrays)

    def _dispatch(self, frame: bytes | None, generation: int, mark: int) -> None:
        if generation != self._current_generation:
            self._current, self._current_generation = set(), generation
        cursors = self._websock._broadcast_buffer.generator_cursors
        whole = None
        for client_id, connection in tuple(self._websock._live_connections.items()):
            if cursors.get(client_id, -1) < mark:
                continue
            if client_id in self._busy:  # skips this frame: sent every mesh when it is free again
                if frame is not None:
                    self._current.discard(client_id)
                continue
            data = frame
            if client_id not in self._current:
                if whole is None:
                    impls = [handle._impl for handle in self._handles]
                    whole = self._encode(impls, [impl.props.vertices for impl in impls])
                data = whole
            if data is None:  # nothing moved, and this client has every mesh
                continue
            self._busy.add(client_id)
            self._current.add(client_id)
            self._loop.create_task(self._write(client_id, connection, data, generation))

    async def _write(self, client_id: int, connection, frame: bytes, generation: int) -> None:
        try:
            if generation == self._generation:  # checked and written in one step of the loop
                await connection.send(frame)
        except (WebSocketException, OSError):  # a closing connection: viser's handler tears it down
            pass
        finally:
            self._busy.discard(client_id)


class SerializedVertices:
    """``VertexStream``'s stand-in for a scene serializer (``server.get_scene_serializer()``): each
    frame's mesh updates recorded as the messages a page is sent, at the serializer's clock.

    viser's serializer (how viser saves a scene as a ``.viser`` file or a page) records what goes
    through its server's message queue. The vertex stream writes past that queue, and viser's own
    setter (``handle.vertices = ...``) casts to float32: twice the bytes of the int16 millimetres
    the meshes move in. So ``send`` inserts each update's ``SceneNodeUpdateMessage``, stamped with
    its owner as viser's scene API stamps it, straight into the serializer (``_insert_message``).
    The serializer keeps the arrays (``KiteMeshes`` writes the next frame into a new one).
    """

    def __init__(self, serializer: infra.StateSerializer):
        self._serializer = serializer

    def replacing(self) -> None:
        """Nothing to hold back: the serializer records the meshes' removal and creation in order."""

    def created(self, handles: list) -> None:
        """As ``replacing``."""

    def send(self, updates: list[tuple[object, np.ndarray]]) -> None:
        """One frame: each (mesh handle, (V, 3) int16 or float32 vertices), as ``VertexStream.send``."""
        for handle, vertices in updates:
            impl = handle._impl
            update = _messages.SceneNodeUpdateMessage(impl.name, {"vertices": vertices}, owner=impl.api._owner_id)
            self._serializer._insert_message(update)


# -- the page ------------------------------------------------------------------------------------


def client_build() -> Path:
    """The folder viser serves its built browser client from (the build is one ``index.html``)."""
    return Path(viser.__file__).resolve().parent / "client" / "build"


_page_lock = threading.Lock()  # one server built at a time while WebsockServer.start is wrapped


def server_with_page(root: Path, host: str, port: int, label: str | None = None, verbose: bool = False,
                     pages: dict[str, str] | None = None) -> viser.ViserServer:  # fmt: skip
    """A ``viser.ViserServer`` whose web server serves the files of ``root`` instead of viser's build.

    viser 1.1.1 has no option for it: ``ViserServer`` makes its ``WebsockServer`` with its own
    build folder as ``_http_server_root`` and starts it within its constructor, and the server
    thread reads that path once, as it starts. So while the constructor runs,
    ``WebsockServer.start`` sets the path first (and is put back after, whatever happens).

    ``pages`` maps a path without a suffix (``/wall/front``) to an HTML file of ``root``
    (``wall/front.html``). viser types a reply by the path's suffix, so it would send such a
    path as ``application/octet-stream`` (a browser downloads it); its ``process_request`` (the
    handler ``start`` gives ``websockets.asyncio.server.serve``) is wrapped to answer those
    paths with their file instead. A page's websocket is opened on the page's own path, so
    ``client_path`` tells which page a client is.
    """
    start = infra.WebsockServer.start
    aliases = {path: "/" + file.lstrip("/") for path, file in (pages or {}).items()}

    def start_on_root(websock) -> None:
        websock._http_server_root = root
        start(websock)

    def serve_pages(handler, *args, process_request=None, **kwargs):
        def answer(connection, request):
            path = request.path.partition("?")[0]
            if process_request is not None and path in aliases and request.headers.get("Upgrade") != "websocket":
                request = Request(aliases[path] + request.path[len(path):], request.headers)
            return process_request(connection, request) if process_request is not None else None

        return serve(handler, *args, process_request=answer, **kwargs)

    serve = websockets.asyncio.server.serve
    with _page_lock:
        infra.WebsockServer.start = start_on_root
        if aliases:
            websockets.asyncio.server.serve = serve_pages  # read by viser's server thread before start returns
        try:
            return viser.ViserServer(host=host, port=port, label=label, verbose=verbose)
        finally:
            infra.WebsockServer.start = start
            websockets.asyncio.server.serve = serve


def client_path(server: viser.ViserServer, client_id: int) -> str | None:
    """The path (without its query) of the page whose websocket is client ``client_id``; None once it closed.

    viser's page opens its websocket on its own URL, so a page served at ``/wall/front`` is a
    client whose connection's request path is ``/wall/front``.
    """
    connection = server._websock_server._live_connections.get(client_id)
    return None if connection is None or connection.request is None else connection.request.path.partition("?")[0]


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
    _call_soon(server._websock_server._background_event_loop, transport.abort)


def _call_soon(loop, callback, *args) -> None:
    """``callback(*args)`` in the thread of viser's event loop ``loop``; nothing once the loop is closed."""
    try:
        loop.call_soon_threadsafe(callback, *args)
    except RuntimeError:  # the loop is closed: the server is stopping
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
