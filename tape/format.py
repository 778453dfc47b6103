"""A recording of the key space as an MCAP file: what `kites record` writes and `kites replay` reads.

MCAP is the convention for recorded pub/sub streams (rosbag2's default store), and the ``mcap``
package's reader reads these files: a message is a channel id, two times and the bytes.

- **Profile** ``kites``; a metadata record ``kites`` (``FileInfo``: format version, when and
  where it was recorded, the key expressions, the flush period).
- **A channel per key** and per kind of event on it (``Channel``): the topic is the Zenoh key;
  the channel's metadata says what happened there (``source`` ``sample`` or ``liveliness``,
  ``kind`` ``put`` or ``delete``), the sample's Zenoh encoding, priority, congestion control and
  express flag, so a replay sends each sample as it was sent. A key whose samples change any of
  those gets another channel with the same topic. No schema: every payload is Kites' own
  (msgpack, docs/wire.md) and kept as raw bytes.
- **A message per sample**: ``data`` the raw payload (empty for a delete and for liveliness),
  ``log_time`` when the recorder received it (unix ns), ``publish_time`` its Zenoh timestamp
  (unix ns; the arrival when it had none), ``sequence`` its number on its channel. Messages are
  written in arrival order, so ``log_time`` never decreases and a key's messages are in the order
  they arrived.
- **Chunks** of zstd, closed at most ``FLUSH_S`` after their first message: a recorder killed
  with SIGKILL loses at most that much, and what it wrote before is complete chunks.

``read`` reads a file front to back without its summary (so a truncated one reads up to its
last complete record) and says in ``Tail`` how it ended.
"""

from __future__ import annotations

import os
import struct
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import zstandard
from mcap.exceptions import McapError
from mcap.records import Channel as McapChannel
from mcap.records import Chunk, Footer, Message, Metadata
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import CompressionType, Writer

PROFILE = "kites"
FORMAT_VERSION = 1
INFO = "kites"  # the metadata record's name
FLUSH_S = 1.0  # s: a chunk is closed this long after its first message at the latest
CHUNK_BYTES = 4 << 20  # and once it holds this many bytes
SOURCES = ("sample", "liveliness")
KINDS = ("put", "delete")
PRIORITIES = ("REAL_TIME", "INTERACTIVE_HIGH", "INTERACTIVE_LOW", "DATA_HIGH", "DATA", "DATA_LOW", "BACKGROUND")
CONGESTION = ("DROP", "BLOCK")


class BadRecording(ValueError):
    """A file that is not a Kites recording, with what is wrong with it."""


@dataclass(frozen=True)
class Channel:
    """What every message of one channel shares: its key and how its samples were sent."""

    key: str
    source: str = "sample"  # "sample" (put or delete on the key) or "liveliness" (a token)
    kind: str = "put"  # "put" or "delete"
    encoding: str = "zenoh/bytes"  # the sample's Zenoh encoding
    priority: str = "DATA"
    congestion: str = "DROP"
    express: bool = False

    def metadata(self) -> dict[str, str]:
        return {"source": self.source, "kind": self.kind, "encoding": self.encoding, "priority": self.priority,
                "congestion": self.congestion, "express": "1" if self.express else "0"}  # fmt: skip

    @classmethod
    def of(cls, topic: str, meta: dict[str, str]) -> Channel:
        """The channel an MCAP channel record describes, every field checked (BadRecording)."""

        def one_of(name, allowed, default):
            value = meta.get(name, default)
            if value not in allowed:
                raise BadRecording(f"channel {topic!r}: {name} {value!r} is not one of {', '.join(allowed)}")
            return value

        if not topic or not topic.startswith("kites/"):
            raise BadRecording(f"channel {topic!r}: not a Kites key")
        return cls(topic, one_of("source", SOURCES, "sample"), one_of("kind", KINDS, "put"),
                   meta.get("encoding", "zenoh/bytes"), one_of("priority", PRIORITIES, "DATA"),
                   one_of("congestion", CONGESTION, "DROP"), meta.get("express", "0") == "1")  # fmt: skip

    @property
    def message_encoding(self) -> str:
        # MCAP's well-known name where the payload is one (every Kites payload is msgpack)
        return "msgpack" if self.source == "sample" and self.kind == "put" else ""


@dataclass(frozen=True)
class FileInfo:
    """The metadata record ``kites``: what a reader needs to know about the recording as a whole."""

    version: int = FORMAT_VERSION
    started: float = 0.0  # unix s
    host: str = ""
    endpoint: str = ""
    keys: tuple[str, ...] = ()
    flush_s: float = FLUSH_S

    def metadata(self) -> dict[str, str]:
        return {"version": str(self.version), "started": repr(self.started), "host": self.host,
                "endpoint": self.endpoint, "keys": " ".join(self.keys), "flush_s": repr(self.flush_s)}  # fmt: skip

    @classmethod
    def of(cls, meta: dict[str, str]) -> FileInfo:
        try:
            version = int(meta.get("version", ""))
            started, flush_s = float(meta.get("started", "0")), float(meta.get("flush_s", repr(FLUSH_S)))
        except ValueError:
            raise BadRecording(f"metadata {INFO!r}: version, started and flush_s must be numbers: {meta}") from None
        if version != FORMAT_VERSION:
            raise BadRecording(f"metadata {INFO!r}: format version {version}, this build reads {FORMAT_VERSION}")
        return cls(version, started, meta.get("host", ""), meta.get("endpoint", ""),
                   tuple(meta.get("keys", "").split()), flush_s)  # fmt: skip


@dataclass(frozen=True)
class Entry:
    """One recorded event: a sample put or deleted, or a liveliness token appearing or going."""

    channel: Channel
    log_time: int  # ns, unix: when the recorder received it
    publish_time: int  # ns, unix: its Zenoh timestamp (or the arrival)
    data: bytes


class TapeWriter:
    """Writes entries into an MCAP file, a channel registered the first time it is used; ``flush``
    closes the chunk in progress (the recorder calls it at least every ``FLUSH_S``)."""

    def __init__(self, path: Path, info: FileInfo):
        self.path = Path(path)
        self._file = open(self.path, "wb")  # noqa: SIM115 (closed by close())
        self._mcap = Writer(self._file, chunk_size=CHUNK_BYTES, compression=CompressionType.ZSTD)
        self._mcap.start(profile=PROFILE, library="kites")
        self._mcap.add_metadata(INFO, info.metadata())
        self._channels: dict[Channel, int] = {}
        self._sequence: dict[int, int] = {}
        self.messages = 0
        self.payload_bytes = 0
        self.chunk_started: float | None = None  # monotonic s of the open chunk's first message

    def add(self, channel: Channel, log_time: int, publish_time: int, data: bytes) -> None:
        cid = self._channels.get(channel)
        if cid is None:
            cid = self._channels[channel] = self._mcap.register_channel(
                channel.key, channel.message_encoding, 0, channel.metadata()
            )
            self._sequence[cid] = 0
        self._mcap.add_message(cid, log_time, data, publish_time, sequence=self._sequence[cid])
        self._sequence[cid] += 1
        self.messages += 1
        self.payload_bytes += len(data)
        if self.chunk_started is None:
            self.chunk_started = time.monotonic()

    def flush(self) -> None:
        """Close the chunk in progress and write it out (to the OS: a killed process keeps it)."""
        self._mcap.flush()
        self.chunk_started = None

    def due(self) -> bool:
        return self.chunk_started is not None and time.monotonic() - self.chunk_started >= FLUSH_S

    def close(self) -> None:
        """Write the summary (indexes, statistics) and close the file."""
        self._mcap.finish()
        self._file.close()

    @property
    def size(self) -> int:
        return self._file.tell()


@dataclass
class Tail:
    """How reading a file ended: whole (its footer read), or cut short and where."""

    complete: bool = False
    read_bytes: int = 0  # up to the end of the last record read whole
    file_bytes: int = 0
    reason: str = ""  # why reading stopped early
    info: FileInfo | None = None
    messages: int = 0
    last_log_time: int | None = None

    @property
    def lost_bytes(self) -> int:
        return self.file_bytes - self.read_bytes

    def describe(self) -> str:
        """One line for a person: nothing lost, or what was."""
        if self.complete:
            return f"complete: {self.messages} messages"
        flush = self.info.flush_s if self.info else FLUSH_S
        return (f"the file ends without its summary ({self.reason}): read {self.messages} messages up to its last "
                f"complete chunk; {self.lost_bytes} of {self.file_bytes} bytes after it are unreadable, and the "
                f"recorder held at most its last {flush:g} s unwritten")  # fmt: skip


def read(path: Path, tail: Tail | None = None) -> Iterator[Entry]:
    """Every entry of the recording at ``path`` in file (arrival) order.

    Raises BadRecording if the file is not a Kites recording at all; a file cut short (a recorder
    killed) ends the iteration at its last complete chunk, and ``tail`` (if given) says so.
    """
    tail = tail if tail is not None else Tail()
    path = Path(path)
    tail.file_bytes = os.path.getsize(path)
    with open(path, "rb", buffering=1 << 20) as f:
        reader = StreamReader(f, emit_chunks=True, record_size_limit=1 << 30)
        records = reader.records
        channels: dict[int, Channel] = {}
        seen_header = False
        position = 0  # bytes of records read whole
        while True:
            try:
                record = next(records)
            except StopIteration:
                return
            except (McapError, EOFError, struct.error, ValueError, zstandard.ZstdError, OSError) as e:
                if not seen_header:
                    raise BadRecording(f"{path}: not an MCAP file ({type(e).__name__}: {e})") from None
                tail.reason = f"{type(e).__name__}{': ' + str(e) if str(e) else ''}"[:120]
                return
            position = reader._stream.count  # the stream's own count: bytes consumed, not buffered
            if not seen_header:
                seen_header = True
                if getattr(record, "profile", None) != PROFILE:
                    raise BadRecording(f"{path}: MCAP profile {getattr(record, 'profile', None)!r}, not {PROFILE!r}")
                continue
            if isinstance(record, Chunk):
                try:
                    inner = _chunk_records(record)
                except (McapError, EOFError, struct.error, ValueError, zstandard.ZstdError) as e:
                    tail.reason = f"a damaged chunk ({type(e).__name__})"
                    return
                for item in inner:
                    yield from _entry(item, channels, tail, path)
            elif isinstance(record, Metadata) and record.name == INFO:
                tail.info = FileInfo.of(record.metadata)
            elif isinstance(record, Footer):
                tail.complete = True
                tail.read_bytes = tail.file_bytes
                return
            else:
                yield from _entry(record, channels, tail, path)
            tail.read_bytes = position


def _chunk_records(chunk: Chunk) -> list:
    return breakup_chunk(chunk, validate_crc=True)


def _entry(record, channels: dict[int, Channel], tail: Tail, path: Path) -> Iterator[Entry]:
    if isinstance(record, McapChannel):
        channels[record.id] = Channel.of(record.topic, dict(record.metadata))
    elif isinstance(record, Message):
        channel = channels.get(record.channel_id)
        if channel is None:
            raise BadRecording(f"{path}: a message on channel {record.channel_id}, which no channel record declares")
        tail.messages += 1
        tail.last_log_time = record.log_time
        yield Entry(channel, record.log_time, record.publish_time, bytes(record.data))


def by_key(path: Path) -> dict[tuple[str, str, str], list[Entry]]:
    """A recording's entries grouped by (key, source, kind), each group in arrival order."""
    out: dict[tuple[str, str, str], list[Entry]] = {}
    for e in read(path):
        out.setdefault((e.channel.key, e.channel.source, e.channel.kind), []).append(e)
    return out
