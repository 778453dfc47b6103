"""`kites viewer`: kiteDisplay, the viser browser scene that stands in for the CAVE.

    kites viewer --connect tcp/127.0.0.1:7447 [--host 127.0.0.1] [--port 8080] [--viewer-id NAME]

It prints ``viewer: http://HOST:PORT`` once it serves, and runs until SIGINT or SIGTERM; then
it stops drawing, withdraws its tokens and subscriptions, stops the viser server and closes
the Zenoh session, in that order, and exits 0.

The parts, each in its own module: ``feed`` (what arrives), ``kites`` (merged meshes),
``imagery`` (patterns), ``scene`` (the room), ``world`` (the floor and the water the entries
say the kites fly in), ``wand`` (wind and traces), ``avatars``
(tracked cameras), ``grab`` (picking and moving a kite), ``hud`` (the network made visible),
``watchdog`` (a frozen browser is dropped), ``page`` (viser's page, reconnecting without focus).
``Viewer`` wires them together and owns the render loop: one thread at ``FPS`` that takes
the newest frames, decodes them, moves the meshes and paces everything else. With the HUD,
every ``hud.PERIOD_S``, it puts its own status (``codec.DisplayStatus``: kites drawn, meshes,
draw rate, browsers, what arrived and what was refused) on ``kites/display/<viewer>/status``,
and once more, ``final``, as it stops: harnesses read that, not the HUD's text.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
import os
import re
import signal
import socket
import sys
import threading
import time
from pathlib import Path

import numpy as np
import zenoh

import fabric
from kite import codec, keys
from kite.codec import Rejections
from viewer import imagery, viser_seam
from viewer.avatars import Avatars
from viewer.feed import Entry, Feed
from viewer.grab import PICK_RADIUS, Grab, Target, nearest_kite
from viewer.hud import PERIOD_S, Hud, KiteLine
from viewer.kites import KiteMeshes, build_layout, look
from viewer.link import LinkSummary
from viewer.scene import build_room
from viewer.wand import Traces, Wand
from viewer.watchdog import Watchdog
from viewer.world import World

log = logging.getLogger("kites.viewer")

FPS = 60.0  # render loop ticks per second
TRACES_HZ = 30.0
AVATARS_HZ = 10.0
CONNECT_WAIT_S = 30.0  # how long to keep trying the router at start
ID_MAX = 48  # characters: a client's name, "<id>-<n>", must stay one key chunk


def default_viewer_id() -> str:
    host = re.sub(r"[^A-Za-z0-9_-]", "-", socket.gethostname())[:32] or "viewer"
    return f"{host}-{os.getpid()}"


class Viewer:
    """The whole scene for one viser server and one Zenoh session; use it in a ``with`` block.

    For tests and tools: ``kites_shown()``, ``wind_velocity()``, ``wand_gizmo``, ``selected_kite``,
    ``client_names()``, ``perf``, ``rejections`` and ``status`` (the last one put).
    """

    def __init__(self, session: zenoh.Session, server, viewer_id: str, fps: float = FPS):
        self.session = session
        self.server = server
        self.viewer_id = viewer_id
        self.fps = fps
        self.rejections = Rejections(log)
        self.feed = Feed(session, self.rejections)
        build_room(server)
        self.world = World(server)
        self.meshes = KiteMeshes(server)
        server.scene.on_click()(self._on_scene_click)
        self.traces = Traces(server.scene)
        self.avatars = Avatars(session, viewer_id, self.feed)
        with server.gui.add_folder("Wind wand"):
            self.wand = Wand(server, self._put_wind, self.avatars.client_name)
        with server.gui.add_folder("Grab"):
            self.grab = Grab(server, imagery.names(), self._locate, self._put_anchor, self._put_imagery,
                             self.avatars.client_name)  # fmt: skip
        self.hud = Hud(server)
        self.watchdog = Watchdog(server, lambda client_id: f"{viewer_id}-{client_id}")
        server.on_client_connect(self.avatars.connect)
        server.on_client_disconnect(self.avatars.disconnect)
        self._positions: dict[str, np.ndarray] = {}  # kite -> (N, 3) float32, its latest decoded frame
        self._shape: dict[str, tuple[str, int, int]] = {}  # kite -> (worker, rows, cols)
        self._override: dict[str, tuple[str, Entry | None]] = {}  # kite -> (imagery, the entry it overrides)
        # What ``shown`` is made of, by version: it is rebuilt only when one of them changed.
        self._looks_version = 0  # +1 at every imagery override
        self._shape_version = 0  # +1 when a kite comes, goes or changes shape
        self._entries: dict[str, Entry] = {}  # the feed's entries, as of ``_entries_version``
        self._entries_version = -1
        self._alive: set[str] = set()
        self._shown_key: tuple = ()
        self._world_key: tuple = ()  # (entries version, shown) the world was last shown for
        self._sent_winds: set[tuple[str, float]] = set()  # (origin, time) of winds put here: their echoes
        self._shown: tuple = ()
        self.kites_seen: set[str] = set()  # every kite ever shown
        self._stacked = np.zeros((0, 3), np.float32)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        # draws: scene updates pushed (a rebuild of the meshes, or their vertices moved)
        self.perf = {"ticks": 0, "draws": 0, "decoded": 0, "decode_s": 0.0, "draw_s": 0.0, "started": time.monotonic()}
        self.status_key = keys.display_status(viewer_id)
        self.status: codec.DisplayStatus | None = None
        self._last_status = (self.perf["started"], 0, 0, 0.0, 0.0)  # (monotonic, ticks, draws, decode_s, draw_s)

    # -- lifetime ------------------------------------------------------------------------------

    def __enter__(self) -> Viewer:
        self.feed.__enter__()
        self._thread = threading.Thread(target=self._loop, name="kites-viewer-render", daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *_exc) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        try:
            with self.feed.lock:
                entries = dict(self.feed.entries)
            self._put_status(entries, final=True)
        finally:  # a callback subscriber still declared at exit hangs the process
            self.avatars.close()
            self.feed.__exit__()

    # -- what tests and tools look at -----------------------------------------------------------

    def kites_shown(self) -> list[str]:
        layout = self.meshes.layout
        return list(layout.names) if layout is not None else []

    def wind_velocity(self) -> tuple[float, float, float]:
        return self.wand.velocity

    @property
    def wand_gizmo(self):
        return self.wand.gizmo

    @property
    def grab_gizmo(self):
        return self.grab.gizmo

    @property
    def selected_kite(self) -> str | None:
        return self.grab.selected.kite if self.grab.selected else None

    def client_names(self) -> list[str]:
        return self.avatars.names

    def report(self) -> dict:
        """What this viewer saw, for ``--report`` (``kites up`` checks it)."""
        elapsed = max(time.monotonic() - self.perf["started"], 1e-9)
        return {"viewer_id": self.viewer_id, "kites_seen": sorted(self.kites_seen), "kites_shown": self.kites_shown(),
                "frames_received": self.feed.frames_received, "frames_decoded": self.perf["decoded"],
                "ticks_per_s": self.perf["ticks"] / elapsed, "decode_fraction": self.perf["decode_s"] / elapsed,
                "draw_fraction": self.perf["draw_s"] / elapsed, "rejected": self.rejections.as_dict(),
                "clients_dropped": self.watchdog.as_list(), "seconds": elapsed,
                "status": dataclasses.asdict(self.status) if self.status is not None else None}  # fmt: skip

    def positions(self, kite: str) -> np.ndarray | None:
        """(N, 3) the latest drawn frame of ``kite``."""
        return self._positions.get(kite)

    # -- the key space ---------------------------------------------------------------------------

    def _put_wind(self, velocity, origin: str) -> None:
        now = time.time()
        self._sent_winds.add((origin, now))
        if len(self._sent_winds) > 256:
            self._sent_winds = set(sorted(self._sent_winds, key=lambda x: x[1])[-64:])
        self.session.put(keys.WIND, codec.encode_wind(velocity, origin=origin, time=now))

    def _put_anchor(self, target: Target, head, origin: str) -> None:
        payload = codec.encode_anchor(head, origin=origin, time=time.time())
        self.session.put(keys.anchor(target.worker, target.kite), payload)

    def _put_imagery(self, target: Target, name: str) -> None:
        with self.feed.lock:
            entry = self.feed.entries.get(target.kite)
        self._override[target.kite] = (name, entry)
        self._looks_version += 1
        self.session.put(keys.imagery(target.worker, target.kite), codec.encode_imagery(name))

    # -- picking ----------------------------------------------------------------------------------

    def _imagery_of(self, kite: str, entry: Entry | None) -> str:
        override = self._override.get(kite)
        if override is not None:
            if override[1] is entry:
                return override[0]
            del self._override[kite]  # the worker's newer entry has the say
        return entry.imagery if entry is not None and entry.imagery else imagery.DEFAULT

    def _locate(self, kite: str) -> Target | None:
        shape, positions = self._shape.get(kite), self._positions.get(kite)
        if shape is None or positions is None:
            return None
        with self.feed.lock:
            entry = self.feed.entries.get(kite)
        worker, rows, cols = shape
        if entry is not None and entry.head is not None:
            head = entry.head
        else:
            head = tuple(float(c) for c in positions.reshape(rows, cols, 3)[:, 0].mean(axis=0))
        return Target(kite, worker, head, self._imagery_of(kite, entry))

    async def _on_scene_click(self, event) -> None:
        layout = self.meshes.layout
        if layout is None:
            return
        k = nearest_kite(self._stacked, layout.offsets, event.ray_origin, event.ray_direction, within=PICK_RADIUS)
        if k is not None:
            self.grab.pick(layout.names[k])

    # -- the render loop ---------------------------------------------------------------------------

    def _loop(self) -> None:
        period = 1.0 / self.fps
        next_tick = time.monotonic()
        last = {"traces": 0.0, "avatars": 0.0, "hud": 0.0}
        while not self._stop.is_set():
            now = time.monotonic()
            try:
                self.tick(now, last)
            except Exception:  # keep drawing; a bug is logged with its traceback
                log.exception("viewer: a render tick failed")
            self.perf["ticks"] += 1
            next_tick += period
            delay = next_tick - time.monotonic()
            if delay < -period:
                next_tick = time.monotonic()  # fell behind: draw less often rather than in bursts
            else:
                self._stop.wait(max(delay, 0.0))

    def tick(self, now: float, last: dict[str, float]) -> None:
        c0 = time.thread_time()
        fresh = self.feed.take_frames()
        shapes = self._shape
        for kite, latest in fresh.items():
            self._positions[kite] = latest.positions
            shape = (latest.worker, latest.rows, latest.cols)
            if shapes.get(kite) != shape:
                shapes[kite] = shape
                self._shape_version += 1
        self.perf["decoded"] += len(fresh)
        c1 = time.thread_time()
        with self.feed.lock:
            alive = set(self.feed.workers)
            if self.feed.entries_version != self._entries_version:
                self._entries, self._entries_version = dict(self.feed.entries), self.feed.entries_version
        entries = self._entries
        wind = self.feed.take_wind()
        if alive != self._alive:
            self._alive = alive
            for kite in [k for k, (worker, _, _) in shapes.items() if worker not in alive]:
                del shapes[kite], self._positions[kite]
                self._shape_version += 1
        key = (self._shape_version, self._entries_version, self._looks_version)
        if key == self._shown_key:
            shown = self._shown
        else:
            shown = tuple(
                (kite, rows, cols, self._imagery_of(kite, entries.get(kite)))
                for kite, (_, rows, cols) in sorted(shapes.items())
            )
            self._shown_key = key
        if shown != self._shown:
            self._rebuild(shown)
            self.perf["draws"] += 1
        elif fresh and self.meshes.layout is not None:
            layout = self.meshes.layout
            for kite in fresh:
                if kite in self._positions:
                    self._stacked[layout.span(kite)] = self._positions[kite]
            self.perf["draws"] += self.meshes.draw(self._stacked)
        wall = time.time()  # the waves' clock
        if (self._entries_version, shown) != self._world_key:
            self._world_key = (self._entries_version, shown)
            self.perf["draws"] += self.world.show([entries[k] for k, *_rest in shown if k in entries], wall)
        self.perf["draws"] += self.world.draw(wall)
        self.perf["decode_s"] += c1 - c0
        self.perf["draw_s"] += time.thread_time() - c1
        if wind is not None and (wind.origin, wind.time) not in self._sent_winds:
            self.wand.follow(wind.velocity)
        self.wand.poll(now)
        self.grab.poll(now)
        self.avatars.poll(now)
        self.watchdog.poll(now)
        if now - last["traces"] >= 1.0 / TRACES_HZ:
            self.traces.step(min(now - last["traces"], 0.1), self.wand.velocity)
            last["traces"] = now
        if now - last["avatars"] >= 1.0 / AVATARS_HZ:
            self.avatars.draw()
            last["avatars"] = now
        if now - last["hud"] >= PERIOD_S:
            self._update_hud(entries)
            self._show_flown_wind()
            last["hud"] = now

    def _rebuild(self, shown: tuple) -> None:
        """New merged meshes for the kites ``shown`` ((kite, rows, cols, imagery), sorted)."""
        looks = [look(kite, rows, cols, name) for kite, rows, cols, name in shown]
        layout = build_layout(looks)
        stacked = np.zeros((layout.n_points, 3), np.float32)
        for kite, *_rest in shown:
            stacked[layout.span(kite)] = self._positions[kite]
        self._stacked = stacked
        if looks:
            self.meshes.show(layout, stacked)
        else:
            self.meshes.clear()
        self._shown = shown
        self.kites_seen.update(kite for kite, *_rest in shown)
        self.grab.set_kites([kite for kite, *_rest in shown])

    def _show_flown_wind(self) -> None:
        """Until a wind is stored, the wand shows the wind the workers fly in: their scene's own
        (each worker's status says which), rather than a still air that is not there."""
        if self.wand.by_person:
            return
        with self.feed.lock:
            if self.feed.wind is not None:
                return
            flown = [s.wind for w, s in sorted(self.feed.status.items()) if w in self.feed.workers]
        flown = [w for w in flown if isinstance(w, (list, tuple)) and len(w) == 3]
        if not flown:
            return
        try:
            velocity = tuple(float(c) for c in flown[0])
        except (TypeError, ValueError):
            return
        if all(np.isfinite(velocity)) and (velocity != self.wand.velocity or not self.wand.note):
            self.wand.follow(velocity, note="the scene's wind (none stored)")

    def _update_hud(self, entries: dict[str, Entry]) -> None:
        wall, lines, worker_status, display = self._put_status(entries)
        self.hud.update(wall, lines, worker_status, self.selected_kite, display)

    def _put_status(
        self, entries: dict[str, Entry], final: bool = False
    ) -> tuple[float, list[KiteLine], dict[str, codec.Status], codec.DisplayStatus]:
        """Put this viewer's status on ``status_key``: (wall time, the HUD's kite lines, the live workers' status,
        the viewer's status put)."""
        wall = time.time()
        with self.feed.lock:
            lines = [
                KiteLine(kite, worker, entries[kite].site if kite in entries else "", link.summary(wall))
                for kite, (worker, _, _) in sorted(self._shape.items())
                if (link := self.feed.links.get(kite)) is not None
            ]
            worker_status = {w: s for w, s in self.feed.status.items() if w in self.feed.workers}
        self.status = self._display_status(wall, lines, entries, final)
        self.session.put(self.status_key, codec.encode_display_status(self.status))
        return wall, lines, worker_status, self.status

    def _display_status(self, wall: float, lines: list[KiteLine], entries: dict[str, Entry],
                        final: bool) -> codec.DisplayStatus:  # fmt: skip
        """What the HUD's viewer line shows and more; rates over the time since the last status."""
        now = time.monotonic()
        totals = (now, self.perf["ticks"], self.perf["draws"], self.perf["decode_s"], self.perf["draw_s"])
        span = max(now - self._last_status[0], 1e-9)
        tick_hz, draw_hz, decode_load, draw_load = ((b - a) / span for a, b in zip(self._last_status[1:], totals[1:],
                                                                                    strict=True))  # fmt: skip
        self._last_status = totals
        layout = self.meshes.layout
        drawn = layout.names if layout is not None else ()
        workers: dict[str, codec.WorkerDrawn] = {}
        for kite in drawn:
            worker, site = self._shape[kite][0], entries[kite].site if kite in entries else ""
            had = workers.get(worker, codec.WorkerDrawn(0, ""))
            workers[worker] = codec.WorkerDrawn(had.kites + 1, had.site or site)
        received = LinkSummary.merge([line.link for line in lines])
        clients = self.client_names()
        return codec.DisplayStatus(
            viewer=self.viewer_id, t_send=wall, uptime_s=now - self.perf["started"], final=final,
            viser=viser_seam.SUPPORTED, frame_versions=codec.FRAME_VERSIONS, kites=len(drawn),
            meshes=len(layout.colours) if layout is not None else 0, kites_seen=len(self.kites_seen), workers=workers,
            draws=self.perf["draws"], draw_hz=draw_hz, tick_hz=tick_hz, decode_load=decode_load, draw_load=draw_load,
            clients=len(clients), client_names=tuple(clients), clients_dropped=len(self.watchdog.dropped),
            frames_received=self.feed.frames_received, frames_decoded=self.perf["decoded"],
            reception=codec.Reception(**dataclasses.asdict(received)),
            rejected=self.rejections.as_dict(), rejected_total=self.rejections.total, wind=self.wand.velocity,
        )  # fmt: skip


# -- the command ----------------------------------------------------------------------------------


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--connect", metavar="ENDPOINT", help="the router's Zenoh endpoint (default: the Zenoh "
                        f"settings' connect/endpoints, else {fabric.DEFAULT_ENDPOINT})")  # fmt: skip
    parser.add_argument("--host", default="127.0.0.1", help="address the web server binds (default 127.0.0.1)")
    parser.add_argument("--port", type=int, default=8080, help="web server port; the next free one if taken (8080)")
    parser.add_argument("--viewer-id", metavar="NAME", help="this viewer's name in the key space (default host-pid)")
    parser.add_argument("--report", type=Path, metavar="PATH", help="at exit, write what this viewer saw as JSON")
    parser.add_argument("--phone-port", type=fabric.web_port, metavar="P",
                        help="also serve the phone's wand at /wand on port P (viewer/phone.py)")  # fmt: skip
    parser.add_argument("--tls", nargs="+", metavar="CERT KEY",
                        help="the phone's wand over HTTPS: CERT KEY files, or 'self-signed' (made once)")  # fmt: skip
    parser.add_argument("--cave", nargs="?", const="default", metavar="FILE",
                        help="serve a page per screen of this installation file at /wall/<screen>, drawn from the "
                             "tracked head, and /head to walk it by keyboard (no FILE: the 10 ft CAVE)")  # fmt: skip
    parser.add_argument("--eye-separation", type=float, default=0.065, metavar="M",
                        help="with --cave: the stereo pages' distance between the eyes (default 0.065 m)")  # fmt: skip
    parser.add_argument("--calibrate", action="store_true",
                        help="with --cave: draw markers at the screens' corners and in the room, and lines across "
                             "the seams, to align the projectors by")  # fmt: skip
    fabric.add_zenoh_arguments(parser)


def _tls(args: argparse.Namespace) -> tuple[Path, Path] | None | str:
    """The certificate and key for --tls (None without it), or a one-line reason it cannot be had."""
    from viewer import phone

    if not args.tls:
        return None
    if args.tls == ["self-signed"]:
        try:
            return phone.self_signed()
        except RuntimeError as e:
            return str(e)
    if len(args.tls) != 2:
        return f"--tls: CERT KEY (two files) or self-signed, got {' '.join(args.tls)!r}"
    cert, key = (Path(p).expanduser() for p in args.tls)
    for what, path in (("CERT", cert), ("KEY", key)):
        if not path.is_file():
            return f"--tls: {what} {path}: no such file"
    return cert, key


def _open(args: argparse.Namespace, stop: threading.Event) -> zenoh.Session | None:
    """A client session on the router, retrying every second for CONNECT_WAIT_S; None if stopped or given up."""
    try:
        conf = fabric.config("client", args.connect, settings=args.zenoh_settings)
    except zenoh.ZError as error:
        print(f"kites viewer: --connect: not a Zenoh endpoint: {fabric.zenoh_reason(error)}", file=sys.stderr)
        return None
    try:
        return fabric.open_with_retries(conf, stop, every=1.0, give_up_after=CONNECT_WAIT_S)
    except zenoh.ZError as error:
        where = ", ".join(fabric.endpoints(conf, "connect"))
        print(f"kites viewer: cannot reach the router at {where}: {fabric.zenoh_reason(error)}", file=sys.stderr)
        return None


def _phone_wand(args: argparse.Namespace, viewer: Viewer, tls):
    """The phone's wand server if asked for (--phone-port), its winds through the wand's rate limit."""
    if args.phone_port is None:
        return None
    from viewer.phone import ORIGIN, PhoneWand, RodGrab
    from viewer.wand import POSITION

    def send(velocity, origin: str) -> None:
        viewer.wand.throttle.offer((velocity, origin), time.monotonic())

    def kites() -> list[tuple[str, tuple[float, float, float]]]:
        return [(kite, target.head) for kite in list(viewer._shape) if (target := viewer._locate(kite)) is not None]

    def move(kite: str, head) -> None:  # the page sends at most 20 a second, the last always
        target = viewer._locate(kite)
        if target is not None:
            viewer._put_anchor(target, head, ORIGIN)

    try:
        wand = PhoneWand(args.host, args.phone_port, send, tls, RodGrab(POSITION, kites, move))
    except OSError as e:
        print(f"kites viewer: --phone-port {args.phone_port}: cannot serve the phone's wand: {e.strerror or e}",
              file=sys.stderr, flush=True)  # fmt: skip
        return None
    print(f"viewer: the phone's wand at {wand.scheme}://{args.host}:{wand.port}/wand", flush=True)
    return wand


def run(args: argparse.Namespace) -> int:
    from viewer import walls
    from viewer.page import close_page, viser_server

    if not logging.getLogger().handlers:
        logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    zenoh.init_log_from_env_or("error")
    viewer_id = args.viewer_id or default_viewer_id()
    if not keys.NAME_PATTERN.fullmatch(viewer_id) or len(viewer_id) > ID_MAX:
        print(f"kites viewer: --viewer-id: must match [A-Za-z0-9_-]{{1,{ID_MAX}}}, got {viewer_id!r}", file=sys.stderr)
        return 2
    if not 0 <= args.port <= 65535:  # viser's server thread dies on any other, and the viewer then hangs
        print(f"kites viewer: --port: must be 0 to 65535, got {args.port}", file=sys.stderr)
        return 2
    tls = _tls(args)
    if isinstance(tls, str):
        print(f"kites viewer: {tls}", file=sys.stderr)
        return 2
    if tls is not None and args.phone_port is None:
        print("kites viewer: --tls is for the phone's wand: give --phone-port too", file=sys.stderr)
        return 2
    from cave.installation import from_option_or_reason

    room = from_option_or_reason(args.cave)
    if isinstance(room, str):
        print(f"kites viewer: {room}", file=sys.stderr)
        return 2
    if args.calibrate and room is None:
        print("kites viewer: --calibrate is for the walls: give --cave too", file=sys.stderr)
        return 2
    if not (math.isfinite(args.eye_separation) and 0 <= args.eye_separation <= 0.5):
        print(f"kites viewer: --eye-separation: must be 0 to 0.5 m, got {args.eye_separation}", file=sys.stderr)
        return 2
    stop = threading.Event()
    previous = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        session = _open(args, stop)
        if session is None:
            return 0 if stop.is_set() else 1
        with session:
            server = viser_server(args.host, args.port, label="Kites", pages=walls.pages(room) if room else None,
                                  documents=walls.documents(room) if room else None)  # fmt: skip
            try:
                with Viewer(session, server, viewer_id) as viewer:
                    base = f"http://{args.host}:{server.get_port()}"
                    print(f"viewer: {base}", flush=True)
                    cave = None
                    if room is not None:
                        cave = walls.Walls(session, server, room, viewer.rejections, args.eye_separation)
                        if args.calibrate:
                            walls.draw_calibration(server, room)
                        print("\n".join(walls.describe(room, base)), flush=True)
                    wand = _phone_wand(args, viewer, tls)
                    try:
                        while not stop.wait(0.25):
                            pass
                    finally:
                        if wand is not None:
                            wand.close()
                        if cave is not None:
                            cave.close()
                    elapsed = max(time.monotonic() - viewer.perf["started"], 1e-9)
                    print(
                        f"kites viewer: stopping after {elapsed:.0f} s; {viewer.perf['ticks'] / elapsed:.1f} ticks/s, "
                        f"{viewer.perf['decoded']} frames decoded, decode {viewer.perf['decode_s'] / elapsed:.2%} "
                        f"and draw {viewer.perf['draw_s'] / elapsed:.2%} of a core",
                        file=sys.stderr,
                        flush=True,
                    )
                    if args.report:
                        args.report.parent.mkdir(parents=True, exist_ok=True)
                        args.report.write_text(json.dumps(viewer.report(), indent=2))
            finally:
                close_page(server)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return 0
