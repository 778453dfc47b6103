"""`kites bench display`: the most kites the display chain (router, viewer, one client) carries at 60 fps.

The physics is left out: frames of N kites come from a replayed source (``bench.standin
--kites N``: a second of flight of six kites, looped and placed across the CAVE, encoded live
into each worker's stream, ``kites/sim/<worker>/stream``, as a worker encodes them) pinned alone
to core 0 (``taskset``), with this process. A `kites router`, `kites viewer` and one emulated
page (``bench.e2e.Client``: viser's handshake, a camera that sees every kite, every message
decoded) share core 1: the chain a display host runs.

Over the window (after a warm-up) one try measures:

- ``viewer_fps``: the viewer's scene updates a second (its display status' ``draw_hz``);
- ``client_fps``: messages carrying kite vertices the client received a second;
- ``frames_drawn_fraction``: of the kite frames the source sent, the fraction the viewer
  received and decoded, by the sequence numbers (its status' ``reception``: ``1 - lost /
  expected`` over the window's statuses): every frame it received is in the meshes it draws
  next, so this is the chain's loss;
- ``source_fps``: the frames a second each kite was sent at (the source's ``--report`` lines):
  a try counts only if the source kept its 60 (at least ``MIN_FRACTION`` of it);
- ``router_cpu``, ``viewer_cpu``, ``client_cpu``: each process's CPU time over the window, of one
  core (the three share core 1).

N passes when the viewer draws at least ``MIN_VIEWER_FPS`` times a second, the client receives
at least ``MIN_FRACTION`` of the updates the viewer drew (``client_fps / viewer_fps``),
``frames_drawn_fraction`` is at least ``MIN_FRACTION``, the viewer shows all N kites and the
source kept its rate. A search (``bench.search.largest_passing``,
up from ``--range LO`` or down from it) finds the largest N that passes, to within ``--step``.

    kites bench display [--quick] [--json PATH] [--range LO HI] [--step N] [--seconds S]
"""

from __future__ import annotations

import argparse
import math
import os
import re
import sys
import tempfile
import time
from pathlib import Path

import zenoh

import fabric
from bench import release, search
from bench.e2e import Client
from bench.release import fmt
from bench.viewer import _spawn, _stop, _wait_line, cpu_seconds
from kite import codec, keys

FPS = 60.0
MIN_VIEWER_FPS = 55.0  # scene updates a second, at least
MIN_FRACTION = 0.99  # of the frames sent that the viewer decodes, and of the viewer's updates that reach the client
KITES_PER_WORKER = 100  # the source's kites are split among stand-in workers of at most this many
SOURCE_CORE, DISPLAY_CORE = 0, 1
VIEWER = "bench-display"
# The client's view: 30 m from the stand-in's disc of heads (1.3 m across, tails up to 10 m out),
# every kite in it. The source culls nothing, so the view only has to be one a person might have.
CAMERA, LOOK_AT = (0.0, -25.0, 15.0), (0.0, 0.0, 1.0)
SENT = re.compile(r"standin: at ([0-9.]+) sent (\d+) kite frames")


FULL = search.Plan(lo=200, hi=2000, step=50, warmup_s=5.0, seconds=10.0)
QUICK = search.Plan(lo=200, hi=1000, step=100, warmup_s=3.0, seconds=5.0)
SMOKE = search.Plan(lo=8, hi=8, step=1, warmup_s=2.0, seconds=2.0)


def pinned(core: int, argv: list[str]) -> list[str]:
    return ["taskset", "-c", str(core), *argv]


def _sent(path: Path) -> list[tuple[float, int]]:
    """The source's (unix s, kite frames sent) lines so far."""
    return [(float(t), int(n)) for t, n in SENT.findall(path.read_text())]


class DisplayStatuses:
    """The viewer's display statuses (kites/display/<viewer>/status) as they come."""

    def __init__(self, session: zenoh.Session):
        self.seen: list[codec.DisplayStatus] = []
        self.rejections = codec.Rejections()
        self._subscriber = session.declare_subscriber(keys.display_status(VIEWER), self._on_status)

    def _on_status(self, sample: zenoh.Sample) -> None:
        try:
            self.seen.append(codec.decode_display_status(sample.payload.to_bytes()))
        except codec.Rejected as e:  # counted and logged once (a viewer's own status should never be)
            self.rejections.add(str(sample.key_expr), e)

    def since(self, t: float) -> list[codec.DisplayStatus]:
        return [s for s in self.seen if s.t_send >= t]


def _rate(points: list[tuple[float, float]]) -> float | None:
    """(last - first) count over (last - first) time of ``points`` (time, count)."""
    if len(points) < 2 or points[-1][0] <= points[0][0]:
        return None
    return (points[-1][1] - points[0][1]) / (points[-1][0] - points[0][0])


def try_kites(kites: int, plan: search.Plan, folder: Path, progress) -> dict:
    """One try: the source with ``kites`` kites on core 0, router, viewer and client on core 1."""
    task = progress.add_task(f"{kites} kites: starting the chain", total=None)
    python = sys.executable
    port, endpoint = fabric.free_port(), f"tcp/127.0.0.1:{fabric.free_port()}"
    out = {name: folder / f"{name}-{kites}.out" for name in ("router", "standin", "viewer")}
    procs = []
    try:
        router = _spawn(pinned(DISPLAY_CORE, [python, "-m", "piece.cli", "router", "--listen", endpoint, "--state",
                                              str(folder / f"state-{kites}.msgpack")]), out["router"])  # fmt: skip
        procs.append(router)
        _wait_line(out["router"], "listening on", router, 30)
        workers = max(1, math.ceil(kites / KITES_PER_WORKER))
        standin = _spawn(pinned(SOURCE_CORE, [python, "-m", "bench.standin", "--connect", endpoint, "--kites",
                                              str(kites), "--workers", str(workers), "--fps", str(FPS), "--report"]),
                         out["standin"])  # fmt: skip
        procs.append(standin)
        _wait_line(out["standin"], "kites of", standin, 120)
        viewer = _spawn(pinned(DISPLAY_CORE, [python, "-m", "piece.cli", "viewer", "--connect", endpoint, "--port",
                                              str(port), "--host", "127.0.0.1", "--viewer-id", VIEWER]),
                        out["viewer"])  # fmt: skip
        procs.append(viewer)
        _wait_line(out["viewer"], r"viewer: (http://\S+)", viewer, 60)
        with fabric.open_session("client", connect=[endpoint]) as session, \
                Client(f"http://127.0.0.1:{port}", CAMERA, LOOK_AT) as client:  # fmt: skip
            os.sched_setaffinity(client._process.pid, {DISPLAY_CORE})
            statuses = DisplayStatuses(session)
            what = f"{kites} kites: {plan.warmup_s:g} s warm-up, {plan.seconds:g} s measured"
            progress.update(task, description=what, total=plan.warmup_s + plan.seconds)
            time.sleep(plan.warmup_s)
            progress.update(task, completed=plan.warmup_s)
            t0, mono0 = time.time(), time.monotonic()
            pids = {"router": router.pid, "viewer": viewer.pid, "client": client._process.pid}
            cpu0 = {name: cpu_seconds(pid) for name, pid in pids.items()}
            counts0 = client.counts()
            while (elapsed := time.monotonic() - mono0) < plan.seconds:
                time.sleep(min(0.1, plan.seconds - elapsed))
                progress.update(task, completed=plan.warmup_s + elapsed)
            wall = time.monotonic() - mono0
            cpu1 = {name: cpu_seconds(pid) for name, pid in pids.items()}
            counts1, t1 = client.counts(), time.time()
            time.sleep(0.6)  # the status and the source's line that close the window
            window = [s for s in statuses.since(t0) if s.t_send <= t1 + 0.6]
            sent = [p for p in _sent(out["standin"]) if t0 <= p[0] <= t1 + 0.6]
    finally:
        _stop(list(reversed(procs)))
        progress.remove_task(task)
    drawn = [s.draw_hz for s in window]
    expected = sum(s.reception.expected for s in window)
    fraction = 1 - sum(s.reception.lost for s in window) / expected if expected else 0.0
    sent_rate = _rate(sent)
    viewer_fps = sum(drawn) / len(drawn) if drawn else 0.0
    client_fps = (counts1[1] - counts0[1]) / wall
    row = {
        "kites": kites,
        "viewer_fps": viewer_fps,
        "client_fps": client_fps,
        "frames_drawn_fraction": fraction,
        "router_cpu": (cpu1["router"] - cpu0["router"]) / wall,
        "viewer_cpu": (cpu1["viewer"] - cpu0["viewer"]) / wall,
        "client_cpu": (cpu1["client"] - cpu0["client"]) / wall,
        "source_fps": sent_rate / kites if sent_rate else 0.0,
        "viewer_frames_per_s": _rate([(s.t_send, s.frames_received) for s in window]),
        "client_bytes_per_s": (counts1[2] - counts0[2]) / wall,
        "kites_drawn": window[-1].kites if window else 0,
        "statuses": len(window),
    }
    row["passed"] = bool(viewer_fps >= MIN_VIEWER_FPS and client_fps >= MIN_FRACTION * viewer_fps
                         and fraction >= MIN_FRACTION and row["kites_drawn"] == kites
                         and row["source_fps"] >= MIN_FRACTION * FPS)  # fmt: skip
    return row


def measure(plan: search.Plan, progress) -> dict:
    if len(os.sched_getaffinity(0)) < 2:
        raise RuntimeError("kites bench display needs two cores: the source on one, the display chain on the other")
    os.sched_setaffinity(0, {SOURCE_CORE})  # this process beside the source, off the display's core
    rows = []
    with tempfile.TemporaryDirectory(prefix="kites-bench-display-") as tmp:

        def passes(n: int) -> bool:
            rows.append(try_kites(n, plan, Path(tmp), progress))
            return rows[-1]["passed"]

        best, tried = search.largest_passing(plan.lo, plan.hi, plan.step, passes)
    return {
        "rows": sorted(rows, key=lambda r: r["kites"]),
        "max_kites": best,
        "tried": tried,
        "criteria": {
            "min_viewer_fps": MIN_VIEWER_FPS,
            "min_client_fraction_of_viewer_fps": MIN_FRACTION,
            "min_frames_drawn_fraction": MIN_FRACTION,
            "source_core": SOURCE_CORE,
            "display_core": DISPLAY_CORE,
            "fps": FPS,
        },  # fmt: skip
        "plan": {"lo": plan.lo, "hi": plan.hi, "step": plan.step, "warmup_s": plan.warmup_s, "seconds": plan.seconds},
    }


def print_tables(result: dict) -> None:
    t = release.table("the display chain on one core: router, viewer, one client; the source on the other",
                      "kites", "source fps", "viewer fps", "client fps", "frames drawn", "router CPU", "viewer CPU",
                      "client CPU", "to the client", "passed")  # fmt: skip
    for r in result["rows"]:
        t.add_row(str(r["kites"]), fmt(r["source_fps"]), fmt(r["viewer_fps"]), fmt(r["client_fps"]),
                  fmt(r["frames_drawn_fraction"]),
                  f"{r['router_cpu']:.1%}", f"{r['viewer_cpu']:.1%}", f"{r['client_cpu']:.1%}",
                  f"{r['client_bytes_per_s'] / 1e6:.1f} MB/s",
                  fmt(r["passed"]))  # fmt: skip
    release.console.print(t)
    release.console.print(f"largest number of kites the display chain carries (>= {MIN_VIEWER_FPS:g} draws/s, "
                          f">= {MIN_FRACTION:.0%} of frames): {result['max_kites']}")  # fmt: skip


def add_arguments(parser: argparse.ArgumentParser) -> None:
    search.add_arguments(parser, QUICK)


def run(args: argparse.Namespace) -> int:
    plan = search.plan_of(args, "kites bench display", FULL, QUICK, SMOKE)
    if plan is None:
        return 2
    if len(os.sched_getaffinity(0)) < 2:
        print("kites bench display: needs two cores (the source on one, the display chain on the other)",
              file=sys.stderr)  # fmt: skip
        return 2
    zenoh.init_log_from_env_or("error")
    note = f"; the source on core {SOURCE_CORE}, router, viewer and client on core {DISPLAY_CORE}"
    release.run_benchmark(args, release.full_kite(), lambda progress: measure(plan, progress), print_tables, note)
    return 0
