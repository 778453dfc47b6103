"""kiteSim: a worker that owns kites, steps them in real time and streams their frames over Zenoh.

    worker = Worker(load_scene("scenes/default.toml"), name="w1", connect="tcp/127.0.0.1:7447")
    worker.run(stop)   # stop: a threading.Event; returns once set, its session closed

On the network (keys from kite.keys, payloads from kite.codec):

| key                                     | the worker            | when                              |
|-----------------------------------------|-----------------------|-----------------------------------|
| ``kites/sim/<worker>/<kite>/frame``     | puts                  | every display frame, each kite    |
| ``kites/sim/<worker>/status``           | puts                  | every 0.5 s                       |
| ``kites/scene/<kite>``                  | puts, deletes         | at start, on changes; deleted on  |
|                                         |                       | removal and on a clean stop       |
| ``kites/wind``                          | gets, subscribes      | at start, on reconnection; always |
|                                         |                       | (applied within ~1 ms, see Wind)  |
| ``kites/sim/<worker>/*/anchor``         | subscribes            | a grab moves a kite's head        |
| ``kites/sim/<worker>/*/imagery``        | subscribes            | a kite shows other imagery        |
| ``kites/sim/<worker>/control``          | queryable             | add or remove a kite (sim.control)|
| ``kites/display/*/camera``              | subscribes            | what the displays see (Skipping)  |
| ``kites/alive/display/*``               | liveliness subscriber | which displays are alive          |
| ``kites/alive/sim/<worker>``            | liveliness token      | from ready to stop                |

Decisions:

- **One thread.** Everything that touches the kites runs on the thread that calls ``run``.
  Zenoh's threads only queue samples, and the loop takes them between frames, so a command
  is applied whole between two steps and never races the physics; no lock. Subscribers and
  the queryable use ring channels, drained once a frame; a ring channel bounds the work a
  flood of commands can cause per frame (the oldest are dropped). The wind is the one
  callback (see Wind), undeclared before the session closes (a callback left declared hangs
  the interpreter at exit). One exception: a kite added with a spec no
  flock has needs a new flock, whose stable dt takes 0.1 to 3 s to work out; that is built
  on a helper thread and handed to the loop, and the control query is answered once the
  kite flies, so the other kites do not stall meanwhile.
- **Real time.** ``sim.clock.FrameClock``: each display frame advances every flock to the
  worker's sim clock (``round((t - flock.time) / dt)`` steps, in one compiled call, so a
  flock's time stays within dt/2 of the clock) and then publishes every kite's frame. A
  frame simulates exactly one frame period, never more: when the machine cannot keep up,
  the kites fly in slow motion (status ``behind: true``, ``realtime_factor`` < 1) and the
  work per frame stays bounded, so lag cannot feed on itself.
- **Frames** are published best effort with congestion control DROP (a stale frame is worth
  nothing), at priority INTERACTIVE_HIGH: above bulk data (status, stored values at DATA),
  below REAL_TIME, which stays free for the commands a person is waiting on (a grab). Not
  express: measured on loopback through a router, express did not lower the latency
  (median 0.12 to 0.2 ms either way) but made each put cost 60 us in the loop instead of
  2 us, which 100 kites would feel. Status is reliable at the default priority.
- **Skipping what no one sees.** The physics steps every kite at the full rate, always; only
  frames are left out. The worker keeps every display client's tracked camera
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
  Sequence numbers count frames sent, so a skipped frame is not a loss. A frame carries what
  drawing needs (positions, 1 mm dpcm8; sequence number; sim and send times) and the ``time``
  of the wind it was computed in (``wind_time``: the wind applied before the frame's steps),
  so a client can tell which frames follow a wind change.
- **Wind.** The scene's wind until the storage says otherwise: at start the worker subscribes
  to ``kites/wind`` and then gets it from the storage (so no change can fall between the
  two), and applies what it gets before it reports ready. A live sample always wins over a
  stored reply still in flight. Bad wind samples, and deletes of the wind
  (``codec.wind_deleted``), are counted per key and reason (status ``rejected``) and the kites
  fly on in the last good wind, also while the router is away.
  A person moving the wind wand should feel it at once (the floor: p99 <= 5 ms from the put
  to the kites on loopback), but drained once a frame a wind waited up to a frame period
  (16.7 ms). So the wind subscriber's callback only queues the sample (a bounded deque, the
  oldest dropped, like a ring channel) and sets an event, and the loop waits on that event
  between frames instead of sleeping: a wind is applied (``Flock.set_wind`` on every flock,
  microseconds) on the loop thread within about 0.1 ms of its arrival when the worker is
  idle, and at the start of the next frame when it arrives mid-step. Status
  ``wind_latency_ms`` is the time from the sender's timestamp (``Wind.time``) to that
  application, over the last ``WIND_LATENCY_WINDOW`` winds (same clock only on one machine).
- **Reconnection** (measured with zenoh 1.10.2): a client session whose router restarts
  reconnects by itself (zenoh retries every 1 s, backing off to 4 s) and re-declares its
  subscribers, queryable, publishers and liveliness token; nothing needs reopening. The
  worker notices a router come back (``session.info.routers_zid()``, checked every frame,
  0.4 us) and then puts its scene entries again (a router may have restarted empty) and
  asks the storage for the wind again (it may have changed while the worker was away).
  Until the first connection ``zenoh.open`` fails at once; the worker retries every second.
- **Scene entries** (``kites/scene/<kite>``, a map: ``kite``, ``worker``, ``site``, ``head``
  (m), ``heading`` (rad), ``imagery``, ``spec``: every KiteSpec field) describe the kites
  that fly, so a viewer can build a kite's mesh before its first frame. A clean stop
  deletes them, so stopped kites do not linger in the store; a killed worker cannot, which
  is why an entry names its worker: a viewer pairs it with the worker's liveliness token.
  Head moves are written at most every status period; imagery changes at once.

Status: a ``codec.Status`` every 0.5 s, rates over that window; its fields and their units
are in ``codec.Status`` and docs/wire.md.
"""

from __future__ import annotations

import dataclasses
import logging
import sys
import threading
import time
from collections import deque
from collections.abc import Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
import zenoh

import fabric
from kite import codec, keys
from kite.codec import Rejected, Rejections
from kite.flock import Flock
from kite.scene import MAX_KITES, Scene, SceneKite, scene_flocks
from kite.spec import KiteSpec
from sim.clock import FrameClock
from sim.control import AddKite, decode_control
from sim.view import Views, sweep

log = logging.getLogger("kites.sim")

STATUS_PERIOD = 0.5  # s
WIND_QUERY_TIMEOUT = 2.0  # s
OPEN_RETRY = 1.0  # s between attempts to reach the router before the first connection
OPEN_TIMEOUT_MS = 1000  # how long one attempt waits for the router
FRAME_PRIORITY = zenoh.Priority.INTERACTIVE_HIGH
COMMAND_QUEUE = 256  # samples per subscriber between two frames; older ones are dropped
CONTROL_QUEUE = 64
STOP_CHECK = 0.02  # s: the longest wait between two looks at the stop event
WARM_UP_NOTE = 10.0  # s between the lines a compiling worker prints
WIND_LATENCY_WINDOW = 1000  # applied winds that status wind_latency_ms summarizes
UNSEEN_FPS = 4.0  # frames/s of a kite no display sees
REST_FPS = 10.0  # frames/s of a kite at rest
REST_SPEED = 0.01  # m/s: a kite whose points are all slower is at rest (< 1 mm between frames at REST_FPS)


@dataclass
class _Batch:
    """One flock and its kites' names, in the flock's order."""

    flock: Flock
    names: list[str]
    previous: np.ndarray | None = None  # (K, 3, N) positions at the last frame, to tell kites at rest


@dataclass
class _Kite:
    name: str
    site: str
    imagery: str
    head: tuple[float, float, float]  # m, as last commanded
    heading: float  # rad
    batch: _Batch
    publisher: zenoh.Publisher | None = None


@dataclass
class _Window:
    """What happened since the last status, to report rates over it."""

    wall0: float
    sim: float = 0.0  # s of sim time flown
    frames: int = 0
    steps: int = 0  # flock steps (each steps all of a flock's kites)
    kite_steps: int = 0
    step_s: float = 0.0  # wall time in Flock.step
    publish_s: float = 0.0  # wall time encoding and putting frames
    busy_s: float = 0.0  # wall time working (not waiting for the next frame)
    dropped0: float = 0.0
    lag_max: float = 0.0


@dataclass
class _Building:
    """A kite waiting for a flock of its own, built on the builder thread; its query is answered when it flies."""

    kite: SceneKite
    query: zenoh.Query
    flock: Future


@dataclass
class _WindQuery:
    replies: zenoh.handlers.Handler
    deadline: float


class _WindInbox:
    """Wind samples from Zenoh's callback thread to the loop; see "Wind" in the module docstring.

    The callback only appends and sets ``ready``; the loop clears ``ready`` before it drains,
    so a sample appended meanwhile wakes the next wait. Only the loop pops.
    """

    def __init__(self, size: int):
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
class Counters:
    frames_sent: int = 0
    guard_events: int = 0  # kites the guard caught, summed over step calls
    unrecovered: int = 0  # kites frozen at their last good state, summed over step calls
    reconnects: int = 0
    kites_added: int = 0
    kites_removed: int = 0
    anchors: int = 0
    wind_applied: int = 0  # live wind samples
    frames_skipped: int = 0  # kite frames left out: unseen or at rest


class Worker:
    """Owns a scene's kites and flies them over one Zenoh client session; see the module docstring."""

    def __init__(
        self,
        scene: Scene,
        name: str,
        site: str = "",
        connect: str | None = None,
        zenoh_settings: fabric.Settings = fabric.NO_SETTINGS,
        fps: float | None = None,
        encoding: str = "dpcm8",
        kite_defaults: dict | None = None,
        segments: int = 1,
        out=None,
        unseen_fps: float = UNSEEN_FPS,
        rest_fps: float = REST_FPS,
    ):
        """``connect``: the router's endpoint (None: ``zenoh_settings``' connect/endpoints, else
        ``fabric.DEFAULT_ENDPOINT``); ``zenoh_settings``: see ``fabric.config``.
        ``kite_defaults``: the scene file's raw ``[kite]`` table, for kites added at run time.
        ``unseen_fps``, ``rest_fps``: see "Skipping" in the module docstring (at most ``fps``)."""
        self.name = keys.check_name(name, "worker")
        if encoding not in codec.ENCODINGS:
            raise ValueError(f"encoding: must be one of {', '.join(codec.ENCODINGS)}, got {encoding!r}")
        self.scene = scene
        self.site = site
        self.connect = connect
        self.zenoh_settings = zenoh_settings
        self.fps = float(fps or scene.fps)
        if not 0 < self.fps <= 1000:
            raise ValueError(f"fps: must be a number of frames/s in (0, 1000], got {fps!r}")
        self.period = 1.0 / self.fps
        for what, rate in (("unseen_fps", unseen_fps), ("rest_fps", rest_fps)):
            if not 0 < rate <= 1000:
                raise ValueError(f"{what}: must be a number of frames/s in (0, 1000], got {rate!r}")
        self.unseen_fps, self.rest_fps = min(float(unseen_fps), self.fps), min(float(rest_fps), self.fps)
        self.views = Views()
        self.kites_unseen = 0  # at the last frame
        self.kites_at_rest = 0
        self._sent_at: dict[str, float] = {}  # kite -> sim time of its last frame
        self.encoding = encoding
        if not 1 <= segments <= codec.MAX_SEGMENTS:
            raise ValueError(f"segments: must be 1 to {codec.MAX_SEGMENTS}, got {segments!r}")
        self.segments = segments  # frames go out as this many segments (fewer for a kite under 3 columns each)
        self.kite_defaults = dict(kite_defaults or {})
        self.out = out or sys.stdout
        self.wind: tuple[float, float, float] = tuple(scene.wind)
        self.wind_time: float | None = None  # the ``time`` of the wind from kites/wind flown in; None: the scene's
        self.rejections = Rejections(log)
        self.counts = Counters()
        self.batches: list[_Batch] = []
        self.kites: dict[str, _Kite] = {}
        self.sim_time = 0.0  # s: the worker's sim clock; every flock is stepped to it
        self.connected = False
        self._seq: dict[str, int] = {}  # per kite name; survives a remove and re-add
        self._session: zenoh.Session | None = None
        self._pending_wind: codec.Wind | None = None
        self._wind_latency: deque[float] = deque(maxlen=WIND_LATENCY_WINDOW)  # ms
        self._wind_query: _WindQuery | None = None
        self._entries_dirty: set[str] = set()
        self._building: list[_Building] = []
        self._builder: ThreadPoolExecutor | None = None
        by_name = {k.name: k for k in scene.kites}
        for flock, names in scene_flocks(scene):
            batch = _Batch(flock, list(names))
            self.batches.append(batch)
            for k, kite_name in enumerate(names):
                sk = by_name[kite_name]
                self.kites[kite_name] = _Kite(
                    kite_name, sk.site or site, sk.spec.imagery, sk.head, float(flock.headings[k]), batch
                )

    # -- running ---------------------------------------------------------------------------

    def warm_up(self) -> None:
        """One step of every flock: compiles (or loads) the numba kernels before anything is announced.

        A compile takes a minute or two (numba's cache makes later starts take seconds), so while
        it lasts a line every WARM_UP_NOTE s says what the worker is doing: whoever waits for its
        ready line (``kites up``) sees that it is alive."""
        done = threading.Event()
        started = time.monotonic()

        def note() -> None:
            while not done.wait(WARM_UP_NOTE):
                seconds = time.monotonic() - started
                print(f"kites sim {self.name}: still compiling the physics kernels ({seconds:.0f} s; once, then "
                      "numba's cache has them)", file=self.out, flush=True)  # fmt: skip

        threading.Thread(target=note, name=f"{self.name}-warm-up-note", daemon=True).start()
        try:
            for batch in self.batches:
                batch.flock.step(1)
                self._frame_periods(batch)  # compiles (or loads) sim.view.sweep too
        finally:
            done.set()
        self.sim_time = max((b.flock.time for b in self.batches), default=0.0)

    def run(self, stop: threading.Event) -> None:
        """Fly until ``stop`` is set; the session is closed when this returns."""
        self.warm_up()
        session = self._open(stop)
        if session is None:
            return
        with session, ThreadPoolExecutor(1, thread_name_prefix=f"{self.name}-flocks") as self._builder:
            self._session = session
            try:
                self._fly(session, stop)
            finally:
                for building in self._building:  # answered before the session closes
                    building.flock.cancel()
                    self._reply(building.query, "stopping: the worker is shutting down")
                    building.query.drop()
                self._building.clear()
                self._session = None

    def _open(self, stop: threading.Event) -> zenoh.Session | None:
        conf = fabric.config("client", self.connect, connect_timeout_ms=OPEN_TIMEOUT_MS, settings=self.zenoh_settings)
        where = ", ".join(fabric.endpoints(conf, "connect"))

        def on_wait(error: zenoh.ZError) -> None:
            log.warning("no router at %s yet (%s); retrying every %g s", where, fabric.zenoh_reason(error), OPEN_RETRY)

        return fabric.open_with_retries(conf, stop, every=OPEN_RETRY, on_wait=on_wait)  # never gives up

    def _fly(self, session: zenoh.Session, stop: threading.Event) -> None:
        winds = _WindInbox(COMMAND_QUEUE)
        subscriber = session.declare_subscriber(keys.WIND, winds)
        try:
            self._fly_subscribed(session, stop, winds)
        finally:
            subscriber.undeclare()  # before the session closes: see "One thread" in the module docstring

    def _fly_subscribed(self, session: zenoh.Session, stop: threading.Event, winds: _WindInbox) -> None:
        ring = zenoh.handlers.RingChannel
        anchors = session.declare_subscriber(keys.anchors_of(self.name), ring(COMMAND_QUEUE))
        imagery = session.declare_subscriber(keys.imagery_of(self.name), ring(COMMAND_QUEUE))
        control = session.declare_queryable(keys.control(self.name), ring(CONTROL_QUEUE))
        cameras = session.declare_subscriber(keys.CAMERAS_ALL, ring(COMMAND_QUEUE))
        displays = session.liveliness().declare_subscriber(keys.ALIVE_DISPLAYS, ring(COMMAND_QUEUE), history=True)
        status = session.declare_publisher(keys.status(self.name))
        for kite in self.kites.values():
            kite.publisher = self._declare_frames(session, kite.name)
        self.connected = bool(session.info.routers_zid())
        self._fetch_stored_wind(session)
        for name in self.kites:
            self._put_entry(name)
        token = session.liveliness().declare_token(keys.alive_sim(self.name))
        kinds = ", ".join(
            f"{len(b.names)} x {b.flock.spec.rows}x{b.flock.spec.cols} dt {b.flock.dt * 1e3:.3f} ms"
            for b in self.batches
        )
        print(
            f"kites sim {self.name}: ready, flying {len(self.kites)} kites ({kinds}) at {self.fps:g} fps "
            f"via {self.connect}, wind {list(self.wind)} m/s",
            file=self.out,
            flush=True,
        )
        try:
            self._loop(session, stop, winds, (anchors, imagery, cameras, displays), control, status)
        finally:
            if self.connected:
                for name in self.kites:  # see "Scene entries" in the module docstring
                    session.delete(keys.scene(name))
            token.undeclare()
            for entity in (anchors, imagery, cameras, displays, control, status):
                entity.undeclare()
            for kite in self.kites.values():
                if kite.publisher is not None:
                    kite.publisher.undeclare()
                    kite.publisher = None
            log.info("%s: stopped after %d frames", self.name, self.counts.frames_sent)

    def _loop(self, session, stop, winds: _WindInbox, subscribers, control, status) -> None:
        anchors, imagery, cameras, displays = subscribers
        clock = FrameClock(self.period, time.perf_counter())
        window = _Window(time.perf_counter())
        while True:
            if self._wait(clock, stop, winds):
                return
            lag = clock.begin(time.perf_counter())
            t0 = time.perf_counter()
            self._check_connection(session)
            self._take_winds(winds)
            self._poll_wind_query()
            if self._pending_wind is not None:
                self._apply_wind(self._pending_wind)
                self._pending_wind = None
            for sample in _drain(anchors):
                self._guarded(str(sample.key_expr), self._on_kite_command, sample)
            for sample in _drain(imagery):
                self._guarded(str(sample.key_expr), self._on_kite_command, sample)
            for sample in _drain(displays):
                self._guarded(keys.ALIVE_DISPLAYS, self._on_display, sample)
            for sample in _drain(cameras):  # counted under the one expression: client names are unbounded
                self._guarded(keys.CAMERAS_ALL, self._on_camera, sample)
            for query in _drain(control):
                if not self._on_control(query):
                    query.drop()  # answered; a deferred one is dropped once its flock is built
            self._finish_builds()
            t1 = time.perf_counter()
            self.sim_time += self.period
            steps, kite_steps = self._step()
            t2 = time.perf_counter()
            self._publish_frames()
            t3 = time.perf_counter()
            window.sim += self.period
            window.frames += 1
            window.steps += steps
            window.kite_steps += kite_steps
            window.step_s += t2 - t1
            window.publish_s += t3 - t2
            window.busy_s += t3 - t0
            window.lag_max = max(window.lag_max, lag)
            if t3 - window.wall0 >= STATUS_PERIOD:
                self._flush_entries()
                status.put(self._status(window, clock, t3))
                window = _Window(t3, dropped0=clock.dropped)

    def _wait(self, clock: FrameClock, stop: threading.Event, winds: _WindInbox) -> bool:
        """Wait until the next frame is due, applying winds as they arrive; True once ``stop`` is set."""
        while (pause := clock.wait(time.perf_counter())) > 0 and not stop.is_set():
            if winds.ready.wait(min(pause, STOP_CHECK)):
                self._take_winds(winds)
        return stop.is_set()

    # -- physics -----------------------------------------------------------------------------

    def _step(self) -> tuple[int, int]:
        """Bring every flock to the worker's sim clock; returns (flock steps, kite steps)."""
        steps = kite_steps = 0
        for batch in self.batches:
            flock = batch.flock
            n = round((self.sim_time - flock.time) / flock.dt)
            if n < 1 or flock.n_kites == 0:
                continue
            frozen = int(flock.counts.unrecovered.sum())
            self.counts.guard_events += flock.step(n)
            self.counts.unrecovered += int(flock.counts.unrecovered.sum()) - frozen
            steps += n
            kite_steps += n * flock.n_kites
        return steps, kite_steps

    def _apply_wind(self, wind: codec.Wind) -> None:
        self.wind, self.wind_time = wind.velocity, wind.time
        for batch in self.batches:
            batch.flock.set_wind(self.wind)

    def _frame_periods(self, batch: _Batch) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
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

    def _publish_frames(self) -> None:
        now = time.time()
        unseen_total = at_rest_total = 0
        for batch in self.batches:
            flock, spec = batch.flock, batch.flock.spec
            x = flock.x
            periods, unseen, at_rest = self._frame_periods(batch)
            unseen_total += int(unseen.sum())
            at_rest_total += int(at_rest.sum())
            due = self.sim_time - periods + self.period / 2  # sent at or before this: due now
            for k, name in enumerate(batch.names):
                if self._sent_at.get(name, -np.inf) > due[k]:
                    self.counts.frames_skipped += 1
                    continue
                self._sent_at[name] = self.sim_time
                seq = self._seq.get(name, 0)
                if self.segments > 1:
                    for payload in codec.encode_frame_segments(self.name, name, seq, flock.time, now, spec.rows,
                                                               spec.cols, x[k], min(self.segments, spec.cols // 3),
                                                               self.encoding, wind_time=self.wind_time):  # fmt: skip
                        self.kites[name].publisher.put(payload)
                else:
                    payload = codec.encode_frame(self.name, name, seq, flock.time, now, spec.rows, spec.cols, x[k],
                                                 self.encoding, wind_time=self.wind_time)  # fmt: skip
                    self.kites[name].publisher.put(payload)
                self._seq[name] = seq + 1
                self.counts.frames_sent += 1
        self.kites_unseen, self.kites_at_rest = unseen_total, at_rest_total

    # -- the wind ------------------------------------------------------------------------------

    def _fetch_stored_wind(self, session: zenoh.Session) -> None:
        """Ask the storage for the wind and wait for the answer (start-up only)."""
        for reply in session.get(keys.WIND, timeout=WIND_QUERY_TIMEOUT):
            self._on_stored_wind(reply)
        if self._pending_wind is not None:
            self._apply_wind(self._pending_wind)
            self._pending_wind = None

    def _on_stored_wind(self, reply: zenoh.Reply) -> None:
        sample = reply.ok
        if sample is not None:
            self._guarded(keys.WIND, self._take_stored_wind, sample)

    def _take_stored_wind(self, sample: zenoh.Sample) -> None:
        self._pending_wind = codec.decode_wind(sample.payload.to_bytes())

    def _poll_wind_query(self) -> None:
        query = self._wind_query
        if query is None:
            return
        try:
            while (reply := query.replies.try_recv()) is not None:
                self._on_stored_wind(reply)
        except zenoh.ZError:  # "channel is empty and closed": every reply is in
            self._wind_query = None
            return
        if time.perf_counter() > query.deadline:
            self._wind_query = None

    def _take_winds(self, winds: _WindInbox) -> None:
        for sample in winds.drain():
            self._guarded(keys.WIND, self._on_wind, sample)

    def _on_wind(self, sample: zenoh.Sample) -> None:
        """Apply a live wind at once (between steps: this runs on the loop thread) and time it."""
        if sample.kind != zenoh.SampleKind.PUT:
            raise codec.wind_deleted()  # counted; the kites fly on in the last wind
        wind = codec.decode_wind(sample.payload.to_bytes())
        self._wind_query = None  # a live wind is newer than whatever the storage answers
        self._apply_wind(wind)
        self.counts.wind_applied += 1
        if wind.time > 0:  # 0: the sender gave no timestamp
            self._wind_latency.append(1e3 * (time.time() - wind.time))

    def wind_latency_ms(self) -> codec.WindLatency:
        """The last applied winds' latencies (ms; None without any)."""
        if not self._wind_latency:
            return codec.WindLatency(None, None, None, 0)
        ms = np.fromiter(self._wind_latency, float)
        p50, p99 = np.percentile(ms, [50, 99])
        return codec.WindLatency(float(p50), float(p99), float(ms.max()), len(ms))

    # -- the router ------------------------------------------------------------------------------

    def _check_connection(self, session: zenoh.Session) -> None:
        connected = bool(session.info.routers_zid())
        if connected == self.connected:
            return
        self.connected = connected
        if not connected:
            log.warning("%s: lost the router at %s; flying on in wind %s", self.name, self.connect, list(self.wind))
            return
        self.counts.reconnects += 1
        log.info("%s: reconnected to %s", self.name, self.connect)
        for name in self.kites:
            self._put_entry(name)
        replies = session.get(keys.WIND, timeout=WIND_QUERY_TIMEOUT)
        self._wind_query = _WindQuery(replies, time.perf_counter() + WIND_QUERY_TIMEOUT + 1)

    # -- commands ------------------------------------------------------------------------------

    def _guarded(self, key: str, handle, arg) -> None:
        """Run one message's handler; a bad message is counted under ``key`` and dropped, never raised."""
        try:
            handle(arg)
        except Rejected as e:
            self.rejections.add(key, e)
        except Exception as e:  # a bug must not stop the kites; count it and say where
            log.exception("%s: handling a message on %s failed", self.name, key)
            self.rejections.add(key, Rejected("internal", type(e).__name__))

    def _on_kite_command(self, sample: zenoh.Sample) -> None:
        if sample.kind != zenoh.SampleKind.PUT:
            return
        try:
            _, name, command = keys.parse_kite_command(str(sample.key_expr))
        except keys.BadKey as e:
            raise Rejected("key", str(e)) from None
        kite = self.kites.get(name)
        if kite is None:
            raise Rejected("unknown-kite", name)
        payload = sample.payload.to_bytes()
        if command == "anchor":
            anchor = codec.decode_anchor(payload)
            kite.batch.flock.move_head(kite.batch.names.index(name), anchor.head, anchor.heading)
            kite.head = anchor.head
            if anchor.heading is not None:
                kite.heading = anchor.heading
            self.counts.anchors += 1
            self._entries_dirty.add(name)
        else:
            kite.imagery = codec.decode_imagery(payload).imagery
            self._put_entry(name)

    def _on_camera(self, sample: zenoh.Sample) -> None:
        if sample.kind != zenoh.SampleKind.PUT:
            return  # a deleted pose: the client's token says when it is gone
        try:
            client = keys.parse_camera(str(sample.key_expr))
        except keys.BadKey as e:
            raise Rejected("key", str(e)) from None
        self.views.camera(client, codec.decode_camera(sample.payload.to_bytes()))

    def _on_display(self, sample: zenoh.Sample) -> None:
        try:
            client = keys.parse_alive_display(str(sample.key_expr))
        except keys.BadKey as e:
            raise Rejected("key", str(e)) from None
        self.views.display(client, sample.kind == zenoh.SampleKind.PUT)

    def _on_control(self, query: zenoh.Query) -> bool:
        """Answer one control query; True if the answer waits for a flock being built (``_finish_builds``)."""
        key = keys.control(self.name)
        error = None
        try:
            payload = query.payload.to_bytes() if query.payload is not None else b""
            request = decode_control(payload, self.scene, self.kite_defaults)
            if isinstance(request, AddKite):
                if self._add_or_build(request.kite, query):
                    return True
            else:
                self.remove_kite(request.name)
        except Rejected as e:
            self.rejections.add(key, e)
            error = str(e)
        except Exception as e:
            log.exception("%s: a control request failed", self.name)
            self.rejections.add(key, Rejected("internal", type(e).__name__))
            error = f"internal: {type(e).__name__}"
        self._reply(query, error)
        return False

    def _reply(self, query: zenoh.Query, error: str | None) -> None:
        query.reply(keys.control(self.name), codec.encode_map({"ok": error is None, "error": error}))

    def _check_new(self, sk: SceneKite) -> None:
        if sk.name in self.kites or any(b.kite.name == sk.name for b in self._building):
            raise Rejected("duplicate-kite", f"{sk.name} already flies here")
        if len(self.kites) + len(self._building) >= MAX_KITES:
            raise Rejected("too-many-kites", f"a worker flies at most {MAX_KITES}")

    def _batch_for(self, spec: KiteSpec) -> _Batch | None:
        """The flock that kites of ``spec`` join: imagery does not change how a kite moves."""
        motion = spec.replace(imagery=KiteSpec.imagery)
        return next((b for b in self.batches if b.flock.spec.replace(imagery=KiteSpec.imagery) == motion), None)

    def _new_flock(self, sk: SceneKite) -> Flock:
        """A flock for a new spec: its stable dt and topology take 0.1 to 3 s to work out (kite.stability)."""
        return Flock(
            sk.spec,
            heads=[sk.head],
            headings=[sk.heading],
            integrator=self.scene.integrator,
            dt=self.scene.dt,
            dtype=self.scene.dtype,
            wind=self.wind,
        )

    def add_kite(self, sk: SceneKite) -> None:
        """Fly one more kite now: in the flock of its spec, or in a new flock built here (slow, see ``_new_flock``)."""
        self._check_new(sk)
        self._attach(sk, None if self._batch_for(sk.spec) else self._new_flock(sk))

    def _add_or_build(self, sk: SceneKite, query: zenoh.Query) -> bool:
        """Add ``sk`` at once if a flock of its spec flies; else build one off the loop thread (True)."""
        self._check_new(sk)
        if self._batch_for(sk.spec) is not None:
            self._attach(sk, None)
            return False
        self._building.append(_Building(sk, query, self._builder.submit(self._new_flock, sk)))
        return True

    def _finish_builds(self) -> None:
        for building in [b for b in self._building if b.flock.done()]:
            self._building.remove(building)
            error = None
            try:
                flock = building.flock.result()
                self._attach(building.kite, None if self._batch_for(building.kite.spec) else flock)
            except Exception as e:  # the spec passed the scene parser: a failure here is a bug
                log.exception("%s: building a flock for %s failed", self.name, building.kite.name)
                self.rejections.add(keys.control(self.name), Rejected("internal", type(e).__name__))
                error = f"internal: {type(e).__name__}"
            self._reply(building.query, error)
            building.query.drop()

    def _attach(self, sk: SceneKite, flock: Flock | None) -> None:
        """Fly ``sk``: in ``flock`` (new, holding just this kite) or else in the existing flock of its spec."""
        if flock is None:
            batch = self._batch_for(sk.spec)
            batch.flock.add_kite(sk.head, sk.heading)
            batch.names.append(sk.name)
        else:
            flock.time = self.sim_time
            flock.set_wind(self.wind)  # it may have changed while the flock was built
            batch = _Batch(flock, [sk.name])
            self.batches.append(batch)
        kite = _Kite(sk.name, sk.site or self.site, sk.spec.imagery, sk.head, sk.heading, batch)
        self.kites[sk.name] = kite
        if self._session is not None:
            kite.publisher = self._declare_frames(self._session, sk.name)
            self._put_entry(sk.name)
        self.counts.kites_added += 1
        log.info("%s: added kite %s", self.name, sk.name)

    def remove_kite(self, name: str) -> None:
        kite = self.kites.get(name)
        if kite is None:
            raise Rejected("unknown-kite", f"{str(name)[:64]!r} does not fly here")
        batch = kite.batch
        index = batch.names.index(name)
        batch.flock.remove_kite(index)
        batch.names.pop(index)
        if not batch.names:
            self.batches.remove(batch)
        del self.kites[name]
        self._entries_dirty.discard(name)
        self._sent_at.pop(name, None)
        if kite.publisher is not None:
            kite.publisher.undeclare()
        if self._session is not None:
            self._session.delete(keys.scene(name))
        self.counts.kites_removed += 1
        log.info("%s: removed kite %s", self.name, name)

    # -- what the worker tells ---------------------------------------------------------------

    def _declare_frames(self, session: zenoh.Session, kite: str) -> zenoh.Publisher:
        return session.declare_publisher(
            keys.frame(self.name, kite),
            congestion_control=zenoh.CongestionControl.DROP,
            priority=FRAME_PRIORITY,
            express=False,  # see "Frames" in the module docstring
            reliability=zenoh.Reliability.BEST_EFFORT,
        )

    def scene_entry(self, name: str) -> codec.SceneEntry:
        kite = self.kites[name]
        spec = dataclasses.asdict(kite.batch.flock.spec.replace(imagery=kite.imagery))
        return codec.SceneEntry(name, self.name, kite.site, kite.imagery, kite.head, kite.heading, spec)

    def _put_entry(self, name: str) -> None:
        self._entries_dirty.discard(name)
        if self._session is not None:
            self._session.put(keys.scene(name), codec.encode_scene_entry(self.scene_entry(name)))

    def _flush_entries(self) -> None:
        for name in list(self._entries_dirty):
            self._put_entry(name)

    def _status(self, w: _Window, clock: FrameClock, now: float) -> bytes:
        wall = max(now - w.wall0, 1e-9)
        frames = max(w.frames, 1)
        dts = [b.flock.dt for b in self.batches]
        return codec.encode_status(
            codec.Status(
                worker=self.name,
                site=self.site,
                t=self.sim_time,
                t_send=time.time(),
                kites=tuple(self.kites),
                dt=min(dts) if dts else 0.0,
                integrator=self.scene.integrator,
                fps=self.fps,
                encoding=self.encoding,
                segments=self.segments,
                steps_per_s=w.steps / wall,
                kite_steps_per_s=w.kite_steps / wall,
                realtime_factor=w.sim / wall,
                step_cost_ms=1e3 * w.step_s / frames,  # per frame, all flocks
                publish_cost_ms=1e3 * w.publish_s / frames,
                frame_budget_ms=1e3 * self.period,
                load=w.busy_s / wall,
                lag_s=clock.lag,
                lag_max_s=w.lag_max,
                behind=clock.dropped > w.dropped0,
                dropped_s=clock.dropped,
                guard_events=self.counts.guard_events,
                unrecovered=self.counts.unrecovered,
                guard=self._guard_by_kite(),
                frames_sent=self.counts.frames_sent,
                anchors=self.counts.anchors,
                kites_added=self.counts.kites_added,
                kites_removed=self.counts.kites_removed,
                wind=self.wind,
                wind_applied=self.counts.wind_applied,
                wind_latency_ms=self.wind_latency_ms(),
                connected=self.connected,
                reconnects=self.counts.reconnects,
                rejected=self.rejections.as_dict(),
                rejected_total=self.rejections.total,
                frame_rates=codec.FrameRates(self.fps, self.unseen_fps, self.rest_fps),
                rest_speed=REST_SPEED,
                cameras=tuple(self.views.counted),
                kites_unseen=self.kites_unseen,
                kites_at_rest=self.kites_at_rest,
                frames_skipped=self.counts.frames_skipped,
            )
        )

    def _guard_by_kite(self) -> dict[str, codec.GuardCount]:
        """The kites the guard ever caught, with their counts (Flock.counts), so a display can point at them."""
        out = {}
        for batch in self.batches:
            counts = batch.flock.counts
            for k in map(int, counts.events.nonzero()[0]):
                out[batch.names[k]] = codec.GuardCount(int(counts.events[k]), int(counts.unrecovered[k]))
        return out


def _drain(handler) -> Iterator:
    """What a channel holds now, without waiting."""
    while (item := handler.try_recv()) is not None:
        yield item
