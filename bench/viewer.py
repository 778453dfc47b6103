"""`kites bench viewer`: the viewer's server CPU and the bytes it sends a client, at 60 fps, for 12, 100 and 500 kites.

Two measurements per size, both with one client that completes viser's handshake (the
``viser-v<version>`` subprotocol and a first camera report) and then reads and counts every
byte, as a browser would without drawing (``Probe``; ``--browser`` uses headless chromium
with playwright instead and counts the websocket frames it receives):

- ``rows``, **the server**: what drawing costs the viser server, in this process: the room
  and the merged meshes of ``viewer.kites`` (one per colour across all kites) for N kites,
  whose frames (flown once with ``bench.standin.replay_tracks`` and looped) are copied
  into the stacked array and pushed at 60 Hz exactly as the render loop does.
  ``server_cpu_fraction`` is ``time.process_time`` (every thread: the loop here and viser's
  event loop that serializes and sends) over the wall time; 1.0 is one core.
- ``end_to_end``, **the whole viewer**: real processes on loopback, a `kites router`, a
  stand-in publishing N kites at 60 fps (``bench.standin`` in replay mode) and `kites
  viewer`; its CPU time (all threads: zenoh's, the render loop's decoding and drawing,
  viser's) is read from /proc. Its ``--report`` at exit adds how often it drew and what
  decoding and drawing cost (``decode_fraction``, ``draw_fraction``, of a core).

    kites bench viewer [--quick] [--json PATH] [--browser] [--sizes N ...]
"""

from __future__ import annotations

import argparse
import json
import os
import re
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from rich.console import Console
from rich.table import Table

import fabric
from viewer.page import CHROMIUM, CHROMIUM_ARGS

SIZES = (12, 100, 500)
FPS = 60.0


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of process ``pid`` (all its threads), s."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _probe(url: str, received, connected, stop) -> None:
    """The probe's process: handshake, one camera report, then add every byte received to ``received``."""
    from viewer import viser_seam

    camera = viser_seam.ClientCamera(wxyz=(1.0, 0.0, 0.0, 0.0), position=(7.5, -9.0, 5.0), look_at=(0.0, 0.0, 1.2),
                                     fov=1.0, width=1400, height=850)  # fmt: skip
    for data in viser_seam.windows(url, camera, connected.set, stop):
        with received.get_lock():
            received.value += len(data)


class Probe:
    """A headless viser client in its own process (its reading must not count as the server's CPU).

    It completes viser's handshake, sends one camera report, then counts every byte received
    (``viewer.viser_seam``'s client).
    """

    def __init__(self, url: str):
        import multiprocessing

        context = multiprocessing.get_context("spawn")
        self.url = url.replace("http://", "ws://")
        self._received = context.Value("d", 0.0)
        self._connected, self._stop = context.Event(), context.Event()
        self._process = context.Process(target=_probe, args=(self.url, self._received, self._connected, self._stop),
                                        daemon=True)  # fmt: skip

    @property
    def bytes(self) -> float:
        return self._received.value

    def __enter__(self) -> Probe:
        self._process.start()
        if not self._connected.wait(20.0):
            self.__exit__()
            raise TimeoutError(f"the probe could not connect to {self.url}")
        return self

    def __exit__(self, *_exc) -> None:
        self._stop.set()
        self._process.join(5.0)
        if self._process.is_alive():
            self._process.kill()
            self._process.join(5.0)


class Browser:
    """Headless chromium on the viewer's page; ``bytes`` counts the websocket frames it receives."""

    def __init__(self, url: str):
        self.url = url
        self.bytes = 0
        self.messages = 0
        self._stop = threading.Event()
        self._ready = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self.error: Exception | None = None

    def __enter__(self) -> Browser:
        self._thread.start()
        if not self._ready.wait(60.0) or self.error:
            raise RuntimeError(f"chromium did not open {self.url}: {self.error}")
        return self

    def __exit__(self, *_exc) -> None:
        self._stop.set()
        self._thread.join(20.0)

    def _count(self, payload) -> None:
        self.bytes += len(payload)
        self.messages += 1

    def _run(self) -> None:
        from playwright.sync_api import sync_playwright

        try:
            with sync_playwright() as p, tempfile.TemporaryDirectory(prefix="kites-chromium-") as profile:
                context = p.chromium.launch_persistent_context(
                    profile, executable_path=CHROMIUM, headless=True, args=CHROMIUM_ARGS,
                    viewport={"width": 1280, "height": 800},
                )  # fmt: skip
                page = context.new_page()
                page.on("websocket", lambda ws: ws.on("framereceived", self._count))
                page.goto(self.url)
                self._ready.set()
                while not self._stop.is_set():
                    page.wait_for_timeout(200)
                context.close()
        except Exception as e:
            self.error = e
            self._ready.set()


def _spawn(args: list[str], out: Path) -> subprocess.Popen:
    return subprocess.Popen(args, stdout=open(out, "w"), stderr=open(out.with_suffix(".err"), "w"),
                            start_new_session=True)  # fmt: skip


def _wait_line(path: Path, pattern: str, proc: subprocess.Popen, timeout: float) -> re.Match:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        match = re.search(pattern, path.read_text())
        if match:
            return match
        if proc.poll() is not None:
            break
        time.sleep(0.1)
    raise RuntimeError(f"{path.name}: no line matching {pattern!r}: {path.with_suffix('.err').read_text()[-2000:]}")


def _stop(procs: list[subprocess.Popen]) -> None:
    for proc in procs:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
    for proc in procs:
        try:
            proc.wait(10.0)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(5.0)


def measure(kites: int, seconds: float, warmup: float, browser: bool, folder: Path) -> dict:
    """One row: the viewer's CPU and bytes sent to one client with ``kites`` kites at FPS."""
    python = sys.executable
    port = fabric.free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    procs: list[subprocess.Popen] = []
    try:
        router = _spawn([python, "-m", "piece.cli", "router", "--listen", endpoint, "--state",
                         str(folder / f"state-{kites}.msgpack")], folder / f"router-{kites}.out")  # fmt: skip
        procs.append(router)
        _wait_line(folder / f"router-{kites}.out", "listening on", router, 30)
        workers = max(1, kites // 25)
        standin = _spawn([python, "-m", "bench.standin", "--connect", endpoint, "--kites", str(kites), "--workers",
                          str(workers), "--fps", str(FPS)], folder / f"standin-{kites}.out")  # fmt: skip
        procs.append(standin)
        _wait_line(folder / f"standin-{kites}.out", "kites of", standin, 120)
        viewer = _spawn([python, "-m", "piece.cli", "viewer", "--connect", endpoint, "--port", str(fabric.free_port()),
                         "--viewer-id", "bench", "--report", str(folder / f"viewer-{kites}.json")],
                        folder / f"viewer-{kites}.out")  # fmt: skip
        procs.append(viewer)
        url = _wait_line(folder / f"viewer-{kites}.out", r"viewer: (http://\S+)", viewer, 60).group(1)
        client = Browser(url) if browser else Probe(url)
        with client:
            time.sleep(warmup)
            cpu0, bytes0, t0 = cpu_seconds(viewer.pid), client.bytes, time.monotonic()
            time.sleep(seconds)
            cpu1, bytes1, t1 = cpu_seconds(viewer.pid), client.bytes, time.monotonic()
        _stop([viewer])
        report_path = folder / f"viewer-{kites}.json"
        report = json.loads(report_path.read_text()) if report_path.exists() else None
    finally:
        _stop(list(reversed(procs)))
    wall = t1 - t0
    row = {"kites": kites, "clients": 1, "server_cpu_fraction": (cpu1 - cpu0) / wall,
           "bytes_per_s": (bytes1 - bytes0) / wall, "client": "chromium" if browser else "probe"}  # fmt: skip
    if report:  # the viewer's own account (``--report``), over its whole run
        row.update(draw_hz=report["ticks_per_s"], decode_fraction=report["decode_fraction"],
                   draw_fraction=report["draw_fraction"])  # fmt: skip
        if report.get("status"):
            row["scene_updates_hz"] = report["status"]["draws"] / max(report["seconds"], 1e-9)
    return row


def measure_draw(kites: int, seconds: float, warmup: float, browser: bool) -> dict:
    """One row: the viser server's CPU and bytes sent to one client, drawing ``kites`` kites at FPS."""
    import numpy as np
    import viser

    from bench.standin import REPLAY_KINDS, layout, placed, replay_tracks
    from viewer import imagery
    from viewer.kites import KiteMeshes, build_layout, look
    from viewer.scene import build_room

    tracks = replay_tracks(min(kites, REPLAY_KINDS), FPS)
    heads, headings = layout(kites)
    frames = np.stack([[placed(p, heads[k], headings[k]) for p in tracks[k % len(tracks)]] for k in range(kites)])
    frames = frames.astype(np.float32)  # (K, F, N, 3)
    names = imagery.names()
    kite_layout = build_layout([look(f"standin-kite-{k:03d}", 5, 50, names[k % len(names)]) for k in range(kites)])
    stacked = frames[:, 0].reshape(-1, 3).copy()
    server = viser.ViserServer(host="127.0.0.1", port=fabric.free_port(), verbose=False)
    try:
        build_room(server)
        meshes = KiteMeshes(server)
        meshes.show(kite_layout, stacked)
        client = (
            Browser(f"http://127.0.0.1:{server.get_port()}")
            if browser
            else Probe(f"http://127.0.0.1:{server.get_port()}")
        )
        with client:
            period, i = 1.0 / FPS, 0
            start = next_tick = time.monotonic()
            marks = {}
            while time.monotonic() - start < warmup + seconds:
                if "t0" not in marks and time.monotonic() - start >= warmup:
                    marks.update(t0=time.monotonic(), cpu0=time.process_time(), bytes0=client.bytes)
                f = i % frames.shape[1]
                for k, name in enumerate(kite_layout.names):  # as the render loop copies each kite's new frame
                    stacked[kite_layout.span(name)] = frames[k, f]
                meshes.draw(stacked)
                i += 1
                next_tick += period
                time.sleep(max(0.0, next_tick - time.monotonic()))
            t1, cpu1, bytes1 = time.monotonic(), time.process_time(), client.bytes
    finally:
        server.stop()
    wall = t1 - marks["t0"]
    return {"kites": kites, "clients": 1, "server_cpu_fraction": (cpu1 - marks["cpu0"]) / wall,
            "bytes_per_s": (bytes1 - marks["bytes0"]) / wall, "meshes": len(kite_layout.colours),
            "vertices": int(sum(len(g) for g in kite_layout.gather)), "points": kite_layout.n_points,
            "client": "chromium" if browser else "probe"}  # fmt: skip


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--quick", action="store_true", help="4 s per measurement instead of 10")
    parser.add_argument("--json", type=Path, metavar="PATH", help="write the rows as JSON")
    parser.add_argument("--browser", action="store_true", help="a headless chromium client instead of the probe")
    parser.add_argument("--sizes", type=int, nargs="+", default=list(SIZES), metavar="N", help="kites per run")
    parser.add_argument("--no-end-to-end", action="store_true", help="only the server measurement")


def run(args: argparse.Namespace) -> int:
    console = Console()
    seconds, warmup = (4.0, 3.0) if args.quick else (10.0, 5.0)
    client = "chromium" if args.browser else "probe"
    rows, end_to_end = [], []
    for n in args.sizes:
        with console.status(f"server, {n} kites: {warmup:.0f} s warm-up, {seconds:.0f} s measured"):
            rows.append(measure_draw(n, seconds, warmup, args.browser))
    if not args.no_end_to_end:
        with tempfile.TemporaryDirectory(prefix="kites-bench-viewer-") as tmp:
            for n in args.sizes:
                with console.status(f"whole viewer, {n} kites: {warmup:.0f} s warm-up, {seconds:.0f} s measured"):
                    end_to_end.append(measure(n, seconds, warmup, args.browser, Path(tmp)))
    table = Table(title=f"the viser server drawing at {FPS:.0f} Hz, one {client} client")
    for column in ("kites", "meshes", "vertices", "server CPU (of a core)", "sent to the client"):
        table.add_column(column, justify="right")
    for r in rows:
        table.add_row(str(r["kites"]), str(r["meshes"]), f"{r['vertices']:,}", f"{r['server_cpu_fraction']:.1%}",
                      f"{r['bytes_per_s'] / 1e6:.2f} MB/s")  # fmt: skip
    console.print(table)
    if end_to_end:
        table = Table(title=f"the whole viewer process, frames at {FPS:.0f} fps over zenoh, one {client} client")
        for column in ("kites", "viewer CPU (of a core)", "decode", "draw", "drawn Hz", "sent to the client"):
            table.add_column(column, justify="right")
        for r in end_to_end:
            table.add_row(str(r["kites"]), f"{r['server_cpu_fraction']:.1%}", f"{r.get('decode_fraction', 0):.1%}",
                          f"{r.get('draw_fraction', 0):.1%}", f"{r.get('draw_hz', 0):.0f}",
                          f"{r['bytes_per_s'] / 1e6:.2f} MB/s")  # fmt: skip
        console.print(table)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"fps": FPS, "rows": rows, "end_to_end": end_to_end}, indent=2))
    return 0
