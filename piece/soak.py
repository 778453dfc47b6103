"""`kites soak`: the whole piece for a long while, in a wind that changes at random, and what went wrong.

    kites soak --minutes 60 [--kites 100] [--workers 2] [--json PATH] [--seed S]

Runs `kites up` (router, workers, viewer) with K kites as copies of the default scene's first,
one headless viewer client reading everything the viewer sends (``piece.live.ViewerWatch``),
and a Zenoh client (``piece.live.Observer``) that puts a new random wind on ``kites/wind``
twice a second (a random walk of direction and speed, 0 to 12 m/s, and a gust every 20 s or
so) and watches every frame and status, the workers' and the viewer's. At the end it reports:

- ``non_finite``: non-finite numbers in decoded frames and worker status, frames the decoder
  refused as not finite, and workers that died saying a position was not finite (a
  non-finite position cannot be encoded: the worker's guard must catch it first);
- ``guard_events``: the workers' guard events (``status.guard_events``, summed over restarts),
  with ``unrecovered`` (kites the guard froze) alongside;
- ``crashes``: children that exited while nobody asked them to (as `kites up`'s supervisor
  reported them), and ``restarts``: how often it started one again;
- ``frames_lost_fraction``: sequence gaps over frames expected, as this client received them
  (a worker's restart starts a new sequence and is not counted as loss);
- ``realtime_factor``: per worker, simulated seconds per wall second over the run (1.0: real
  time; lower: the machine could not keep up and the kites flew in slow motion);
- ``rss_growth_fraction``: the largest growth of resident memory (VmRSS, /proc) of any
  process of the piece (`kites up` itself, the router, each worker, the viewer) between the
  end of the warm-up (a sixth of the run, at most two minutes: caches, buffers and the
  viewer's first client fill up there) and the end, each process's own start and end in
  ``processes``;
- ``viewer_client``: what the headless client got (``connects``, ``bytes``, ``vertex_updates``)
  and ``kites_in``, the kites the viewer said it draws (its status); ``viewer_status``, the
  viewer's last status as it sent it (``codec.DisplayStatus``'s fields).

Floor, for 60 minutes: 0 non-finite, 0 crashes, memory growth at most 10%.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import re
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from piece.live import Observer, Piece, ViewerWatch, conclude, rss_bytes

WIND_PERIOD = 0.5  # s between wind changes
WIND_MAX = 12.0  # m/s, the random walk's ceiling (gusts reach it)
GUST_EVERY = 20.0  # s, mean time between gusts
SAMPLE_PERIOD = 5.0  # s between memory samples
PROGRESS_PERIOD = 30.0  # s between progress lines
WARMUP_MAX = 120.0  # s
FLOOR = {"non_finite": 0, "crashes": 0, "rss_growth_fraction": 0.10}
# The last line of a traceback a worker dies with when a position it encodes is not finite.
NON_FINITE_DEATH = re.compile(r"\w+Error: .*(must be finite|non-finite|not finite)", re.IGNORECASE)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--minutes", type=float, required=True, help="how long to run (the floor is for 60)")
    parser.add_argument("--kites", type=int, default=100, help="kites to fly (default 100)")
    parser.add_argument("--workers", type=int, default=2, help="worker processes they are spread over (default 2)")
    parser.add_argument("--json", type=Path, metavar="PATH", help="write the report as JSON")
    parser.add_argument("--seed", type=int, default=0, help="seed of the random wind (default 0)")
    parser.add_argument("--nice", type=int, default=0, help="run the piece at this niceness (0 to 19)")


class RandomWind:
    """A wind that wanders: its heading and speed random-walk, and now and then a gust jumps them."""

    def __init__(self, seed: int):
        self.rng = np.random.default_rng(seed)
        self.heading = self.rng.uniform(0, 2 * np.pi)  # rad, about +z
        self.speed = 3.0  # m/s
        self.changes = 0

    def next(self, dt: float) -> tuple[float, float, float]:
        if self.rng.random() < dt / GUST_EVERY:
            self.speed = self.rng.uniform(0.0, WIND_MAX)
            self.heading = self.rng.uniform(0, 2 * np.pi)
        else:
            self.speed = float(np.clip(self.speed + self.rng.normal(0, 0.5), 0.0, WIND_MAX))
            self.heading += self.rng.normal(0, 0.15)
        lift = self.rng.normal(0, 0.05) * self.speed
        self.changes += 1
        return (self.speed * math.cos(self.heading), self.speed * math.sin(self.heading), float(lift))


def _validate(args: argparse.Namespace) -> str | None:
    if not (math.isfinite(args.minutes) and 0 < args.minutes <= 7 * 24 * 60):
        return f"--minutes: must be more than 0 and at most 10080 (a week), got {args.minutes}"
    if not 1 <= args.kites <= 2000:
        return f"--kites: must be 1 to 2000, got {args.kites}"
    if not 1 <= args.workers <= min(64, args.kites):
        return f"--workers: must be 1 to 64 and at most --kites, got {args.workers}"
    if not 0 <= args.nice <= 19:
        return f"--nice: must be 0 to 19, got {args.nice}"
    return None


def _sample(piece: Piece, samples: dict[str, list[tuple[float, int, int]]]) -> None:
    """Append (t, pid, rss bytes) for `kites up` and each of its children."""
    now = time.monotonic()
    pids = {"up": piece.proc.pid, **piece.children()}
    for name, pid in pids.items():
        rss = rss_bytes(pid)
        if rss is not None:
            samples.setdefault(name, []).append((now, pid, rss))


def memory_report(samples: dict[str, list[tuple[float, int, int]]], start: float) -> list[dict]:
    """Per process: resident memory at ``start`` (the first sample of its last pid from then on) and at the end."""
    out = []
    for name, rows in samples.items():
        pid = rows[-1][1]
        mine = [r for r in rows if r[1] == pid and r[0] >= start] or [rows[-1]]
        first, last = mine[0][2], mine[-1][2]
        out.append({"process": name, "pid": pid, "pids": len({r[1] for r in rows}),
                    "rss_start_mb": first / 2**20, "rss_end_mb": last / 2**20,
                    "rss_max_mb": max(r[2] for r in mine) / 2**20,
                    "growth_fraction": (last - first) / first})  # fmt: skip
    return out


def soak(minutes: float, kites: int, workers: int, seed: int = 0, nice: int = 0, log=print) -> dict:
    seconds = minutes * 60.0
    warmup = min(WARMUP_MAX, seconds / 6)
    with tempfile.TemporaryDirectory(prefix="kites-soak-") as folder:
        piece = Piece(Path(folder), "--kites", str(kites), "--workers", str(workers), nice=nice)
        started = time.monotonic()
        with piece:
            log(f"kites soak: the piece is up after {time.monotonic() - started:.0f} s: {piece.children()}")
            with Observer(piece.endpoint) as seen, ViewerWatch(piece.url) as client:
                return _run(piece, seen, client, seconds, warmup, kites, workers, seed, log)


def _run(piece: Piece, seen: Observer, client: ViewerWatch, seconds: float, warmup: float, kites: int,
         workers: int, seed: int, log) -> dict:  # fmt: skip
    wind = RandomWind(seed)
    stop = threading.Event()

    def blow() -> None:
        while not stop.wait(WIND_PERIOD):
            seen.put_wind(wind.next(WIND_PERIOD), origin="soak")

    deadline = time.monotonic() + 60.0

    def started() -> bool:  # every kite flies, and every worker has reported its sim time
        return len(seen.flying(time.monotonic() - 2.0)) >= kites and all(seen.status_of(w) for w in seen.alive.copy())

    while not started() and time.monotonic() < deadline:
        time.sleep(0.2)
    blower = threading.Thread(target=blow, name="kites-soak-wind", daemon=True)
    blower.start()
    samples: dict[str, list[tuple[float, int, int]]] = {}
    t0 = time.monotonic()
    crashes0, restarts0 = len(piece.exits), len(piece.restarts)
    base = seen.totals()
    sim0 = {w: (s.t, time.monotonic()) for w in seen.workers if (s := seen.status_of(w))}
    load0 = os.getloadavg()
    next_sample = next_progress = t0
    try:
        while (now := time.monotonic()) < t0 + seconds:
            if now >= next_sample:
                _sample(piece, samples)
                next_sample += SAMPLE_PERIOD
            if now >= next_progress and now > t0:
                totals = seen.totals()
                log(f"  {(now - t0) / 60:6.1f} min: {totals['frames_received'] - base['frames_received']:,} frames,"
                    f" {totals['frames_lost'] - base['frames_lost']} lost, {totals['guard_events']} guard events,"
                    f" {len(piece.exits) - crashes0} crashes, {len(piece.restarts) - restarts0} restarts;"
                    f" RSS MB " + ", ".join(f"{n} {r[-1][2] / 2**20:.0f}" for n, r in samples.items())
                    + f"; load {os.getloadavg()[0]:.1f}")  # fmt: skip
                next_progress += PROGRESS_PERIOD
            if piece.proc.poll() is not None:
                log(f"kites soak: kites up exited with {piece.proc.returncode} after {(now - t0) / 60:.1f} min")
                break
            time.sleep(min(0.5, max(0.0, min(next_sample, next_progress, t0 + seconds) - now)))
        _sample(piece, samples)
    finally:
        stop.set()
        blower.join(5.0)
    elapsed = time.monotonic() - t0
    totals = seen.totals()
    crashes = piece.exits[crashes0:]
    up_died = piece.proc.poll() is not None
    deaths = [line for _, line in piece.lines if NON_FINITE_DEATH.search(line)]
    processes = memory_report(samples, t0 + warmup)
    refused_non_finite = sum(n for reason, n in totals["rejected"].items() if "finite" in reason)
    received = totals["frames_received"] - base["frames_received"]
    lost = totals["frames_lost"] - base["frames_lost"]
    statuses = {w: seen.status_of(w) for w in sorted(seen.workers)}
    # sim seconds flown per wall second over the run, for a worker that ran all along (its sim clock kept going)
    pace = {w: (s.t - sim0[w][0]) / (time.monotonic() - sim0[w][1]) for w, s in statuses.items()
            if s and w in sim0 and s.t > sim0[w][0]}  # fmt: skip
    return {
        "minutes": elapsed / 60,
        "kites": kites,
        "non_finite": totals["non_finite"] + len(deaths) + refused_non_finite,
        "guard_events": totals["guard_events"],
        "crashes": len(crashes) + int(up_died),
        "restarts": len(piece.restarts) - restarts0,
        "frames_lost_fraction": lost / max(received + lost, 1),
        "rss_growth_fraction": max((p["growth_fraction"] for p in processes), default=0.0),
        "workers": workers,
        "unrecovered": totals["unrecovered"],
        "frames_received": received,
        "frames_lost": lost,
        "kites_seen": totals["kites_seen"],
        "rejected": totals["rejected"],
        "winds_put": wind.changes,
        "crashed": [{"process": name, "status": status, "after_s": t - t0} for t, name, status in crashes],
        "warmup_s": warmup,
        "processes": processes,
        "realtime_factor": pace,
        "viewer_client": {
            "connects": client.connects,
            "bytes": client.bytes,
            "vertex_updates": client.vertex_updates,
            "kites_in": seen.kites_drawn(),
        },  # fmt: skip
        "viewer_status": dataclasses.asdict(viewer) if (viewer := seen.viewer_status()) else None,
        "load_average": {"start": load0[0], "end": os.getloadavg()[0]},
    }


def floor_misses(report: dict) -> list[str]:
    """What the report misses of the floor (meant for 60 minutes)."""
    misses = []
    if report["non_finite"] > FLOOR["non_finite"]:
        misses.append(f"{report['non_finite']} non-finite values (floor 0)")
    if report["crashes"] > FLOOR["crashes"]:
        misses.append(f"{report['crashes']} crashes (floor 0)")
    if report["rss_growth_fraction"] > FLOOR["rss_growth_fraction"]:
        worst = max(report["processes"], key=lambda p: p["growth_fraction"])
        misses.append(f"memory grew {report['rss_growth_fraction']:.1%} ({worst['process']}; floor 10%)")
    return misses


def print_report(report: dict) -> None:
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"kites soak: {report['kites']} kites, {report['workers']} workers, "
                        f"{report['minutes']:.1f} min")  # fmt: skip
    for column in ("process", "RSS start MB", "RSS end MB", "max MB", "growth"):
        table.add_column(column, justify="left" if column == "process" else "right")
    for p in report["processes"]:
        table.add_row(p["process"], f"{p['rss_start_mb']:.1f}", f"{p['rss_end_mb']:.1f}", f"{p['rss_max_mb']:.1f}",
                      f"{p['growth_fraction']:+.1%}")  # fmt: skip
    console = Console()
    console.print(table)
    print(
        f"non-finite {report['non_finite']} · guard events {report['guard_events']} (unrecovered "
        f"{report['unrecovered']}) · crashes {report['crashes']} · restarts {report['restarts']} · frames lost "
        f"{report['frames_lost']:,} of {report['frames_received'] + report['frames_lost']:,} "
        f"({report['frames_lost_fraction']:.4%}) · memory growth {report['rss_growth_fraction']:+.1%} · "
        f"{report['winds_put']:,} winds",
        flush=True,
    )
    misses = floor_misses(report)
    verdict = "met" if not misses else "missed: " + "; ".join(misses)
    print(f"floor (0 non-finite, 0 crashes, memory growth <= 10%; meant for 60 minutes): {verdict}", flush=True)


def run(args: argparse.Namespace) -> int:
    problem = _validate(args)
    if problem:
        print(f"kites soak: {problem}", file=sys.stderr, flush=True)
        return 2
    return conclude("soak", lambda: soak(args.minutes, args.kites, args.workers, args.seed, args.nice,
                                       log=lambda line: print(line, flush=True)), print_report, args.json)  # fmt: skip
