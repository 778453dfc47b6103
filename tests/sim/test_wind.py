"""sim.wind on its own: winds reach every flock on the loop thread, timed; bad ones are counted; a live
wind beats a stored one still on its way. A Worker that never opens a session, and stand-in samples."""

from __future__ import annotations

import time
from types import SimpleNamespace

import numpy as np
import zenoh

from kite import codec, keys
from sim.wind import WindInbox
from sim.worker import Worker
from tests.sim.workers import idle_worker


def worker() -> Worker:
    w = idle_worker()
    assert len(w.fleet.batches) == 2  # two specs: a wind must reach both flocks
    return w


def put(payload: bytes) -> SimpleNamespace:
    """A sample as Zenoh hands it to a subscriber: what the worker reads of one."""
    return SimpleNamespace(kind=zenoh.SampleKind.PUT, payload=SimpleNamespace(to_bytes=lambda: payload))


def reply(payload: bytes) -> SimpleNamespace:
    return SimpleNamespace(ok=put(payload))


class Replies:
    """A get's reply channel: what has arrived so far."""

    def __init__(self, *replies):
        self.replies = list(replies)

    def try_recv(self):
        return self.replies.pop(0) if self.replies else None


class Storage:
    """A session whose ``get`` on kites/wind answers with ``replies``."""

    def __init__(self, replies):
        self.replies = replies

    def get(self, key: str, timeout: float):
        assert key == keys.WIND
        return self.replies


def flown(w: Worker) -> list[tuple[float, ...]]:
    return [tuple(b.flock.wind) for b in w.fleet.batches]


def test_the_inbox_keeps_the_newest_samples_and_wakes_the_loop_for_one_that_comes_while_it_drains():
    inbox = WindInbox(size=3)
    assert not inbox.ready.is_set()
    for i in range(5):
        inbox(i)
    assert inbox.ready.is_set()
    assert list(inbox.drain()) == [2, 3, 4]  # the oldest dropped, like a ring channel
    assert not inbox.ready.is_set()
    inbox(5)
    draining = inbox.drain()
    assert next(draining) == 5
    inbox(6)  # Zenoh's thread, while the loop drains
    assert list(draining) == [6]
    assert inbox.ready.wait(0)  # the next wait does not sleep through a sample


def test_a_live_wind_reaches_every_flock_and_only_a_stamped_one_is_timed():
    w = worker()
    stamp = time.time() - 0.05
    w.winds.inbox(put(codec.encode_wind((1.0, 2.0, 0.0), "test", stamp)))
    w.winds.take()
    assert flown(w) == [(1.0, 2.0, 0.0)] * 2
    assert (w.fleet.wind, w.fleet.wind_time) == ((1.0, 2.0, 0.0), stamp)  # what frames and status say
    latency = w.winds.latency_ms()
    assert latency.n == 1 and 50 <= latency.p50 == latency.max < 5000  # ms since the stamp
    w.winds.inbox(put(codec.encode_wind((3.0, 0.0, 0.0))))  # no stamp: applied, not timed
    w.winds.take()
    assert flown(w) == [(3.0, 0.0, 0.0)] * 2 and w.fleet.wind_time == 0.0
    assert w.winds.applied == 2 and w.winds.latency_ms().n == 1


def test_bad_winds_and_deletes_are_counted_and_the_kites_fly_on_in_the_last_good_one():
    w = worker()
    w.winds.inbox(put(codec.encode_wind((1.0, 1.0, 0.0), "test", time.time())))
    w.winds.inbox(put(b"\xc1 not msgpack"))
    w.winds.inbox(put(codec.encode_map({"velocity": [float("nan"), 0.0, 0.0]})))
    w.winds.inbox(SimpleNamespace(kind=zenoh.SampleKind.DELETE, payload=None))
    w.winds.take()
    assert flown(w) == [(1.0, 1.0, 0.0)] * 2
    assert w.rejections.as_dict() == {keys.WIND: {"not-msgpack": 1, "non-finite:velocity": 1, "delete": 1}}
    assert w.winds.applied == 1


def test_the_stored_wind_is_flown_at_start_and_is_not_a_live_one():
    w = worker()
    stored = codec.encode_wind((-2.5, 4.0, 0.5), "storage", 1234.0)
    w.winds.fetch_stored(Storage([SimpleNamespace(ok=None), reply(stored)]))  # an error reply is skipped
    assert flown(w) == [(-2.5, 4.0, 0.5)] * 2 and w.fleet.wind_time == 1234.0
    assert w.winds.applied == 0 and w.winds.latency_ms().n == 0  # nobody just put it


def test_a_live_wind_beats_the_storages_answer_still_on_its_way_after_a_reconnection():
    stored = reply(codec.encode_wind((9.0, 0.0, 0.0), "storage", 1.0))
    alone, raced = worker(), worker()
    for w in (alone, raced):
        replies = Replies()
        w.winds.ask_storage(Storage(replies))
        w.winds.take()  # nothing yet: the kites fly on in the scene's wind
        assert flown(w) == [(0.0, 0.0, 0.0)] * 2
        if w is raced:
            w.winds.inbox(put(codec.encode_wind((1.0, 0.0, 0.0), "wand", time.time())))
            w.winds.take()
        replies.replies.append(stored)  # the storage's answer comes in late
        w.winds.take()
    assert flown(alone) == [(9.0, 0.0, 0.0)] * 2
    assert flown(raced) == [(1.0, 0.0, 0.0)] * 2
    assert np.isfinite(raced.winds.latency_ms().p50)
