"""`kites replay`: a recording (tape/format.py) played into a router on its own schedule.

    kites replay show.mcap --speed 1 --loop --from 30

Each recorded sample is put again, byte for byte, on its own key with the encoding, priority,
congestion control and express flag it was recorded with, at its recorded arrival time (from
the first message, divided by ``--speed``), from one thread in file order, so every key's samples
go out in their recorded order. Liveliness tokens are declared and undeclared as they were
recorded (the workers appear and go as they did), so a viewer shows the recording exactly as it
showed the live piece. Each sample carries an attachment (``codec.encode_replay``) with the
seconds between its recording and now, which the viewer adds to a frame's ``t_send``: its HUD
shows the latencies of the recording, not hours.

- A recording's first instant holds the piece's state as it began (the tokens up, the stored values:
  `kites record` writes them first): they are declared and put before the clock starts, not timed.
- ``--from S`` starts S s in: what was stored then (the scene entries) and the tokens that were
  up then are put and declared first, then the samples from S on are played.
- ``--loop`` plays again from ``--from`` when the end is reached, first bringing the tokens and the
  stored values back to what they were at ``--from``. A receiver's stream decoder sees each kite's
  sequence numbers start again and waits for its next key frame (at most ``key_every`` frames).
- The wind (``kites/wind``) is stored by the router: a recorded wind is replayed only with
  ``--wind``, so that playing a recording into a live piece does not overwrite its wind.
- At the end, the scene entries the replay put (and the recording did not delete) are deleted and
  its tokens undeclared, as a worker stopping cleanly does.
- A file cut short (a recorder killed) plays up to its last complete chunk; the replay says how
  much was unreadable, before and after playing.

The replay measures its own send times against the schedule (``send_error_ms``); what a receiver
sees is measured by `kites bench replay`.
"""

from __future__ import annotations

import argparse
import json
import queue
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import zenoh
from mcap.exceptions import McapError
from mcap.reader import make_reader

import fabric
from kite import codec, keys

from .format import BadRecording, Channel, Entry, Tail, read
from .record import SWITCH_INTERVAL_S, key_expression, positive_number

STORED = tuple(zenoh.KeyExpr(e) for e in keys.STORED)
# s between putting the state (a burst: 100 kites' scene entries) and the clock's start, so the burst has
# gone through the router and the receivers before the first timed sample (measured: without it, the
# first 0.3 s of a 100-kite replay arrived up to 12 ms late)
STATE_LEAD_S = 0.1
SPIN_NS = 1_000_000  # ns: the last millisecond before a sample's time is waited out by spinning, not sleeping


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", type=Path, metavar="FILE.mcap", help="a recording made by kites record")
    parser.add_argument("--speed", type=positive_number, default=1.0, metavar="X",
                        help="play X times as fast as recorded (default 1)")  # fmt: skip
    parser.add_argument("--loop", action="store_true", help="play again from --from at the end, until Ctrl-C")
    parser.add_argument("--from", dest="start", type=float, default=0.0, metavar="SECONDS",
                        help="start this many seconds into the recording (default 0)")  # fmt: skip
    parser.add_argument("--keys", type=key_expression, action="append", metavar="EXPR",
                        help="replay only the keys under this expression (repeatable; default: all)")  # fmt: skip
    parser.add_argument("--wind", action="store_true", help="replay the recorded wind too (it goes to the storage)")
    parser.add_argument("--connect", metavar="ENDPOINT", help="the router's Zenoh endpoint (default: Zenoh's)")
    parser.add_argument("--json", type=Path, metavar="PATH", help="write the summary as JSON")
    parser.add_argument("--quiet", action="store_true", help="no progress line, only the summary")
    fabric.add_zenoh_arguments(parser)


def is_stored(key: str) -> bool:
    ke = zenoh.KeyExpr(key)
    return any(s.intersects(ke) for s in STORED)


def is_state(entry: Entry) -> bool:
    """A token or a stored value: what a recording's first instant holds (the piece's state as it began)."""
    return entry.channel.source == "liveliness" or is_stored(entry.channel.key)


@dataclass
class State:
    """What the recording had up at a moment: the liveliness tokens, and the stored keys' newest puts."""

    tokens: set[str] = field(default_factory=set)
    stored: dict[str, Entry] = field(default_factory=dict)

    def apply(self, entry: Entry) -> None:
        ch = entry.channel
        if ch.source == "liveliness":
            (self.tokens.add if ch.kind == "put" else self.tokens.discard)(ch.key)
        elif is_stored(ch.key):
            if ch.kind == "put":
                self.stored[ch.key] = entry
            else:
                self.stored.pop(ch.key, None)

    def copy(self) -> State:
        return State(set(self.tokens), dict(self.stored))


class Sender:
    """The replay's side of the session: a publisher per recorded channel, the tokens it holds, and
    the stored values it has put (to delete at the end)."""

    def __init__(self, session: zenoh.Session):
        self.session = session
        self._publishers: dict[tuple, zenoh.Publisher] = {}
        self.tokens: dict[str, zenoh.LivelinessToken] = {}
        self.put_stored: set[str] = set()  # stored keys this replay has put and not deleted
        self.sent = 0

    def publisher(self, ch: Channel) -> zenoh.Publisher:
        at = (ch.key, ch.encoding, ch.priority, ch.congestion, ch.express)
        pub = self._publishers.get(at)
        if pub is None:
            pub = self._publishers[at] = self.session.declare_publisher(
                ch.key, encoding=zenoh.Encoding(ch.encoding), priority=getattr(zenoh.Priority, ch.priority),
                congestion_control=getattr(zenoh.CongestionControl, ch.congestion), express=ch.express,
            )  # fmt: skip
        return pub

    def send(self, entry: Entry) -> None:
        ch = entry.channel
        if ch.source == "liveliness":
            if ch.kind == "put" and ch.key not in self.tokens:
                self.tokens[ch.key] = self.session.liveliness().declare_token(ch.key)
            elif ch.kind == "delete" and ch.key in self.tokens:
                self.tokens.pop(ch.key).undeclare()
        elif ch.kind == "put":
            self.publisher(ch).put(entry.data, attachment=codec.encode_replay(time.time() - entry.log_time / 1e9))
            if is_stored(ch.key):
                self.put_stored.add(ch.key)
        else:
            self.publisher(ch).delete()
            self.put_stored.discard(ch.key)
        self.sent += 1

    def reconcile(self, state: State) -> None:
        """Bring the tokens and the stored values to ``state``: undeclare and delete what it lacks, declare
        and put what it has."""
        for key in [k for k in self.tokens if k not in state.tokens]:
            self.tokens.pop(key).undeclare()
        for key in [k for k in self.put_stored if k not in state.stored]:
            self.session.delete(key)
            self.put_stored.discard(key)
        for key in sorted(state.tokens - set(self.tokens)):
            self.tokens[key] = self.session.liveliness().declare_token(key)
            self.sent += 1
        for entry in state.stored.values():
            self.send(entry)

    def close(self) -> None:
        for token in self.tokens.values():
            token.undeclare()
        self.tokens.clear()
        for key in sorted(self.put_stored):
            if key.startswith(f"{keys.ROOT}/scene/"):
                self.session.delete(key)
        self.put_stored.clear()
        for pub in self._publishers.values():
            pub.undeclare()
        self._publishers.clear()


@dataclass
class Overview:
    """A recording before it is played: how long, how many messages, whether it is whole, its channels."""

    messages: int
    first_ns: int | None
    last_ns: int | None
    complete: bool
    tail: Tail | None  # when it is not complete: how reading it ended
    channels: tuple[Channel, ...] = ()

    @property
    def seconds(self) -> float:
        return 0.0 if self.first_ns is None else (self.last_ns - self.first_ns) / 1e9


def overview(path: Path) -> Overview:
    """From the summary if the file has one (instant), else by reading it through (BadRecording if it is
    not a Kites recording)."""
    try:
        with open(path, "rb") as f:
            summary = make_reader(f).get_summary()
        if summary is not None and summary.statistics is not None:
            s = summary.statistics
            if s.message_count:
                channels = tuple(Channel.of(c.topic, dict(c.metadata)) for c in summary.channels.values())
                return Overview(s.message_count, s.message_start_time, s.message_end_time, True, None, channels)
    except (McapError, ValueError, EOFError, OSError):
        pass
    tail = Tail()
    first = last = None
    channels = {}
    for entry in read(path, tail):
        first = entry.log_time if first is None else first
        last = entry.log_time
        channels[entry.channel] = None
    return Overview(tail.messages, first, last, tail.complete, tail, tuple(channels))


END = None  # what the reader puts after the last entries


def read_ahead(path: Path, tail: Tail, stop: threading.Event, batch: int = 256, depth: int = 64):
    """``read(path, tail)`` on a thread of its own, ``batch`` entries at a time and up to ``depth`` batches
    ahead, so that decompressing and parsing the next chunk never delays a sample that is due."""
    ahead: queue.Queue = queue.Queue(depth)
    failure: list[BaseException] = []

    def fill() -> None:
        items = []
        try:
            for entry in read(path, tail):
                items.append(entry)
                if len(items) >= batch:
                    while not stop.is_set():
                        try:
                            ahead.put(items, timeout=0.1)
                            break
                        except queue.Full:
                            pass
                    items = []
                    if stop.is_set():
                        return
            if items:
                ahead.put(items)
        except BaseException as e:  # handed to the reader's side
            failure.append(e)
        finally:
            ahead.put(END)

    threading.Thread(target=fill, name="kites-replay-read", daemon=True).start()
    while True:
        items = ahead.get()
        if items is END:
            if failure:
                raise failure[0]
            return
        yield from items


def live_workers(session: zenoh.Session, channels: tuple[Channel, ...]) -> list[str]:
    """The recorded workers whose liveliness tokens are up on this router now (live workers of the same name)."""
    recorded = {c.key for c in channels if c.source == "liveliness" and c.key.startswith(f"{keys.ROOT}/alive/sim/")}
    if not recorded:
        return []
    try:
        up = {str(r.ok.key_expr) for r in session.liveliness().get(keys.ALIVE_SIMS, timeout=1.0) if r.ok is not None}
    except zenoh.ZError:
        return []
    return sorted(keys.parse_alive_sim(k) for k in recorded & up)


class Replay:
    """Plays ``path`` through ``sender``: ``run()`` until the end (or for ever with ``loop``), ``stop`` to end early."""

    def __init__(self, path: Path, sender: Sender, speed: float = 1.0, start_s: float = 0.0, loop: bool = False,
                 exprs: tuple[str, ...] | None = None, wind: bool = False,
                 channels: tuple[Channel, ...] = ()):  # fmt: skip
        self.path, self.sender, self.speed, self.start_s, self.loop = path, sender, speed, start_s, loop
        self.channels = channels  # declared before the first sample goes: a declaration takes a while
        self._matchers = None if not exprs else [zenoh.KeyExpr(e) for e in exprs]
        self.wind = wind
        self.stop = threading.Event()
        self.errors_ns: list[int] = []  # send time - scheduled time, per sample of the timed part
        self.passes = 0
        self.withheld = 0  # recorded winds not replayed (no --wind)
        self.position_s = 0.0  # s into the recording of the last sample sent
        self.tail = Tail()
        self._wanted: dict[str, bool] = {}

    def _keep(self, entry: Entry) -> bool:
        key = entry.channel.key
        keep = self._wanted.get(key)
        if keep is None:
            ke = zenoh.KeyExpr(key)
            keep = self._matchers is None or any(m.intersects(ke) for m in self._matchers)
            if key == keys.WIND and not self.wind:
                keep = False
            self._wanted[key] = keep
        if not keep and key == keys.WIND and entry.channel.source == "sample":
            self.withheld += 1
        return keep

    def run(self) -> None:
        at_start: State | None = None
        for ch in self.channels:
            if ch.source == "sample" and self._keep(Entry(ch, 0, 0, b"")):
                self.sender.publisher(ch)
        self.withheld = 0
        while not self.stop.is_set():
            self.tail = Tail()
            entries = read_ahead(self.path, self.tail, self.stop)
            state, t0, t_from = State(), None, None
            timed = False
            begin = 0
            for entry in entries:
                if t0 is None:
                    t0 = entry.log_time
                    t_from = t0 + int(self.start_s * 1e9)
                if not timed:
                    if entry.log_time < t_from or (entry.log_time == t0 and is_state(entry)):
                        if at_start is None and self._keep(entry):
                            state.apply(entry)
                        continue
                    timed = True  # the first sample at or after --from: the state then goes out first
                    self.sender.reconcile(state if at_start is None else at_start)
                    at_start = at_start or state.copy()
                    begin = time.perf_counter_ns() + int(STATE_LEAD_S * 1e9)
                if not self._keep(entry):
                    continue
                due = begin + int((entry.log_time - t_from) / self.speed)
                if not self._wait(due):
                    return
                self.errors_ns.append(time.perf_counter_ns() - due)
                self.sender.send(entry)
                self.position_s = (entry.log_time - t0) / 1e9
            self.passes += 1
            if not timed or not self.loop:
                return

    def _wait(self, due: int) -> bool:
        """Wait until ``due`` (perf_counter ns): sleep to within SPIN_NS, then spin. False if stopped."""
        while True:
            left = due - time.perf_counter_ns()
            if left <= 0:
                return not self.stop.is_set()
            if left > SPIN_NS:
                if self.stop.wait((left - SPIN_NS) / 1e9):
                    return False

    def send_error_ms(self) -> dict[str, float | None]:
        if not self.errors_ns:
            return {"p50": None, "p99": None, "max": None}
        e = np.asarray(self.errors_ns) / 1e6
        return {"p50": round(float(np.percentile(e, 50)), 3), "p99": round(float(np.percentile(e, 99)), 3),
                "max": round(float(e.max()), 3)}  # fmt: skip


def run(args: argparse.Namespace) -> int:
    sys.setswitchinterval(SWITCH_INTERVAL_S)  # the sending thread gets the GIL back at once after a wait
    path: Path = args.file
    if not path.is_file():
        print(f"kites replay: {path}: {'not a file' if path.exists() else 'no such file'}", file=sys.stderr)
        return 2
    try:
        seen = overview(path)
    except BadRecording as e:
        print(f"kites replay: {e}", file=sys.stderr)
        return 2
    if seen.messages == 0:
        print(f"kites replay: {path}: no messages to replay", file=sys.stderr)
        return 2
    if not 0 <= args.start < seen.seconds:
        print(f"kites replay: --from {args.start:g}: the recording runs from 0 to {seen.seconds:.1f} s",
              file=sys.stderr)  # fmt: skip
        return 2
    print(f"kites replay: {path}: {seen.seconds:.1f} s, {seen.messages} messages"
          + ("" if seen.complete else f"; {seen.tail.describe()}"), flush=True)  # fmt: skip
    session = fabric.open_client_or_say("kites replay", args.connect, args.zenoh_settings)
    if session is None:
        return 1
    with session:
        if clash := live_workers(session, seen.channels):
            print(f"kites replay: warning: {', '.join(clash)} already fly on this router: their frames and the "
                  "replay's mix under the same keys (replay into a router of its own)", file=sys.stderr)  # fmt: skip
        sender = Sender(session)
        replay = Replay(path, sender, args.speed, args.start, args.loop, tuple(args.keys or ()), args.wind,
                        seen.channels)  # fmt: skip
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: replay.stop.set())
        worker = threading.Thread(target=replay.run, name="kites-replay", daemon=True)
        started = time.monotonic()
        worker.start()
        tty, shown = sys.stderr.isatty(), time.monotonic()
        while worker.is_alive():
            worker.join(0.1)
            if not args.quiet and time.monotonic() - shown >= (0.5 if tty else 10.0):
                shown = time.monotonic()
                line = (f"kites replay: at {replay.position_s:6.1f} of {seen.seconds:.1f} s (pass {replay.passes + 1})"
                        f"  {sender.sent} sent  late p99 {replay.send_error_ms()['p99']} ms")  # fmt: skip
                print(f"\r{line}" if tty else line, end="" if tty else "\n", file=sys.stderr, flush=True)
        if tty and not args.quiet:
            print(file=sys.stderr)
        sender.close()
    summary = {
        "file": str(path), "sent": sender.sent, "seconds": round(time.monotonic() - started, 3),
        "recording_seconds": round(seen.seconds, 3), "passes": replay.passes, "speed": args.speed,
        "from": args.start, "winds_withheld": replay.withheld, "send_error_ms": replay.send_error_ms(),
        "complete": replay.tail.complete, "unreadable_bytes": replay.tail.lost_bytes,
    }  # fmt: skip
    err = summary["send_error_ms"]
    print(f"kites replay: sent {sender.sent} samples in {summary['seconds']:.1f} s ({replay.passes} passes); "
          f"send time against the recording's: p50 {err['p50']} ms, p99 {err['p99']} ms"
          + (f"; {replay.withheld} winds not replayed (--wind replays them)" if replay.withheld else ""))  # fmt: skip
    if not replay.tail.complete and replay.passes:
        print(f"kites replay: {replay.tail.describe()}")
    if args.json:
        args.json.write_text(json.dumps(summary, indent=2) + "\n")
    return 0
