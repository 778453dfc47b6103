"""What every process of the piece shares, below all of them: how to open a Zenoh session the
Kites way, where the checkout's files are, and how a process starts children that go with it.

Keeping the session configuration in one place stops the router, the workers and the viewer
from drifting apart on mode, endpoints, scouting and timeouts. Everything from `sim/`,
`router/`, `viewer/` and `deploy/` up to the command layer (`piece/`) imports this; it imports
none of them.

Zenoh settings from the command line, as in zenoh-python's examples: every process that opens
a session takes ``--zenoh-config FILE`` (a zenoh configuration file) and ``--cfg KEY:VALUE``
(repeatable; KEY a configuration path such as ``transport/link/tx/queue/size/interactive_high``,
VALUE JSON5), so a queue size is not a code change. ``add_zenoh_arguments`` adds both and checks
them while the command line is parsed (a bad one is argparse's one-line error and exit status 2);
``config`` builds a session's configuration from them in this order, each step over the last:

1. the file, or zenoh's defaults without one;
2. Kites' own defaults (``KITES_DEFAULTS``: no multicast scouting, a deeper INTERACTIVE_HIGH
   queue; ``DEFAULT_ENDPOINT`` for a client to connect to and a router to listen on), each only
   where the file leaves zenoh's default, so a file that sets one keeps its value;
3. what the process asks for itself: its mode, its ``--connect``/``--listen``, its connect timeout;
4. every ``--cfg`` in order, the last of a key winning: ``--cfg`` always has the last word.
"""

from __future__ import annotations

import argparse
import ctypes
import dataclasses
import json
import re
import signal
import socket
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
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
    try:
        port = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a port number: {text!r}") from None
    if not 0 <= port <= 65535:
        raise argparse.ArgumentTypeError(f"must be 0 to 65535, got {port}")
    return port


# -- Zenoh settings from the command line -------------------------------------------------------

# Kites' choices where zenoh's defaults do not suit the piece: (key, JSON5 value), each applied only where the
# file (if any) leaves zenoh's default. Multicast scouting is off: Kites processes find each other through the
# endpoints they are given, never by chance on a shared network. Frames travel at INTERACTIVE_HIGH with congestion
# control DROP; zenoh's default queue (2 batches; a message is dropped after waiting 1 ms for room) lost 0.65% of
# 100 kites' frames, in bursts, when a busy worker or router thread was scheduled late, and a deeper queue absorbs
# the bursts. The wait stays at 1 ms: on a link truly slower than the stream, frames must be dropped, not block
# the worker's loop.
KITES_DEFAULTS = (
    ("scouting/multicast/enabled", "false"),
    ("transport/link/tx/queue/size/interactive_high", "8"),
)
# Where a client connects and a router listens when neither the file, the process nor a --cfg says.
DEFAULT_ENDPOINTS = {
    "client": ("connect/endpoints", [DEFAULT_ENDPOINT]),
    "router": ("listen/endpoints", [DEFAULT_ENDPOINT]),
}
MODES = ("router", "client", "peer")

# In zenoh's messages: where in its Rust sources it failed; the message inside a Rust error value
# (`Str("...")`, `Message { msg: "..." ... }`); a JSON5 syntax error's picture of the spot (pest's "--> line:column",
# the text with a caret, "= expected ...").
_RUST_SOURCE = re.compile(r" at \S+\.rs:\d+\.?")
_WRAPPED = re.compile(r'(?:Str\(|msg: )"(.*?)"(?:\)|, location)', re.S)
_SYNTAX = re.compile(r"-->\s*(\d+):(\d+).*?=\s*(.+)", re.S)


def zenoh_reason(error: BaseException | str) -> str:
    """zenoh's message for ``error`` as one plain line: what went wrong, without Rust's wrapping or source paths.

    e.g. "unknown key"; "expected array, boolean, null, number, object, or string (line 1, column 1)".
    """
    text = _RUST_SOURCE.sub("", str(error))
    if wrapped := _WRAPPED.search(text):
        text = wrapped[1].replace("\\n", "\n").replace('\\"', '"')
    if syntax := _SYNTAX.search(text):
        text = f"{syntax[3].strip()} (line {syntax[1]}, column {syntax[2]})"
    return " ".join(text.split())


@dataclass(frozen=True)
class Settings:
    """A process's Zenoh settings from its command line: ``--zenoh-config`` and every ``--cfg``, checked.

    ``file``: an absolute path (a child started elsewhere finds it too); ``pairs``: (key, JSON5 value) in order.
    """

    file: Path | None = None
    pairs: tuple[tuple[str, str], ...] = ()

    def argv(self) -> list[str]:
        """The flags that give a child process these same settings."""
        words = ["--zenoh-config", str(self.file)] if self.file else []
        for key, value in self.pairs:
            words += ["--cfg", f"{key}:{value}"]
        return words


NO_SETTINGS = Settings()


def zenoh_config_file(text: str) -> Path:
    """An argparse type: a zenoh configuration file that exists and zenoh reads; its absolute path."""
    path = Path(text).expanduser().absolute()
    if not path.is_file():
        raise argparse.ArgumentTypeError(f"{text}: {'not a file' if path.exists() else 'no such file'}")
    try:
        zenoh.Config.from_file(path)
    except (zenoh.ZError, ValueError, OSError) as error:
        raise argparse.ArgumentTypeError(f"{text}: {zenoh_reason(error)}") from None
    return path


def zenoh_pair(text: str) -> tuple[str, str]:
    """An argparse type: ``KEY:VALUE``, split at the first ':', that zenoh accepts in a fresh configuration."""
    key, colon, value = text.partition(":")
    if not colon or not key or not value:
        raise argparse.ArgumentTypeError(
            f"expected KEY:VALUE, e.g. transport/link/tx/queue/size/interactive_high:16, got {text!r}"
        )
    try:
        zenoh.Config().insert_json5(key, value)
    except (zenoh.ZError, ValueError) as error:
        raise argparse.ArgumentTypeError(f"{key}: zenoh refuses {value!r}: {zenoh_reason(error)}") from None
    return key, value


class _Into(argparse.Action):
    """Folds ``--zenoh-config`` and each ``--cfg`` into the one ``Settings`` at ``args.zenoh_settings``."""

    def __call__(self, parser, namespace, value, option_string=None) -> None:
        settings = getattr(namespace, self.dest)
        if self.type is zenoh_pair:
            settings = dataclasses.replace(settings, pairs=(*settings.pairs, value))
        else:
            settings = dataclasses.replace(settings, file=value)
        setattr(namespace, self.dest, settings)


def add_zenoh_arguments(parser: argparse.ArgumentParser) -> None:
    """``--zenoh-config FILE`` and ``--cfg KEY:VALUE``, read together as ``args.zenoh_settings`` (a ``Settings``)."""
    shared = {"dest": "zenoh_settings", "default": NO_SETTINGS, "action": _Into}
    parser.add_argument(
        "--zenoh-config",
        type=zenoh_config_file,
        metavar="FILE",
        help="a zenoh configuration file (JSON5), the base of this process's session configuration",
        **shared,
    )
    parser.add_argument(
        "--cfg",
        type=zenoh_pair,
        metavar="KEY:VALUE",
        help="one zenoh setting, KEY a configuration path, VALUE JSON5, e.g. "
        "transport/link/tx/queue/size/interactive_high:16; repeatable; wins over the file and every other flag",
        **shared,
    )


def endpoints(conf: zenoh.Config, kind: str) -> list[str]:
    """The endpoints ``conf`` will ``kind`` ("connect" or "listen") on, for saying where: a process's own words.

    A group of locators (``{"strategy": "allOf", "locators": [...]}``, one session over several links) is
    written as its locators joined by " + "."""
    value = json.loads(conf.get_json(f"{kind}/endpoints"))
    if isinstance(value, dict) and "locators" not in value:  # per mode: {"router": [...], "client": [...]}
        value = value.get(json.loads(conf.get_json("mode")) or "peer", [])
    if isinstance(value, dict):
        value = [value]
    return [" + ".join(e.get("locators", [])) if isinstance(e, dict) else e for e in value or []]


# -- one session over two links: reliable traffic over TCP, best effort over UDP -----------------------

# Zenoh has no retransmission over UDP: a declaration (a subscriber, an interest, a liveliness token) lost on
# a UDP link stays lost, and a worker can stay silent for good. One session may hold several links, each
# marked by its endpoint's metadata (`?rel=1` reliable, `?rel=0` best effort); zenoh sends each message on a
# link of its reliability, so declarations, queries and status go over TCP (resent when lost) and frames,
# published best effort, over UDP (a lost one is a lost frame, never a late one). Both ends must admit two
# links a session (`transport/unicast/max_links`, default 1: then the open fails); a client names its links as
# one group (`strategy: "allOf"`: a plain list of both opened only the TCP link). A lost handshake message on
# the UDP link waits
# `transport/unicast/open_timeout` (default 10 s) before zenoh tries again: 1 s gets a lossy link up sooner.
# Opening the session waits for both links (a TCP connect and two handshakes, three round trips or more), so
# the open gets `connect/timeout_ms` of 10 s, where a worker's own 1 s never sufficed at 240 ms round trips, and
# tries again within it every 0.5 to 1 s instead of zenoh's 1, 2, 4 s: at 20% loss each way, 5 of 8 opens failed
# in 10 s with zenoh's retry periods, 1 of 8 with these.
SPLIT_LINK_ROUTER = (("transport/unicast/max_links", "2"),)
SPLIT_LINK_OPEN_TIMEOUT_MS = 1000  # one handshake message's wait
SPLIT_LINK_CONNECT_TIMEOUT_MS = 10_000  # the whole open's
SPLIT_LINK_RETRY = "{period_init_ms: 500, period_max_ms: 1000, period_increase_factor: 1.5}"


def split_link(address: str) -> tuple[tuple[str, str], ...]:
    """The ``--cfg`` pairs of a client reaching a router at ``address`` (``host:port``, TCP and UDP on the
    same port) over one session of two links: TCP for reliable messages, UDP for best effort ones.

    The router needs ``SPLIT_LINK_ROUTER`` and must listen on both (``tcp/0.0.0.0:P``, ``udp/0.0.0.0:P``)."""
    group = {"strategy": "allOf", "locators": [f"tcp/{address}?rel=1", f"udp/{address}?rel=0"]}
    return (
        ("connect/endpoints", json.dumps([group])),
        *SPLIT_LINK_ROUTER,
        ("transport/unicast/open_timeout", str(SPLIT_LINK_OPEN_TIMEOUT_MS)),
        ("connect/timeout_ms", str(SPLIT_LINK_CONNECT_TIMEOUT_MS)),
        ("connect/retry", SPLIT_LINK_RETRY),
    )


def config(
    mode: str,
    connect: str | Sequence[str] | None = None,
    listen: str | Sequence[str] | None = None,
    connect_timeout_ms: int | None = None,
    settings: Settings = NO_SETTINGS,
) -> zenoh.Config:
    """A zenoh.Config for ``mode`` ("router", "client" or "peer"), built in the order the module docstring gives.

    ``connect``, ``listen``: an endpoint or several (None or empty: the process names none, so the settings' or
    the default apply). ``connect_timeout_ms``: how long ``zenoh.open`` waits for an endpoint (-1: for ever;
    None: zenoh's default, which fails at once when nothing listens). zenoh.ZError for an endpoint zenoh refuses.
    """
    if mode not in MODES:
        raise ValueError(f"mode: must be router, client or peer, got {mode!r}")
    conf = zenoh.Config.from_file(settings.file) if settings.file else zenoh.Config()
    untouched = zenoh.Config()
    defaults = list(KITES_DEFAULTS)
    if mode in DEFAULT_ENDPOINTS:
        key, value = DEFAULT_ENDPOINTS[mode]
        defaults.append((key, json.dumps(value)))
    for key, value in defaults:
        if conf.get_json(key) == untouched.get_json(key):
            conf.insert_json5(key, value)
    conf.insert_json5("mode", json.dumps(mode))
    for key, given in (("connect/endpoints", connect), ("listen/endpoints", listen)):
        if given:
            conf.insert_json5(key, json.dumps([given] if isinstance(given, str) else list(given)))
    if connect_timeout_ms is not None:
        conf.insert_json5("connect/timeout_ms", json.dumps(int(connect_timeout_ms)))
    for key, value in settings.pairs:
        conf.insert_json5(key, value)
    return conf


def open_session(
    mode: str,
    connect: str | Sequence[str] | None = None,
    listen: str | Sequence[str] | None = None,
    connect_timeout_ms: int | None = None,
    settings: Settings = NO_SETTINGS,
) -> zenoh.Session:
    """``zenoh.open`` on ``config(...)``; use it as a context manager (``with open_session(...) as s:``)."""
    return zenoh.open(config(mode, connect, listen, connect_timeout_ms, settings))


def open_client_or_say(command: str, connect: str | None, settings: Settings = NO_SETTINGS,
                       timeout_ms: int = 10_000) -> zenoh.Session | None:  # fmt: skip
    """A client session on ``connect`` (None: the settings' or the default endpoint), waiting up to
    ``timeout_ms`` for it; or None after one line on stderr, ``<command>: no router at ...: <why>``.
    For the commands that need a router once, at start (`kites record`, `replay`, `osc`)."""
    try:
        return zenoh.open(config("client", connect=connect, connect_timeout_ms=timeout_ms, settings=settings))
    except zenoh.ZError as e:
        print(f"{command}: no router at {connect or 'the default endpoint'}: {zenoh_reason(e)}", file=sys.stderr)
        return None


def open_with_retries(
    conf: zenoh.Config,
    stop: threading.Event,
    every: float = 1.0,
    give_up_after: float | None = None,
    on_wait: Callable[[zenoh.ZError], None] | None = None,
) -> zenoh.Session | None:
    """``zenoh.open(conf)``, tried again every ``every`` s while it fails (no router there yet).

    Returns the session (use it in a ``with``), or None once ``stop`` is set. ``give_up_after``: seconds after
    which the last zenoh.ZError is raised instead (None: never give up). ``on_wait(error)`` is called once, when
    the first attempt fails, to say that the process waits. One helper, so that the worker's and the viewer's
    waits differ only in their policy (every, give_up_after), never in how they try.
    """
    deadline = None if give_up_after is None else time.monotonic() + give_up_after
    waited = False
    while not stop.is_set():
        try:
            return zenoh.open(conf)
        except zenoh.ZError as error:
            left = None if deadline is None else deadline - time.monotonic()
            if left is not None and left <= 0:
                raise
            if not waited and on_wait is not None:
                on_wait(error)
            waited = True
            stop.wait(every if left is None else min(every, left))
    return None
