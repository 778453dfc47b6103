"""Every kite's frames: which are due this display frame, encoded (``kite.codec``) and put on the
worker's stream (``kites/sim/<worker>/stream``) and, for a kite someone subscribes to, on the kite's
own key (``kites/sim/<worker>/<kite>/frame``). Runs on the loop thread, after the steps.

    frames = Frames("w1", fps=60, encoding="dpcm8", segments=1, unseen_fps=4, rest_fps=10, views=Views())
    frames.open(session)
    frames.declare(session, "kite-1")
    frames.publish(fleet)   # each kite whose own period has passed

- **Two ways out.** Displays read the **stream**: each frame's due kites of one shape as batches
  (``codec.StreamEncoder``: at most ``batch_kites`` kites a batch, each kite coded against its
  frame before, a key frame every ``key_every`` of its frames), one put per batch whatever
  the number of kites. The **per-kite keys** stay the piece's path-keyed database: a kite's
  frame goes there too (a standalone ``dpcm8`` or ``f32`` frame) while a subscriber matches
  its key (zenoh's matching status, read every ``MATCH_PERIOD``), and costs nothing when none does.

- **Frames** are published best effort with congestion control DROP (a stale frame is worth
  nothing), at priority INTERACTIVE_HIGH: above bulk data (status, stored values at DATA),
  below REAL_TIME, which stays free for the commands a person is waiting on (a grab). Not
  express: measured on loopback through a router, express did not lower the latency
  (median 0.12 to 0.2 ms either way) but made each put cost 60 us in the loop instead of
  2 us, which 100 kites would feel. A frame carries what drawing needs (positions, 1 mm
  dpcm8; sequence number; sim and send times) and the ``time`` of the wind it was computed in
  (``Fleet.wind_time``: the wind applied before the frame's steps), so a client can tell which
  frames follow a wind change.
- **Skipping what no one sees.** The physics steps every awake kite at the full rate, seen or not
  (a kite settled in still air sleeps, ``kite.flock``: it does not move, so it is at rest here);
  only frames are left out. The worker keeps every display client's tracked camera
  (``kites/display/<client>/camera``, counted while the client's liveliness token is up:
  ``sim.view.Views``) and, each frame, tests every kite's bounding sphere against their
  views. A kite no camera sees goes out at ``unseen_fps`` (4 by default: not frozen when a
  camera swings back, at 1/15 of the bytes), a kite at rest (no point moved faster than
  ``REST_SPEED`` over the last frame: it moves under 1 mm, the frame's quantum, between two
  frames at ``rest_fps``) at ``rest_fps`` (10), the slower of the two when both hold; every other
  kite at ``fps``. A kite is sent when its own frame period has passed since its last
  frame, so one that comes into view goes out in the very next frame. With no live camera
  every kite is seen: a plain subscriber or a viewer without cameras gets every moving kite at
  the full rate, and kites at rest at ``rest_fps`` (what they lose is under a frame's quantum).
  Sequence numbers count frames sent, so a skipped frame is not a loss.
"""

from __future__ import annotations

import time

import numpy as np
import zenoh

from kite import codec, keys
from sim.fleet import Batch, Fleet
from sim.view import Views, sweep

FRAME_PRIORITY = zenoh.Priority.INTERACTIVE_HIGH
UNSEEN_FPS = 4.0  # frames/s of a kite no display sees
REST_FPS = 10.0  # frames/s of a kite at rest
REST_SPEED = 0.01  # m/s: a kite whose points are all slower is at rest (< 1 mm between frames at REST_FPS)
MATCH_PERIOD = 0.25  # s between two reads of which per-kite keys have a subscriber


class Frames:
    """The frames of a worker's kites; see the module docstring. Rates in frames/s, at most ``fps``."""

    def __init__(
        self, worker: str, fps: float, encoding: str, segments: int, unseen_fps: float, rest_fps: float, views: Views,
        key_every: int = codec.KEY_EVERY, batch_kites: int = codec.BATCH_KITES,
    ):  # fmt: skip
        self.worker = worker
        self.key_every, self.batch_kites = key_every, batch_kites
        self.fps = fps
        self.period = 1.0 / fps  # s: one display frame
        self.unseen_fps, self.rest_fps = min(unseen_fps, fps), min(rest_fps, fps)
        self.encoding = encoding
        self.segments = segments  # frames go out as this many segments (fewer for a kite under 3 columns each)
        self.views = views
        self.publishers: dict[str, zenoh.Publisher] = {}  # per kite, while the worker is on a session
        self.stream: zenoh.Publisher | None = None  # kites/sim/<worker>/stream, likewise
        self.encoders: dict[tuple[int, int], codec.StreamEncoder] = {}  # (rows, cols) -> the stream's coder
        self.matched: set[str] = set()  # kites whose own key has a subscriber, as last read
        self._matched_at = -np.inf  # time.monotonic() of that read
        self.sent = 0  # kite frames sent (a segmented frame counts once)
        self.skipped = 0  # kite frames left out: unseen or at rest
        self.unseen = 0  # kites, at the last frame
        self.at_rest = 0
        self._seq: dict[str, int] = {}  # per kite name; survives a remove and re-add
        self._sent_at: dict[str, float] = {}  # kite -> sim time of its last frame

    @property
    def rates(self) -> codec.FrameRates:
        return codec.FrameRates(self.fps, self.unseen_fps, self.rest_fps)

    # -- publishers ---------------------------------------------------------------------------

    @staticmethod
    def _publisher(session: zenoh.Session, key: str) -> zenoh.Publisher:
        return session.declare_publisher(
            key,
            congestion_control=zenoh.CongestionControl.DROP,
            priority=FRAME_PRIORITY,
            express=False,  # see "Frames" in the module docstring
            reliability=zenoh.Reliability.BEST_EFFORT,
        )

    def open(self, session: zenoh.Session) -> None:
        """The stream's publisher; before any kite's."""
        self.stream = self._publisher(session, keys.stream(self.worker))

    def declare(self, session: zenoh.Session, kite: str) -> None:
        self.publishers[kite] = self._publisher(session, keys.frame(self.worker, kite))
        self.recheck()

    def recheck(self) -> None:
        """Read at the next frame which kites' own keys have a subscriber."""
        self._matched_at = -np.inf

    def forget(self, kite: str) -> None:
        """``kite`` stopped flying: its publisher goes, its next frame is a key frame; its sequence
        number is kept for a re-add."""
        self._sent_at.pop(kite, None)
        self.matched.discard(kite)
        for encoder in self.encoders.values():
            encoder.forget(kite)
        publisher = self.publishers.pop(kite, None)
        if publisher is not None:
            publisher.undeclare()

    def undeclare(self) -> None:
        """Every publisher, before the session closes."""
        for publisher in self.publishers.values():
            publisher.undeclare()
        self.publishers.clear()
        if self.stream is not None:
            self.stream.undeclare()
            self.stream = None
        self.matched.clear()

    def _read_matching(self) -> None:
        now = time.monotonic()
        if now - self._matched_at >= MATCH_PERIOD:
            self._matched_at = now
            self.matched = {k for k, p in self.publishers.items() if p.matching_status.matching}

    def _encoder(self, rows: int, cols: int) -> codec.StreamEncoder:
        encoder = self.encoders.get((rows, cols))
        if encoder is None:
            encoder = self.encoders[rows, cols] = codec.StreamEncoder(
                self.worker, rows, cols, min(self.segments, cols // 3), key_every=self.key_every,
                batch_kites=self.batch_kites)  # fmt: skip
        return encoder

    # -- each frame ---------------------------------------------------------------------------

    def periods(self, batch: Batch) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(periods (K,) s between frames, unseen (K,) bool, at rest (K,) bool) of ``batch``'s kites now.

        At rest: no point moved faster than ``REST_SPEED`` over the last frame (by its
        positions, so a grabbed kite whose pinned points jump between frames is moving)."""
        planes = batch.flock.x.transpose(0, 2, 1)  # (K, 3, N): the flock's own layout, no copy
        k, cameras = len(planes), self.views.any
        moved2, centres, radii = np.empty(k), np.empty((k, 3)), np.empty(k)
        if batch.previous is not None and batch.previous.shape == planes.shape:
            sweep(planes, batch.previous, moved2, centres, radii, cameras)
            at_rest = moved2 < (REST_SPEED * self.period) ** 2
        else:  # the first frame, or kites came or went: moving until the next frame says otherwise
            batch.previous = planes.copy()
            sweep(planes, batch.previous, moved2, centres, radii, cameras)
            at_rest = np.zeros(k, bool)
        unseen = ~self.views.visible(centres, radii) if cameras else np.zeros(k, bool)
        periods = np.full(k, self.period)
        periods[at_rest] = 1.0 / self.rest_fps
        periods[unseen] = np.maximum(periods[unseen], 1.0 / self.unseen_fps)
        return periods, unseen, at_rest

    def publish(self, fleet: Fleet) -> None:
        """Put the frame of every kite of ``fleet`` whose own period has passed, at its sim time."""
        now = time.time()
        sim_time, wind_time = fleet.sim_time, fleet.wind_time
        seqs, sent_at, publishers = self._seq, self._sent_at, self.publishers
        self._read_matching()
        matched = self.matched
        unseen_total = at_rest_total = sent = skipped = 0
        for batch in fleet.batches:
            flock, spec = batch.flock, batch.flock.spec
            x = flock.x
            periods, unseen, at_rest = self.periods(batch)
            unseen_total += int(unseen.sum())
            at_rest_total += int(at_rest.sum())
            due = sim_time - periods + self.period / 2  # sent at or before this: due now
            indices, names, numbers = [], [], []
            for k, name in enumerate(batch.names):
                if sent_at.get(name, -np.inf) > due[k]:
                    skipped += 1
                    continue
                sent_at[name] = sim_time
                indices.append(k)
                names.append(name)
                numbers.append(seqs.get(name, 0))
            if not indices:
                continue
            if self.stream is not None:
                for payload in self._encoder(spec.rows, spec.cols).encode(x, np.array(indices), names, numbers,
                                                                          flock.time, now, wind_time):  # fmt: skip
                    self.stream.put(payload)
            for k, name, seq in zip(indices, names, numbers, strict=True):
                if name in matched:
                    self._put_own(publishers[name], name, seq, flock.time, now, spec, x[k], wind_time)
                seqs[name] = seq + 1
            sent += len(indices)
        self.sent += sent
        self.skipped += skipped
        self.unseen, self.at_rest = unseen_total, at_rest_total

    def _put_own(self, publisher: zenoh.Publisher, name: str, seq: int, t_sim: float, now: float, spec, x,
                 wind_time: float | None) -> None:  # fmt: skip
        """One kite's frame on its own key: whole, or in segments."""
        if self.segments > 1:
            for payload in codec.encode_frame_segments(self.worker, name, seq, t_sim, now, spec.rows, spec.cols, x,
                                                       min(self.segments, spec.cols // 3), self.encoding,
                                                       wind_time=wind_time):  # fmt: skip
                publisher.put(payload)
        else:
            publisher.put(codec.encode_frame(self.worker, name, seq, t_sim, now, spec.rows, spec.cols, x,
                                             self.encoding, wind_time=wind_time))  # fmt: skip
