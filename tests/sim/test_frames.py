"""sim.frames on its own: a kite at rest goes out at the rest rate, a skipped frame uses no sequence number,
a kite removed and added again goes on counting (and is sent as a key frame), the stream carries every
frame sent, and a kite's own key only while someone subscribes to it. A Worker that never opens a
session; the frames go to stand-in publishers."""

from __future__ import annotations

from kite import codec
from sim.frames import REST_FPS
from sim.worker import Worker
from tests.sim.workers import CALM, idle_worker


class Matching:
    def __init__(self, matching: bool):
        self.matching = matching


class Publisher:
    """A kite's own key, with a subscriber on it unless ``matching`` is false."""

    def __init__(self, matching: bool = True):
        self.frames: list[codec.Frame] = []
        self.matching_status = Matching(matching)

    def put(self, payload: bytes) -> None:
        self.frames.append(codec.decode_frame(payload))

    def undeclare(self) -> None:
        self.frames.append(None)  # nothing may come after


class Stream:
    """The worker's stream, decoded as a display decodes it."""

    def __init__(self):
        self.decoder = codec.StreamDecoder()
        self.batches: list[codec.Batch] = []

    def put(self, payload: bytes) -> None:
        self.batches.append(self.decoder.decode(payload))

    def undeclare(self) -> None:
        pass

    def seqs(self, kite: str) -> list[int]:
        return [s for b in self.batches for k, s in zip(b.kites, b.seqs, strict=True) if k == kite]


def fly(w: Worker, frames: int) -> None:
    """``frames`` display frames of the worker's loop: the clock, the steps, the frames."""
    for _ in range(frames):
        w.fleet.sim_time += w.period
        w.fleet.step()
        w.frames.publish(w.fleet)


def test_a_kite_at_rest_goes_out_at_the_rest_rate_and_counts_only_the_frames_it_sends():
    w = idle_worker(CALM, fps=60)
    publisher = w.frames.publishers["calm-1"] = Publisher()
    stream = w.frames.stream = Stream()
    fly(w, 60)  # 1 s
    seqs = [f.seq for f in publisher.frames]
    assert len(seqs) == REST_FPS  # the first frame (moving until a second says otherwise), then every 0.1 s
    assert seqs == list(range(len(seqs)))
    assert stream.seqs("calm-1") == seqs  # every one decoded, none waiting
    assert all(b.waiting == () for b in stream.batches)
    assert (w.frames.sent, w.frames.skipped, w.frames.at_rest) == (len(seqs), 60 - len(seqs), 1)


def test_a_kite_removed_and_added_again_goes_on_counting_its_frames():
    w = idle_worker(CALM, fps=60)
    first = w.frames.publishers["calm-1"] = Publisher()
    stream = w.frames.stream = Stream()
    fly(w, 3)
    kite = w.scene.kites[0]
    w.remove_kite("calm-1")
    assert "calm-1" not in w.frames.publishers and not w.fleet.batches
    w.add_kite(kite)
    again = w.frames.publishers["calm-1"] = Publisher()
    w.frames.recheck()  # as declaring it does
    fly(w, 1)  # a new flock: moving, so sent at once
    assert [f and f.seq for f in first.frames] == [0, None] and [f.seq for f in again.frames] == [1]
    assert (w.fleet.added, w.fleet.removed) == (1, 1)
    assert stream.seqs("calm-1") == [0, 1] and bool(stream.batches[-1].header.key[0])  # a key frame again


def test_the_stream_goes_on_while_no_one_subscribes_to_a_kite_s_own_key():
    w = idle_worker(CALM, fps=60)
    publisher = w.frames.publishers["calm-1"] = Publisher(matching=False)
    stream = w.frames.stream = Stream()
    fly(w, 12)
    assert publisher.frames == [] and stream.seqs("calm-1") == [0, 1]  # the rest rate: frames 0 and 6
    publisher.matching_status.matching = True  # a subscriber came: read again within MATCH_PERIOD
    w.frames.recheck()
    fly(w, 6)
    assert [f.seq for f in publisher.frames] == [2] and stream.seqs("calm-1") == [0, 1, 2]
