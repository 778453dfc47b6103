"""kiteSim: a worker that owns kites, steps them in real time and streams their frames over Zenoh.

    worker = Worker(load_scene("scenes/default.toml"), name="w1", connect="tcp/127.0.0.1:7447")
    worker.run(stop)   # stop: a threading.Event; returns once set, its session closed

``Worker`` composes the pieces and runs the frame loop; each piece owns one concern and says
in its own docstring why it is built the way it is:

| piece                      | owns                                                                          |
|----------------------------|-------------------------------------------------------------------------------|
| ``sim.fleet.Fleet``        | the kites in their flocks, the sim clock, the wind they fly in; stepping      |
| ``sim.frames.Frames``      | which frames are due (skipping what no display sees), encoding, publishing    |
| ``sim.wind.WindFeed``      | live and stored winds, applied at once and timed                              |
| ``sim.control.Control``    | control queries: kites added (new flocks built on a helper thread), removed   |
| ``sim.entries``            | the kites' scene entries in the router's storage                              |
| ``sim.link``               | the session: opened with retries, the worker's declarations, the router there |
| ``sim.status``             | the status report and the window its rates are over                           |
| ``sim.heartbeat``          | a line every few seconds while the kernels compile                            |
| ``sim.contacts``           | other workers' kites near its own: async as received, sync in lockstep        |

On the network (keys from kite.keys, payloads from kite.codec):

| key                                     | the worker            | when                              | piece          |
|-----------------------------------------|-----------------------|-----------------------------------|----------------|
| ``kites/sim/<worker>/<kite>/frame``     | puts                  | every display frame, each kite    | sim.frames     |
| ``kites/sim/<worker>/status``           | puts                  | every 0.5 s                       | sim.status     |
| ``kites/scene/<kite>``                  | puts, deletes         | at start, on changes; deleted on  | sim.entries    |
|                                         |                       | removal and on a clean stop       |                |
| ``kites/wind``                          | gets, subscribes      | at start, on reconnection; always | sim.wind       |
|                                         |                       | (applied within ~1 ms)            |                |
| ``kites/sim/<worker>/*/anchor``         | subscribes            | a grab moves a kite's head        | sim.link       |
| ``kites/sim/<worker>/*/imagery``        | subscribes            | a kite shows other imagery        | sim.link       |
| ``kites/sim/<worker>/control``          | queryable             | add or remove a kite              | sim.control    |
| ``kites/display/*/camera``              | subscribes            | what the displays see (Skipping)  | sim.view       |
| ``kites/alive/display/*``               | liveliness subscriber | which displays are alive          | sim.view       |
| ``kites/contact/<worker>``              | puts                  | every frame ([collisions] async   | sim.contacts   |
|                                         |                       | or sync): its kites' boxes        |                |
| ``kites/contact/<worker>/<peer>``       | puts                  | every frame, to near peers        | sim.contacts   |
| ``kites/contact/*``, ``.../*/<worker>`` | subscribes            | the others' boxes and states      | sim.contacts   |
| ``kites/alive/sim/<worker>``            | liveliness token      | from ready to stop                | sim.link       |

Decisions:

- **One thread.** Everything that touches the kites runs on the thread that calls ``run``.
  Zenoh's threads only queue samples, and the loop takes them between frames, so a command
  is applied whole between two steps and never races the physics; no lock. Subscribers and
  the queryable use ring channels, drained once a frame (``sim.link``). The wind is the one
  callback (``sim.wind``), undeclared before the session closes (a callback left declared hangs
  the interpreter at exit); every other declaration is undeclared before it too, the
  liveliness token first. One exception: a kite added with a spec no flock has needs a new
  flock, built on a helper thread and handed to the loop (``sim.control``). The compiling
  note's thread (``sim.heartbeat``) only prints.
- **Real time.** ``sim.clock.FrameClock``: each display frame advances every flock to the
  worker's sim clock (``Fleet.step``) and then publishes every kite's frame that is due. A
  frame simulates exactly one frame period, never more: when the machine cannot keep up,
  the kites fly in slow motion (status ``behind: true``, ``realtime_factor`` < 1) and the
  work per frame stays bounded, so lag cannot feed on itself.
- **Bad messages** never reach the physics and never stop the loop: a handler's
  ``codec.Rejected`` is counted per key and reason (status ``rejected``); any other error is
  logged with its traceback and counted as ``internal``.
"""

from __future__ import annotations

import logging
import sys
import threading
import time

import zenoh

import fabric
from kite import codec, keys
from kite.codec import Rejected, Rejections
from kite.flock import Flock
from kite.scene import Scene, SceneKite
from sim.clock import FrameClock
from sim.contacts import Neighbours
from sim.control import Control
from sim.entries import SceneEntries
from sim.fleet import Fleet
from sim.frames import REST_FPS, UNSEEN_FPS, Frames
from sim.heartbeat import Heartbeat
from sim.link import Link, Router, client_config, drain, open_client
from sim.status import STATUS_PERIOD, Report, Window
from sim.view import Views
from sim.wind import WindFeed

log = logging.getLogger("kites.sim")

STOP_CHECK = 0.02  # s: the longest wait between two looks at the stop event
WARM_UP_NOTE = 10.0  # s between the lines a compiling worker prints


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
        key_every: int = codec.KEY_EVERY,
        batch_kites: int = codec.BATCH_KITES,
    ):
        """``connect``: the router's endpoint (None: ``zenoh_settings``' connect/endpoints, else
        ``fabric.DEFAULT_ENDPOINT``); ``zenoh_settings``: see ``fabric.config``.
        ``kite_defaults``: the scene file's raw ``[kite]`` table, for kites added at run time.
        ``unseen_fps``, ``rest_fps``: see "Skipping" in sim.frames (at most ``fps``); ``key_every``,
        ``batch_kites``: the display stream's (``codec.StreamEncoder``)."""
        self.name = keys.check_name(name, "worker")
        if encoding not in codec.ENCODINGS:
            raise ValueError(f"encoding: must be one of {', '.join(codec.ENCODINGS)}, got {encoding!r}")
        self.scene = scene
        self.site = site
        self.fps = float(fps or scene.fps)
        if not 0 < self.fps <= 1000:
            raise ValueError(f"fps: must be a number of frames/s in (0, 1000], got {fps!r}")
        self.period = 1.0 / self.fps
        for what, rate in (("unseen_fps", unseen_fps), ("rest_fps", rest_fps)):
            if not 0 < rate <= 1000:
                raise ValueError(f"{what}: must be a number of frames/s in (0, 1000], got {rate!r}")
        if not 1 <= segments <= codec.MAX_SEGMENTS:
            raise ValueError(f"segments: must be 1 to {codec.MAX_SEGMENTS}, got {segments!r}")
        if not 1 <= key_every <= codec.MAX_KEY_EVERY:
            raise ValueError(f"key_every: must be 1 to {codec.MAX_KEY_EVERY}, got {key_every!r}")
        if not 1 <= batch_kites <= codec.MAX_BATCH_KITES:
            raise ValueError(f"batch_kites: must be 1 to {codec.MAX_BATCH_KITES}, got {batch_kites!r}")
        self.kite_defaults = dict(kite_defaults or {})
        self.out = out or sys.stdout
        self.rejections = Rejections(log)
        self.views = Views()
        self.fleet = Fleet(scene, site)
        self.frames = Frames(self.name, self.fps, encoding, segments, float(unseen_fps), float(rest_fps), self.views,
                             key_every, batch_kites)  # fmt: skip
        self.winds = WindFeed(self.fleet, self._guarded)
        self.entries = SceneEntries(self.name, self.fleet)
        self._conf = client_config(connect, zenoh_settings)
        self.where = ", ".join(fabric.endpoints(self._conf, "connect"))  # the endpoints it tries, for its lines
        self.router = Router(self.name, self.where)
        self.control = Control(
            self.name, scene, self.kite_defaults, self.fleet, self.rejections, self._fly_kite, self.remove_kite
        )
        self.report = Report(
            worker=self.name,
            site=site,
            integrator=scene.integrator,
            fleet=self.fleet,
            frames=self.frames,
            winds=self.winds,
            router=self.router,
            rejections=self.rejections,
        )
        touch = scene.collisions
        # Contacts with other workers' kites (sim.contacts), when the scene says async or sync.
        self.neighbours = (Neighbours(self.name, touch.mode, self.fleet, self.fps, self.rejections)
                           if touch is not None and touch.mode != "off" else None)  # fmt: skip
        self.report.neighbours = self.neighbours
        self._session: zenoh.Session | None = None

    # -- running ---------------------------------------------------------------------------

    def warm_up(self) -> None:
        """One step of every flock: compiles (or loads) the numba kernels before anything is announced.

        A compile takes a minute or two (numba's cache makes later starts take seconds), so while
        it lasts a line every WARM_UP_NOTE s says what the worker is doing: whoever waits for its
        ready line (``kites up``) sees that it is alive."""

        def note(seconds: float) -> str:
            return (f"kites sim {self.name}: still compiling the physics kernels ({seconds:.0f} s; once, then "
                    "numba's cache has them)")  # fmt: skip

        with Heartbeat(self.out, WARM_UP_NOTE, note, name=f"{self.name}-warm-up-note"):
            for batch in self.fleet.batches:
                batch.flock.step(1)
                self.frames.periods(batch)  # compiles (or loads) sim.view.sweep too
        self.fleet.sim_time = max((b.flock.time for b in self.fleet.batches), default=0.0)

    def run(self, stop: threading.Event) -> None:
        """Fly until ``stop`` is set; the session is closed when this returns."""
        self.warm_up()
        session = open_client(self._conf, stop)
        if session is None:
            return
        with session, self.control:  # the control queries still waiting are answered before the session closes
            self._session = self.entries.session = session
            try:
                self._fly(session, stop)
            finally:
                self._session = self.entries.session = None

    def _fly(self, session: zenoh.Session, stop: threading.Event) -> None:
        with self.winds.subscribed(session):  # subscribed before the storage is asked: no change falls between
            link = Link(session, self.name)
            try:
                self.frames.open(session)
                if self.neighbours is not None:
                    self.neighbours.open(session)
                for name in self.fleet.kites:
                    self.frames.declare(session, name)
                self.router.start(session)
                self.winds.fetch_stored(session)
                self.entries.put_all()
                link.announce()
                kinds = ", ".join(
                    f"{len(b.names)} x {b.flock.spec.rows}x{b.flock.spec.cols} dt {b.flock.dt * 1e3:.3f} ms"
                    for b in self.fleet.batches
                )
                print(
                    f"kites sim {self.name}: ready, flying {len(self.fleet.kites)} kites ({kinds}) at {self.fps:g} "
                    f"fps via {self.where}, wind {list(self.fleet.wind)} m/s",
                    file=self.out,
                    flush=True,
                )
                self._loop(link, stop)
            finally:
                if self.router.connected:
                    self.entries.delete_all()  # see sim.entries
                link.undeclare()
                if self.neighbours is not None:
                    self.neighbours.close()
                self.frames.undeclare()
                log.info("%s: stopped after %d frames", self.name, self.frames.sent)

    def _loop(self, link: Link, stop: threading.Event) -> None:
        session = link.session
        clock = FrameClock(self.period, time.perf_counter())
        window = Window(time.perf_counter())
        while True:
            if self._wait(clock, stop):
                return
            lag = clock.begin(time.perf_counter())
            t0 = time.perf_counter()
            if self.router.check(session, self.fleet.wind):  # see "Reconnection" in sim.link
                self.entries.put_all()
                self.winds.ask_storage(session)
            self.winds.take()
            self._take_commands(link)
            self.control.finish_builds()
            remote = self.neighbours.before_frame(stop) if self.neighbours is not None else ()
            t1 = time.perf_counter()
            self.fleet.sim_time += self.period
            steps, kite_steps = self.fleet.step(remote)
            if self.neighbours is not None:
                self.neighbours.after_frame()
            t2 = time.perf_counter()
            self.frames.publish(self.fleet)
            t3 = time.perf_counter()
            window.frame(self.period, steps, kite_steps, lag, t0, t1, t2, t3)
            if t3 - window.wall0 >= STATUS_PERIOD:
                self.entries.flush()
                link.status.put(codec.encode_status(self.report.status(window, clock, t3)))
                window = Window(
                    t3, dropped0=clock.dropped, collision0=self.fleet.collision_s, contacts0=self.fleet.contacts
                )

    def _wait(self, clock: FrameClock, stop: threading.Event) -> bool:
        """Wait until the next frame is due, applying winds as they arrive; True once ``stop`` is set."""
        while (pause := clock.wait(time.perf_counter())) > 0 and not stop.is_set():
            if self.winds.inbox.ready.wait(min(pause, STOP_CHECK)):
                self.winds.take_live()
        return stop.is_set()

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

    def _take_commands(self, link: Link) -> None:
        for sample in drain(link.anchors):
            self._guarded(str(sample.key_expr), self._on_kite_command, sample)
        for sample in drain(link.imagery):
            self._guarded(str(sample.key_expr), self._on_kite_command, sample)
        for sample in drain(link.displays):
            self._guarded(keys.ALIVE_DISPLAYS, self._on_display, sample)
        for sample in drain(link.cameras):  # counted under the one expression: client names are unbounded
            self._guarded(keys.CAMERAS_ALL, self._on_camera, sample)
        for query in drain(link.control):
            self.control.answer(query)

    def _on_kite_command(self, sample: zenoh.Sample) -> None:
        if sample.kind != zenoh.SampleKind.PUT:
            return
        try:
            _, name, command = keys.parse_kite_command(str(sample.key_expr))
        except keys.BadKey as e:
            raise Rejected("key", str(e)) from None
        kite = self.fleet.kites.get(name)
        if kite is None:
            raise Rejected("unknown-kite", name)
        payload = sample.payload.to_bytes()
        if command == "anchor":
            self.fleet.move_head(kite, codec.decode_anchor(payload))
            self.entries.moved(name)
        else:
            kite.imagery = codec.decode_imagery(payload).imagery
            self.entries.put(name)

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

    # -- kites coming and going ----------------------------------------------------------------

    def add_kite(self, sk: SceneKite) -> None:
        """Fly one more kite now: in the flock of its spec, or in a new flock built here (slow, see
        ``Fleet.new_flock``). On the loop's thread, or before ``run``."""
        self.control.check_new(sk)
        self._fly_kite(sk, None if self.fleet.batch_for(sk.spec) else self.fleet.new_flock(sk))

    def _fly_kite(self, sk: SceneKite, flock: Flock | None) -> None:
        """``Fleet.attach``, and on the network: its frames' publisher and its scene entry."""
        self.fleet.attach(sk, flock)
        if self._session is not None:
            self.frames.declare(self._session, sk.name)
            self.entries.put(sk.name)
        log.info("%s: added kite %s", self.name, sk.name)

    def remove_kite(self, name: str) -> None:
        """Stop flying ``name``; ``codec.Rejected`` if it does not fly here."""
        self.fleet.remove(name)
        self.frames.forget(name)
        self.entries.delete(name)
        log.info("%s: removed kite %s", self.name, name)
