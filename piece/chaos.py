"""`kites chaos`: faults against a live piece, and how long it takes to recover from each.

    kites chaos [--quick] [--json PATH] [--faults NAME ...] [--kites 12] [--workers 2]

One `kites up` (router, workers, viewer) runs for the whole command; each fault is done to
it in turn, once the piece is whole again after the previous one. What is seen is read by a
Zenoh client of the router (``piece.live.Observer``: frames, status, liveliness, the stored
wind, and the viewer's own status on ``kites/display/<viewer>/status``: the kites it draws)
and by a headless viser client of the viewer (``piece.live.ViewerWatch``: its mesh vertex
updates, i.e. the kites moving as a browser gets them); the browser faults drive Debian's
chromium with playwright. Times are from the fault (or from the healing, where said) to the
first observation, polled every 20 ms; the viewer puts its status every 0.5 s, which bounds
the resolution of what it draws.

The faults, what is done, and when the piece counts as recovered:

- ``worker-sigkill``: SIGKILL one worker; `kites up` restarts it. Its kites leave the viewer
  within 1 s, and every one flies again (a new sequence of frames, and the viewer draws them
  all) within 5 s of the kill.
- ``router-restart``: store a wind, SIGKILL the router; `kites up` restarts it on the same
  endpoint with its state file. Every worker's frames and the viewer's drawing are back within
  5 s of the new router's ready line, and the stored wind and every worker's wind are the one
  stored before.
- ``link-cut``: SIGSTOP the router for 10 s, then SIGCONT (every link through it is cut,
  nothing is closed). Every worker's frames and the viewer's drawing resume by themselves
  within 30 s of the healing.
- ``browser-frozen``: a chromium page on the viewer; SIGSTOP chromium while the scene
  streams. The viewer drops the client (its token ``kites/alive/display/<client>`` goes)
  within 30 s, and the viewer's resident memory grows at most 10% meanwhile.
- ``tab-unfocused``: a chromium page on the viewer without focus (another tab in front, and
  ``document.hasFocus()`` false for the page: see ``UNFOCUSED``); SIGKILL the viewer, `kites
  up` restarts it. The page is back (a second display client, after the headless watcher, in
  the new viewer's liveliness tokens) within 30 s of the new viewer's ready line. The control,
  ``tab-focused`` (not run by default), is the same with the page focused: viser's page
  retries then, and the harness sees it come back.

- ``sync-worker-killed``: a second `kites up` of ``scenes/crossing.toml`` without a viewer, whose
  two workers step in lockstep while their kites are near (``[collisions] mode = "sync"``);
  once both report the other in their group, SIGKILL one. The other flies on: its frames stall
  at most 1 s (it forgets a peer whose liveliness token goes at once, one silent for 1 s then:
  sim.contacts), and its status says it has forgotten the peer and waits for nobody.

``--quick`` runs each fault once (under two minutes of faults, for CI); without it, each is run
``--trials`` times (default 3) and the worst recovery is reported.
JSON: ``{"faults": [{"fault", "recovered", "recovery_s", ...details}], "kites", "workers", "trials"}``.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from kite import codec
from piece.live import Observer, Piece, ViewerWatch, cmdline, conclude, descendants, rss_bytes, send_signal

FAULTS = ("worker-sigkill", "router-restart", "link-cut", "browser-frozen", "tab-unfocused", "sync-worker-killed")
PIECE_FAULTS = FAULTS[:5]  # run on the one piece; sync-worker-killed starts its own
SYNC_SCENE = "scenes/crossing.toml"
SYNC_STALL_FLOOR = 1.0  # s: the longest the survivor's frames may stall once its group's other worker is killed
POLL = 0.02  # s
CUT_S = 10.0  # s the link stays cut
HEALTHY_TIMEOUT = 60.0  # s for the piece to be whole again before a fault
VANISH_FLOOR = 1.0  # s: a killed worker's kites leave the viewer
FLY_AGAIN_FLOOR = 5.0  # s: ... and fly again
RECONNECT_FLOOR = 5.0  # s: after a router restart
RESUME_FLOOR = 30.0  # s: after a cut heals, or a viewer restarts under an unfocused tab
DROP_FLOOR = 30.0  # s: a frozen browser is dropped
FROZEN_WATCH = 40.0  # s: how long a frozen browser is watched (quick: DROP_FLOOR + 5)
MEMORY_FLOOR = 0.10  # growth of the viewer's RSS while a browser is frozen
CHROMIUM = "/usr/bin/chromium"
CONNECTED = "svg.tabler-icon-cloud-check"  # viser's title bar icon while its websocket is connected
# A tab without focus: the browser's own answer to document.hasFocus() is false. Another tab in
# front is not enough under playwright, which tells every page it has focus, and with its focus
# emulation off chromium still gave the viewer's page focus now and then; so the browser's answer
# (Document.prototype.hasFocus) is replaced, before any of the page's scripts, by a false one.
# viser's page retries a lost connection only while that answer is true; what the viewer serves
# may answer otherwise (viewer/page.py keeps the browser's answer as document.kitesHasFocus()).
UNFOCUSED = "Document.prototype.hasFocus = function () { return false; };"
BROWSER_FOCUS = "(document.kitesHasFocus || document.hasFocus).call(document)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--quick", action="store_true", help="each fault once (for CI: a few minutes in all)")
    parser.add_argument("--json", type=Path, metavar="PATH", help="write the results as JSON")
    parser.add_argument("--faults", nargs="+", choices=[*FAULTS, "tab-focused"], default=list(FAULTS),
                        metavar="FAULT", help=f"which faults to run, in order (default all: {', '.join(FAULTS)}; "
                                              "tab-focused: the control for tab-unfocused)")  # fmt: skip
    parser.add_argument("--kites", type=int, default=12, help="kites the piece flies (default 12)")
    parser.add_argument("--workers", type=int, default=2, help="worker processes (default 2)")
    parser.add_argument("--trials", type=int, default=3, help="runs of each fault without --quick (default 3)")


@dataclass
class Live:
    """The piece and the two observers every fault uses."""

    piece: Piece
    seen: Observer
    client: ViewerWatch
    kites: int
    workers: list[str]
    quick: bool
    log: Callable[[str], None]

    def pid(self, name: str) -> int:
        pid = self.piece.children().get(name)
        if pid is None:
            raise RuntimeError(f"kites up runs no {name} now: {self.piece.children()}")
        return pid

    def whole(self, timeout: float = HEALTHY_TIMEOUT) -> None:
        """Wait until every kite flies and the viewer draws them all; RuntimeError with what is missing."""
        deadline = time.monotonic() + timeout
        while True:
            now = time.monotonic()
            flying = self.seen.flying(now - 1.0)
            alive = set(self.seen.alive)
            drawn = self.seen.kites_drawn()
            if len(flying) >= self.kites and drawn == self.kites and set(self.workers) <= alive:
                return
            if now > deadline:
                raise RuntimeError(f"the piece is not whole after {timeout:g} s: {len(flying)} of {self.kites} "
                                   f"kites fly, the viewer draws {drawn}, workers alive {sorted(alive)}")  # fmt: skip
            time.sleep(0.1)


def until(predicate: Callable[[], object], timeout: float) -> float | None:
    """The monotonic time at which ``predicate()`` first held, polled every POLL s; None after ``timeout`` s."""
    deadline = time.monotonic() + timeout
    while True:
        if predicate():
            return time.monotonic()
        if time.monotonic() > deadline:
            return None
        time.sleep(POLL)


def _since(t: float | None, t0: float) -> float | None:
    return None if t is None else round(t - t0, 3)


def _drawing_since(live: Live, t: float) -> Callable[[], bool]:
    """The viewer says, in a status since ``t``, that it draws every kite, and has moved them since ``t``."""
    return lambda: live.seen.kites_drawn(since=t) == live.kites and live.client.last_vertices > t


def _frames_since(live: Live, kites: list[str], t: float) -> Callable[[], bool]:
    return lambda: all(live.seen.first_frame_after(k, t) is not None for k in kites)


# -- the faults ------------------------------------------------------------------------------------


def worker_sigkill(live: Live) -> dict:
    name = live.workers[0]
    mine = live.seen.kites_of(name)
    epochs = live.seen.epochs()
    pid = live.pid(name)
    t0 = time.monotonic()
    os.kill(pid, signal.SIGKILL)
    gone = until(lambda: live.seen.drawn_at_most(live.kites - len(mine), t0) is not None, 10.0)
    t_gone = live.seen.drawn_at_most(live.kites - len(mine), t0) if gone else None
    t_token = live.seen.event_after("sim", name, "delete", t0)
    new_run = until(lambda: all(live.seen.epochs().get(k, 0) > epochs.get(k, 0) for k in mine), 60.0)
    drawn = until(lambda: live.seen.drawn_at_least(live.kites, t_gone or t0) is not None, 60.0)
    t_drawn = live.seen.drawn_at_least(live.kites, t_gone or t0) if drawn else None
    t_back = max(new_run, t_drawn) if new_run and t_drawn else None
    restarted = live.piece.wait_line(r"ready", 0.0, since=t0, child=name)
    vanish_s, back_s = _since(t_gone, t0), _since(t_back, t0)
    return {
        "fault": "worker-sigkill",
        "recovered": vanish_s is not None
        and vanish_s <= VANISH_FLOOR
        and back_s is not None
        and back_s <= FLY_AGAIN_FLOOR,
        "recovery_s": back_s,
        "worker": name,
        "kites": len(mine),
        "vanished_from_viewer_s": vanish_s,
        "liveliness_lost_s": _since(t_token, t0),
        "frames_again_s": _since(new_run, t0),
        "viewer_draws_all_again_s": _since(t_drawn, t0),
        "worker_ready_s": _since(restarted[0] if restarted else None, t0),
        "floors_s": {"vanish": VANISH_FLOOR, "fly_again": FLY_AGAIN_FLOOR},
    }


def _wind_of(status: codec.Status | None):
    return None if status is None else status.wind


def router_restart(live: Live) -> dict:
    rng = np.random.default_rng(int(time.time()))
    velocity = tuple(round(float(c), 3) for c in (*rng.uniform(-6, 6, 2), rng.uniform(-0.5, 0.5)))
    put = live.seen.put_wind(velocity, origin="chaos")
    t_put = time.monotonic()
    stored = until(lambda: (w := live.seen.stored_wind()) is not None and w.velocity == put.velocity, 10.0)
    applied = until(lambda: all(_close(_wind_of(live.seen.status_of(w, t_put)), velocity) for w in live.workers), 10.0)
    if not (stored and applied):
        raise RuntimeError(f"the wind {velocity} was not stored and applied before the router's restart")
    pid = live.pid("router")
    t0 = time.monotonic()
    os.kill(pid, signal.SIGKILL)
    ready = live.piece.wait_line(r"listening", 60.0, since=t0, child="router")
    if ready is None:
        return {"fault": "router-restart", "recovered": False, "recovery_s": None,
                "error": "the router was not restarted within 60 s"}  # fmt: skip
    t_ready = ready[0]
    back: dict[str, float | None] = {}
    for worker in live.workers:
        t = until(_frames_since(live, live.seen.kites_of(worker), t_ready), 30.0)
        back[worker] = _since(t, t_ready)
    t_viewer = until(_drawing_since(live, t_ready), 30.0)
    viewer_s = _since(t_viewer, t_ready)
    until(lambda: all(live.seen.status_of(w, t_ready) for w in live.workers), 5.0)
    winds = {w: _wind_of(live.seen.status_of(w, t_ready)) for w in live.workers}
    after = live.seen.stored_wind()
    wind_kept = (
        after is not None and after.velocity == put.velocity and all(_close(v, velocity) for v in winds.values())
    )
    times = [*back.values(), viewer_s]
    worst = None if None in times else max(times)
    return {
        "fault": "router-restart",
        "recovered": worst is not None and worst <= RECONNECT_FLOOR and wind_kept,
        "recovery_s": worst,
        "router_ready_after_kill_s": round(t_ready - t0, 3),
        "workers_frames_again_s": back,
        "viewer_draws_again_s": viewer_s,
        "wind_before": list(velocity),
        "wind_stored_after": list(after.velocity) if after else None,
        "wind_of_workers_after": {w: list(v) if v else None for w, v in winds.items()},
        "wind_kept": wind_kept,
        "floor_s": RECONNECT_FLOOR,
        "measured_from": "the restarted router's ready line",
    }


def _close(a, b, tol: float = 1e-6) -> bool:
    return a is not None and len(a) == len(b) and all(abs(x - y) <= tol for x, y in zip(a, b, strict=True))


def link_cut(live: Live) -> dict:
    pid = live.pid("router")
    wind = live.seen.stored_wind()
    t0 = time.monotonic()
    os.kill(pid, signal.SIGSTOP)
    try:
        time.sleep(CUT_S)
    finally:
        os.kill(pid, signal.SIGCONT)
    t_heal = time.monotonic()
    dropped = sorted({n for t, kind, n, what in list(live.seen.events) if t0 < t and what == "delete"})
    back: dict[str, float | None] = {}
    for worker in live.workers:
        t = until(_frames_since(live, live.seen.kites_of(worker), t_heal), RESUME_FLOOR)
        back[worker] = _since(t, t_heal)
    t_viewer = until(_drawing_since(live, t_heal), RESUME_FLOOR)
    viewer_s = _since(t_viewer, t_heal)
    after = live.seen.stored_wind()
    times = [*back.values(), viewer_s]
    worst = None if None in times else max(times)
    return {
        "fault": "link-cut",
        "recovered": worst is not None and worst <= RESUME_FLOOR,
        "recovery_s": worst,
        "cut_s": round(t_heal - t0, 3),
        "how": "SIGSTOP of the router for the cut, SIGCONT to heal",
        "workers_frames_again_s": back,
        "viewer_draws_again_s": viewer_s,
        "tokens_lost_during_cut": dropped,
        "wind_kept": wind is None or (after is not None and after.velocity == wind.velocity),
        "measured_from": "the healing (SIGCONT)",
    }


class Chromium:
    """Headless Debian chromium under playwright, in a ``with``; ``pids()`` are its processes."""

    def __init__(self):
        self._playwright = None
        self.browser = None

    def __enter__(self) -> Chromium:
        from playwright.sync_api import sync_playwright

        from viewer.page import CHROMIUM_ARGS

        if not Path(CHROMIUM).exists():
            raise RuntimeError(f"{CHROMIUM} is missing (apt-get install -y chromium)")
        self._playwright = sync_playwright().start()
        try:
            self.browser = self._playwright.chromium.launch(executable_path=CHROMIUM, headless=True,
                                                            args=[*CHROMIUM_ARGS, "--disable-quic"])  # fmt: skip
        except BaseException:
            self._playwright.stop()
            raise
        return self

    def __exit__(self, *_exc) -> None:
        for pid in self.pids():
            send_signal(pid, signal.SIGCONT)
        try:
            self.browser.close()
        finally:
            self._playwright.stop()

    def pids(self) -> list[int]:
        return [pid for pid in descendants(os.getpid()) if "chromium" in (cmdline(pid) or [""])[0]]

    def open(self, live: Live, context=None, script: str | None = None):
        """A page on the viewer (running ``script`` before the page's own), once connected: (page, its
        client name in the key space)."""
        before = set(live.seen.displays)
        context = context or self.browser.new_context(viewport={"width": 1280, "height": 800})
        page = context.new_page()
        if script:
            page.add_init_script(script)
        page.set_default_timeout(60_000)
        page.goto(live.piece.url)
        page.wait_for_selector(CONNECTED)
        if until(lambda: set(live.seen.displays) - before, 60.0) is None:
            raise RuntimeError("the viewer published no liveliness token for the page within 60 s")
        # ... and has drawn the piece: its HUD counts every kite, and three animation frames went by
        # after (each waits for the frame before it). The first frames compile the scene's shaders: in
        # a software-rendered page on a loaded machine one such frame took 18 s, and a fault made
        # meanwhile measured the page's start, not the fault (its script stalls for all of it).
        page.wait_for_function(f"() => document.body.innerText.includes('{live.kites} kites in')")
        page.wait_for_function("() => (window.kitesFrames = (window.kitesFrames || 0) + 1) >= 3", polling="raf")
        return page, sorted(set(live.seen.displays) - before)[0]


def browser_frozen(live: Live) -> dict:
    watch_s = DROP_FLOOR + 5.0 if live.quick else FROZEN_WATCH
    with Chromium() as chromium:
        page, name = chromium.open(live)
        time.sleep(3.0)  # let it stream
        viewer = live.pid("viewer")
        base = float(np.median([_rss_sleep(viewer, 0.2) for _ in range(5)]))
        frozen = chromium.pids()
        t0 = time.monotonic()
        for pid in frozen:
            send_signal(pid, signal.SIGSTOP)
        samples, t_drop = [], None
        try:
            while (now := time.monotonic()) < min(t0 + watch_s, (t_drop or float("inf")) + 5.0):
                rss = rss_bytes(viewer)
                if rss is not None:
                    samples.append((now - t0, rss))
                if t_drop is None and name not in live.seen.displays:
                    t_drop = live.seen.event_after("display", name, "delete", t0) or now
                time.sleep(0.5)
            other_live = time.monotonic() - live.client.last_vertices < 2.0
        finally:
            for pid in frozen:
                send_signal(pid, signal.SIGCONT)
    peak = max(r for _, r in samples) if samples else base
    growth = (peak - base) / base
    drop_s = _since(t_drop, t0)
    return {
        "fault": "browser-frozen",
        "recovered": drop_s is not None and drop_s <= DROP_FLOOR and growth <= MEMORY_FLOOR,
        "recovery_s": drop_s,
        "client": name,
        "dropped_s": drop_s,
        "watched_s": watch_s,
        "chromium_processes_stopped": len(frozen),
        "viewer_rss_before_mb": round(base / 2**20, 1),
        "viewer_rss_peak_mb": round(peak / 2**20, 1),
        "viewer_rss_growth_fraction": round(growth, 4),
        "viewer_rss_mb_every_5s": [round(r / 2**20, 1) for t, r in samples[::10]],
        "other_client_still_drawn": other_live,
        "floors": {"dropped_s": DROP_FLOOR, "rss_growth_fraction": MEMORY_FLOOR},
    }


def _rss_sleep(pid: int, pause: float) -> int:
    rss = rss_bytes(pid) or 0
    time.sleep(pause)
    return rss


def tab_unfocused(live: Live) -> dict:
    return _tab_after_restart(live, unfocused=True)


def tab_focused(live: Live) -> dict:
    """The control for ``tab-unfocused``: the same with the page in front and focused (viser's page retries)."""
    return _tab_after_restart(live, unfocused=False)


def _tab_after_restart(live: Live, unfocused: bool) -> dict:
    fault = "tab-unfocused" if unfocused else "tab-focused"
    with Chromium() as chromium:
        context = chromium.browser.new_context(viewport={"width": 1280, "height": 800})
        page, name = chromium.open(live, context, UNFOCUSED if unfocused else None)
        if unfocused:
            other = context.new_page()
            other.set_content("<title>another tab</title><p>the kiosk's other tab</p>")
            other.bring_to_front()
        focused = bool(page.evaluate(BROWSER_FOCUS))
        if focused == unfocused:
            raise RuntimeError(f"the browser's document.hasFocus() stayed {focused}: the fault could not be set up")
        page_sees_focus = bool(page.evaluate("document.hasFocus()"))  # what viser's script asks
        viewer = live.pid("viewer")
        connects = live.client.connects
        t0 = time.monotonic()
        os.kill(viewer, signal.SIGKILL)
        ready = live.piece.wait_line(r"http://", 90.0, since=t0, child="viewer")
        if ready is None:
            return {"fault": fault, "recovered": False, "recovery_s": None,
                    "error": "the viewer was not restarted within 90 s"}  # fmt: skip
        t_ready = ready[0]

        def clients() -> list[tuple[float, str]]:
            """(when, name) of each display client the new viewer announced, first token of each."""
            first: dict[str, float] = {}
            for t, kind, n, what in list(live.seen.events):
                if t > t_ready and kind == "display" and what == "put":
                    first.setdefault(n, t)
            return sorted((t, n) for n, t in first.items())

        # Two clients come back: the headless watcher (it retries every 0.1 s) and, if it retries, the page.
        # Read from the viewer's liveliness tokens, not from the page: a SwiftShader page's script can
        # stall for 30 s after its viewer goes, and so can anything asked of it.
        t_back = until(lambda: len(clients()) >= 2, 2 * RESUME_FLOOR)  # watched past the floor, to say how late
        back = clients()
    back_s = _since(back[1][0], t_ready) if t_back is not None else None
    return {
        "fault": fault,
        "recovered": back_s is not None and back_s <= RESUME_FLOOR and focused != unfocused,
        "recovery_s": back_s,
        "client_before": name,
        "page_had_focus": focused,
        "page_script_sees_focus": page_sees_focus,
        "viewer_ready_after_kill_s": round(t_ready - t0, 3),
        "watcher_back_s": _since(back[0][0], t_ready) if back else None,
        "watcher_reconnected": live.client.connects > connects,
        "page_connected_again_s": back_s,
        "clients_back": len(back),
        "floor_s": RESUME_FLOOR,
        "measured_from": "the restarted viewer's ready line",
        "observed_through": "the new viewer's display liveliness tokens (the page's and the watcher's)",
    }


def sync_worker_killed(folder: Path, log) -> dict:
    """The ``sync-worker-killed`` fault, on a piece of its own (the module docstring)."""
    from fabric import ROOT

    with Piece(folder, "--scene", str(ROOT / SYNC_SCENE), "--no-viewer") as piece:
        with Observer(piece.endpoint) as seen:
            names = sorted(n for n in piece.children() if n not in ("router", "viewer"))
            grouped = until(lambda: all((st := seen.status_of(n)) is not None and st.lockstep_group for n in names),
                            60.0)  # fmt: skip
            if len(names) != 2 or grouped is None:
                groups = {n: getattr(seen.status_of(n), "lockstep_group", None) for n in names}
                return {"fault": "sync-worker-killed", "recovered": False, "recovery_s": None,
                        "error": f"no sync group of two workers within 60 s: {groups}"}  # fmt: skip
            victim, survivor = names
            theirs = seen.kites_of(survivor)
            log(f"kites chaos: {victim} and {survivor} step in lockstep; killing {victim}")
            t0 = time.monotonic()
            os.kill(piece.children()[victim], signal.SIGKILL)
            last, stall, frames, left = t0, 0.0, 0, None
            while time.monotonic() < t0 + 4.0:
                t = seen.first_frame_after(theirs[0], last)
                if t is not None:
                    stall = max(stall, t - last)
                    last = t
                    frames += 1
                st = seen.status_of(survivor, t0)
                if left is None and st is not None and st.peers_left >= 1 and victim not in st.lockstep_group:
                    left = time.monotonic()  # it forgot the killed worker (`kites up` restarts it soon after)
                time.sleep(POLL)
            stall = max(stall, time.monotonic() - last)
            return {
                "fault": "sync-worker-killed",
                "recovered": stall <= SYNC_STALL_FLOOR + 0.1 and frames > 0 and left is not None,
                "recovery_s": round(stall, 3),
                "killed": victim,
                "survivor": survivor,
                "longest_stall_s": round(stall, 3),
                "survivor_left_group_s": _since(left, t0),
                "floor_s": SYNC_STALL_FLOOR,
            }


RUNS = {"worker-sigkill": worker_sigkill, "router-restart": router_restart, "link-cut": link_cut,
        "browser-frozen": browser_frozen, "tab-unfocused": tab_unfocused, "tab-focused": tab_focused}  # fmt: skip


def worst(trials: list[dict]) -> dict:
    """One entry for several trials of a fault: the worst (not recovered, else the slowest), with them all."""
    pick = max(trials, key=lambda r: (not r["recovered"], r["recovery_s"] is None, r["recovery_s"] or 0.0))
    return {**pick, "trials": len(trials), "recovered_trials": sum(r["recovered"] for r in trials),
            "recovery_s_all": [r["recovery_s"] for r in trials]}  # fmt: skip


def _trial(live: Live, fault: str, trial: int) -> dict:
    live.whole()
    try:
        result = RUNS[fault](live)
    except Exception as error:  # noqa: BLE001 (a fault that cannot be run is reported, not fatal)
        result = {"fault": fault, "recovered": False, "recovery_s": None, "error": f"{type(error).__name__}: {error}"}
    details = {k: v for k, v in result.items() if k not in ("fault", "recovered", "recovery_s")}
    live.log(f"  {fault} (trial {trial + 1}): recovered {result['recovered']}, recovery {result['recovery_s']} s; "
             + json.dumps(details))  # fmt: skip
    return result


def chaos(faults: list[str], kites: int, workers: int, trials: int, quick: bool, log=print) -> dict:
    results = []
    with tempfile.TemporaryDirectory(prefix="kites-chaos-") as folder:
        on_piece = [f for f in faults if f != "sync-worker-killed"]
        if on_piece:
            with Piece(Path(folder), "--kites", str(kites), "--workers", str(workers)) as piece:
                with Observer(piece.endpoint) as seen, ViewerWatch(piece.url) as client:
                    names = sorted(n for n in piece.children() if n not in ("router", "viewer"))
                    live = Live(piece, seen, client, kites, names, quick, log)
                    live.whole()
                    log(f"kites chaos: the piece is whole: {kites} kites over {names}, viewer at {piece.url}")
                    for fault in on_piece:
                        runs = [_trial(live, fault, trial) for trial in range(1 if quick else trials)]
                        results.append(worst(runs) if len(runs) > 1 else runs[0])
                    try:
                        live.whole()
                    except RuntimeError as error:
                        log(f"kites chaos: after the faults: {error}")
        if "sync-worker-killed" in faults:
            runs = []
            for trial in range(1 if quick else trials):
                try:
                    result = sync_worker_killed(Path(folder) / f"sync-{trial}", log)
                except Exception as error:  # noqa: BLE001 (a fault that cannot be run is reported, not fatal)
                    result = {"fault": "sync-worker-killed", "recovered": False, "recovery_s": None,
                              "error": f"{type(error).__name__}: {error}"}  # fmt: skip
                log(f"  sync-worker-killed (trial {trial + 1}): recovered {result['recovered']}, "
                    f"recovery {result['recovery_s']} s")  # fmt: skip
                runs.append(result)
            results.append(worst(runs) if len(runs) > 1 else runs[0])
    return {"faults": results, "kites": kites, "workers": workers, "trials": 1 if quick else trials}


def print_report(report: dict) -> None:
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"kites chaos: {report['kites']} kites, {report['workers']} workers, "
                        f"{report['trials']} trial(s) each")  # fmt: skip
    for column in ("fault", "recovered", "recovery (s)", "detail"):
        table.add_column(column, justify="right" if column == "recovery (s)" else "left")
    for r in report["faults"]:
        detail = r.get("error") or ", ".join(
            f"{k} {v}" for k, v in r.items()
            if k in ("vanished_from_viewer_s", "router_ready_after_kill_s", "viewer_draws_again_s", "wind_kept",
                     "viewer_rss_growth_fraction", "page_had_focus", "viewer_ready_after_kill_s",
                     "longest_stall_s", "survivor_left_group_s")
        )  # fmt: skip
        seconds = "-" if r["recovery_s"] is None else f"{r['recovery_s']:.2f}"
        table.add_row(r["fault"], "yes" if r["recovered"] else "NO", seconds, detail)
    Console().print(table)


def run(args: argparse.Namespace) -> int:
    if not 1 <= args.kites <= 500:
        print(f"kites chaos: --kites: must be 1 to 500, got {args.kites}", file=sys.stderr)
        return 2
    if not 1 <= args.workers <= min(16, args.kites):
        print(f"kites chaos: --workers: must be 1 to 16 and at most --kites, got {args.workers}", file=sys.stderr)
        return 2
    if not 1 <= args.trials <= 20:
        print(f"kites chaos: --trials: must be 1 to 20, got {args.trials}", file=sys.stderr)
        return 2

    def measure() -> dict:
        return chaos(args.faults, args.kites, args.workers, args.trials, args.quick, log=lambda x: print(x, flush=True))

    return conclude("chaos", measure, print_report, args.json)
