"""Lost frames, counted from sequence numbers one way for every reader (the viewer's HUD, the
live harness behind soak and chaos, the network benchmark).

A worker numbers each kite's frames 0, 1, 2, ... as it sends them; a frame it skips uses no
number (docs/wire.md). So within one run of a worker, every number between the lowest and the
highest seen that never arrived is a lost frame, and a frame that arrives after a later one
(late) is not lost. A run ends when the worker starts again and numbers from 0: a number more
than ``RESTART_SEQ`` below the highest of the run so far.

``Sequence`` counts as frames arrive (a few attribute updates a frame); ``count`` counts a
recorded array of numbers; both give the same answer for the same arrivals.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

# A number this far or less below the run's highest is late; further below, a new run. One router
# path keeps a publisher's order, so a best-effort frame is lost or on time, seldom late.
RESTART_SEQ = 2


def restarted(seq: int, highest: int) -> bool:
    """Whether ``seq`` begins a new run, after a run whose highest number is ``highest``."""
    return seq < highest - RESTART_SEQ


class Loss(NamedTuple):
    expected: int  # over each run, its highest number - its lowest + 1
    received: int  # distinct numbers that arrived

    @property
    def lost(self) -> int:
        return self.expected - self.received

    @property
    def fraction(self) -> float | None:
        """lost / expected, or None when nothing was expected."""
        return self.lost / self.expected if self.expected else None


def runs(seqs) -> list[np.ndarray]:
    """``seqs`` (one kite's numbers in arrival order) cut into its runs."""
    s = np.asarray(seqs, np.int64)
    out = []
    while s.size:
        behind = np.flatnonzero(s < np.maximum.accumulate(s) - RESTART_SEQ)
        cut = int(behind[0]) if behind.size else s.size
        out.append(s[:cut])
        s = s[cut:]
    return out


def count(seqs) -> Loss:
    """The ``Loss`` of one kite's sequence numbers, in the order they arrived."""
    expected = received = 0
    for run in runs(seqs):
        expected += int(run.max() - run.min() + 1)
        received += len(np.unique(run))
    return Loss(expected, received)


class Sequence:
    """One kite's numbers counted as they arrive: ``add`` each, read ``loss`` and ``runs``."""

    __slots__ = ("highest", "received", "lost", "runs")

    def __init__(self):
        self.highest = -1  # of the current run; -1 before the first frame
        self.received = 0  # frames that arrived, over every run
        self.lost = 0  # numbers missing, over every run, less those that came late
        self.runs = 0

    def add(self, seq: int, new_run: bool = False) -> bool:
        """Count frame ``seq`` (``new_run``: the caller knows a new run begins, e.g. another worker
        now flies the kite). False if it came late: it was counted lost when a later one came, and
        now is not."""
        self.received += 1
        if new_run or self.highest < 0 or restarted(seq, self.highest):
            self.runs += 1
        elif seq > self.highest + 1:
            self.lost += seq - self.highest - 1
        elif seq <= self.highest:
            self.lost = max(self.lost - 1, 0)
            return False
        self.highest = seq
        return True

    @property
    def loss(self) -> Loss:
        return Loss(self.received + self.lost, self.received)
