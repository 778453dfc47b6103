"""sim.frames on its own: a kite at rest goes out at the rest rate, a skipped frame uses no sequence number,
and a kite removed and added again goes on counting. A Worker that never opens a session; the frames go
to stand-in publishers."""

from __future__ import annotations

from kite import codec
from sim.frames import REST_FPS
from sim.worker import Worker
from tests.sim.workers import CALM, idle_worker


class Publisher:
    def __init__(self):
        self.frames: list[codec.Frame] = []

    def put(self, payload: bytes) -> None:
        self.frames.append(codec.decode_frame(payload))

    def undeclare(self) -> None:
        self.frames.append(None)  # nothing may come after


def fly(w: Worker, frames: int) -> None:
    """``frames`` display frames of the worker's loop: the clock, the steps, the frames."""
    for _ in range(frames):
        w.fleet.sim_time += w.period
        w.fleet.step()
        w.frames.publish(w.fleet)


def test_a_kite_at_rest_goes_out_at_the_rest_rate_and_counts_only_the_frames_it_sends():
    w = idle_worker(CALM, fps=60)
    publisher = w.frames.publishers["calm-1"] = Publisher()
    fly(w, 60)  # 1 s
    seqs = [f.seq for f in publisher.frames]
    assert len(seqs) == REST_FPS  # the first frame (moving until a second says otherwise), then every 0.1 s
    assert seqs == list(range(len(seqs)))
    assert (w.frames.sent, w.frames.skipped, w.frames.at_rest) == (len(seqs), 60 - len(seqs), 1)


def test_a_kite_removed_and_added_again_goes_on_counting_its_frames():
    w = idle_worker(CALM, fps=60)
    first = w.frames.publishers["calm-1"] = Publisher()
    fly(w, 3)
    kite = w.scene.kites[0]
    w.remove_kite("calm-1")
    assert "calm-1" not in w.frames.publishers and not w.fleet.batches
    w.add_kite(kite)
    again = w.frames.publishers["calm-1"] = Publisher()
    fly(w, 1)  # a new flock: moving, so sent at once
    assert [f and f.seq for f in first.frames] == [0, None] and [f.seq for f in again.frames] == [1]
    assert (w.fleet.added, w.fleet.removed) == (1, 1)
