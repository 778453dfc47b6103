"""A live piece under observation, for `kites soak` and `kites chaos`.

    with Piece(folder, "--kites", "12", "--workers", "2") as piece, Observer(piece.endpoint) as seen:
        piece.children()          # {"router": pid, "chicago": pid, ..., "viewer": pid}
        seen.kites_of("chicago")  # the kites whose frames arrived from that worker

- ``Piece`` is `kites up` as a child process (so what is measured is what a technician
  runs): its output lines with their arrival times, what its supervisor said (exits,
  restarts), its children found through /proc, and their resident memory.
- ``Observer`` is a real Zenoh client of the piece's router: frames (each worker's stream ``kites/sim/*/stream``,
  decoded and validated with ``kite.codec``; sequence gaps are lost frames), worker status
  (guard events summed over a worker's restarts), the viewer's own status
  (``kites/display/*/status``: the kites it draws, so "the kites vanish from the viewer" is
  read from the viewer's own count), worker and display liveliness, the stored wind. Its
  session retries a lost router every 0.1 s (zenoh's default backs off to 4 s), so its own
  reconnection does not blur a measured one.
- ``ViewerWatch`` is a headless viser client of the viewer (``viewer.viser_seam``'s, as the
  benchmarks' probes are) that counts the mesh vertex updates the viewer sends: the kites
  moving, as a browser gets them. It reconnects by itself when the viewer restarts.

Every wait is bounded; times are ``time.monotonic()``.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import zenoh

import fabric
from kite import codec, keys
from kite.codec import Rejected
from kite.sequence import Sequence

ROOT = Path(__file__).resolve().parents[1]
UP_READY = re.compile(r"kites up: (open (http://\S+) in a browser|running)")
UP_EXITED = re.compile(r"kites up: (\S+) exited with status (-?\d+)")
UP_RESTARTING = re.compile(r"kites up: restarting (\S+) \(restart (\d+)\)")
UP_CHILD_LINE = re.compile(r"^\s*(\S+) \| (.*)$")
START_TIMEOUT = 180.0  # s: a first start compiles the numba kernels, and the machine may be busy
OBSERVER_RETRY = {"period_init_ms": 100, "period_max_ms": 200, "period_increase_factor": 1.0}
# s: a viewer's status older than this is not the viewer's state now (it puts one every 0.5 s; one
# that was killed leaves its last as the newest).
VIEWER_STALE_S = 2.0


def rss_bytes(pid: int) -> int | None:
    """Resident memory of process ``pid`` (VmRSS), bytes; None if it is gone."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
    except (OSError, ValueError):
        return None
    return None


def child_pids(parent: int) -> list[int]:
    """The pids whose parent is ``parent``."""
    out = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                stat = Path(f"/proc/{entry}/stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == parent:
                out.append(int(entry))
    return out


def descendants(parent: int) -> list[int]:
    """Every process below ``parent`` (children, their children, ...)."""
    out, todo = [], [parent]
    while todo:
        kids = child_pids(todo.pop())
        out += kids
        todo += kids
    return out


def cmdline(pid: int) -> list[str]:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().decode(errors="replace").split("\0")[:-1]
    except OSError:
        return []


def role_of(argv: list[str]) -> str | None:
    """The name `kites up` gives a child from its command line: router, viewer, or the worker's --name."""
    if "piece.cli" not in argv:
        return None
    words = argv[argv.index("piece.cli") + 1 :]
    if not words:
        return None
    if words[0] == "sim" and "--name" in words:
        return words[words.index("--name") + 1]
    return words[0] if words[0] in ("router", "viewer") else None


def conclude(command: str, measure: Callable[[], dict], show: Callable[[dict], None], path: Path | None) -> int:
    """The end of `kites soak` and `kites chaos`: measure, show the table, write ``path`` (JSON); the exit status.

    A piece that cannot be started or observed is one line on stderr and status 1, not a traceback.
    """
    try:
        result = measure()
    except (RuntimeError, TimeoutError) as error:
        print(f"kites {command}: {error}", file=sys.stderr, flush=True)
        return 1
    show(result)
    if path:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(result, indent=2))
    return 0


# -- the piece -------------------------------------------------------------------------------------


class Piece:
    """`kites up` with ``up_args`` on a free router port and a free viewer port, state in ``folder``."""

    def __init__(self, folder: Path, *up_args: str, nice: int = 0):
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.endpoint = fabric.endpoint_at(fabric.free_port())
        self.port = fabric.free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.argv = [sys.executable, "-m", "piece.cli", "up", "--listen", self.endpoint, "--port", str(self.port),
                     "--state-dir", str(self.folder / "state"), *up_args]  # fmt: skip
        self.nice = nice
        self.lines: list[tuple[float, str]] = []  # (monotonic arrival, line), stdout and stderr merged
        self.exits: list[tuple[float, str, int]] = []  # (t, child, status) as the supervisor reported them
        self.restarts: list[tuple[float, str]] = []
        self.proc: subprocess.Popen | None = None
        self._log = open(self.folder / "up.log", "w")  # noqa: SIM115 (closed in stop)

    def __enter__(self) -> Piece:
        self.start()
        return self

    def __exit__(self, *_exc) -> None:
        self.stop()

    def start(self, timeout: float = START_TIMEOUT) -> None:
        """Start `kites up`; return once it says it runs (every child ready), else RuntimeError with its output."""
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        preexec = (lambda: os.nice(self.nice)) if self.nice else None
        self.proc = subprocess.Popen(self.argv, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                     stdin=subprocess.DEVNULL, text=True, preexec_fn=preexec)  # fmt: skip
        threading.Thread(target=self._read, daemon=True).start()
        if self.wait_line(UP_READY, timeout) is None:
            tail = "\n".join(line for _, line in self.lines[-30:])
            self.stop()
            raise RuntimeError(f"kites up did not start within {timeout:g} s; its last lines:\n{tail}")

    def _read(self) -> None:
        for raw in self.proc.stdout:
            line = raw.rstrip("\n")
            now = time.monotonic()
            self.lines.append((now, line))
            self._log.write(f"{now:.3f} {line}\n")
            if m := UP_EXITED.search(line):
                self.exits.append((now, m[1], int(m[2])))
            elif m := UP_RESTARTING.search(line):
                self.restarts.append((now, m[1]))

    def wait_line(self, pattern: re.Pattern | str, timeout: float, since: float = 0.0, child: str | None = None):
        """(t, match) of the first line after ``since`` (monotonic) matching ``pattern`` (of ``child``'s
        forwarded output if given); None after ``timeout`` s or once `kites up` has exited."""
        pattern = re.compile(pattern) if isinstance(pattern, str) else pattern
        deadline, seen = time.monotonic() + timeout, 0
        while True:
            lines = self.lines
            for t, line in lines[seen:]:
                if t < since:
                    continue
                if child is not None:
                    forwarded = UP_CHILD_LINE.match(line)
                    if forwarded is None or forwarded[1] != child:
                        continue
                    line = forwarded[2]
                if m := pattern.search(line):
                    return t, m
            seen = len(lines)
            if time.monotonic() > deadline or (self.proc is not None and self.proc.poll() is not None):
                return None
            time.sleep(0.02)

    def children(self) -> dict[str, int]:
        """{child name: pid} of what `kites up` runs now."""
        if self.proc is None:
            return {}
        out = {}
        for pid in child_pids(self.proc.pid):
            name = role_of(cmdline(pid))
            if name is not None:
                out[name] = pid
        return out

    def wait_child(self, name: str, other_than: int | None, timeout: float) -> int | None:
        """The pid of child ``name`` once it is not ``other_than`` (a restart); None after ``timeout`` s."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            pid = self.children().get(name)
            if pid is not None and pid != other_than:
                return pid
            time.sleep(0.02)
        return None

    def stop(self, timeout: float = 60.0) -> int | None:
        """SIGTERM `kites up` (it stops its children in order) and wait; its exit status (None: killed)."""
        proc = self.proc
        status = None
        if proc is not None:
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
            try:
                status = proc.wait(timeout)
            except subprocess.TimeoutExpired:
                for pid in descendants(proc.pid):
                    send_signal(pid, signal.SIGKILL)
                proc.kill()
                proc.wait(10)
        if not self._log.closed:
            self._log.close()
        return status


def send_signal(pid: int, sig: int) -> None:
    """``os.kill`` that lets a process already gone be."""
    try:
        os.kill(pid, sig)
    except ProcessLookupError:
        pass


# -- what travels through the router --------------------------------------------------------------


@dataclass
class KiteFrames:
    """The frames of one kite as they arrived: sequence gaps are lost frames."""

    worker: str
    seqs: Sequence = field(default_factory=Sequence)  # received, lost, runs (a restarted worker counts from 0)
    arrivals: deque = field(default_factory=lambda: deque(maxlen=16))  # monotonic times of the last frames


@dataclass
class WorkerSeen:
    status: codec.Status | None = None
    guard_events: int = 0  # over every run of this worker (its status counts from its own start)
    unrecovered: int = 0
    last_guard: tuple[int, int] = (0, 0)
    runs: int = 0
    last_frame: float = 0.0  # monotonic
    status_at: float = 0.0  # monotonic arrival of ``status``
    statuses: int = 0


@dataclass
class ViewerSeen:
    status: codec.DisplayStatus
    at: float  # monotonic arrival of ``status``


def drawn_by(status: codec.DisplayStatus) -> int:
    """The kites a viewer's status says it draws: none once it has stopped (its ``final`` status)."""
    return 0 if status.final else status.kites


class Observer:
    """A Zenoh client on ``endpoint`` that watches frames, status and liveliness; use it in a ``with``."""

    def __init__(self, endpoint: str, decode: bool = True):
        self.endpoint = endpoint
        self.decode = decode
        self.lock = threading.Lock()
        self.kites: dict[str, KiteFrames] = {}
        self.workers: dict[str, WorkerSeen] = {}
        self.viewers: dict[str, ViewerSeen] = {}  # viewer -> its latest status
        # (t, viewer, kites drawn) each time a viewer's count changed, by its status (0 once it stopped)
        self.drawn: deque[tuple[float, str, int]] = deque(maxlen=10_000)
        self.alive: set[str] = set()  # workers with a liveliness token
        self.displays: set[str] = set()  # display clients (browsers) with a liveliness token
        self.events: list[tuple[float, str, str, str]] = []  # (t, "sim" | "display", name, "put" | "delete")
        self.rejected: dict[str, int] = {}  # reason -> count, frames and statuses that failed to decode
        self.non_finite = 0  # non-finite positions in frames (a status with one is rejected: see ``rejected``)
        self.frames = 0
        self._decoders: dict[str, codec.StreamDecoder] = {}  # worker -> its stream's, with ``decode``
        self._session: zenoh.Session | None = None
        self._entities: list = []

    def __enter__(self) -> Observer:
        conf = fabric.config("client", connect=[self.endpoint], connect_timeout_ms=10_000)
        conf.insert_json5("connect/retry", json.dumps(OBSERVER_RETRY))
        self._session = zenoh.open(conf)
        s, alive = self._session, self._session.liveliness()
        self._entities = [
            alive.declare_subscriber(keys.ALIVE_SIMS, self._on_alive_sim, history=True),
            alive.declare_subscriber(keys.ALIVE_DISPLAYS, self._on_alive_display, history=True),
            s.declare_subscriber(keys.STREAMS_ALL, self._on_batch),
            s.declare_subscriber(keys.STATUS_ALL, self._on_status),
            s.declare_subscriber(keys.DISPLAY_STATUS_ALL, self._on_display_status),
        ]
        return self

    def __exit__(self, *_exc) -> None:
        for entity in self._entities:
            entity.undeclare()
        self._entities = []
        if self._session is not None:
            self._session.close()
            self._session = None

    # -- callbacks (zenoh's threads): count, never raise -------------------------------------------

    def _reject(self, reason: str) -> None:
        with self.lock:
            self.rejected[reason] = self.rejected.get(reason, 0) + 1

    def _on_batch(self, sample: zenoh.Sample) -> None:
        """A worker's stream: every kite frame in it counted (and with ``decode``, decoded and checked)."""
        now = time.monotonic()
        try:
            worker = keys.parse_stream(str(sample.key_expr))
            payload = sample.payload.to_bytes()
            if self.decode:
                with self.lock:  # one decoder per worker: its batches decode in order
                    decoder = self._decoders.get(worker)
                    if decoder is None:
                        decoder = self._decoders[worker] = codec.StreamDecoder()
                    batch = decoder.decode(payload, worker)
                head, bad = batch.header, int((~np.isfinite(batch.positions)).sum())
            else:
                head, bad = codec.decode_batch_header(payload), 0
        except (Rejected, keys.BadKey) as e:
            self._reject(f"frame: {getattr(e, 'reason', None) or e}")
            return
        if head.seg:
            return  # a frame counts once, by its segment 0
        with self.lock:
            self.non_finite += bad
            for kite, seq in zip(head.kites, head.seqs, strict=True):
                self.frames += 1
                k = self.kites.get(kite)
                if k is None:
                    k = self.kites[kite] = KiteFrames(worker)
                if not k.seqs.add(seq, new_run=worker != k.worker):
                    continue  # a late one
                k.worker = worker
                k.arrivals.append(now)
            w = self.workers.setdefault(worker, WorkerSeen())
            w.last_frame = now

    def _read(self, sample: zenoh.Sample, what: str, parse, decode) -> tuple | None:
        """(the name in the sample's key, its payload decoded), or None with the reason counted under ``what``."""
        try:
            return parse(str(sample.key_expr)), decode(sample.payload.to_bytes())
        except (Rejected, keys.BadKey) as e:
            self._reject(f"{what}: {getattr(e, 'reason', None) or e}")
            return None

    def _on_status(self, sample: zenoh.Sample) -> None:
        if (read := self._read(sample, "status", keys.parse_status, codec.decode_status)) is None:
            return
        worker, status = read
        with self.lock:
            w = self.workers.setdefault(worker, WorkerSeen())
            guard = (status.guard_events, status.unrecovered)
            if w.status is None or guard[0] < w.last_guard[0] or status.t < w.status.t:
                w.runs += 1  # a new run of this worker: its counts start again
                w.last_guard = (0, 0)
            w.guard_events += guard[0] - w.last_guard[0]
            w.unrecovered += guard[1] - w.last_guard[1]
            w.last_guard = guard
            w.status = status
            w.status_at = time.monotonic()
            w.statuses += 1

    def _on_display_status(self, sample: zenoh.Sample) -> None:
        now = time.monotonic()
        read = self._read(sample, "display status", keys.parse_display_status, codec.decode_display_status)
        if read is None:
            return
        viewer, status = read
        with self.lock:
            seen = self.viewers.get(viewer)
            if seen is None or drawn_by(seen.status) != drawn_by(status):
                self.drawn.append((now, viewer, drawn_by(status)))
            self.viewers[viewer] = ViewerSeen(status, now)

    def _on_alive(self, kind: str, parse, sample: zenoh.Sample, into: set) -> None:
        try:
            name = parse(str(sample.key_expr))
        except keys.BadKey as e:
            self._reject(f"liveliness: {e}")
            return
        put = sample.kind == zenoh.SampleKind.PUT
        with self.lock:
            (into.add if put else into.discard)(name)
            self.events.append((time.monotonic(), kind, name, "put" if put else "delete"))

    def _on_alive_sim(self, sample: zenoh.Sample) -> None:
        self._on_alive("sim", keys.parse_alive_sim, sample, self.alive)

    def _on_alive_display(self, sample: zenoh.Sample) -> None:
        self._on_alive("display", keys.parse_alive_display, sample, self.displays)

    # -- questions -----------------------------------------------------------------------------------

    def kites_of(self, worker: str) -> list[str]:
        with self.lock:
            return sorted(k for k, f in self.kites.items() if f.worker == worker)

    def flying(self, since: float) -> set[str]:
        """The kites with a frame that arrived after ``since`` (monotonic)."""
        with self.lock:
            return {k for k, f in self.kites.items() if f.arrivals and f.arrivals[-1] > since}

    def first_frame_after(self, kite: str, since: float) -> float | None:
        """When the first frame of ``kite`` after ``since`` arrived (within its last 16), or None."""
        with self.lock:
            f = self.kites.get(kite)
            return next((t for t in f.arrivals if t > since), None) if f else None

    def event_after(self, kind: str, name: str, what: str, since: float) -> float | None:
        with self.lock:
            return next((t for t, k, n, w in self.events if t > since and k == kind and n == name and w == what), None)

    def totals(self) -> dict:
        with self.lock:
            received = sum(k.seqs.received for k in self.kites.values())
            lost = sum(k.seqs.lost for k in self.kites.values())
            return {
                "frames_received": received,
                "frames_lost": lost,
                "frames_lost_fraction": lost / max(received + lost, 1),
                "guard_events": sum(w.guard_events for w in self.workers.values()),
                "unrecovered": sum(w.unrecovered for w in self.workers.values()),
                "non_finite": self.non_finite,
                "rejected": dict(self.rejected),
                "kites_seen": len(self.kites),
            }

    def status_of(self, worker: str, since: float = 0.0) -> codec.Status | None:
        """The latest status of ``worker`` if it arrived after ``since`` (monotonic)."""
        with self.lock:
            w = self.workers.get(worker)
            return w.status if w and w.status and w.status_at > since else None

    def viewer_status(self, since: float = 0.0) -> codec.DisplayStatus | None:
        """The newest viewer's status, if it arrived after ``since`` (monotonic) and less than
        ``VIEWER_STALE_S`` ago; None otherwise."""
        with self.lock:
            newest = max(self.viewers.values(), key=lambda v: v.at, default=None)
        if newest is None or newest.at <= since or time.monotonic() - newest.at > VIEWER_STALE_S:
            return None
        return newest.status

    def kites_drawn(self, since: float = 0.0) -> int | None:
        """How many kites the viewer draws now, by its own status (``viewer_status``); None without one."""
        status = self.viewer_status(since)
        return None if status is None else drawn_by(status)

    def drawn_at_most(self, n: int, since: float) -> float | None:
        """When a viewer's status first said it draws at most ``n`` kites after ``since``."""
        with self.lock:
            return next((t for t, _, kites in self.drawn if t > since and kites <= n), None)

    def drawn_at_least(self, n: int, since: float) -> float | None:
        with self.lock:
            return next((t for t, _, kites in self.drawn if t > since and kites >= n), None)

    def epochs(self) -> dict[str, int]:
        """{kite: how many sequences of its frames began}: a restarted worker begins a new one."""
        with self.lock:
            return {k: f.seqs.runs for k, f in self.kites.items()}

    def put_wind(self, velocity, origin: str = "chaos") -> codec.Wind:
        wind = codec.Wind(tuple(float(c) for c in velocity), origin, time.time())
        self._session.put(keys.WIND, codec.encode_wind(wind.velocity, origin=origin, time=wind.time))
        return wind

    def stored_wind(self, timeout: float = 2.0) -> codec.Wind | None:
        for reply in self._session.get(keys.WIND, timeout=timeout):
            if reply.ok is not None:
                try:
                    return codec.decode_wind(reply.ok.payload.to_bytes())
                except Rejected:
                    return None
        return None


# -- what the viewer shows -------------------------------------------------------------------------


def looking_at(position, target) -> tuple[float, float, float, float]:
    """wxyz of a camera at ``position`` looking at ``target`` with z up, in viser's (OpenCV) convention:
    the camera looks along its +z with +y down; the rotation takes camera axes to world axes."""
    import viser.transforms as tf

    forward = np.asarray(target, float) - np.asarray(position, float)
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, (0.0, 0.0, 1.0))
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    return tuple(float(c) for c in tf.SO3.from_matrix(np.stack([right, down, forward], axis=1)).wxyz)


class ViewerWatch:
    """A headless viser client on ``url`` counting the viewer's mesh updates; use it in a ``with``.

    ``last_vertices``: when the last mesh vertex update arrived (the kites moving, as a browser
    gets them); ``vertex_updates``: how many; ``connects``: how many times it (re)connected.
    How many kites the viewer draws is its own status's to say (``Observer.kites_drawn``).
    """

    def __init__(self, url: str):
        self.url = url.replace("http://", "ws://")
        self.last_vertices = 0.0
        self.vertex_updates = 0
        self.connects = 0
        self.bytes = 0
        self.error: str | None = None
        self._stop = threading.Event()
        self._connected = threading.Event()
        self._thread = threading.Thread(target=self._run, name="kites-viewer-watch", daemon=True)

    def __enter__(self) -> ViewerWatch:
        self._thread.start()
        if not self._connected.wait(30.0):
            self.__exit__()
            raise TimeoutError(f"could not connect to the viewer at {self.url}: {self.error}")
        return self

    def __exit__(self, *_exc) -> None:
        self._stop.set()
        self._thread.join(10.0)

    def _run(self) -> None:
        from viewer import viser_seam
        from viewer.scene import CAMERA_FOV, CAMERA_LOOK_AT, CAMERA_POSITION

        camera = viser_seam.ClientCamera(
            wxyz=looking_at(CAMERA_POSITION, CAMERA_LOOK_AT), position=tuple(CAMERA_POSITION),
            look_at=tuple(CAMERA_LOOK_AT), fov=float(CAMERA_FOV), width=1280, height=800, far=200.0,
        )  # fmt: skip
        reader = viser_seam.WindowReader()
        while not self._stop.is_set():
            try:
                for data in viser_seam.windows(self.url, camera, self._connect, self._stop, open_timeout=5):
                    self.bytes += len(data)
                    self._read(data, reader)
            except viser_seam.LOST as e:
                self.error = f"{type(e).__name__}: {e}"
                self._stop.wait(0.1)

    def _connect(self) -> None:
        self.connects += 1
        self._connected.set()

    def _read(self, data: bytes, reader) -> None:
        try:
            window = reader.read(data)
        except Exception as e:  # noqa: BLE001 (a message we cannot read is noted, never fatal)
            self.error = f"undecodable message: {e}"
            return
        if moved := window.vertex_updates():
            self.last_vertices = time.monotonic()
            self.vertex_updates += moved
