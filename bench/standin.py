"""A stand-in for workers, for developing, benchmarking and testing the viewer without ``sim/``.

    python -m bench.standin --connect tcp/127.0.0.1:7447 --scene scenes/igrid2002.toml
    python -m bench.standin --connect tcp/127.0.0.1:7447 --kites 100 --workers 4   # replayed

It puts on the key space what a worker puts (``sim.worker`` is the real one): a liveliness
token ``kites/alive/sim/<worker>`` per worker, a scene entry per kite on ``kites/scene/<kite>``
(``kite``, ``worker``, ``site``, ``spec``, ``head``, ``heading``, ``imagery``), and every
display frame its kites as batches (``codec.StreamEncoder``) on ``kites/sim/<worker>/stream``,
which is what a viewer reads (the per-kite keys, which a worker feeds only for subscribers, are
left out).

- With ``--scene`` it flies the scene's kites with ``kite.flock`` in real time and obeys the
  wind (``kites/wind``), grabs (``.../anchor``) and imagery changes (``.../imagery``).
- With ``--kites N`` it replays: it flies a few kites for ``REPLAY_S`` seconds once, then
  loops those frames for N kites laid out in the CAVE (re-stamped with ``seq`` and
  ``t_send``), so that hundreds of kites cost the publisher almost nothing but the puts. It
  obeys imagery changes only.

``--loss F`` drops a fraction F of the batches of every other worker (a lossy link, for the HUD);
``--report`` prints ``standin: at <unix s> sent <n> kite frames`` every ``REPORT_S`` (bench.display).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import signal
import sys
import threading
import time

import numpy as np
import zenoh

import fabric
from kite import codec, keys
from kite.flock import Flock, heading_rotation
from kite.scene import load_scene, scene_flocks
from kite.spec import KiteSpec
from viewer import imagery

REPLAY_S = 1.0  # s of frames looped in replay mode
REPORT_S = 0.5  # s between two "sent" lines (--report)
REPLAY_KINDS = 6  # distinct kites flown for a replay
SITES = ("Chicago", "Vancouver", "Tokyo", "Virginia", "Amsterdam", "Sydney")


def layout(n: int, radius: float = 1.3, z: float = 2.6) -> tuple[np.ndarray, np.ndarray]:
    """(n, 3) heads on a sunflower disc in the CAVE's ceiling and (n,) headings pointing outwards."""
    k = np.arange(n) + 0.5
    r = radius * np.sqrt(k / n)
    theta = k * math.pi * (3 - math.sqrt(5))
    heads = np.stack([r * np.cos(theta), r * np.sin(theta), np.full(n, z)], axis=1)
    return heads, theta % (2 * math.pi)


@dataclasses.dataclass
class StandInKite:
    name: str
    worker: str
    site: str
    head: tuple[float, float, float]
    heading: float
    imagery: str
    spec: KiteSpec
    seq: int = 0

    def entry(self) -> dict:
        spec = dataclasses.asdict(self.spec.replace(imagery=self.imagery))
        return {"kite": self.name, "worker": self.worker, "site": self.site, "spec": spec, "head": list(self.head),
                "heading": self.heading, "imagery": self.imagery}  # fmt: skip


class StandIn:
    """The kites of one or more stand-in workers on one session; ``run(stop)`` until ``stop`` is set."""

    def __init__(self, session: zenoh.Session, kites: list[StandInKite], fps: float = 60.0, loss: float = 0.0):
        self.session = session
        self.kites = {k.name: k for k in kites}
        self.fps = fps
        self.loss = loss
        self.workers = sorted({k.worker for k in kites})
        self._lossy = set(self.workers[1::2]) if loss > 0 else set()
        self._rng = np.random.default_rng(7)
        self.frames_sent = 0  # kite frames put
        self.report = False  # print a line of frames sent every REPORT_S
        self.flocks: list[tuple[Flock, list[str]]] = []  # simulated mode
        # replay mode: worker -> (its kites' names, their looped positions (K, F, N, 3) float32, m)
        self.replay: dict[str, tuple[list[str], np.ndarray]] = {}
        self._encoders: dict[tuple[str, int, int], codec.StreamEncoder] = {}  # (worker, rows, cols) -> its stream
        self._commands: list[zenoh.Sample] = []
        self._lock = threading.Lock()

    def _on_command(self, sample: zenoh.Sample) -> None:
        with self._lock:
            self._commands.append(sample)

    def _apply_commands(self) -> None:
        with self._lock:
            commands, self._commands = self._commands, []
        for sample in commands:
            if sample.kind != zenoh.SampleKind.PUT:
                continue
            key = str(sample.key_expr)
            try:
                if key == keys.WIND:
                    wind = codec.decode_wind(sample.payload.to_bytes())
                    for flock, _ in self.flocks:
                        flock.set_wind(wind.velocity)
                    continue
                _, name, command = keys.parse_kite_command(key)
                kite = self.kites.get(name)
                if kite is None:
                    continue
                if command == "imagery":
                    kite.imagery = codec.decode_imagery(sample.payload.to_bytes()).imagery
                    self.session.put(keys.scene(name), codec.encode_map(kite.entry()))
                elif command == "anchor" and self.flocks:
                    anchor = codec.decode_anchor(sample.payload.to_bytes())
                    for flock, names in self.flocks:
                        if name in names:
                            flock.move_head(names.index(name), anchor.head, anchor.heading)
                    kite.head = anchor.head
            except (codec.Rejected, keys.BadKey, ValueError) as e:
                print(f"standin: dropped a message on {key}: {e}", file=sys.stderr)

    def _put_batches(self, worker: str, names: list[str], x: np.ndarray, t_sim: float, now: float) -> None:
        """The frames of ``worker``'s kites ``names`` (positions x (K, N, 3), m) on its stream."""
        spec = self.kites[names[0]].spec
        encoder = self._encoders.get((worker, spec.rows, spec.cols))
        if encoder is None:
            encoder = self._encoders[worker, spec.rows, spec.cols] = codec.StreamEncoder(worker, spec.rows, spec.cols)
        kites = [self.kites[n] for n in names]
        payloads = encoder.encode(x, np.arange(len(names)), names, [k.seq for k in kites], t_sim, now, None)
        for kite in kites:
            kite.seq += 1
        if worker in self._lossy and self._rng.random() < self.loss:
            return
        for payload in payloads:
            self.session.put(keys.stream(worker), payload, congestion_control=zenoh.CongestionControl.DROP)
        self.frames_sent += len(names)

    def _publish(self, frame_index: int) -> None:
        now = time.time()
        if self.flocks:
            for flock, names in self.flocks:
                for worker in sorted({self.kites[n].worker for n in names}):
                    mine = [k for k, n in enumerate(names) if self.kites[n].worker == worker]
                    self._put_batches(worker, [names[k] for k in mine], flock.x[mine], flock.time, now)
            return
        for worker, (names, tracks) in self.replay.items():
            frames = (frame_index + np.arange(len(names)) * 7) % tracks.shape[1]
            self._put_batches(worker, names, tracks[np.arange(len(names)), frames], frame_index / self.fps, now)

    def run(self, stop: threading.Event, seconds: float | None = None) -> None:
        alive = self.session.liveliness()
        tokens = [alive.declare_token(keys.alive_sim(w)) for w in self.workers]
        subscribers = [self.session.declare_subscriber(keys.imagery_of(w), self._on_command) for w in self.workers] + [
            self.session.declare_subscriber(keys.anchors_of(w), self._on_command) for w in self.workers
        ]
        if self.flocks:
            subscribers.append(self.session.declare_subscriber(keys.WIND, self._on_command))
        try:
            for kite in self.kites.values():
                self.session.put(keys.scene(kite.name), codec.encode_map(kite.entry()))
            period = 1.0 / self.fps
            start = next_tick = time.monotonic()
            frame_index = 0
            next_report = start + REPORT_S
            while not stop.is_set() and (seconds is None or time.monotonic() - start < seconds):
                self._apply_commands()
                for flock, _ in self.flocks:
                    flock.step(max(1, round(period / flock.dt)))
                self._publish(frame_index)
                frame_index += 1
                if self.report and time.monotonic() >= next_report:  # what it sent, for bench.display
                    print(f"standin: at {time.time():.6f} sent {self.frames_sent} kite frames", flush=True)
                    next_report += REPORT_S
                next_tick += period
                delay = next_tick - time.monotonic()
                if delay < -period:
                    next_tick = time.monotonic()
                stop.wait(max(delay, 0.0))
            for kite in self.kites.values():
                self.session.delete(keys.scene(kite.name))
        finally:
            for entity in subscribers + tokens:
                entity.undeclare()


def scene_standin(session: zenoh.Session, path: str, workers: int, fps: float | None, loss: float,
                  prefix: str = "standin") -> StandIn:  # fmt: skip
    scene = load_scene(path)
    kites = []
    for i, sk in enumerate(scene.kites):
        kites.append(StandInKite(sk.name, f"{prefix}-{i % workers}", sk.site, sk.head, sk.heading, sk.spec.imagery,
                                 sk.spec))  # fmt: skip
    standin = StandIn(session, kites, fps or scene.fps, loss)
    standin.flocks = scene_flocks(scene)
    return standin


def replay_tracks(kinds: int, fps: float, seconds: float = REPLAY_S) -> np.ndarray:
    """(kinds, F, N, 3) float64: ``seconds`` of frames of ``kinds`` default kites in a gusty wind.

    Heads at the origin, tails along +x; each kite is placed by rotating and moving a track.
    """
    base = Flock(KiteSpec(), heads=np.zeros((kinds, 3)), wind=(2.5, 0.0, 0.5))
    steps = max(1, round(1.0 / fps / base.dt))
    for _ in range(int(fps)):  # a second to fall and catch the wind
        base.step(steps)
    tracks = []
    for i in range(int(seconds * fps)):
        base.set_wind((2.5 + 1.5 * math.sin(i / fps * 2 * math.pi), 0.8 * math.cos(i / fps * 4 * math.pi), 0.5))
        base.step(steps)
        tracks.append(base.x.astype(np.float64).copy())
    return np.stack(tracks, axis=1)


def placed(positions: np.ndarray, head, heading: float) -> np.ndarray:
    """(N, 3) a track's frame (head at the origin, tail along +x) turned to ``heading`` and moved to ``head``."""
    return positions @ heading_rotation(heading).T + np.asarray(head)


def replay_standin(session: zenoh.Session, n: int, workers: int, fps: float, loss: float,
                   prefix: str = "standin") -> StandIn:  # fmt: skip
    spec = KiteSpec()
    track = replay_tracks(min(n, REPLAY_KINDS), fps)
    heads, headings = layout(n)
    names = imagery.names()
    kites, tracks = [], {}
    for k in range(n):
        worker = f"{prefix}-{k % workers}"
        kite = StandInKite(f"{prefix}-kite-{k:03d}", worker, SITES[k % workers % len(SITES)], tuple(heads[k]),
                           float(headings[k]), names[k % len(names)], spec)  # fmt: skip
        kites.append(kite)
        looped = np.stack([placed(p, heads[k], headings[k]) for p in track[k % len(track)]]).astype(np.float32)
        tracks.setdefault(worker, ([], []))
        tracks[worker][0].append(kite.name)
        tracks[worker][1].append(looped)
    replay = {w: (kite_names, np.stack(looped)) for w, (kite_names, looped) in tracks.items()}
    standin = StandIn(session, kites, fps, loss)
    standin.replay = replay
    return standin


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.standin", description=__doc__.split("\n\n")[0])
    parser.add_argument("--connect", metavar="ENDPOINT",
                        help=f"the router (default: the Zenoh settings', else {fabric.DEFAULT_ENDPOINT})")  # fmt: skip
    what = parser.add_mutually_exclusive_group(required=True)
    what.add_argument("--scene", help="fly this scene file's kites")
    what.add_argument("--kites", type=int, help="replay this many kites")
    parser.add_argument("--workers", type=int, default=1, help="stand-in workers to split the kites among")
    parser.add_argument("--fps", type=float, help="frames per second (default: the scene's, or 60)")
    parser.add_argument("--seconds", type=float, help="stop after this long (default: at SIGINT or SIGTERM)")
    parser.add_argument("--name", default="standin", help="workers are NAME-0, NAME-1, ...; replayed kites NAME-kite-N")
    parser.add_argument("--loss", type=float, default=0.0, help="fraction of frames every other worker drops")
    parser.add_argument("--report", action="store_true", help=f"a line of kite frames sent every {REPORT_S:g} s")
    fabric.add_zenoh_arguments(parser)
    args = parser.parse_args(argv)
    zenoh.init_log_from_env_or("error")
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    with fabric.open_session("client", args.connect, settings=args.zenoh_settings) as session:
        if args.scene:
            standin = scene_standin(session, args.scene, args.workers, args.fps, args.loss, args.name)
        else:
            standin = replay_standin(session, args.kites, args.workers, args.fps or 60.0, args.loss, args.name)
        standin.report = args.report
        kites, workers = len(standin.kites), len(standin.workers)
        print(f"standin: {kites} kites of {workers} workers at {standin.fps:g} fps", flush=True)
        standin.run(stop, args.seconds)
        print(f"standin: {standin.frames_sent} frames sent", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
