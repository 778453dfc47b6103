"""What every process of the piece shares, below all of them: how to open a Zenoh session the
Kites way, where the checkout's files are, and how a process starts children that go with it.

Keeping the session configuration in one place stops the router, the workers and the viewer
from drifting apart on mode, endpoints, scouting and timeouts. Everything from `sim/`,
`router/`, `viewer/` and `deploy/` up to the command layer (`piece/`) imports this; it imports
none of them.
"""

from __future__ import annotations

import ctypes
import json
import signal
import socket
from pathlib import Path

import zenoh

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
ROOT = Path(__file__).resolve().parents[1]  # the checkout
DEFAULT_SCENE = ROOT / "scenes" / "igrid2002.toml"  # what `kites up` and `kites netlab` fly


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def endpoint_at(port: int) -> str:
    """The TCP endpoint of ``port`` on 127.0.0.1, as Zenoh spells it."""
    return f"tcp/127.0.0.1:{port}"


def die_with_parent() -> None:
    """In a child (``preexec_fn``): get SIGTERM when the parent dies (Linux), so nothing outlives it."""
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except OSError:
        pass


def web_port(text: str) -> int:
    """An argparse type: a TCP port, 0 to 65535 (0: any free one)."""
    import argparse

    try:
        port = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a port number: {text!r}") from None
    if not 0 <= port <= 65535:
        raise argparse.ArgumentTypeError(f"must be 0 to 65535, got {port}")
    return port


def config(mode: str, connect=(), listen=(), connect_timeout_ms: int | None = None) -> zenoh.Config:
    """A zenoh.Config for ``mode`` ("router", "client" or "peer").

    Multicast scouting is off: Kites processes find each other through the endpoints they
    are given, never by chance on a shared network. ``connect_timeout_ms``: how long
    ``zenoh.open`` waits for an endpoint (-1: for ever; None: zenoh's default, which fails at
    once when nothing listens).
    """
    if mode not in ("router", "client", "peer"):
        raise ValueError(f"mode: must be router, client or peer, got {mode!r}")
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    # Frames travel at INTERACTIVE_HIGH with congestion control DROP. Zenoh's default queue (2
    # batches; a message is dropped after waiting 1 ms for room) lost 0.65% of 100 kites' frames,
    # in bursts, when a busy worker or router thread was scheduled late; a deeper queue absorbs
    # the bursts. The wait stays at 1 ms: on a link truly slower than the stream, frames must be
    # dropped, not block the worker's loop.
    conf.insert_json5("transport/link/tx/queue/size/interactive_high", "8")
    if connect_timeout_ms is not None:
        conf.insert_json5("connect/timeout_ms", json.dumps(int(connect_timeout_ms)))
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    return conf


def open_session(mode: str, connect=(), listen=(), connect_timeout_ms: int | None = None) -> zenoh.Session:
    """``zenoh.open`` on ``config(...)``; use it as a context manager (``with open_session(...) as s:``)."""
    return zenoh.open(config(mode, connect, listen, connect_timeout_ms))
