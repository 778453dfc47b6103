"""`kites bench e2e`: the most kites the whole piece keeps at real time and 60 fps on this machine.

Each try runs `kites up --kites N --workers 2` as a user would (the router, two workers and
the viewer as its supervised children), plus one client on the viewer's page, and watches:

- **the workers**: their statuses on ``kites/sim/*/status``, read through a session of this
  process on the router: ``realtime_factor`` (sim s per wall s) over the window, the lower
  of the two workers' means, and the frames they sent per kite and second;
- **the viewer**: what the client receives: the viser message windows that carry new kite
  vertices (``SceneNodeUpdateMessage`` with ``vertices``), per second. That is the rate the
  kites move on the client's screen, whatever the screen's own frame rate.

N passes when both workers average at least ``MIN_REALTIME`` of real time, neither says
``behind`` for more than one status, the client gets at least ``MIN_FPS`` vertex updates a
second, and the viewer saw all N kites (`kites up --json`). A bisection between ``--range
LO HI`` finds the largest N that passes, to within ``--step``.

**The client is emulated, not a browser.** Headless chromium draws WebGL with SwiftShader on
the CPU: about 2 frames/s for 100 kites (README, "End to end"), taking a core of the two this machine
has. A browser on a visitor's machine draws on its own GPU, so counting chromium's
software rendering would measure SwiftShader, not the piece. The emulated client is a
separate process that speaks viser's websocket protocol the way the page does (the
``viser-v<version>`` subprotocol, a ``ViewerCameraMessage`` for a 1280 x 720 canvas,
then reading and decoding every message window), so the viewer serves it exactly as a
page, publishes its camera on ``kites/display/<client>/camera``, and the workers cull
against that camera. It looks from far enough back to see every kite (the worst case for
the network: nothing is skipped); the status says how many kites it did not see (0). The
viewer's own first view sees them all too (`kites up` lays the copies in a row receding from
the CAVE; measured at 100 kites: 0 unseen).
``--browser`` puts headless chromium on the page instead, in the viewer's first view.

    kites bench e2e [--quick] [--json PATH] [--range LO HI] [--step N] [--seconds S] [--browser]
"""

from __future__ import annotations

import argparse
import json
import math
import signal
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np
import zenoh

import fabric
from bench import release, search
from bench.network import Statuses, _kites
from bench.release import fmt
from bench.viewer import Browser, Probe
from kite import codec
from kite.scene import load_scene
from piece import up
from sim.main import kites_of, replicate
from sim.view import look_at_wxyz

FPS = 60.0
WORKERS = 2
MIN_REALTIME = 0.97  # the workers' sim seconds per wall second, at least
# Vertex updates the client receives per second, at least (issue 17's floor). Not 60: viser
# paces its message windows by waiting one window (1/60 s) after each send that finds nothing
# newer, so the windows drift against the viewer's 60 Hz ticks and now and then carry two ticks
# at once. Measured here: a bare viser server updating a mesh at 60 Hz reached a client at 54 to
# 56 windows/s, and at 60.0 when it called ``server.flush()`` after each update.
MIN_FPS = 50.0
CANVAS = (1280, 720)  # px, the client's
CAMERA_FOV = 1.0  # rad, vertical
READY_TIMEOUT = 180.0  # s: kites up starts its children one after another; a first start compiles kernels


FULL = search.Plan(lo=50, hi=1000, step=25, warmup_s=5.0, seconds=10.0)
QUICK = search.Plan(lo=40, hi=200, step=40, warmup_s=3.0, seconds=4.0)
SMOKE = search.Plan(lo=4, hi=4, step=1, warmup_s=1.0, seconds=2.0)


# -- the client ----------------------------------------------------------------------------------


def kite_heads(kites: int) -> np.ndarray:
    """(N, 3) the heads `kites up --kites N --workers 2` flies (piece.up's plan, sim.main's copies), m."""
    scene = load_scene(up.DEFAULT_SCENE)
    heads = []
    for name, site, copies in up.plan_workers(scene, kites, WORKERS):
        heads += [k.head for k in replicate(kites_of(scene, site), copies, prefix=name).kites]
    return np.array(heads, float)


def camera_seeing_all(kites: int) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """(position, look_at) of a camera that sees every kite of the layout with room to spare.

    The kites lie along y (copies 1 m apart), their tails up to 9.1 m from their heads: the
    camera stands back along -x far enough that the whole row and the tails fit its width."""
    heads = kite_heads(kites)
    low, high = heads.min(axis=0) - 10.0, heads.max(axis=0) + 10.0  # the tails' reach, m
    centre = (low + high) / 2
    half_width = max(high[1] - low[1], high[2] - low[2]) / 2
    tan_half = math.tan(CAMERA_FOV / 2) * min(CANVAS[0] / CANVAS[1], 1.0)
    distance = half_width / tan_half + (high[0] - low[0])
    position = (float(centre[0] - distance), float(centre[1]), float(centre[2] + 2.0))
    return position, tuple(float(c) for c in centre)


def _client(url: str, position, look_at, counts, connected, stop) -> None:
    """The emulated page's process: viser's handshake and camera, then count the windows with kite vertices."""
    from viewer import viser_seam

    camera = viser_seam.ClientCamera(wxyz=look_at_wxyz(position, look_at), position=position, look_at=look_at,
                                     fov=CAMERA_FOV, width=CANVAS[0], height=CANVAS[1])  # fmt: skip
    reader = viser_seam.WindowReader()
    for data in viser_seam.windows(url, camera, connected.set, stop):
        moved = reader.read(data).vertex_updates() > 0
        with counts.get_lock():
            counts[0] += 1
            counts[1] += moved
            counts[2] += len(data)


class Client(Probe):
    """The emulated page in its own process (bench.viewer's probe, which only counts bytes, with a
    chosen camera and decoding); ``counts()`` is (windows, windows with kite vertices, bytes)."""

    def __init__(self, url: str, position, look_at):
        import multiprocessing

        context = multiprocessing.get_context("spawn")
        self.url = url.replace("http://", "ws://")
        self._counts = context.Array("d", 3)
        self._connected, self._stop = context.Event(), context.Event()
        args = (self.url, position, look_at, self._counts, self._connected, self._stop)
        self._process = context.Process(target=_client, args=args, daemon=True)

    def counts(self) -> tuple[float, float, float]:
        with self._counts.get_lock():
            return tuple(self._counts)

    @property
    def bytes(self) -> float:
        return self.counts()[2]


class Page(Browser):
    """``--browser``: headless chromium on the viewer's page (bench.viewer's), its own camera (the viewer's
    first view); ``counts()`` as ``Client``'s, from the websocket frames the page receives."""

    def __init__(self, url: str, *_camera):
        from viewer import viser_seam

        super().__init__(url)
        self._reader = viser_seam.WindowReader()
        self._moved = 0

    def _count(self, payload) -> None:
        super()._count(payload)
        if isinstance(payload, bytes) and self._reader.read(payload).vertex_updates() > 0:
            self._moved += 1

    def counts(self) -> tuple[float, float, float]:
        return float(self.messages), float(self._moved), float(self.bytes)


# -- one try ----------------------------------------------------------------------------------------


def _wait_for(path: Path, text: str, proc: subprocess.Popen, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while text not in path.read_text():
        if proc.poll() is not None:
            raise RuntimeError(f"kites up exited with {proc.returncode}:\n{path.read_text()[-3000:]}")
        if time.monotonic() > deadline:
            raise TimeoutError(f"kites up: no {text!r} within {timeout:g} s:\n{path.read_text()[-3000:]}")
        time.sleep(0.1)


def try_kites(kites: int, plan: search.Plan, folder: Path, progress, browser: bool = False) -> dict:
    """Run the piece with ``kites`` kites and one client (``browser``: chromium); what the workers and it did."""
    task = progress.add_task(f"{kites} kites: starting kites up", total=None)
    port, endpoint = fabric.free_port(), f"tcp/127.0.0.1:{fabric.free_port()}"
    out, report = folder / f"up-{kites}.out", folder / f"up-{kites}.json"
    argv = [*_kites("up"), "--kites", str(kites), "--workers", str(WORKERS), "--port", str(port), "--listen", endpoint,
            "--state-dir", str(folder / f"state-{kites}"), "--exit-after", "3600", "--json", str(report)]  # fmt: skip
    with open(out, "w") as sink:
        proc = subprocess.Popen(argv, stdout=sink, stderr=subprocess.STDOUT, start_new_session=True)
    try:
        _wait_for(out, "kites up: open ", proc, READY_TIMEOUT)
        position, look_at = camera_seeing_all(kites)
        with fabric.open_session("client", connect=[endpoint]) as session, \
                (Page if browser else Client)(f"http://127.0.0.1:{port}", position, look_at) as client:  # fmt: skip
            statuses = Statuses(session)
            workers = [name for name, _, _ in up.plan_workers(load_scene(up.DEFAULT_SCENE), kites, WORKERS)]
            for name in workers:  # the client's camera counts in every worker
                if statuses.wait(name, lambda s: len(s.cameras) == 1, timeout=20.0) is None:
                    raise RuntimeError(f"{name} never took the client's camera: {statuses.last(name)}")
            what = f"{kites} kites: {plan.warmup_s:g} s warm-up, {plan.seconds:g} s measured"
            progress.update(task, description=what, total=plan.warmup_s + plan.seconds)
            time.sleep(plan.warmup_s)
            progress.update(task, completed=plan.warmup_s)
            statuses.poll()
            seen0 = {name: len(statuses.seen.get(name, ())) for name in workers}
            counts0, t0 = client.counts(), time.monotonic()
            while (elapsed := time.monotonic() - t0) < plan.seconds:
                time.sleep(min(0.1, plan.seconds - elapsed))
                statuses.poll()
                progress.update(task, completed=plan.warmup_s + elapsed)
            counts1, wall = client.counts(), time.monotonic() - t0
            for name in workers:  # the status that closes the window
                statuses.wait(name, timeout=2.0)
            window = {name: statuses.seen.get(name, [])[seen0[name] :] for name in workers}
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(60.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10.0)
        progress.remove_task(task)
    ended = json.loads(report.read_text()) if report.exists() else {}
    return _row(kites, window, counts0, counts1, wall, ended)


def _row(kites: int, window: dict[str, list[codec.Status]], counts0, counts1, wall: float, ended: dict) -> dict:
    factors = {name: [s.realtime_factor for s in seen] for name, seen in window.items()}
    behind = {name: sum(bool(s.behind) for s in seen) for name, seen in window.items()}
    sent = {name: seen[-1].frames_sent - seen[0].frames_sent if len(seen) >= 2 else 0
            for name, seen in window.items()}  # fmt: skip
    spans = {name: seen[-1].t_send - seen[0].t_send if len(seen) >= 2 else 0.0 for name, seen in window.items()}
    per_kite = sum(sent.values()) / max(sum(len(s[-1].kites) * spans[n] for n, s in window.items() if s), 1e-9)
    realtime = min((float(np.mean(f)) if f else 0.0) for f in factors.values())
    viewer_fps = (counts1[1] - counts0[1]) / wall
    ticks = ended.get("viewer_ticks_per_s")  # the viewer's own report, through kites up --json
    seen_by_viewer = ended.get("kites_seen_by_viewer")
    row = {
        "kites": kites,
        "sim_realtime_factor": realtime,
        "viewer_fps": viewer_fps,
        "worker_frames_per_kite_s": per_kite,
        "kites_unseen": sum(s[-1].kites_unseen for s in window.values() if s),
        "behind_statuses": behind,
        "worker_load": {n: float(np.mean([s.load for s in seen])) if seen else None for n, seen in window.items()},
        "step_cost_ms": {
            n: float(np.mean([s.step_cost_ms for s in seen])) if seen else None for n, seen in window.items()
        },  # fmt: skip
        "publish_cost_ms": {
            n: float(np.mean([s.publish_cost_ms for s in seen])) if seen else None for n, seen in window.items()
        },  # fmt: skip
        "client_windows_per_s": (counts1[0] - counts0[0]) / wall,
        "client_bytes_per_s": (counts1[2] - counts0[2]) / wall,
        "viewer_ticks_per_s": ticks,
        "kites_seen_by_viewer": seen_by_viewer,
        "errors": ended.get("errors"),
    }
    row["passed"] = bool(realtime >= MIN_REALTIME and max(behind.values(), default=0) <= 1 and viewer_fps >= MIN_FPS
                         and seen_by_viewer == kites)  # fmt: skip
    return row


def measure(plan: search.Plan, progress, browser: bool = False) -> dict:
    rows = []
    with tempfile.TemporaryDirectory(prefix="kites-bench-e2e-") as tmp:

        def passes(n: int) -> bool:
            rows.append(try_kites(n, plan, Path(tmp), progress, browser))
            return rows[-1]["passed"]

        best, tried = search.largest_passing(plan.lo, plan.hi, plan.step, passes)
    by = {r["kites"]: r for r in rows}
    top = by.get(best)
    return {
        "kites": best,
        "sim_realtime_factor": top["sim_realtime_factor"] if top else None,
        "viewer_fps": top["viewer_fps"] if top else None,
        "tried": tried,
        "rows": rows,
        "criteria": {
            "min_realtime_factor": MIN_REALTIME,
            "min_viewer_fps": MIN_FPS,
            "workers": WORKERS,
            "client": "headless chromium" if browser else "emulated viser page (see bench/e2e.py)",
            "camera": "the viewer's first view" if browser else "sees every kite",
        },
        "plan": {"lo": plan.lo, "hi": plan.hi, "step": plan.step, "warmup_s": plan.warmup_s, "seconds": plan.seconds},
    }


def print_tables(result: dict) -> None:
    t = release.table(f"kites up, {WORKERS} workers, the viewer and one client, on this machine", "kites",
                      "realtime factor", "client fps", "frames/s per kite", "viewer ticks/s", "seen by viewer",
                      "kites unseen", "passed")  # fmt: skip
    for r in sorted(result["rows"], key=lambda r: r["kites"]):
        t.add_row(str(r["kites"]), fmt(r["sim_realtime_factor"]), fmt(r["viewer_fps"]),
                  fmt(r["worker_frames_per_kite_s"]), fmt(r["viewer_ticks_per_s"]), fmt(r["kites_seen_by_viewer"]),
                  str(r["kites_unseen"]), fmt(r["passed"]))  # fmt: skip
    release.console.print(t)
    release.console.print(f"largest number of kites at real time (>= {MIN_REALTIME:g}) and {MIN_FPS:g} fps at the "
                          f"client: {result['kites']}")  # fmt: skip


def add_arguments(parser: argparse.ArgumentParser) -> None:
    search.add_arguments(parser, QUICK)
    parser.add_argument("--browser", action="store_true",
                        help="the client is headless chromium (/usr/bin/chromium) in the viewer's first view; "
                             "on a machine without a GPU it measures SwiftShader")  # fmt: skip


def run(args: argparse.Namespace) -> int:
    plan = search.plan_of(args, "kites bench e2e", FULL, QUICK, SMOKE)
    if plan is None:
        return 2
    zenoh.init_log_from_env_or("error")
    note = f"; kites up --workers {WORKERS}, {plan.lo} to {plan.hi} kites, {plan.seconds:g} s a try"

    def measuring(progress) -> dict:
        return measure(plan, progress, args.browser)

    release.run_benchmark(args, release.full_kite(), measuring, print_tables, note)
    return 0
