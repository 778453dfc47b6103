"""Where a worker's wind comes from: live puts on ``kites/wind``, and the storage's answer at start and
after a reconnection; each applied to every flock (``Fleet.set_wind``) on the loop thread, and timed.

    feed = WindFeed(fleet, guarded)
    with feed.subscribed(session):   # the callback subscriber, undeclared before the session closes
        feed.fetch_stored(session)   # start-up: waits for the storage's answer
        ...
        feed.take()                  # each frame: live winds, then the storage's late replies
        feed.take_live()             # while the loop waits for the next frame

The scene's wind blows until the storage says otherwise: at start the worker subscribes to
``kites/wind`` and then gets it from the storage (so no change can fall between the two), and
applies what it gets before it reports ready. A live sample always wins over a stored reply
still in flight. Bad wind samples, and deletes of the wind (``codec.wind_deleted``), are counted
per key and reason (status ``rejected``) and the kites fly on in the last good wind, also while
the router is away.

A person moving the wind wand should feel it at once (the floor: p99 <= 5 ms from the put to
the kites on loopback), but drained once a frame a wind waited up to a frame period (16.7 ms).
So the wind subscriber's callback only queues the sample (``WindInbox``: a bounded deque, the
oldest dropped, like a ring channel) and sets an event, and the loop waits on that event between
frames instead of sleeping: a wind is applied (``Flock.set_wind`` on every flock, microseconds)
on the loop thread within about 0.1 ms of its arrival when the worker is idle, and at the start
of the next frame when it arrives mid-step. Status ``wind_latency_ms`` is the time from the
sender's timestamp (``Wind.time``) to that application, over the last ``WIND_LATENCY_WINDOW``
winds (same clock only on one machine).
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np
import zenoh

from kite import codec, keys
from sim.fleet import Fleet
from sim.link import COMMAND_QUEUE

WIND_QUERY_TIMEOUT = 2.0  # s
WIND_LATENCY_WINDOW = 1000  # applied winds that status wind_latency_ms summarizes

Guarded = Callable[[str, Callable, object], None]  # runs a message's handler; counts a bad one (Worker._guarded)


class WindInbox:
    """Wind samples from Zenoh's callback thread to the loop.

    The callback only appends and sets ``ready``; the loop clears ``ready`` before it drains,
    so a sample appended meanwhile wakes the next wait. Only the loop pops.
    """

    def __init__(self, size: int = COMMAND_QUEUE):
        self.samples: deque[zenoh.Sample] = deque(maxlen=size)
        self.ready = threading.Event()

    def __call__(self, sample: zenoh.Sample) -> None:
        self.samples.append(sample)
        self.ready.set()

    def drain(self) -> Iterator[zenoh.Sample]:
        self.ready.clear()
        while self.samples:
            yield self.samples.popleft()


@dataclass
class _StoredQuery:
    replies: zenoh.handlers.Handler
    deadline: float  # perf_counter s


class WindFeed:
    """The winds a worker's kites fly in; see the module docstring. Every method runs on the loop thread."""

    def __init__(self, fleet: Fleet, guarded: Guarded):
        self.fleet = fleet
        self.inbox = WindInbox()
        self.applied = 0  # live wind samples
        self._guarded = guarded
        self._latency: deque[float] = deque(maxlen=WIND_LATENCY_WINDOW)  # ms
        self._pending: codec.Wind | None = None  # the storage's answer, applied at the next look
        self._query: _StoredQuery | None = None

    @contextmanager
    def subscribed(self, session: zenoh.Session) -> Iterator[None]:
        """Live winds reach ``inbox`` while this lasts: the worker's one callback subscriber, undeclared
        before the session closes (a callback left declared hangs the interpreter at exit)."""
        subscriber = session.declare_subscriber(keys.WIND, self.inbox)
        try:
            yield
        finally:
            subscriber.undeclare()

    def fetch_stored(self, session: zenoh.Session) -> None:
        """Ask the storage for the wind and wait for the answer (start-up only)."""
        for reply in session.get(keys.WIND, timeout=WIND_QUERY_TIMEOUT):
            self._on_stored(reply)
        self._apply_pending()

    def ask_storage(self, session: zenoh.Session) -> None:
        """Ask the storage again without waiting (after a reconnection): ``take`` applies the answer."""
        replies = session.get(keys.WIND, timeout=WIND_QUERY_TIMEOUT)
        self._query = _StoredQuery(replies, time.perf_counter() + WIND_QUERY_TIMEOUT + 1)

    def take(self) -> None:
        """Once a frame, before the steps: the live winds that came, then the storage's replies."""
        self.take_live()
        self._poll_query()
        self._apply_pending()

    def take_live(self) -> None:
        for sample in self.inbox.drain():
            self._guarded(keys.WIND, self._on_live, sample)

    def latency_ms(self) -> codec.WindLatency:
        """The last applied winds' latencies (ms; None without any)."""
        if not self._latency:
            return codec.WindLatency(None, None, None, 0)
        ms = np.fromiter(self._latency, float)
        p50, p99 = np.percentile(ms, [50, 99])
        return codec.WindLatency(float(p50), float(p99), float(ms.max()), len(ms))

    def _on_live(self, sample: zenoh.Sample) -> None:
        """Apply a live wind at once (between steps: this runs on the loop thread) and time it."""
        if sample.kind != zenoh.SampleKind.PUT:
            raise codec.wind_deleted()  # counted; the kites fly on in the last wind
        wind = codec.decode_wind(sample.payload.to_bytes())
        self._query = None  # a live wind is newer than whatever the storage answers
        self.fleet.set_wind(wind)
        self.applied += 1
        if wind.time > 0:  # 0: the sender gave no timestamp
            self._latency.append(1e3 * (time.time() - wind.time))

    def _on_stored(self, reply: zenoh.Reply) -> None:
        sample = reply.ok
        if sample is not None:
            self._guarded(keys.WIND, self._take_stored, sample)

    def _take_stored(self, sample: zenoh.Sample) -> None:
        self._pending = codec.decode_wind(sample.payload.to_bytes())

    def _poll_query(self) -> None:
        query = self._query
        if query is None:
            return
        try:
            while (reply := query.replies.try_recv()) is not None:
                self._on_stored(reply)
        except zenoh.ZError:  # "channel is empty and closed": every reply is in
            self._query = None
            return
        if time.perf_counter() > query.deadline:
            self._query = None

    def _apply_pending(self) -> None:
        if self._pending is not None:
            self.fleet.set_wind(self._pending)
            self._pending = None
