"""`kites bench skip`: the bytes a worker sends when a display sees all its kites, and when it sees half.

A `kites router` and one `kites sim` worker on loopback fly ``kites`` kites in two groups
40 m apart along y (heads 1 m apart, tails along +x, in a light breeze, so none is at rest).
This process is a display client as a viewer is one for each browser: it holds the
liveliness token ``kites/alive/display/<client>`` and puts its camera on
``kites/display/<client>/camera``, and it subscribes to every frame, adding up the payload
sizes (zenoh's own framing, a few tens of bytes a message, not counted) of every worker's stream.

- **all visible**: the camera stands 70 m back along -x and sees both groups;
- **half visible**: the camera stands between the groups and looks at one; the other is
  behind it.

For each, once the worker's status says the camera counts and how many kites it does not
see, the frames and bytes are counted over ``seconds``. ``frames_reduction = 1 - half / all``
of the kite frames: with half the kites at ``unseen_fps`` (4) instead of 60 it is about
0.5 * (1 - 4 / 60) = 0.47; its floor is 0.4. ``reduction`` is the same of the bytes, and is
smaller on the stream: a kite's frame is coded against its frame before, so a kite sent 4
times a second has 15 frames' motion to code in each (measured: about 5 bits a coordinate
against 1 to 2 at 60 fps), and a batch's header is shared by fewer kites. The floor of 0.4 on
bytes held for standalone frames (dpcm8, 0.9 kB each); the stream carries a seen kite in
about a tenth of that, and skipping takes about 28 % off it.

    kites bench skip [--quick] [--json PATH]
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import zenoh

import fabric
from bench import release
from bench.network import START_TIMEOUT, Processes, Statuses
from bench.release import fmt
from kite import codec, keys
from sim.view import look_at_wxyz

FPS = 60.0
WORKER = "skip"
CLIENT = "bench-skip-0"
GAP = 40.0  # m between the groups' nearest heads, along y
FLOOR_REDUCTION = 0.4
CAMERAS = {  # (position, target) m, vertical fov 1 rad, 16:9
    "all": ((-70.0, 0.0, 8.0), (4.0, 0.0, 2.0)),
    "half": ((4.0, 5.0, 3.0), (4.0, GAP, 2.0)),
}


@dataclass(frozen=True)
class Plan:
    kites: int  # even: half in each group
    warmup_s: float  # after the status says the camera counts
    seconds: float  # counted


FULL = Plan(kites=40, warmup_s=1.0, seconds=10.0)
QUICK = Plan(kites=20, warmup_s=1.0, seconds=4.0)
SMOKE = Plan(kites=4, warmup_s=0.5, seconds=1.5)


def scene_text(kites: int) -> str:
    """Two groups of ``kites // 2``, heads from y = +GAP/2 up and from -GAP/2 down, 1 m apart."""
    half = kites // 2
    heads = [GAP / 2 + i for i in range(half)] + [-GAP / 2 - i for i in range(kites - half)]
    body = "".join(f'[[kites]]\nname = "skip-{i}"\nhead = [0.0, {y}, 2.5]\n\n' for i, y in enumerate(heads))
    return f'[scene]\nname = "skip"\nfps = {FPS}\n\n[wind]\nvelocity = [0.0, 1.5, 0.0]\n\n{body}'


class ByteTap:
    """Adds up the kite frames and payload bytes that arrive on the streams (Zenoh's callback thread)."""

    def __init__(self):
        self.frames = 0
        self.bytes = 0
        self._lock = threading.Lock()

    def __call__(self, sample: zenoh.Sample) -> None:
        head = codec.decode_batch_header(sample.payload.to_bytes())
        with self._lock:
            self.frames += len(head.kites) if head.seg == 0 else 0
            self.bytes += head.nbytes

    def read(self) -> tuple[int, int]:
        with self._lock:
            return self.frames, self.bytes


def camera_payload(view: str) -> bytes:
    position, target = CAMERAS[view]
    return codec.encode_camera(position, look_at_wxyz(position, target), 1.0, target, time=time.time(),
                               aspect=16 / 9)  # fmt: skip


def count(view: str, plan: Plan, session, tap: ByteTap, statuses: Statuses, progress) -> dict:
    """Show the worker camera ``view``; the frames and bytes per second that follow."""
    unseen = 0 if view == "all" else plan.kites // 2
    session.put(keys.camera(CLIENT), camera_payload(view))
    status = statuses.wait(WORKER, lambda s: s.cameras == (CLIENT,) and s.kites_unseen == unseen, 10.0)
    if status is None:
        raise RuntimeError(f"the worker did not take the {view!r} camera: last status {statuses.last(WORKER)}")
    time.sleep(plan.warmup_s)
    task = progress.add_task(f"{view} visible: {plan.seconds:g} s", total=plan.seconds)
    frames0, bytes0 = tap.read()
    t0 = time.monotonic()
    while (elapsed := time.monotonic() - t0) < plan.seconds:
        time.sleep(min(0.1, plan.seconds - elapsed))
        progress.update(task, completed=elapsed)
    frames1, bytes1 = tap.read()
    wall = time.monotonic() - t0
    progress.update(task, completed=plan.seconds)
    last = statuses.last(WORKER)
    return {
        "bytes_per_s": (bytes1 - bytes0) / wall,
        "frames_per_s": (frames1 - frames0) / wall,
        "kites_unseen": last.kites_unseen,
        "realtime_factor": last.realtime_factor,
    }


def measure(plan: Plan, progress) -> dict:
    with tempfile.TemporaryDirectory(prefix="kites-bench-skip-") as tmp, Processes(Path(tmp)) as procs:
        scene = Path(tmp) / "skip.toml"
        scene.write_text(scene_text(plan.kites))
        endpoint = procs.router()
        with fabric.open_session("client", connect=[endpoint]) as session:
            tap = ByteTap()
            frames = session.declare_subscriber(keys.STREAMS_ALL, tap)
            token = session.liveliness().declare_token(keys.alive_display(CLIENT))
            try:
                statuses = Statuses(session)
                procs.start_worker(WORKER, endpoint, scene)
                procs.ready(WORKER)
                first = statuses.wait(WORKER, timeout=START_TIMEOUT)
                if first is None:
                    raise RuntimeError(f"{WORKER} is ready but sends no status")
                rows = {view: count(view, plan, session, tap, statuses, progress) for view in CAMERAS}
            finally:
                token.undeclare()
                frames.undeclare()  # before the session closes: a callback left declared hangs the exit
    all_, half = rows["all"]["bytes_per_s"], rows["half"]["bytes_per_s"]
    reduction = 1 - half / all_ if all_ > 0 else float("nan")
    frames_all, frames_half = rows["all"]["frames_per_s"], rows["half"]["frames_per_s"]
    frames_reduction = 1 - frames_half / frames_all if frames_all > 0 else float("nan")
    return {
        "bytes_per_s_all_visible": all_,
        "bytes_per_s_half_visible": half,
        "reduction": reduction,
        "frames_reduction": frames_reduction,
        "kites": plan.kites,
        "seconds": plan.seconds,
        "frame_rates": dataclasses.asdict(first.frame_rates),
        "views": rows,
        "floors": {
            "reduction_ge_0_4": reduction >= FLOOR_REDUCTION,
            "frames_reduction_ge_0_4": frames_reduction >= FLOOR_REDUCTION,
        },  # fmt: skip
    }


def print_tables(result: dict) -> None:
    rates = result["frame_rates"]
    t = release.table(f"one worker, {result['kites']} kites, frames at {fmt(rates['full'])} fps seen and "
                      f"{fmt(rates['unseen'])} fps unseen", "camera sees", "kites unseen", "frames/s", "bytes/s",
                      "realtime factor")  # fmt: skip
    for view, row in result["views"].items():
        t.add_row(view, str(row["kites_unseen"]), fmt(row["frames_per_s"]), fmt(row["bytes_per_s"]),
                  fmt(row["realtime_factor"]))  # fmt: skip
    release.console.print(t)
    floors = result["floors"]
    release.console.print(
        f"frames {fmt(100 * result['frames_reduction'])} % fewer (floor {FLOOR_REDUCTION * 100:g} %: "
        f"{'met' if floors['frames_reduction_ge_0_4'] else 'NOT met'}); bytes {fmt(100 * result['reduction'])} % "
        f"fewer (floor {FLOOR_REDUCTION * 100:g} %, set for standalone frames: "
        f"{'met' if floors['reduction_ge_0_4'] else 'not met on the stream, see bench/skip.py'})"
    )


def add_arguments(parser: argparse.ArgumentParser) -> None:
    release.add_common_arguments(parser, f"{QUICK.kites} kites, {QUICK.seconds:g} s a camera (under a minute)")


def run(args: argparse.Namespace) -> int:
    def note(plan: Plan) -> str:
        return f"; {plan.kites} kites, one worker, {plan.seconds:g} s per camera"

    return release.run_planned(args, (SMOKE, QUICK, FULL), measure, print_tables, note)
