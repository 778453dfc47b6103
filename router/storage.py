"""The wind storage: the latest value of every stored key, answering ``get``, kept in a file.

zenohd's storage-manager is a plugin, and the Python runtime loads no plugins (a
storage-manager config is accepted there and silently does nothing), so this storage is our
own: a subscriber and a queryable on each key expression of ``kite.keys.STORED``.

- A PUT is validated first (``decode_wind`` for ``kites/wind``; a ``kites/scene/<kite>`` key
  and ``decode_scene_entry`` for scene entries). A bad one is counted and logged once per key and
  reason (``Rejections``) and dropped: it never replaces the good value already stored.
  A PUT older than the stored value (by its Zenoh timestamp) is dropped as stale, and a new
  key beyond ``MAX_VALUES`` as full.
- A DELETE removes every stored scene entry its key expression includes (so
  ``delete("kites/scene/**")`` clears the scene). It never removes the wind: a delete that
  includes ``kites/wind`` leaves the stored wind and is counted (``codec.wind_deleted``).
- A query gets one reply per stored key that intersects its key expression, with the payload,
  encoding and timestamp the value arrived with.

The state file is a msgpack map, written whole and atomically (a temporary file in the same
folder, fsync, ``os.replace``), at most every ``debounce`` seconds while values change and
once more on close::

    {"v": 1, "values": {key: {"payload": bytes, "encoding": str, "timestamp": str | None}}}

``timestamp`` is Zenoh's RFC 3339 form, ``"2026-12-13T10:54:00.475442023Z/<zid hex>"``. A
file that cannot be read back whole (not msgpack, wrong shape, a key outside the stored
key space, a payload the codec rejects) is moved aside to ``PATH.corrupt`` with an error
naming both files, and the storage starts empty: nothing is half-loaded or silently lost.
"""

from __future__ import annotations

import functools
import logging
import os
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import msgpack
import zenoh

from kite import codec, keys

STATE_VERSION = 1
DEBOUNCE = 0.2  # s between two writes of the state file while values change
MAX_VALUES = 10_000  # keys: far more kites than a scene flies; beyond it new keys are refused ("full")

log = logging.getLogger("kites.router.storage")


@dataclass(frozen=True)
class Stored:
    """One stored value, as it arrived."""

    payload: bytes
    encoding: str  # Zenoh's form, e.g. "zenoh/bytes"
    timestamp: zenoh.Timestamp | None


class CorruptState(ValueError):
    """A state file that cannot be loaded whole; the message names the file and the problem."""


def validate(key: str, payload: bytes) -> None:
    """Raise ``codec.Rejected`` unless ``payload`` is a good value for the stored ``key``."""
    if "*" in key:
        raise codec.Rejected("wildcard", f"a put on {key!r} names no single key")
    if key == keys.WIND:
        codec.decode_wind(payload)
        return
    try:
        kite = keys.parse_scene(key)
    except keys.BadKey as error:
        raise codec.Rejected("key", str(error)) from None
    codec.decode_scene_entry(payload, kite)


# -- the state file -------------------------------------------------------------------------


def _timestamp_text(timestamp: zenoh.Timestamp | None) -> str | None:
    return None if timestamp is None else timestamp.to_string_rfc3339_lossy()


def load_state(path: Path) -> dict[str, Stored]:
    """The values in the state file at ``path`` ({} if there is none); ``CorruptState`` if unreadable."""
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        return {}
    try:
        data = msgpack.unpackb(raw, raw=False, strict_map_key=True)
    except Exception as error:  # msgpack raises several unrelated types for garbage
        raise CorruptState(f"{path}: not a msgpack file ({type(error).__name__})") from None
    if not isinstance(data, dict) or data.get("v") != STATE_VERSION or not isinstance(data.get("values"), dict):
        raise CorruptState(f"{path}: not a Kites router state file (expected a map with v={STATE_VERSION} and values)")
    values = {}
    for key, entry in data["values"].items():
        if not isinstance(entry, dict) or not isinstance(entry.get("payload"), bytes):
            raise CorruptState(f"{path}: values.{key}: expected a map with payload bytes")
        encoding, stamp = entry.get("encoding", ""), entry.get("timestamp")
        if not isinstance(encoding, str) or not (stamp is None or isinstance(stamp, str)):
            raise CorruptState(f"{path}: values.{key}: encoding and timestamp must be strings")
        try:
            validate(key, entry["payload"])
        except codec.Rejected as error:
            raise CorruptState(f"{path}: values.{key}: {error}") from None
        try:
            timestamp = None if stamp is None else zenoh.Timestamp.parse_rfc3339(stamp)
        except zenoh.ZError:
            raise CorruptState(f"{path}: values.{key}.timestamp: not a Zenoh timestamp: {stamp!r}") from None
        values[key] = Stored(entry["payload"], encoding, timestamp)
    return values


def save_state(path: Path, values: dict[str, Stored]) -> None:
    """Write ``values`` to ``path`` atomically: a reader sees the old file or the new one, whole."""
    data = {
        "v": STATE_VERSION,
        "values": {
            key: {"payload": s.payload, "encoding": s.encoding, "timestamp": _timestamp_text(s.timestamp)}
            for key, s in sorted(values.items())
        },
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(msgpack.packb(data, use_bin_type=True))
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def set_aside(path: Path) -> Path:
    """Rename a corrupt state file to ``PATH.corrupt`` (or ``.corrupt.2``, ... if taken); the new path."""
    target = path.with_name(path.name + ".corrupt")
    n = 1
    while target.exists():
        n += 1
        target = path.with_name(f"{path.name}.corrupt.{n}")
    os.replace(path, target)
    return target


def load_or_set_aside(path: Path) -> dict[str, Stored]:
    """``load_state``, except that a corrupt file is logged, moved aside, and the storage starts empty."""
    try:
        return load_state(path)
    except CorruptState as error:
        aside = set_aside(path)
        log.error("%s; moved it to %s and starting with an empty storage", error, aside)
        return {}


# -- the storage ----------------------------------------------------------------------------


class Storage:
    """The stored keys of ``kite.keys.STORED`` on ``session``, kept in ``state_path``.

    Use it as a context manager: entering declares the subscribers and queryables and starts
    the writer; leaving undeclares them, stops the writer and writes the state a last time.
    Zenoh calls the callbacks on its own threads, so every access to the values holds a lock.
    """

    def __init__(self, session: zenoh.Session, state_path: Path, debounce: float = DEBOUNCE):
        self.session = session
        self.state_path = Path(state_path)
        self.debounce = debounce
        self.rejections = codec.Rejections(log)
        self._values = load_or_set_aside(self.state_path)
        self._lock = threading.Lock()
        self._wake = threading.Condition(self._lock)
        self._dirty = False
        self._closing = False
        self._write_failed = False
        self._declared: list = []
        self.saved = True  # after closing: whether the state file holds the last values
        self._writer = threading.Thread(target=self._write_loop, name="kites-state-writer", daemon=True)

    def __len__(self) -> int:
        with self._lock:
            return len(self._values)

    def values(self) -> dict[str, Stored]:
        """A copy of what is stored now."""
        with self._lock:
            return dict(self._values)

    def __enter__(self) -> Storage:
        self._writer.start()
        try:
            for expr in keys.STORED:
                own = zenoh.KeyExpr(expr)
                self._declared.append(self.session.declare_subscriber(expr, functools.partial(self._on_sample, own)))
                answer = functools.partial(self._on_query, own)
                # complete: this storage holds every value under its key expressions
                self._declared.append(self.session.declare_queryable(expr, answer, complete=True))
        except BaseException:
            self.__exit__(None, None, None)
            raise
        return self

    def __exit__(self, *_exc) -> None:
        for entity in reversed(self._declared):
            entity.undeclare()
        self._declared.clear()
        with self._wake:
            self._closing = True
            self._wake.notify()
        if self._writer.is_alive():
            self._writer.join()
        with self._lock:
            dirty = self._dirty
        self.saved = self._write() if dirty else not self._write_failed

    # -- zenoh callbacks (zenoh's threads) --

    def _on_sample(self, own: zenoh.KeyExpr, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        try:
            if sample.kind == zenoh.SampleKind.DELETE:
                self._delete(own, sample.key_expr)
            else:
                self._put(key, sample)
        except Exception:  # a bug here must not take the router down
            log.exception("storing a sample on %s failed", key)

    def _put(self, key: str, sample: zenoh.Sample) -> None:
        payload = sample.payload.to_bytes()
        try:
            validate(key, payload)
        except codec.Rejected as error:
            self.rejections.add(key, error)
            return
        timestamp = sample.timestamp or self.session.new_timestamp()
        value = Stored(payload, str(sample.encoding), timestamp)
        with self._wake:
            old = self._values.get(key)
            if old is None and len(self._values) >= MAX_VALUES:
                self.rejections.add(key, codec.Rejected("full", f"{MAX_VALUES} keys are stored"))
                return
            if old is not None and old.timestamp is not None and not timestamp >= old.timestamp:
                self.rejections.add(key, codec.Rejected("stale", "older than the stored value"))
                return
            self._values[key] = value
            self._dirty = True
            self._wake.notify()

    def _delete(self, own: zenoh.KeyExpr, expr: zenoh.KeyExpr) -> None:
        """A delete of ``expr`` as the subscriber on ``own`` got it (one delete of ``kites/**`` reaches each)."""
        if own.includes(keys.WIND):
            self.rejections.add(keys.WIND, codec.wind_deleted())
            return
        with self._wake:
            gone = [key for key in self._values if own.includes(key) and expr.includes(key)]
            for key in gone:
                del self._values[key]
            if gone:
                self._dirty = True
                self._wake.notify()

    def _on_query(self, own: zenoh.KeyExpr, query: zenoh.Query) -> None:
        with query:  # finalizes the query on the querier's side when done
            try:
                with self._lock:
                    hits = [(k, v) for k, v in self._values.items() if own.includes(k) and query.key_expr.intersects(k)]
                for key, value in sorted(hits, key=lambda hit: hit[0]):
                    query.reply(key, value.payload, encoding=value.encoding or None, timestamp=value.timestamp)
            except Exception:
                log.exception("answering the query %s failed", query.selector)

    # -- the state file --

    def _write_loop(self) -> None:
        last = -float("inf")
        while True:
            with self._wake:
                self._wake.wait_for(lambda: self._dirty or self._closing)
                if self._closing:
                    return
                # at most one write every `debounce` s; leave the last one to __exit__
                if self._wake.wait_for(lambda: self._closing, last + self.debounce - time.monotonic()):
                    return
            self._write()
            last = time.monotonic()

    def _write(self) -> bool:
        """Write the state file now; whether that worked (a failure is logged, and retried later)."""
        with self._lock:
            snapshot = dict(self._values)
            self._dirty = False
        try:
            save_state(self.state_path, snapshot)
        except OSError as error:
            with self._lock:
                self._dirty = True  # try again with the next change, or on close
            if not self._write_failed:
                log.error("cannot write the state file %s: %s", self.state_path, error)
            self._write_failed = True
            return False
        if self._write_failed:
            log.info("the state file %s is written again", self.state_path)
        self._write_failed = False
        return True
