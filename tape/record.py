"""`kites record`: every sample under the key space into an MCAP file (tape/format.py).

    kites record --out show.mcap --seconds 600

A Zenoh client of the router subscribes to each key expression (``--keys``, repeatable; the
default is every Kites key but the per-kite frame keys, which carry the same frames as the
worker streams, and which a worker sends only while someone subscribes to them) and to the
liveliness tokens under them. Right after subscribing it asks for the tokens up and the stored
values (the wind, the scene entries) and writes each, all at the recording's first instant, before
any live sample (and not at all where a live sample of the key came meanwhile: that one is newer).
So a recording begins with the piece's state, which `kites replay` puts before its clock starts.

Zenoh's threads only append to a queue; one writer thread writes the file and closes a chunk at
least every second, so a recorder killed with SIGKILL leaves a file that replays up to its last
second. The writer reads each stream batch's header (kite.codec) to count kites, frames and the
frames lost on the way (kite.sequence), for the progress line and the summary.
"""

from __future__ import annotations

import argparse
import json
import logging
import signal
import socket
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

import fabric
from kite import codec, keys
from kite.codec import Rejected
from kite.sequence import Sequence

from .format import Channel, FileInfo, TapeWriter

log = logging.getLogger("kites.record")

# Every Kites key but the per-kite frames (docs/wire.md): subscribing to those makes every worker send
# each kite's frame a second time, on its own key.
DEFAULT_KEYS = (keys.WIND, keys.SCENE_ALL, keys.STREAMS_ALL, keys.STATUS_ALL, keys.ANCHORS_ALL, keys.IMAGERY_ALL,
                keys.DISPLAY_ALL, keys.ALIVE_ALL)  # fmt: skip
QUERY_TIMEOUT_S = 2.0
# s: how long a busy thread may hold the GIL before a waiting one gets it. Python's 5 ms let the writer
# (building and compressing a chunk) hold a sample's callback, and so its arrival time, up to 5 ms late;
# measured at 0.2 ms, the recorded times of a replay sat within 0.5 ms of the send times at p99.
SWITCH_INTERVAL_S = 0.0002
SAMPLE, LIVELINESS, SNAPSHOT = 0, 1, 2


def key_expression(text: str) -> str:
    """An argparse type: a Zenoh key expression under ``kites/``."""
    try:
        expr = str(zenoh.KeyExpr(text))
    except (zenoh.ZError, ValueError) as e:
        raise argparse.ArgumentTypeError(f"{text!r}: not a key expression ({fabric.zenoh_reason(e)})") from None
    if not zenoh.KeyExpr(f"{keys.ROOT}/**").intersects(zenoh.KeyExpr(expr)):
        raise argparse.ArgumentTypeError(f"{text!r}: matches no Kites key (they are under {keys.ROOT}/)")
    return expr


def _positive(text: str, what: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if not value > 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"must be a {what} above 0, got {text!r}")
    return value


def positive_seconds(text: str) -> float:
    """An argparse type: seconds, finite and above 0."""
    return _positive(text, "number of seconds")


def positive_number(text: str) -> float:
    """An argparse type: a finite number above 0."""
    return _positive(text, "number")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, required=True, metavar="FILE.mcap", help="the recording to write")
    parser.add_argument("--keys", type=key_expression, action="append", metavar="EXPR",
                        help="a key expression to record (repeatable); default: every Kites key but the per-kite "
                             "frames (the worker streams carry them)")  # fmt: skip
    parser.add_argument("--seconds", type=positive_seconds, metavar="S", help="stop after S s (default: at Ctrl-C)")
    parser.add_argument("--connect", metavar="ENDPOINT", help="the router's Zenoh endpoint (default: Zenoh's)")
    parser.add_argument("--json", type=Path, metavar="PATH", help="write the summary as JSON")
    parser.add_argument("--force", action="store_true", help="overwrite FILE.mcap if it exists")
    parser.add_argument("--quiet", action="store_true", help="no progress line, only the summary")
    fabric.add_zenoh_arguments(parser)


@dataclass
class Counts:
    """What the recorder has seen so far: the progress line and the summary."""

    messages: int = 0
    payload_bytes: int = 0
    file_bytes: int = 0
    batches: int = 0
    frames: int = 0  # kite frames in the stream batches (a segmented kite's frame counted once)
    kites: set[str] = field(default_factory=set)
    workers: set[str] = field(default_factory=set)
    rejected: int = 0  # stream batches whose header did not decode (recorded all the same)
    snapshot: int = 0  # stored values recorded from the storage at the start
    first_ns: int | None = None
    last_ns: int | None = None
    sequences: dict[tuple[str, str], Sequence] = field(default_factory=dict)

    def lost(self) -> tuple[int, int]:
        """(frames lost on the way, frames expected), from the batches' sequence numbers."""
        lost = expected = 0
        for seq in self.sequences.values():
            loss = seq.loss
            lost += loss.lost
            expected += loss.expected
        return lost, expected

    @property
    def seconds(self) -> float:
        return 0.0 if self.first_ns is None else (self.last_ns - self.first_ns) / 1e9

    def summary(self, path: Path) -> dict:
        lost, expected = self.lost()
        kite_minutes = len(self.kites) * self.seconds / 60
        return {
            "file": str(path), "seconds": round(self.seconds, 3), "messages": self.messages,
            "workers": len(self.workers), "kites": len(self.kites), "frames": self.frames, "batches": self.batches,
            "payload_bytes": self.payload_bytes, "file_bytes": self.file_bytes,
            "bytes_per_kite_minute": round(self.file_bytes / kite_minutes) if kite_minutes else None,
            "frames_lost": lost, "frames_expected": expected,
            "loss": round(lost / expected, 6) if expected else None,
            "stored_values_at_start": self.snapshot, "batches_unreadable": self.rejected,
        }  # fmt: skip


def _qos(sample: zenoh.Sample) -> tuple[str, str, bool]:
    def name(value) -> str:  # Priority.DATA -> DATA
        return str(value).rpartition(".")[2]

    return name(sample.priority), name(sample.congestion_control), bool(sample.express)


class Recorder:
    """Records ``exprs`` from ``session`` into ``writer`` until ``stop()``; ``counts`` as it goes."""

    def __init__(self, session: zenoh.Session, writer: TapeWriter, exprs: tuple[str, ...]):
        self.session, self.writer, self.exprs = session, writer, exprs
        self._matchers = [zenoh.KeyExpr(e) for e in exprs]
        self._first_expr: dict[str, int] = {}  # key -> index of the first expression that includes it
        self._queue: deque = deque()
        self._wake = threading.Event()
        self._done = threading.Event()
        self.counts = Counts()
        self._declared = []
        self._thread = threading.Thread(target=self._write, name="kites-record", daemon=True)
        self.error: BaseException | None = None

    # -- Zenoh's threads: append only ---------------------------------------------------------------

    def _owner(self, key: str) -> int | None:
        i = self._first_expr.get(key, -1)
        if i == -1:
            ke = zenoh.KeyExpr(key)
            i = next((n for n, m in enumerate(self._matchers) if m.intersects(ke)), None)
            if len(self._first_expr) < 100_000:
                self._first_expr[key] = i
        return i

    def _on_sample(self, index: int, sample: zenoh.Sample) -> None:
        arrival = time.time_ns()
        key = str(sample.key_expr)
        if self._owner(key) != index:  # an earlier expression records it: once is enough
            return
        self._queue.append((SAMPLE, sample, arrival))
        self._wake.set()

    def _on_token(self, sample: zenoh.Sample) -> None:
        arrival = time.time_ns()
        if self._owner(str(sample.key_expr)) is None:
            return
        self._queue.append((LIVELINESS, sample, arrival))
        self._wake.set()

    # -- the writer thread --------------------------------------------------------------------------

    def start(self, started_ns: int) -> None:
        """Subscribe; write the piece's state at ``started_ns`` (the tokens up and the stored values, every
        one at that time) ahead of every live sample; then start writing those."""
        for n, expr in enumerate(self.exprs):
            self._declared.append(self.session.declare_subscriber(expr, lambda s, n=n: self._on_sample(n, s)))
        tokens = any(m.intersects(zenoh.KeyExpr(keys.ALIVE_ALL)) for m in self._matchers)
        if tokens:
            self._declared.append(self.session.liveliness().declare_subscriber(keys.ALIVE_ALL, self._on_token))
        state = self._state(tokens)
        newer = {str(sample.key_expr) for _, sample, _ in list(self._queue)}  # live since: those are newer
        for what, sample in state:
            if str(sample.key_expr) not in newer:
                self._one(what, sample, started_ns)
        self._thread.start()

    def _state(self, tokens: bool) -> list[tuple[int, zenoh.Sample]]:
        """The liveliness tokens up now and the stored values (wind, scene entries) under the recorded
        expressions."""
        asks = [(LIVELINESS, keys.ALIVE_ALL)] if tokens else []
        asks += [(SNAPSHOT, e) for e in keys.STORED if any(m.intersects(zenoh.KeyExpr(e)) for m in self._matchers)]
        out = []
        for what, expr in asks:
            try:
                if what == LIVELINESS:
                    replies = self.session.liveliness().get(expr, timeout=QUERY_TIMEOUT_S)
                else:
                    replies = self.session.get(expr, timeout=QUERY_TIMEOUT_S)
                for reply in replies:
                    if reply.ok is not None and self._owner(str(reply.ok.key_expr)) is not None:
                        out.append((what, reply.ok))
            except zenoh.ZError as e:
                log.warning("could not ask for %s: %s", expr, fabric.zenoh_reason(e))
        return out

    def stop(self) -> None:
        for d in self._declared:
            try:
                d.undeclare()
            except zenoh.ZError:
                pass
        self._declared.clear()
        self._done.set()
        self._wake.set()
        self._thread.join()

    def _write(self) -> None:
        try:
            while True:
                self._wake.wait(0.1)
                self._wake.clear()
                while self._queue:
                    self._one(*self._queue.popleft())
                if self.writer.due():
                    self.writer.flush()
                self.counts.file_bytes = self.writer.size
                if self._done.is_set() and not self._queue:
                    return
        except BaseException as e:  # the file is the point: say why it stopped, and stop
            self.error = e
            self._done.set()

    def _one(self, what: int, sample: zenoh.Sample, arrival: int) -> None:
        key = str(sample.key_expr)
        delete = sample.kind == zenoh.SampleKind.DELETE
        if what == SNAPSHOT:
            self.counts.snapshot += 1
        if what == LIVELINESS:
            channel = Channel(key, "liveliness", "delete" if delete else "put")
        else:
            priority, congestion, express = _qos(sample)
            channel = Channel(key, "sample", "delete" if delete else "put", str(sample.encoding), priority,
                              congestion, express)  # fmt: skip
        stamp = sample.timestamp
        published = stamp.get_time_as_ntp64().as_nanos() if stamp is not None else arrival
        data = b"" if what == LIVELINESS else sample.payload.to_bytes()
        self.writer.add(channel, arrival, published, data)
        c = self.counts
        c.messages += 1
        c.payload_bytes += len(data)
        c.first_ns = arrival if c.first_ns is None else c.first_ns
        c.last_ns = arrival
        if what == SAMPLE and not delete and key.endswith("/stream"):
            self._count_batch(key, data)

    def _count_batch(self, key: str, data: bytes) -> None:
        c = self.counts
        c.batches += 1
        try:
            worker = keys.parse_stream(key)
            head = codec.decode_batch_header(data)
        except (Rejected, keys.BadKey):
            c.rejected += 1
            return
        c.workers.add(worker)
        if head.seg != 0:
            return
        for kite, seq in zip(head.kites, head.seqs, strict=True):
            c.frames += 1
            c.kites.add(kite)
            s = c.sequences.get((worker, kite))
            if s is None:
                s = c.sequences[(worker, kite)] = Sequence()
            s.add(seq)


def _progress_line(c: Counts, elapsed: float) -> str:
    lost, expected = c.lost()
    loss = f"{100 * lost / expected:.3f}%" if expected else "-"
    return (f"kites record: {elapsed:6.1f} s  {len(c.kites)} kites of {len(c.workers)} workers  {c.frames} frames  "
            f"{c.messages} messages  {c.file_bytes / 1e6:.2f} MB  loss {loss}")  # fmt: skip


def run(args: argparse.Namespace) -> int:
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    logging.basicConfig(level=logging.INFO, format="%(name)s: %(message)s")
    out: Path = args.out
    if out.exists() and not args.force:
        print(f"kites record: {out} exists (--force to overwrite it)", file=sys.stderr)
        return 2
    if not out.parent.is_dir():
        print(f"kites record: {out.parent} is not a folder", file=sys.stderr)
        return 2
    exprs = tuple(dict.fromkeys(args.keys or DEFAULT_KEYS))
    session = fabric.open_client_or_say("kites record", args.connect, args.zenoh_settings)
    if session is None:
        return 1
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    started_ns = time.time_ns()
    info = FileInfo(started=started_ns / 1e9, host=socket.gethostname(), endpoint=args.connect or "", keys=exprs)
    with session:
        writer = TapeWriter(out, info)
        recorder = Recorder(session, writer, exprs)
        started = time.monotonic()
        recorder.start(started_ns)
        deadline = None if args.seconds is None else started + args.seconds
        shown = 0.0
        tty = sys.stderr.isatty()
        while not stop.is_set() and recorder.error is None:
            now = time.monotonic()
            if deadline is not None and now >= deadline:
                break
            if not args.quiet and now - shown >= (0.5 if tty else 10.0):
                shown = now
                line = _progress_line(recorder.counts, now - started)
                print(f"\r{line}" if tty else line, end="" if tty else "\n", file=sys.stderr, flush=True)
            stop.wait(0.05 if deadline is None else max(0.0, min(0.05, deadline - now)))
        recorder.stop()
        writer.close()
        recorder.counts.file_bytes = out.stat().st_size
    if not args.quiet and tty:
        print(file=sys.stderr)
    if recorder.error is not None:
        print(f"kites record: writing {out} failed: {recorder.error!r}", file=sys.stderr)
        return 1
    summary = recorder.counts.summary(out)
    _print_summary(summary)
    if args.json:
        args.json.write_text(json.dumps(summary, indent=2) + "\n")
    return 0


def _print_summary(s: dict) -> None:
    loss = "-" if s["loss"] is None else f"{100 * s['loss']:.3f}% ({s['frames_lost']} of {s['frames_expected']})"
    per = "-" if s["bytes_per_kite_minute"] is None else f"{s['bytes_per_kite_minute'] / 1e3:.1f} kB"
    print(f"kites record: wrote {s['file']}: {s['seconds']:.1f} s, {s['kites']} kites of {s['workers']} workers, "
          f"{s['frames']} frames, {s['messages']} messages, {s['file_bytes']:,} bytes ({per} a kite-minute; "
          f"payloads {s['payload_bytes']:,} bytes), frames lost before the recorder: {loss}")  # fmt: skip
