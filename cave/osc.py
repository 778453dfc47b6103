"""`kites osc`: Open Sound Control into the key space, the convention of show control and sensors.

    kites osc --listen 9000 --connect tcp/127.0.0.1:7447 --cave cave

TouchDesigner, Max/MSP, Ableton and tracker bridges speak OSC over UDP. Each message below becomes
the put a viewer's wand, grab or imagery menu would make (the same keys and payloads, kite.codec);
numbers may be OSC floats or ints.

| address | arguments | puts |
|---|---|---|
| ``/kites/wind`` | ``x y z`` (m/s) | ``kites/wind``: that velocity |
| ``/kites/wind`` | ``dx dy dz speed`` | ``kites/wind``: ``speed`` m/s along the direction |
| ``/kites/wind`` | ``heading_deg speed`` | ``kites/wind``: horizontal, ``heading_deg`` from +x towards +y |
| ``/kites/head`` | ``x y z qw qx qy qz`` | ``kites/display/<cave>/head`` (the quaternion normalised) |
| ``/kites/grab`` | ``kite x y z`` | ``kites/sim/<worker>/<kite>/anchor``: the kite's head there |
| ``/kites/release`` | ``kite`` | the kite's head back where it was when this bridge first grabbed it |
| ``/kites/imagery`` | ``kite name`` | ``kites/sim/<worker>/<kite>/imagery`` |

With ``--send HOST:PORT`` it also sends the kites' state back out for show control, ``--send-hz``
(10) times a second: per kite ``/kites/state kite hx hy hz tx ty tz``, its head (the middle of its
first column) and its tail's tip (the middle of its last), m, decoded from the workers' streams.

A kite's worker comes from its scene entry (``kites/scene/<kite>``, asked of the storage at start
and followed). A message that is not OSC, has another address, the wrong number or types of
arguments, a number that is not finite or out of range, or names a kite no worker flies changes
nothing: it is counted by reason (``codec.Rejections``: each reason logged once, with what was
wrong) and the bridge goes on. Grabs are rate-limited as the viewer's are (20 Hz a kite, the
last one always sent).
"""

from __future__ import annotations

import argparse
import logging
import math
import signal
import socket
import sys
import threading
import time
from dataclasses import dataclass

import zenoh
from pythonosc.osc_message import OscMessage
from pythonosc.osc_packet import OscPacket, ParseError
from pythonosc.udp_client import SimpleUDPClient

import fabric
from kite import codec, keys
from kite.codec import Rejected, Rejections
from kite.spec import WIND_MAX

log = logging.getLogger("kites.osc")

DEFAULT_PORT = 9000
ORIGIN = "osc"
GRAB_HZ = 20.0
HEAD_LIMIT = codec.HEAD_LIMIT
ADDRESSES = ("/kites/wind", "/kites/head", "/kites/grab", "/kites/release", "/kites/imagery")
MAX_DATAGRAM = 65_536


def udp_port(text: str) -> int:
    try:
        port = int(text)
    except ValueError:
        port = -1
    if not 0 <= port <= 65535:
        raise argparse.ArgumentTypeError(f"a UDP port is 0 to 65535, got {text!r}")
    return port


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--listen", type=udp_port, default=DEFAULT_PORT, metavar="UDP_PORT",
                        help=f"the UDP port OSC messages come to (default {DEFAULT_PORT}; 0: a free one)")  # fmt: skip
    parser.add_argument("--host", default="127.0.0.1",
                        help="the address to listen on (default 127.0.0.1; 0.0.0.0 lets the network in)")  # fmt: skip
    parser.add_argument("--connect", metavar="ENDPOINT", help="the router's Zenoh endpoint (default: Zenoh's)")
    parser.add_argument("--cave", default="cave", type=cave_name, metavar="NAME",
                        help="the CAVE whose head /kites/head moves (its key kites/display/NAME/head)")  # fmt: skip
    parser.add_argument("--send", type=host_port, metavar="HOST:PORT",
                        help="also send each kite's head and tip there as /kites/state (show control)")  # fmt: skip
    parser.add_argument("--send-hz", type=send_rate, default=10.0, metavar="HZ",
                        help="how often --send sends every kite's state (default 10, at most 60)")  # fmt: skip
    fabric.add_zenoh_arguments(parser)


def host_port(text: str) -> tuple[str, int]:
    host, colon, port = text.rpartition(":")
    if not colon or not host:
        raise argparse.ArgumentTypeError(f"expected HOST:PORT, e.g. 127.0.0.1:9001, got {text!r}")
    return host, udp_port(port)


def send_rate(text: str) -> float:
    try:
        hz = float(text)
    except ValueError:
        hz = math.nan
    if not 0 < hz <= 60:
        raise argparse.ArgumentTypeError(f"a rate above 0 and at most 60 per second, got {text!r}")
    return hz


def cave_name(text: str) -> str:
    try:
        return keys.check_name(text, "cave")
    except keys.BadKey as e:
        raise argparse.ArgumentTypeError(str(e)) from None


# -- reading a message: the arguments, checked --------------------------------------------------------


def _numbers(params: list, n: int) -> list[float]:
    if len(params) != n or not all(isinstance(p, (int, float)) and not isinstance(p, bool) for p in params):
        raise Rejected("arguments", f"{n} numbers expected, got {_shown(params)}")
    values = [float(p) for p in params]
    if not all(math.isfinite(v) for v in values):
        raise Rejected("non-finite", _shown(params))
    return values


def _shown(params: list) -> str:
    """The arguments as a reason shows them: their types and their first characters."""
    more = " ..." if len(params) > 8 else ""
    return "(" + " ".join(f"{type(p).__name__}:{str(p)[:20]}" for p in params[:8]) + more + ")"


def wind_of(params: list) -> tuple[float, float, float]:
    """The velocity a /kites/wind message asks for (Rejected if it asks for none, or one past WIND_MAX)."""
    if len(params) == 3:
        v = _numbers(params, 3)
    elif len(params) == 4:
        *d, speed = _numbers(params, 4)
        norm = math.sqrt(sum(c * c for c in d))
        if norm < 1e-9:
            raise Rejected("range:direction", "a direction of length 0")
        v = [speed * c / norm for c in d]
    elif len(params) == 2:
        heading, speed = _numbers(params, 2)
        v = [speed * math.cos(math.radians(heading)), speed * math.sin(math.radians(heading)), 0.0]
    else:
        raise Rejected("arguments", f"x y z, dx dy dz speed, or heading_deg speed; got {_shown(params)}")
    if math.sqrt(sum(c * c for c in v)) > WIND_MAX:
        raise Rejected("range:wind", f"{math.sqrt(sum(c * c for c in v)):.1f} m/s, at most {WIND_MAX:g}")
    return (v[0], v[1], v[2])


def head_of(params: list) -> tuple[tuple[float, float, float], tuple[float, float, float, float]]:
    x, y, z, *q = _numbers(params, 7)
    if max(abs(x), abs(y), abs(z)) > HEAD_LIMIT:
        raise Rejected("range:position", f"beyond {HEAD_LIMIT:g} m")
    norm = math.sqrt(sum(c * c for c in q))
    if norm < 1e-6:
        raise Rejected("range:quaternion", "of length 0")
    return (x, y, z), tuple(c / norm for c in q)


def kite_of(param) -> str:
    if not isinstance(param, str):
        raise Rejected("arguments", f"a kite's name first, got {type(param).__name__}")
    try:
        return keys.check_name(param, "kite")
    except keys.BadKey as e:
        raise Rejected("name", str(e)) from None


# -- the bridge ----------------------------------------------------------------------------------------


@dataclass
class Grab:
    home: tuple[float, float, float]  # where the head was when this bridge first grabbed the kite
    last_sent: float = 0.0  # monotonic
    pending: tuple[float, float, float] | None = None  # a position not yet sent (rate limit)


class Bridge:
    """OSC messages in, puts out; ``handle(datagram)`` from the UDP loop (one thread)."""

    def __init__(self, session: zenoh.Session, cave: str, rejections: Rejections | None = None):
        self.session, self.cave = session, cave
        self.rejections = rejections or Rejections(log)
        self.entries: dict[str, codec.SceneEntry] = {}  # kite -> its entry (its worker, its head)
        self._lock = threading.Lock()
        self.grabs: dict[str, Grab] = {}
        self.applied = 0
        self._subscriber = session.declare_subscriber(keys.SCENE_ALL, self._on_entry)
        for reply in session.get(keys.SCENE_ALL, timeout=2.0):
            if reply.ok is not None:
                self._on_entry(reply.ok)

    def close(self) -> None:
        self._subscriber.undeclare()

    def _on_entry(self, sample: zenoh.Sample) -> None:
        try:
            kite = keys.parse_scene(str(sample.key_expr))
        except keys.BadKey:
            return
        with self._lock:
            if sample.kind == zenoh.SampleKind.DELETE:
                self.entries.pop(kite, None)
                return
        try:
            entry = codec.decode_scene_entry(sample.payload.to_bytes(), kite)
        except Rejected as e:
            self.rejections.add(keys.SCENE_ALL, e)
            return
        with self._lock:
            self.entries[kite] = entry

    def _entry(self, kite: str) -> codec.SceneEntry:
        with self._lock:
            entry = self.entries.get(kite)
        if entry is None:
            raise Rejected("unknown-kite", f"{kite!r}: no worker flies it (no scene entry)")
        return entry

    def handle(self, datagram: bytes) -> None:
        """One UDP datagram: a message or a bundle of them, each applied or counted as rejected."""
        try:
            messages = [m.message for m in OscPacket(datagram).messages]
        except ParseError as e:
            self.rejections.add("(not OSC)", Rejected("not-osc", str(e)[:80]))
            return
        except Exception as e:  # python-osc's parser raises more than ParseError on some garbage
            self.rejections.add("(not OSC)", Rejected("not-osc", type(e).__name__))
            return
        for message in messages:
            self.apply(message)

    def apply(self, message: OscMessage) -> None:
        address = message.address
        counted = address if address in ADDRESSES else "(other addresses)"
        try:
            params = list(message.params)
            if address == "/kites/wind":
                self.session.put(keys.WIND, codec.encode_wind(wind_of(params), ORIGIN, time.time()))
            elif address == "/kites/head":
                position, wxyz = head_of(params)
                self.session.put(keys.head(self.cave), codec.encode_head(position, wxyz, ORIGIN, time.time()))
            elif address == "/kites/grab":
                if len(params) != 4:
                    raise Rejected("arguments", f"kite x y z, got {_shown(params)}")
                kite = kite_of(params[0])
                position = tuple(_numbers(params[1:], 3))
                if max(abs(c) for c in position) > 1000.0:
                    raise Rejected("range:position", "beyond 1000 m")
                self._grab(kite, position)
            elif address == "/kites/release":
                if len(params) != 1:
                    raise Rejected("arguments", f"kite, got {_shown(params)}")
                self._release(kite_of(params[0]))
            elif address == "/kites/imagery":
                if len(params) != 2:
                    raise Rejected("arguments", f"kite name, got {_shown(params)}")
                kite, imagery = kite_of(params[0]), params[1]
                if not isinstance(imagery, str) or not keys.NAME_PATTERN.fullmatch(imagery):
                    raise Rejected("name", f"an imagery's name, got {str(imagery)[:40]!r}")
                entry = self._entry(kite)
                self.session.put(keys.imagery(entry.worker, kite), codec.encode_imagery(imagery))
            else:
                raise Rejected("address", f"{address[:60]!r} is not one of {', '.join(ADDRESSES)}")
        except Rejected as e:
            self.rejections.add(counted, e)
            return
        self.applied += 1

    def _grab(self, kite: str, position) -> None:
        entry = self._entry(kite)
        grab = self.grabs.get(kite)
        if grab is None:
            grab = self.grabs[kite] = Grab(tuple(entry.head))
        now = time.monotonic()
        if now - grab.last_sent < 1.0 / GRAB_HZ:
            grab.pending = position  # sent by flush() once the period has passed
            return
        self._send_anchor(entry, kite, position, grab, now)

    def _send_anchor(self, entry, kite: str, position, grab: Grab, now: float) -> None:
        anchor = codec.encode_anchor(position, origin=ORIGIN, time=time.time())
        self.session.put(keys.anchor(entry.worker, kite), anchor)
        grab.last_sent, grab.pending = now, None

    def _release(self, kite: str) -> None:
        entry = self._entry(kite)
        grab = self.grabs.pop(kite, None)
        if grab is None:
            raise Rejected("not-grabbed", f"{kite!r}: this bridge has not grabbed it")
        self.session.put(keys.anchor(entry.worker, kite), codec.encode_anchor(grab.home, origin=ORIGIN,
                                                                              time=time.time()))  # fmt: skip

    def flush(self) -> None:
        """Send each grab's last position held back by the rate limit, once its period has passed."""
        now = time.monotonic()
        for kite, grab in list(self.grabs.items()):
            if grab.pending is not None and now - grab.last_sent >= 1.0 / GRAB_HZ:
                try:
                    self._send_anchor(self._entry(kite), kite, grab.pending, grab, now)
                except Rejected as e:
                    self.rejections.add("/kites/grab", e)
                    grab.pending = None


class StateOut:
    """The kites' heads and tips from every worker's stream, sent out as OSC ``/kites/state`` by ``send``."""

    def __init__(self, session: zenoh.Session, to: tuple[str, int], rejections: Rejections):
        self.client = SimpleUDPClient(*to)
        self.rejections = rejections
        self._lock = threading.Lock()
        self._decoders: dict[str, codec.StreamDecoder] = {}
        self.state: dict[str, tuple[float, ...]] = {}  # kite -> (hx, hy, hz, tx, ty, tz)
        self.sent = 0
        self._subscriber = session.declare_subscriber(keys.STREAMS_ALL, self._on_batch)

    def close(self) -> None:
        self._subscriber.undeclare()

    def _on_batch(self, sample: zenoh.Sample) -> None:
        try:
            worker = keys.parse_stream(str(sample.key_expr))
            with self._lock:
                decoder = self._decoders.get(worker)
                if decoder is None:  # (setdefault would build one, and its zstd context, every batch)
                    decoder = self._decoders[worker] = codec.StreamDecoder()
                batch = decoder.decode(sample.payload.to_bytes(), worker)
        except keys.BadKey:
            return
        except Rejected as e:
            self.rejections.add(keys.STREAMS_ALL, e)
            return
        rows, cols = batch.header.rows, batch.header.kite_cols
        for kite, p in zip(batch.kites, batch.positions, strict=True):
            grid = p.reshape(rows, cols, 3)
            head, tip = grid[:, 0].mean(axis=0), grid[:, -1].mean(axis=0)
            with self._lock:
                self.state[kite] = (*(float(c) for c in head), *(float(c) for c in tip))

    def send(self) -> None:
        with self._lock:
            state = list(self.state.items())
        for kite, values in state:
            self.client.send_message("/kites/state", [kite, *values])
            self.sent += 1


def run(args: argparse.Namespace) -> int:
    logging.basicConfig(level=logging.INFO, format="%(name)s: %(message)s")
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sock.bind((args.host, args.listen))
    except OSError as e:
        print(f"kites osc: cannot listen on udp {args.host}:{args.listen}: {e.strerror or e}", file=sys.stderr)
        return 2
    sock.settimeout(0.05 if args.send is None else min(0.05, 0.5 / args.send_hz))
    session = fabric.open_client_or_say("kites osc", args.connect, args.zenoh_settings)
    if session is None:
        sock.close()
        return 1
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    with session:
        bridge = Bridge(session, args.cave)
        port = sock.getsockname()[1]
        print(f"kites osc: listening on udp {args.host}:{port}, the head of CAVE {args.cave!r}; "
              f"{len(bridge.entries)} kites known", flush=True)  # fmt: skip
        out = None if args.send is None else StateOut(session, args.send, bridge.rejections)
        next_send = time.monotonic()
        try:
            while not stop.is_set():
                try:
                    datagram, _ = sock.recvfrom(MAX_DATAGRAM)
                except TimeoutError:
                    datagram = None
                if datagram is not None:
                    bridge.handle(datagram)
                bridge.flush()
                if out is not None and time.monotonic() >= next_send:
                    next_send += 1.0 / args.send_hz
                    next_send = max(next_send, time.monotonic() - 1.0)  # after a stall, no burst to catch up
                    try:
                        out.send()
                    except OSError as e:  # nobody listening there is no reason to stop; said once
                        out.rejections.add("(state out)", Rejected("send", e.strerror or type(e).__name__))
        finally:
            if out is not None:
                out.close()
            bridge.close()
            sock.close()
    print(f"kites osc: stopped; {bridge.applied} messages applied, {bridge.rejections.total} refused", flush=True)
    return 0
