"""What reaches the viewer from the key space: frames, scene entries, workers, cameras, wind, status.

Zenoh runs the callbacks on its own threads, so they only store what arrived, under one lock;
the render loop (``viewer.main``) takes it from there at its own pace and touches viser.

- **Frames** come on each worker's stream (``kites/sim/*/stream``: batches of its kites' frames,
  each coded against the kite's frame before, ``codec.StreamDecoder``). The callback decodes
  every batch as it arrives (a frame is needed to decode the next: about 5 us a kite), records
  each kite's arrival in its ``LinkStats`` and keeps its newest positions; the render loop
  takes the kites that moved since it last looked, at its own pace, so a viewer that cannot
  keep up draws less often instead of falling behind. What is drawn is what arrived, when it
  arrived: no interpolation. A kite whose frame was coded against one that was lost waits,
  as it was, for its next key frame (at most ``key_every`` frames of it, by the batch).
  The per-kite keys (``kites/sim/*/*/frame``) are not read: subscribing to them would make
  every worker send each frame twice.
- **Segments** (a worker's ``--segments N``): each batch holds one run of columns of its
  kites; the decoder keeps each kite's whole grid, so a lost segment leaves its columns as
  they were (a kink, as in 2002) while the rest moves on. A kite is shown once every segment
  has arrived once. The link statistics count segment 0, one per frame, so its loss stands
  for the segments' loss.
- **Workers** (liveliness ``kites/alive/sim/*``, with history): a kite is shown while its
  worker's token lives and it has sent a frame; when the token goes, its kites go.
- **Scene entries** (``kites/scene/*``: subscribed, plus one ``get`` at start whose replies
  never overwrite a newer live sample), decoded by ``codec.decode_scene_entry`` as the router's
  storage decodes them: site, imagery, head, spec. A DELETE removes one.
- **Cameras** (``kites/display/*/camera`` and liveliness ``kites/alive/display/*``): other
  clients' poses, shown as avatars while their token lives.
- **Wind** (``kites/wind``: subscribed, and one ``get`` at start): the latest, for the wand.
- **Status** (``kites/sim/*/status``): each worker's own report, for the HUD.

Every bad payload is counted in ``rejections`` (per key and reason, logged once) and dropped.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass

import numpy as np
import zenoh

from kite import codec, keys
from kite.codec import Rejected, Rejections
from viewer.link import LinkStats

log = logging.getLogger("kites.viewer")

QUERY_TIMEOUT = 3.0  # s to wait for the storage's answers at start


@dataclass(slots=True)
class Latest:
    """A kite's newest frame, decoded."""

    worker: str
    positions: np.ndarray  # (rows * cols, 3) float32, m
    rows: int
    cols: int
    arrival: float  # unix s
    seq: int


Entry = codec.SceneEntry  # what the viewer draws a kite's entry from (viewer.main names it so)


def parse_entry(key: str, payload: bytes) -> Entry:
    """A scene entry from its key and payload, by the codec's rules (the storage's too); raises Rejected."""
    try:
        kite = keys.parse_scene(key)
    except keys.BadKey as e:
        raise Rejected("key", str(e)) from None
    return codec.decode_scene_entry(payload, kite)


class Feed:
    """Subscriptions on ``session`` and what they stored; use it in a ``with`` block."""

    def __init__(self, session: zenoh.Session, rejections: Rejections | None = None):
        self.session = session
        self.rejections = rejections or Rejections(log)
        self.lock = threading.Lock()
        self.latest: dict[str, Latest] = {}  # kite -> its newest frame
        self._fresh: dict[str, Latest] = {}  # the ones of those not yet taken by the render loop
        self.links: dict[str, LinkStats] = {}  # kite -> arrivals
        self.entries: dict[str, Entry] = {}  # kite -> scene entry
        self.entries_version = 0  # +1 at every change of ``entries``
        self.workers: set[str] = set()  # alive
        self.status: dict[str, codec.Status] = {}  # worker -> its last status
        self.cameras: dict[str, codec.Camera] = {}  # client -> its last pose
        self.displays: set[str] = set()  # alive display clients
        self.wind: codec.Wind | None = None
        self.wind_fresh = False
        self.frames_received = 0  # every frame whose header was good, ever (segment 0 of a segmented one)
        self.decoders: dict[str, codec.StreamDecoder] = {}  # worker -> its stream's (zenoh's threads, under lock)
        self._live_entries: set[str] = set()  # set by a live sample: stored replies must not override
        self._declared: list = []

    # -- lifetime ----------------------------------------------------------------------------

    def __enter__(self) -> Feed:
        s, alive = self.session, self.session.liveliness()
        self._declared = [
            alive.declare_subscriber(keys.ALIVE_SIMS, self._guard(keys.ALIVE_SIMS, self._on_worker), history=True),
            alive.declare_subscriber(
                keys.ALIVE_DISPLAYS, self._guard(keys.ALIVE_DISPLAYS, self._on_display), history=True
            ),
            s.declare_subscriber(keys.STREAMS_ALL, self._guard(keys.STREAMS_ALL, self._on_batch)),
            s.declare_subscriber(keys.SCENE_ALL, self._guard(keys.SCENE_ALL, self._on_entry)),
            s.declare_subscriber(keys.CAMERAS_ALL, self._guard(keys.CAMERAS_ALL, self._on_camera)),
            s.declare_subscriber(keys.WIND, self._guard(keys.WIND, self._on_wind)),
            s.declare_subscriber(keys.STATUS_ALL, self._guard(keys.STATUS_ALL, self._on_status)),
        ]
        s.get(keys.SCENE_ALL, self._guard(keys.SCENE_ALL, self._on_stored_entry), timeout=QUERY_TIMEOUT)
        s.get(keys.WIND, self._guard(keys.WIND, self._on_stored_wind), timeout=QUERY_TIMEOUT)
        return self

    def __exit__(self, *_exc) -> None:
        for entity in reversed(self._declared):
            try:
                entity.undeclare()
            except zenoh.ZError:  # the session is already closing
                pass
        self._declared = []

    def _guard(self, key: str, handle):
        """A zenoh callback that counts a bad message under ``key`` and never raises."""

        def callback(item) -> None:
            try:
                handle(item)
            except Rejected as e:
                self.rejections.add(key, e)
            except Exception as e:  # a bug must not kill zenoh's thread; count it and say where
                log.exception("viewer: handling a message on %s failed", key)
                self.rejections.add(key, Rejected("internal", type(e).__name__))

        return callback

    # -- callbacks (zenoh threads) -----------------------------------------------------------

    def _on_batch(self, sample: zenoh.Sample) -> None:
        arrival = time.time()
        try:
            worker = keys.parse_stream(str(sample.key_expr))
        except keys.BadKey as e:
            raise Rejected("key", str(e)) from None
        payload = sample.payload.to_bytes()
        with self.lock:  # one decoder state per worker: batches of a worker decode one at a time, in order
            decoder = self.decoders.get(worker)
            if decoder is None:
                decoder = self.decoders[worker] = codec.StreamDecoder()
            batch = decoder.decode(payload, worker)
            head = batch.header
            if head.seg == 0:
                t_send = head.t_send + codec.replay_shift(sample.attachment)  # a replayed frame's send time now
                for kite, seq in zip(head.kites, head.seqs, strict=True):
                    link = self.links.get(kite)
                    if link is None:
                        link = self.links[kite] = LinkStats()
                    link.record(seq, t_send, arrival)
                self.frames_received += len(head.kites)
            rows, cols = head.rows, head.kite_cols
            latest, fresh = self.latest, self._fresh
            for kite, seq, positions in zip(batch.kites, batch.seqs, batch.positions, strict=True):
                latest[kite] = fresh[kite] = Latest(worker, positions, rows, cols, arrival, seq)

    def _on_worker(self, sample: zenoh.Sample) -> None:
        try:
            worker = keys.parse_alive_sim(str(sample.key_expr))
        except keys.BadKey as e:
            raise Rejected("key", str(e)) from None
        with self.lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self.workers.add(worker)
            else:
                self.workers.discard(worker)
                self.status.pop(worker, None)
                self.decoders.pop(worker, None)
                for kite in [k for k, f in self.latest.items() if f.worker == worker]:
                    del self.latest[kite]
                    self._fresh.pop(kite, None)
                    self.links.pop(kite, None)

    def _on_entry(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        with self.lock:
            if sample.kind == zenoh.SampleKind.DELETE:
                try:
                    kite = keys.parse_scene(key)
                except keys.BadKey:
                    return  # a delete of a whole subtree: forget nothing by guesswork
                self.entries.pop(kite, None)
                self.entries_version += 1
                self._live_entries.add(kite)
                return
        entry = parse_entry(key, sample.payload.to_bytes())
        with self.lock:
            self.entries[entry.kite] = entry
            self.entries_version += 1
            self._live_entries.add(entry.kite)

    def _on_stored_entry(self, reply: zenoh.Reply) -> None:
        sample = reply.ok
        if sample is None:
            return
        entry = parse_entry(str(sample.key_expr), sample.payload.to_bytes())
        with self.lock:
            if entry.kite not in self._live_entries:
                self.entries[entry.kite] = entry
                self.entries_version += 1

    def _on_display(self, sample: zenoh.Sample) -> None:
        try:
            client = keys.parse_alive_display(str(sample.key_expr))
        except keys.BadKey as e:
            raise Rejected("key", str(e)) from None
        with self.lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self.displays.add(client)
            else:
                self.displays.discard(client)
                self.cameras.pop(client, None)

    def _on_camera(self, sample: zenoh.Sample) -> None:
        if sample.kind != zenoh.SampleKind.PUT:
            return
        try:
            client = keys.parse_camera(str(sample.key_expr))
        except keys.BadKey as e:
            raise Rejected("key", str(e)) from None
        camera = codec.decode_camera(sample.payload.to_bytes())
        with self.lock:
            self.cameras[client] = camera

    def _on_wind(self, sample: zenoh.Sample) -> None:
        if sample.kind != zenoh.SampleKind.PUT:
            raise codec.wind_deleted()  # counted; the wand keeps the last wind, as the workers do
        wind = codec.decode_wind(sample.payload.to_bytes())
        with self.lock:
            self.wind, self.wind_fresh = wind, True

    def _on_stored_wind(self, reply: zenoh.Reply) -> None:
        sample = reply.ok
        if sample is None:
            return
        wind = codec.decode_wind(sample.payload.to_bytes())
        with self.lock:
            if self.wind is None:  # a live sample is newer than the storage's answer
                self.wind, self.wind_fresh = wind, True

    def _on_status(self, sample: zenoh.Sample) -> None:
        if sample.kind != zenoh.SampleKind.PUT:
            return
        status = codec.decode_status(sample.payload.to_bytes())
        with self.lock:
            self.status[status.worker] = status

    # -- for the render loop ------------------------------------------------------------------

    def take_frames(self) -> dict[str, Latest]:
        """The kites whose latest frame is new since the last call (alive workers only), marked taken."""
        with self.lock:
            fresh, self._fresh = self._fresh, {}
            workers = self.workers
            return {kite: latest for kite, latest in fresh.items() if latest.worker in workers}

    def take_wind(self) -> codec.Wind | None:
        """The wind, if it changed since the last call."""
        with self.lock:
            if not self.wind_fresh:
                return None
            self.wind_fresh = False
            return self.wind
