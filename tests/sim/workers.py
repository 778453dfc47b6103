"""`kites sim` workers for tests: as real processes (start one, wait until it flies, watch what it
sends), and as a ``Worker`` that never opens a session, for tests of its pieces (``idle_worker``).

Every wait is bounded. A worker's stdout and stderr go to files in the test's tmp_path, and
its ``ready`` line is what ``start_worker`` waits for (printed once it flies: kernels
compiled or loaded, stored wind fetched, liveliness token declared).
"""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path
from typing import NamedTuple

import zenoh

from kite import codec, keys
from kite.scene import parse_scene
from tests import rig

WORKER_COMMAND = (sys.executable, "-m", "piece.cli", "sim")
DEFAULT_SCENE = rig.ROOT / "scenes" / "default.toml"
READY = ": ready, flying "
START_TIMEOUT = 90.0  # s: the first run on a fresh machine compiles the numba kernels (10 to 15 s)

# Two small kites of two specs: two flocks, quick to build.
TWO_FLOCKS = """[kite]
rows = 2
cols = 3

[[kites]]
name = "a"
head = [0.0, 0.0, 3.0]

[[kites]]
name = "b"
head = [0.0, 2.0, 3.0]
rows = 3
"""

CALM = """[scene]
name = "calm"
dt = 0.0005

[wind]
velocity = [0.0, 0.0, 0.0]

[kite]  # every point pinned: at rest until its head is moved
rows = 2
cols = 3
pinned = [[0, 0], [0, 1], [0, 2], [1, 0], [1, 1], [1, 2]]

[[kites]]
name = "calm-1"
head = [0.0, 60.0, 2.5]
"""


def idle_worker(scene: str = TWO_FLOCKS, **options):
    """A ``sim.worker.Worker`` on the scene file text ``scene`` that never opens a session: its pieces, by hand."""
    from sim.worker import Worker  # here: the process tests need not import the physics

    return Worker(parse_scene(scene, "idle.toml"), "w1", **options)


class WorkerProcess(NamedTuple):
    proc: subprocess.Popen
    name: str
    out: Path
    err: Path

    def output(self) -> str:
        return f"stdout:\n{self.out.read_text()}\nstderr:\n{self.err.read_text()}"


def start_worker(
    tmp_path: Path,
    endpoint: str,
    name: str,
    scene: Path = DEFAULT_SCENE,
    *args: str,
    wait: bool = True,
    timeout: float = START_TIMEOUT,
) -> WorkerProcess:
    """Start `kites sim` as worker ``name`` on ``endpoint``; with ``wait``, return once it printed its ready line."""
    out, err = tmp_path / f"worker-{name}.out", tmp_path / f"worker-{name}.err"
    with open(out, "wb") as stdout, open(err, "wb") as stderr:
        proc = subprocess.Popen(
            [*WORKER_COMMAND, "--connect", endpoint, "--scene", str(scene), "--name", name, *args],
            cwd=rig.ROOT,
            stdin=subprocess.DEVNULL,
            stdout=stdout,
            stderr=stderr,
        )
    worker = WorkerProcess(proc, name, out, err)
    if wait:
        try:
            wait_ready(worker, timeout)
        except BaseException:
            rig.stop(proc)
            raise
    return worker


def wait_ready(worker: WorkerProcess, timeout: float = START_TIMEOUT) -> None:
    deadline = time.monotonic() + timeout
    while READY not in worker.out.read_text():
        if worker.proc.poll() is not None:
            raise RuntimeError(f"kites sim {worker.name} exited with {worker.proc.returncode}\n{worker.output()}")
        if time.monotonic() > deadline:
            raise TimeoutError(f"kites sim {worker.name} not ready within {timeout} s\n{worker.output()}")
        time.sleep(0.05)


class Watch:
    """A client session on one worker's frames and status, decoded with kite.codec; use it in a ``with``."""

    def __init__(self, endpoint: str, worker: str):
        self.worker = worker
        self.session = rig.client(endpoint)
        ring = zenoh.handlers.RingChannel
        self._frames = self.session.declare_subscriber(keys.frames_of(worker), ring(4096))
        self._status = self.session.declare_subscriber(keys.status(worker), ring(256))
        self.frames: dict[str, list[codec.Frame]] = {}  # per kite, the last ones, in arrival order
        self.status: codec.Status | None = None

    def __enter__(self) -> Watch:
        return self

    def __exit__(self, *_exc) -> None:
        self.session.close()

    def poll(self) -> None:
        while (sample := self._frames.try_recv()) is not None:
            frame = codec.decode_frame(sample.payload.to_bytes())
            kept = self.frames.setdefault(frame.kite, [])
            kept.append(frame)
            del kept[:-600]
        while (sample := self._status.try_recv()) is not None:
            self.status = codec.decode_status(sample.payload.to_bytes())

    def last(self, kite: str) -> codec.Frame | None:
        kept = self.frames.get(kite)
        return kept[-1] if kept else None

    def wait_status(self, predicate=lambda s: True, timeout: float = 5.0) -> codec.Status:
        """The first status (from now on) for which ``predicate`` holds."""
        self.poll()
        self.status = None

        def check():
            self.poll()
            return self.status if self.status is not None and predicate(self.status) else None

        try:
            return rig.wait_until(check, timeout)
        except TimeoutError:
            raise TimeoutError(f"no status of {self.worker} matched within {timeout} s; last: {self.status}") from None

    def wait_frame(self, kite: str, predicate=lambda f: True, timeout: float = 5.0) -> codec.Frame:
        """The first frame of ``kite`` (from now on) for which ``predicate`` holds."""
        self.poll()
        self.frames.pop(kite, None)

        def check():
            self.poll()
            return next((f for f in self.frames.get(kite, ()) if predicate(f)), None)

        try:
            return rig.wait_until(check, timeout)
        except TimeoutError:
            raise TimeoutError(f"no frame of {self.worker}/{kite} matched within {timeout} s") from None


def receive(handler, timeout: float = 5.0):
    """The next item of a Zenoh channel (a subscriber, a get's replies), waiting at most ``timeout`` s."""
    deadline = time.monotonic() + timeout
    while (item := handler.try_recv()) is None:
        if time.monotonic() > deadline:
            raise TimeoutError(f"nothing arrived within {timeout} s")
        time.sleep(0.001)
    return item
