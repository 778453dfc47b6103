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

from dataclasses import dataclass

import numpy as np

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

    def _recent(self, now: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(arrival, sent, seq) of the window's arrivals, in arrival order."""
        n, cap = self._n, len(self._seq)
        if n <= cap:
            order = np.arange(n)
        else:
            order = (np.arange(cap) + n) % cap  # oldest first
        arrival = self._arrival[order]
        keep = arrival >= now - self.window
        return arrival[keep], self._sent[order][keep], self._seq[order][keep]

    def summary(self, now: float) -> LinkSummary:
        arrival, sent, seq = self._recent(now)
        frames = len(arrival)
        if frames == 0:
            return EMPTY
        span = now - self._first
        if span >= self.window:
            fps = frames / self.window
        elif frames >= 2 and arrival[-1] > arrival[0]:
            fps = (frames - 1) / (arrival[-1] - arrival[0])
        else:
            fps = 0.0
        expected, received = sequence.count(seq)
        lost = expected - received
        intervals = np.diff(arrival)
        return LinkSummary(
            frames=frames,
            fps=float(fps),
            latency_ms=float(np.mean(arrival - sent) * 1e3),
            loss=lost / expected,
            jitter_ms=float(np.std(intervals) * 1e3) if len(intervals) >= 2 else None,
            lost=lost,
            expected=expected,
        )
