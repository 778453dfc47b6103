"""`kites up`: the whole piece on one machine: the router with its storage, a worker per site, the viewer.

    kites up                              # iGrid 2002: 12 kites, 4 sites, 4 workers
    kites up --kites 40 --workers 2       # 40 kites spread over 2 workers
    kites up --connect tcp/10.0.0.5:7447  # join an existing router instead of starting one

Every part is its own process (``kites router``, ``kites sim``, ``kites viewer``), started
the way a technician would start them by hand, so what runs here is what runs across hosts.
``up`` supervises them: a child that dies is restarted (with a growing pause, so a child
that cannot start does not spin) and ``up`` says so. Ctrl-C or SIGTERM stops them in order:
the viewer, then the workers, then the router, which writes the stored wind to its state
file as it stops. Children also get SIGTERM if ``up`` itself is killed (Linux
PR_SET_PDEATHSIG), so no process is left behind.

``--zenoh-config FILE`` and every ``--cfg KEY:VALUE`` (``fabric.add_zenoh_arguments``) go to every child that
opens a session: the router, the workers and the viewer. Where the router listens and the others connect is
``up``'s own ``--listen``/``--connect``: a ``--cfg`` that moves endpoints moves them for every child alike.

``--exit-after SECONDS --json PATH`` runs unattended for SECONDS once every part is up, stops cleanly and writes
``{"workers", "kites_seen_by_viewer", "frames_received", "viewer_ticks_per_s", "errors"}`` (CI's smoke test).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shlex
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import fabric
from kite import keys
from kite.scene import SceneError, load_scene

ROOT, DEFAULT_SCENE = fabric.ROOT, fabric.DEFAULT_SCENE
SITES = ("Chicago", "Vancouver", "Tokyo", "Virginia", "Amsterdam", "Singapore", "Fukuoka", "Paris")
READY_TIMEOUT = 120.0  # s a starting child may stay silent: one that prints progress (a compile) is waited for
STOP_TIMEOUT = 10.0  # s each child gets to stop before it is killed
# s: the first pause before a restart (doubling with each failure in a row), and the longest. Short,
# because a killed worker's kites should fly again within 5 s and a worker takes 2 to 5 s to start.
RESTART_PAUSE = (0.25, 30.0)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--scene",
        type=Path,
        default=None,
        metavar="FILE",
        help="scene file (default: scenes/igrid2002.toml, twelve kites from four sites)",
    )
    parser.add_argument("--kites", type=int, metavar="N", help="fly N kites (copies of the scene's first) instead")
    parser.add_argument(
        "--workers",
        type=int,
        metavar="N",
        help="spread the kites over N worker processes (default: one per site in the scene)",
    )
    parser.add_argument("--port", type=fabric.web_port, default=8080, help="the viewer's web port (default 8080)")
    parser.add_argument("--host", default="127.0.0.1", help="address the viewer binds (default 127.0.0.1)")
    parser.add_argument("--connect", metavar="ENDPOINT", help="join this router instead of starting one")
    parser.add_argument(
        "--listen",
        default=None,
        metavar="ENDPOINT",
        help=f"where the router listens (default {fabric.DEFAULT_ENDPOINT}, or a free port if taken)",
    )
    parser.add_argument(
        "--state-dir",
        type=Path,
        default=None,
        metavar="DIR",
        help="where the router keeps the wind and the scene (default ~/.local/state/kites/up)",
    )
    parser.add_argument(
        "--exit-after", type=float, metavar="SECONDS", help="stop cleanly this long after every part is up"
    )
    parser.add_argument("--json", type=Path, metavar="PATH", help="with --exit-after: write what happened as JSON")
    parser.add_argument("--no-viewer", action="store_true", help="run the router and workers only")
    parser.add_argument("--cave", nargs="?", const="default", metavar="FILE",
                        help="the viewer also serves a page per screen of this installation file at /wall/<screen> "
                             "and /head (no FILE: the 10 ft CAVE; see kites viewer --cave)")  # fmt: skip
    parser.add_argument("--calibrate", action="store_true", help="with --cave: the walls' calibration pattern")
    fabric.add_zenoh_arguments(parser)


# -- the plan: which processes, with which arguments ------------------------------------------------


@dataclass
class Child:
    name: str
    argv: list[str]
    ready_word: str  # a line containing this on stdout means the child is up
    proc: subprocess.Popen | None = None
    restarts: int = 0
    next_start: float = 0.0
    ready: threading.Event = field(default_factory=threading.Event)
    lines: list[str] = field(default_factory=list)
    last_output: float = 0.0  # time.monotonic() of its last line (or of its start)


def _kites_command(*words: str) -> list[str]:
    return [sys.executable, "-m", "piece.cli", *words]


def _port_taken(endpoint: str) -> bool:
    host, _, port = endpoint.split("/", 1)[-1].rpartition(":")
    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host or "127.0.0.1", int(port)))
        except OSError:
            return True
    return False


def plan_workers(scene, n_kites: int | None, n_workers: int | None) -> list[tuple[str, str, int | None]]:
    """(worker name, site whose kites it flies, copies of the first kite or None) per worker."""
    if n_kites is not None:
        workers = n_workers or 1
        share = [n_kites // workers + (i < n_kites % workers) for i in range(workers)]
        return [(keys.name_for_site(SITES[i % len(SITES)], i) + ("" if i < len(SITES) else f"-{i}"),
                 SITES[i % len(SITES)], k) for i, k in enumerate(share) if k > 0]  # fmt: skip
    sites = list(dict.fromkeys(k.site for k in scene.kites))
    if n_workers is not None and n_workers != len(sites):
        raise SceneError(str(scene.source), "--workers",
                         f"the scene's kites come from {len(sites)} sites ({', '.join(map(repr, sites))}); "
                         f"use --kites N to fly N kites over {n_workers} workers")  # fmt: skip
    names, out = set(), []
    for i, site in enumerate(sites):
        name = keys.name_for_site(site, i)
        while name in names:
            name = f"{name}-{i}"
        names.add(name)
        out.append((name, site, None))
    return out


# -- running them ----------------------------------------------------------------------------------------


def _pump(child: Child, stream, out) -> None:
    for raw in iter(stream.readline, ""):
        line = raw.rstrip("\n")
        child.lines.append(line)
        child.last_output = time.monotonic()
        del child.lines[:-200]
        if child.ready_word in line:
            child.ready.set()
        print(f"{child.name:>12} | {line}", file=out, flush=True)


def _start(child: Child) -> None:
    child.ready.clear()
    child.last_output = time.monotonic()
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    child.proc = subprocess.Popen(
        child.argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT, env=env,
        preexec_fn=fabric.die_with_parent, start_new_session=True,
    )  # fmt: skip
    for stream, out in ((child.proc.stdout, sys.stdout), (child.proc.stderr, sys.stderr)):
        threading.Thread(target=_pump, args=(child, stream, out), daemon=True).start()


def _stop(child: Child) -> int | None:
    proc = child.proc
    if proc is None or proc.poll() is not None:
        return None if proc is None else proc.returncode
    proc.send_signal(signal.SIGTERM)
    try:
        return proc.wait(STOP_TIMEOUT)
    except subprocess.TimeoutExpired:
        print(f"kites up: {child.name} did not stop within {STOP_TIMEOUT:g} s: killed", file=sys.stderr)
        proc.kill()
        return proc.wait()


def run(args: argparse.Namespace) -> int:
    try:
        scene_path = args.scene or DEFAULT_SCENE
        scene = load_scene(scene_path)
        if args.kites is not None and not 1 <= args.kites <= 10_000:
            raise SceneError(str(scene_path), "--kites", f"must be 1 to 10000, got {args.kites}")
        if args.workers is not None and not 1 <= args.workers <= 64:
            raise SceneError(str(scene_path), "--workers", f"must be 1 to 64, got {args.workers}")
        workers = plan_workers(scene, args.kites, args.workers)
    except SceneError as error:
        print(f"kites up: {error}", file=sys.stderr)
        return 2
    if args.exit_after is not None and not (math.isfinite(args.exit_after) and args.exit_after > 0):
        print(f"kites up: --exit-after: must be a number of seconds > 0, got {args.exit_after}", file=sys.stderr)
        return 2
    if args.json and args.exit_after is None:
        print("kites up: --json needs --exit-after (the report is written when it stops)", file=sys.stderr)
        return 2
    room = _installation(args)
    if isinstance(room, str):
        print(f"kites up: {room}", file=sys.stderr)
        return 2
    state_dir = (
        args.state_dir or Path(os.environ.get("XDG_STATE_HOME", Path.home() / ".local" / "state")) / "kites" / "up"
    )
    state_dir.mkdir(parents=True, exist_ok=True)
    report_path = state_dir / f"viewer-report-{os.getpid()}.json"

    children: list[Child] = []
    zenoh_flags = args.zenoh_settings.argv()  # every child that opens a session gets the same settings
    if args.connect:
        endpoint = args.connect
    else:
        endpoint = args.listen or fabric.DEFAULT_ENDPOINT
        if args.listen is None and _port_taken(endpoint):
            endpoint = f"tcp/127.0.0.1:{fabric.free_port()}"
            # Said, because a viewer or worker started by hand with the default endpoint would meet whatever holds it.
            print(f"kites up: {fabric.DEFAULT_ENDPOINT} is taken, so the router listens on {endpoint} "
                  f"(connect to it with --connect {endpoint})", file=sys.stderr, flush=True)  # fmt: skip
        children.append(Child("router", _kites_command("router", "--listen", endpoint, "--state",
                                                        str(state_dir / "router.msgpack"), *zenoh_flags),
                              "listening"))  # fmt: skip
    for name, site, copies in workers:
        argv = _kites_command("sim", "--connect", endpoint, "--scene", str(scene_path), "--name", name, "--site", site)
        argv += ["--kites", str(copies)] if copies is not None else ["--kites-of", site]  # copies: <name>-<i>
        children.append(Child(name, [*argv, *zenoh_flags], "ready"))
    if not args.no_viewer:
        cave = [] if room is None else ["--cave", args.cave] + (["--calibrate"] if args.calibrate else [])
        children.append(Child("viewer", _kites_command("viewer", "--connect", endpoint, "--host", args.host,
                                                        "--port", str(args.port), "--report", str(report_path),
                                                        *cave, *zenoh_flags), "http://"))  # fmt: skip

    stop = threading.Event()
    previous = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)}
    errors: list[str] = []
    status = 1
    worker_names = {name for name, _, _ in workers}
    warmed = False
    try:
        for child in children:
            if child.name in worker_names and not warmed:
                _warm(stop)  # before the first worker: the kernels compile once, not in every worker
                warmed = True
            _start(child)
            if child.name == "router" and not _wait_ready(child, stop, errors):
                return status
        if not all(_wait_ready(child, stop, errors) for child in children):
            return status
        _announce(children, endpoint, args, scene_path, workers, room)
        status = 0
        started = time.monotonic()  # --exit-after counts from here: the piece runs that long, whole
        while not stop.is_set():
            if args.exit_after is not None and time.monotonic() - started >= args.exit_after:
                break
            _supervise(children, errors)
            stop.wait(0.25)
    finally:
        _finish(children, previous, errors, args, report_path, workers)
    return status


def _wait_ready(child: Child, stop: threading.Event, errors: list[str]) -> bool:
    """Wait for ``child``'s ready line while it lives and is not silent for READY_TIMEOUT: a
    worker compiling its kernels says so every few seconds (sim.worker), and is waited for."""
    while not child.ready.is_set():
        if stop.is_set():
            return False
        if child.proc.poll() is not None:
            errors.append(f"{child.name} exited with status {child.proc.returncode} while starting")
            print(f"kites up: {errors[-1]}; its last words:\n  " + "\n  ".join(child.lines[-5:]), file=sys.stderr)
            return False
        if time.monotonic() > child.last_output + READY_TIMEOUT:
            errors.append(f"{child.name} said nothing for {READY_TIMEOUT:g} s while starting")
            print(f"kites up: {errors[-1]}", file=sys.stderr)
            return False
        child.ready.wait(0.1)
    return True


def _warm(stop: threading.Event) -> None:
    """`kites warm` in a child process, its lines shown: compiles the kernels (or finds them in
    the caches, in a few seconds) before the workers start. If it fails, each worker compiles
    them itself, as it would anyway."""
    child = Child("warm", _kites_command("warm"), "kites warm: done")
    _start(child)
    while child.proc.poll() is None:
        if stop.is_set() or time.monotonic() > child.last_output + READY_TIMEOUT:
            _stop(child)
            break
        stop.wait(0.1)
    if child.proc.returncode:
        print(f"kites up: kites warm ended with status {child.proc.returncode}: the workers compile the kernels "
              "themselves", file=sys.stderr)  # fmt: skip


def _installation(args: argparse.Namespace):
    """The installation of --cave (None without it), or a one-line reason it cannot be had: checked here,
    before anything starts, and read again by the viewer."""
    if args.calibrate and args.cave is None:
        return "--calibrate is for the walls: give --cave too"
    if args.cave is None:
        return None
    if args.no_viewer:
        return "--cave: the walls are the viewer's pages: not with --no-viewer"
    from cave.installation import from_option_or_reason

    return from_option_or_reason(args.cave)


def _announce(children, endpoint, args, scene_path, workers, room) -> None:
    print("kites up: running", flush=True)
    for child in children:
        print(f"  {child.name:<12} pid {child.proc.pid:<8} {shlex.join(child.argv[3:])}", flush=True)
    print(f"  router endpoint {endpoint}; scene {scene_path}; {len(workers)} workers", flush=True)
    if not args.no_viewer:
        host = "127.0.0.1" if args.host in ("0.0.0.0", "") else args.host
        viewer = next(c for c in children if c.name == "viewer")
        url = next((w for line in viewer.lines for w in line.split() if w.startswith("http://")), None)
        print(f"kites up: open {url or f'http://{host}:{args.port}'} in a browser (Ctrl-C stops everything)",
              flush=True)  # fmt: skip
        if room is not None:
            from viewer import walls

            for line in walls.describe(room, (url or f"http://{host}:{args.port}").rstrip("/")):
                print("kites up: " + line.removeprefix("viewer: "), flush=True)
        local = args.host in ("127.0.0.1", "localhost", "::1")
        print(f"kites up: the viewer binds {args.host}: " + ("only this machine can open it (--host 0.0.0.0 lets the "
              "network in)" if local else "other machines can open it"), flush=True)  # fmt: skip


def _supervise(children: list[Child], errors: list[str]) -> None:
    now = time.monotonic()
    for child in children:
        if child.proc.poll() is None:
            if child.ready.is_set() and child.restarts and now - child.next_start > 60:
                child.restarts = 0  # up for a minute: the next failure starts the back-off afresh
            continue
        if child.next_start == 0.0 or child.next_start < now - RESTART_PAUSE[1] * 2:
            pause = min(RESTART_PAUSE[0] * 2**child.restarts, RESTART_PAUSE[1])
            child.next_start = now + pause
            errors.append(f"{child.name} exited with status {child.proc.returncode}")
            print(f"kites up: {child.name} exited with status {child.proc.returncode}; restarting in {pause:g} s",
                  file=sys.stderr, flush=True)  # fmt: skip
        if now >= child.next_start:
            child.restarts += 1
            print(f"kites up: restarting {child.name} (restart {child.restarts})", file=sys.stderr, flush=True)
            _start(child)
            child.next_start = 0.0


def _finish(children, previous, errors, args, report_path: Path, workers) -> None:
    # In order: the viewer (nobody watches), the workers (nothing flies), the router last (it saves the wind).
    order = [c for c in children if c.name == "viewer"] + [c for c in children if c.name not in ("viewer", "router")]
    order += [c for c in children if c.name == "router"]
    for child in order:
        code = _stop(child)
        if code not in (None, 0):
            errors.append(f"{child.name} stopped with status {code}")
    for sig, handler in previous.items():
        signal.signal(sig, handler)
    print("kites up: stopped", flush=True)
    if args.json:
        seen, frames, ticks = 0, 0, None
        try:
            report = json.loads(report_path.read_text())
            seen, frames = len(report["kites_seen"]), int(report["frames_received"])
            ticks = float(report["ticks_per_s"])
        except (OSError, ValueError, KeyError, TypeError) as e:
            if not args.no_viewer:
                errors.append(f"no viewer report at {report_path}: {e}")
        out = {"workers": len(workers), "kites_seen_by_viewer": seen, "frames_received": frames,
               "viewer_ticks_per_s": ticks, "errors": errors}  # fmt: skip
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(out, indent=2))
    report_path.unlink(missing_ok=True)
