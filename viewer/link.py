"""A kite's link, measured from what arrives: frames per second, latency, loss and jitter.

The 2002 piece made the network visible through the kites themselves: a slow kite is a
low-bandwidth link, the lag of its answer to the wind is latency, jaggedness is packet loss.
The HUD puts numbers beside that, all taken over the last ``WINDOW`` seconds of arrivals:

- **fps**: frames that arrived per second.
- **latency**: mean of (arrival time - the frame's ``t_send``), ms. Both are unix clocks, so
  between hosts it includes their clock offset.
- **loss**: frames missing from the sequence numbers seen, counted by ``kite.sequence``
  (``1 - unique / (max - min + 1)``); a frame that arrives late still counts as arrived.
- **jitter**: standard deviation of the intervals between arrivals, ms.

A sequence number that ``kite.sequence`` says begins a new run means the worker started
again (its numbering restarts at 0): the statistics start afresh too.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from kite import sequence

WINDOW = 3.0  # s of arrivals the statistics are taken over
CAPACITY = 1024  # arrivals kept; 3 s at up to 340 frames/s


@dataclass(frozen=True)
class LinkSummary:
    frames: int  # arrivals in the window
    fps: float  # frames/s
    latency_ms: float | None
    loss: float | None  # 0..1
    jitter_ms: float | None
    lost: int  # missing sequence numbers in the window
    expected: int  # max - min + 1 over the window's sequence numbers

    @staticmethod
    def merge(summaries: list[LinkSummary]) -> LinkSummary:
        """One worker's links together: fps summed, latency and jitter weighted by frames, loss pooled."""
        frames = sum(s.frames for s in summaries)
        lost = sum(s.lost for s in summaries)
        expected = sum(s.expected for s in summaries)

        def weighted(name: str) -> float | None:
            pairs = [(getattr(s, name), s.frames) for s in summaries if getattr(s, name) is not None and s.frames]
            weight = sum(w for _, w in pairs)
            return sum(v * w for v, w in pairs) / weight if weight else None

        return LinkSummary(
            frames=frames,
            fps=sum(s.fps for s in summaries),
            latency_ms=weighted("latency_ms"),
            loss=lost / expected if expected else None,
            jitter_ms=weighted("jitter_ms"),
            lost=lost,
            expected=expected,
        )


EMPTY = LinkSummary(0, 0.0, None, None, None, 0, 0)


class LinkStats:
    """The last ``capacity`` arrivals of one kite's frames; ``record`` is cheap, ``summary`` does the sums."""

    def __init__(self, window: float = WINDOW, capacity: int = CAPACITY):
        self.window = window
        self._arrival = np.zeros(capacity)  # s, unix
        self._sent = np.zeros(capacity)  # s, unix (the frame's t_send)
        self._seq = np.zeros(capacity, np.int64)
        self._n = 0  # arrivals recorded since the last restart
        self._first = 0.0  # arrival time of the first of them
        self._highest = -1  # the highest sequence number since the last restart
        self.total = 0  # arrivals ever recorded

    def record(self, seq: int, t_send: float, arrival: float) -> None:
        n, cap = self._n, len(self._seq)
        if n and sequence.restarted(seq, self._highest):
            n = 0  # the worker restarted: its numbering began again
        if n == 0:
            self._first, self._highest = arrival, seq
        self._highest = max(self._highest, seq)
        i = n % cap
        self._arrival[i], self._sent[i], self._seq[i] = arrival, t_send, seq
        self._n = n + 1
        self.total += 1

    def summary(self, now: float) -> LinkSummary:
        """The window's figures (one compiled pass: the HUD asks for every kite's twice a second)."""
        frames, fps, latency, lost, expected, jitter = _summary(self._arrival, self._sent, self._seq, self._n,
                                                                self._first, now, self.window)  # fmt: skip
        if frames == 0:
            return EMPTY
        return LinkSummary(
            frames=int(frames),
            fps=float(fps),
            latency_ms=float(latency * 1e3),
            loss=lost / expected,
            jitter_ms=None if math.isnan(jitter) else float(jitter * 1e3),
            lost=int(lost),
            expected=int(expected),
        )


@njit(cache=True, nogil=True)
def _summary(arrival_ring, sent_ring, seq_ring, n, first, now, window):
    """(frames, fps, mean latency s, lost, expected, jitter s or NaN) of a ring's arrivals in the window.

    The ring holds the last ``len(ring)`` of ``n`` arrivals; loss is ``kite.sequence.count``'s:
    runs cut where a number falls more than RESTART_SEQ below the run's highest so far."""
    cap = arrival_ring.shape[0]
    count = min(n, cap)
    start = 0 if n <= cap else n % cap  # the oldest
    arrival, sent, seq = np.empty(count), np.empty(count), np.empty(count, np.int64)
    frames = 0
    for j in range(count):
        i = (start + j) % cap
        if arrival_ring[i] >= now - window:
            arrival[frames], sent[frames], seq[frames] = arrival_ring[i], sent_ring[i], seq_ring[i]
            frames += 1
    if frames == 0:
        return 0, 0.0, 0.0, 0, 0, np.nan
    if now - first >= window:
        fps = frames / window
    elif frames >= 2 and arrival[frames - 1] > arrival[0]:
        fps = (frames - 1) / (arrival[frames - 1] - arrival[0])
    else:
        fps = 0.0
    latency = 0.0
    for j in range(frames):
        latency += arrival[j] - sent[j]
    latency /= frames
    expected = received = 0
    run0, highest = 0, seq[0]
    for j in range(1, frames + 1):
        if j == frames or seq[j] < highest - RESTART_SEQ:  # the run [run0, j) ends
            run = np.sort(seq[run0:j])
            expected += run[-1] - run[0] + 1
            received += 1
            for r in range(1, len(run)):
                received += run[r] != run[r - 1]
            if j < frames:
                run0, highest = j, seq[j]
        else:
            highest = max(highest, seq[j])
    jitter = np.nan
    if frames >= 3:  # at least two intervals
        mean = (arrival[frames - 1] - arrival[0]) / (frames - 1)
        total = 0.0
        for j in range(1, frames):
            d = arrival[j] - arrival[j - 1] - mean
            total += d * d
        jitter = math.sqrt(total / (frames - 1))
    return frames, fps, latency, expected - received, expected, jitter


RESTART_SEQ = sequence.RESTART_SEQ
