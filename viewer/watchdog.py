"""Frozen browsers: a client that stops reading while the scene streams is dropped.

viser 1.1.1 never notices a browser whose process is stopped while it streams: its producer
waits in the websocket's ``drain()`` for buffer space that never comes, and the websockets
keepalive can't help, because its ping waits in the same ``drain()`` before its timeout
starts. The client stays connected for ever, its avatar stays in every other viewer, and its
share of the stream waits in the kernel.

``Watchdog.poll`` (the render loop calls it) reads, for each client's TCP connection, how many
bytes are waiting to go out (asyncio's write buffer plus the kernel's send queue) and how many
the browser's kernel has acknowledged (``TCP_INFO``'s ``tcpi_bytes_acked``, Linux). A browser
that reads, however slowly, keeps acknowledging; a stopped one fills its receive window within
a second and then acknowledges nothing. A connection with bytes waiting and none acknowledged
for ``STALL_S`` is aborted (no closing handshake: the peer would never answer it), and viser's
own disconnect path then runs: the client's handles go, its liveliness token
``kites/alive/display/<client>`` goes with them (``viewer.avatars``), and what was queued for
it is freed. An idle scene sends nothing, so nothing waits; there websockets' keepalive
(a ping every 20 s, 20 s to answer) closes a dead connection.

Each drop is logged (``viewer: client NAME dropped: frozen, ...``), counted in the HUD line and
listed in ``kites viewer --report`` (``clients_dropped``).
"""

from __future__ import annotations

import fcntl
import logging
import socket
import struct
import termios
import time
from collections.abc import Callable
from dataclasses import dataclass

from viewer import viser_seam

log = logging.getLogger("kites.viewer")

STALL_S = 10.0  # s with bytes waiting and none acknowledged before a client is dropped
PERIOD_S = 0.5  # s between two looks at the connections
_TCPI_BYTES_ACKED = 120  # offset of tcpi_bytes_acked (__u64) in Linux's struct tcp_info (since 4.1)


@dataclass
class Progress:
    """What the watchdog last saw of one connection."""

    acked: int  # bytes the browser's kernel had acknowledged
    since: float  # time.monotonic() of the last acknowledgement, or of the last time nothing waited
    waiting: int = 0  # bytes written but not acknowledged


@dataclass(frozen=True)
class Dropped:
    client_id: int
    name: str
    waiting: int  # bytes
    stalled_s: float
    time: float  # unix s


def tcp_progress(sock: socket.socket) -> tuple[int, int]:
    """(bytes acknowledged by the peer, bytes in the kernel's send queue) of a connected TCP socket."""
    info = sock.getsockopt(socket.IPPROTO_TCP, socket.TCP_INFO, 256)
    acked = struct.unpack_from("<Q", info, _TCPI_BYTES_ACKED)[0] if len(info) >= _TCPI_BYTES_ACKED + 8 else 0
    queued = struct.unpack("i", fcntl.ioctl(sock.fileno(), termios.TIOCOUTQ, b"\0\0\0\0"))[0]
    return acked, queued


class Watchdog:
    """Drops the clients of ``server`` (a viser 1.1.1 ``ViserServer``) that stopped reading.

    ``name(client_id)`` names a client for the log; ``poll(now)`` does the work at most every
    ``PERIOD_S`` (cheap: two system calls a client). ``dropped`` lists every drop.
    """

    def __init__(self, server, name: Callable[[int], str] = str, stall_s: float = STALL_S):
        self._server = server
        self._name = name
        self.stall_s = stall_s
        self._seen: dict[int, Progress] = {}
        self._last_poll = float("-inf")
        self.dropped: list[Dropped] = []

    def poll(self, now: float) -> None:
        if now - self._last_poll < PERIOD_S:
            return
        self._last_poll = now
        transports = viser_seam.client_transports(self._server)
        for client_id in [c for c in self._seen if c not in transports]:
            del self._seen[client_id]
        for client_id, transport in transports.items():
            sock = transport.get_extra_info("socket") if transport is not None else None
            if sock is None or transport.is_closing():
                continue
            try:
                acked, queued = tcp_progress(sock)
            except OSError:  # closed under us, or not TCP: nothing to judge
                continue
            waiting = transport.get_write_buffer_size() + queued
            seen = self._seen.get(client_id)
            if seen is None or acked != seen.acked or waiting == 0:
                self._seen[client_id] = Progress(acked, now, waiting)
                continue
            seen.waiting = waiting
            if now - seen.since >= self.stall_s:
                self._drop(client_id, transport, seen, now)

    def _drop(self, client_id: int, transport, seen: Progress, now: float) -> None:
        name = self._name(client_id)
        dropped = Dropped(client_id, name, seen.waiting, now - seen.since, time.time())
        self.dropped.append(dropped)
        del self._seen[client_id]
        log.warning("viewer: client %s dropped: frozen, %.0f kB unsent and nothing acknowledged for %.1f s",
                    name, seen.waiting / 1e3, dropped.stalled_s)  # fmt: skip
        viser_seam.abort(self._server, transport)

    def as_list(self) -> list[dict]:
        return [{"client": d.name, "unsent_bytes": d.waiting, "stalled_s": round(d.stalled_s, 2), "time": d.time}
                for d in self.dropped]  # fmt: skip
