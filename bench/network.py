"""`kites bench network`: what carrying the kites over Zenoh costs, with real processes on loopback.

A `kites router` on a free 127.0.0.1 port and real `kites sim` workers; this process is one
more client, which puts winds and subscribes to every frame. Its frame subscriber is a
callback that stamps each arrival with ``time.time()`` and decodes only the frame's header
(``codec.decode_frame_header``: no positions), so thousands of frames a second stay cheap to watch.
Every clock is this machine's ``time.time()``, so sender timestamps compare directly.

- **Wind latency**: one worker flying scenes/default.toml (three 5 x 50 kites). ``winds``
  gusts are put on ``kites/wind`` ``WIND_GAP`` apart (20 ms, not a multiple of the 16.7 ms
  frame, so they land at every phase of it), each stamped ``time=time.time()``; at the end
  the worker's status ``wind_latency_ms`` says how long each took from the put to
  ``Flock.set_wind`` on the worker's loop.
- **Frame latency**: the same worker's frames meanwhile, on its stream (``kites/sim/<worker>/stream``,
  what a display reads): arrival minus the batch's ``t_send`` (the worker's clock just before
  it encodes a frame's kites).
- **Bytes per frame**: a kite frame's share of its batch (the batch's payload over its kites;
  zenoh's own framing, a few tens of bytes a batch, not counted), over the loss window's 100
  kites (``bytes_per_frame``; the 3-kite wind worker's in ``bytes_per_frame_3_kites``).
  Mbit/s per kite = bytes * 8 * 60 / 1e6, as if every kite went at the full 60 frames/s.
- **Encoding error**: in this process, bench.release's kite released in gusty wind (a new
  gust every frame, ``Gusts``), every frame through a ``codec.StreamEncoder`` and decoder:
  the largest 3D distance between a decoded and an exact point. The stream promises at most
  sqrt(3)/2 of its 1 mm quantum, frame after frame (its residuals are exact).
- **Loss**: ``kites`` kites at 60 fps, at most ``KITES_PER_WORKER`` a worker, each worker one
  site of scenes/igrid2002.toml (``--kites-of SITE --kites N``: distinct kite names). After
  a warm-up, every frame that arrives within the window is counted against its kite's seq
  numbers: ``loss_fraction = missing / expected``. The workers' statuses over the window say
  whether they kept up (``realtime_factor`` about 1, ``behind`` false) and how many frames
  they sent; the frames sent between a worker's first and last status in the window (by
  ``frames_sent``) are matched with the frames received whose ``t_send`` falls between the
  two statuses' ``t_send``.

    kites bench network [--quick] [--json PATH]
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import zenoh

import fabric
from bench import release
from bench.release import fmt
from bench.viewer import _spawn, _stop, _wait_line, cpu_seconds
from kite import codec, keys, sequence
from kite.scene import load_scene
from sim.status import STATUS_PERIOD

ROOT = Path(__file__).resolve().parents[1]
WIND_SCENE = ROOT / "scenes" / "default.toml"
LOSS_SCENE = ROOT / "scenes" / "igrid2002.toml"
FPS = 60.0  # both scenes' frame rate
WIND_GAP = 0.02  # s between two winds
KITES_PER_WORKER = 50  # one worker steps about 100 kites' worth on one core (bench capacity): leave room
GUST_MEAN = (0.0, 3.0, 0.5)  # m/s
GUST_SIGMA = 2.0  # m/s, per component, about the mean
GUST_TAU = 0.5  # s, how long a gust lasts
START_TIMEOUT = 120.0  # s: a first start compiles the numba kernels
STATUS_TIMEOUT = 5.0  # s: a status comes every 0.5 s
FLOOR_MBIT_PER_KITE = 0.25
FLOOR_ENCODING_ERROR_M = 1e-3
FLOOR_WIND_P99_MS = 5.0
FLOOR_LOSS = 1e-3


@dataclass(frozen=True)
class Plan:
    winds: int  # put, WIND_GAP apart
    kites: int  # flown at once for the loss
    warmup_s: float  # before the loss window
    loss_s: float  # the loss window
    encoding_frames: int  # encoded and decoded in process


FULL = Plan(winds=200, kites=100, warmup_s=3.0, loss_s=10.0, encoding_frames=600)
QUICK = Plan(winds=50, kites=100, warmup_s=2.0, loss_s=5.0, encoding_frames=300)
SMOKE = Plan(winds=20, kites=10, warmup_s=1.0, loss_s=2.0, encoding_frames=60)


class Gusts:
    """A gusty wind: each component an Ornstein-Uhlenbeck process about ``GUST_MEAN`` (m/s)."""

    def __init__(self, seed: int):
        self._rng = np.random.default_rng(seed)
        self.wind = np.array(GUST_MEAN)

    def next(self, dt: float) -> tuple[float, float, float]:
        """The wind ``dt`` s later."""
        pull = dt / GUST_TAU
        self.wind += pull * (GUST_MEAN - self.wind) + GUST_SIGMA * math.sqrt(2 * pull) * self._rng.normal(size=3)
        return tuple(float(c) for c in self.wind)


class FrameTap:
    """Every kite frame that arrives on a stream, as (arrival, worker, kite, seq, t_send, bytes); times in unix s.

    Called on Zenoh's callback thread; it only decodes the batch's header and appends a row per
    kite, ``bytes`` its share of the batch."""

    def __init__(self):
        self.frames: list[tuple[float, str, str, int, float, float]] = []

    def __call__(self, sample: zenoh.Sample) -> None:
        arrival = time.time()
        head = codec.decode_batch_header(sample.payload.to_bytes())
        share = head.nbytes / len(head.kites)
        if head.seg == 0:
            self.frames += [(arrival, head.worker, k, s, head.t_send, share) for k, s in zip(head.kites, head.seqs,
                                                                                              strict=True)]  # fmt: skip

    def of(self, workers, t0: float, t1: float) -> list[tuple[float, str, str, int, float, float]]:
        """The frames of ``workers`` that arrived between ``t0`` and ``t1``."""
        workers = set(workers)
        return [f for f in list(self.frames) if t0 <= f[0] <= t1 and f[1] in workers]


class Statuses:
    """The workers' statuses, in arrival order per worker, from a ring channel polled here."""

    def __init__(self, session: zenoh.Session):
        self._subscriber = session.declare_subscriber(keys.STATUS_ALL, zenoh.handlers.RingChannel(1024))
        self.seen: dict[str, list[codec.Status]] = {}
        self.rejections = codec.Rejections()

    def poll(self) -> None:
        while (sample := self._subscriber.try_recv()) is not None:
            try:
                status = codec.decode_status(sample.payload.to_bytes())
            except codec.Rejected as e:
                self.rejections.add(str(sample.key_expr), e)
                continue
            self.seen.setdefault(status.worker, []).append(status)

    def wait(self, worker: str, predicate=lambda s: True, timeout: float = STATUS_TIMEOUT) -> codec.Status | None:
        """The first status of ``worker`` from now on that ``predicate`` holds for; None after ``timeout`` s."""
        self.poll()
        start = len(self.seen.get(worker, ()))
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            self.poll()
            match = next((s for s in self.seen.get(worker, ())[start:] if predicate(s)), None)
            if match is not None:
                return match
            time.sleep(0.02)
        return None

    def last(self, worker: str) -> codec.Status | None:
        self.poll()
        return (self.seen.get(worker) or [None])[-1]


class Processes:
    """The router and the workers this benchmark starts: logs in ``folder``; all stopped on exit."""

    def __init__(self, folder: Path):
        self.folder = folder
        self.procs: dict[str, subprocess.Popen] = {}

    def __enter__(self) -> Processes:
        return self

    def __exit__(self, *_exc) -> None:
        _stop(list(reversed(self.procs.values())))

    def router(self) -> str:
        endpoint = f"tcp/127.0.0.1:{fabric.free_port()}"
        out = self.folder / "router.out"
        state = self.folder / "router.msgpack"
        proc = _spawn([*_kites("router"), "--listen", endpoint, "--state", str(state)], out)
        self.procs["router"] = proc
        _wait_line(out, "listening on", proc, 30)
        return endpoint

    def start_worker(self, name: str, endpoint: str, scene: Path, *options: str) -> None:
        """Start worker ``name``; ``ready`` waits for it."""
        argv = [*_kites("sim"), "--connect", endpoint, "--scene", str(scene), "--name", name, *options]
        self.procs[name] = _spawn(argv, self.folder / f"{name}.out")

    def ready(self, name: str) -> None:
        _wait_line(self.folder / f"{name}.out", ": ready, flying ", self.procs[name], START_TIMEOUT)

    def stop(self, name: str) -> None:
        _stop([self.procs.pop(name)])

    def cpu_s(self, name: str) -> float:
        return cpu_seconds(self.procs[name].pid)


def _kites(*words: str) -> list[str]:
    return [sys.executable, "-m", "piece.cli", *words]


def _percentiles_ms(seconds) -> tuple[float | None, float | None]:
    """(p50, p99) in ms of latencies in s; (None, None) without any."""
    if len(seconds) == 0:
        return None, None
    p50, p99 = np.percentile(1e3 * np.asarray(seconds, float), [50, 99])
    return float(p50), float(p99)


# -- the measurements -----------------------------------------------------------------------


def encoding_error(frames: int, progress) -> dict:
    """Fly bench.release's kite in gusts and code every frame: the worst 3D error (m) and the mean size."""
    spec = release.full_kite()
    gusts = Gusts(seed=0)
    flock = release.release(spec, "verlet", "auto", dtype=np.float32, wind=GUST_MEAN)
    steps = max(1, round(release.FRAME_S / flock.dt))
    encoder, decoder = codec.StreamEncoder("bench", spec.rows, spec.cols), codec.StreamDecoder()
    worst, sizes = 0.0, []
    task = progress.add_task("encoding error, a kite in gusts", total=frames)
    for seq in range(frames):
        flock.set_wind(gusts.next(release.FRAME_S))
        flock.step(steps)
        exact = flock.x.astype(np.float64)  # (1, N, 3) m, what a worker encodes
        (payload,) = encoder.encode(flock.x, np.arange(1), ["gusty"], [seq], flock.time, time.time(), None)
        decoded = decoder.decode(payload).positions[0].astype(np.float64)
        worst = max(worst, float(np.linalg.norm(decoded - exact[0], axis=1).max()))
        sizes.append(len(payload))
        progress.advance(task)
    return {"max_encoding_error_m": worst, "bytes_per_frame_gusty": float(np.mean(sizes)), "encoding_frames": frames}


def wind_and_frames(plan: Plan, procs: Processes, endpoint: str, session, tap: FrameTap, statuses: Statuses,
                    progress) -> dict:  # fmt: skip
    """Wind latency from the worker's status; frame latency and size from the tap, meanwhile."""
    name = "net-wind"
    task = progress.add_task(f"wind latency: {plan.winds} winds {WIND_GAP * 1e3:g} ms apart", total=plan.winds)
    procs.start_worker(name, endpoint, WIND_SCENE)
    procs.ready(name)
    first = statuses.wait(name, timeout=START_TIMEOUT)
    if first is None:
        raise RuntimeError(f"{name} is ready but sends no status")
    gusts = Gusts(seed=1)
    t0 = time.time()
    start = time.monotonic()
    for i in range(plan.winds):
        time.sleep(max(0.0, start + i * WIND_GAP - time.monotonic()))
        session.put(keys.WIND, codec.encode_wind(gusts.next(WIND_GAP), origin="bench-network", time=time.time()))
        progress.advance(task)
    wanted = first.wind_applied + plan.winds
    status = statuses.wait(name, lambda s: s.wind_applied >= wanted) or statuses.last(name)
    t1 = time.time()
    procs.stop(name)
    frames = tap.of([name], t0, t1)
    frame_p50, frame_p99 = _percentiles_ms([f[0] - f[4] for f in frames])
    wind = status.wind_latency_ms
    size = float(np.mean([f[5] for f in frames])) if frames else math.nan
    return {
        "wind_latency_ms_p50": wind.p50,
        "wind_latency_ms_p99": wind.p99,
        "wind_latency_ms_max": wind.max,
        "winds_sent": plan.winds,
        "winds_applied": status.wind_applied - first.wind_applied,
        "winds_timed": wind.n,
        "frame_latency_ms_p50": frame_p50,
        "frame_latency_ms_p99": frame_p99,
        "frame_latency_frames": len(frames),
        "frame_latency_kites": len(first.kites),
        "bytes_per_frame_3_kites": size,
    }


def shares(kites: int, sites: list[str]) -> list[tuple[str, int]]:
    """(site, kites) per worker: as few workers as KITES_PER_WORKER allows, the kites split evenly."""
    workers = max(1, math.ceil(kites / KITES_PER_WORKER))
    if workers > len(sites):
        raise ValueError(f"kites: at most {KITES_PER_WORKER * len(sites)} ({len(sites)} sites), got {kites}")
    return [(sites[i], kites // workers + (i < kites % workers)) for i in range(workers)]


def loss(plan: Plan, procs: Processes, endpoint: str, tap: FrameTap, statuses: Statuses, progress) -> dict:
    """``plan.kites`` kites through the router: seq gaps, what the workers sent, whether they kept up."""
    sites = list(dict.fromkeys(k.site for k in load_scene(LOSS_SCENE).kites))
    workers = {f"net-{site.lower()}": (site, n) for site, n in shares(plan.kites, sites)}
    starting = progress.add_task(f"loss: starting {len(workers)} workers, {plan.kites} kites", total=len(workers))
    for name, (site, n) in workers.items():
        procs.start_worker(name, endpoint, LOSS_SCENE, "--site", site, "--kites-of", site, "--kites", str(n))
    for name in workers:
        procs.ready(name)
        if statuses.wait(name, timeout=START_TIMEOUT) is None:
            raise RuntimeError(f"{name} is ready but sends no status")
        progress.advance(starting)
    window = progress.add_task(f"loss: {plan.warmup_s:g} s warm-up, {plan.loss_s:g} s counted",
                               total=plan.warmup_s + plan.loss_s)  # fmt: skip
    time.sleep(plan.warmup_s)
    progress.advance(window, plan.warmup_s)
    cpu0, bench_cpu0 = {name: procs.cpu_s(name) for name in ("router", *workers)}, time.process_time()
    t0 = time.time()
    while (now := time.time()) < t0 + plan.loss_s:
        statuses.poll()
        time.sleep(min(0.1, t0 + plan.loss_s - now))
        progress.update(window, completed=plan.warmup_s + min(plan.loss_s, time.time() - t0))
    t1 = time.time()
    cpu = {name: (procs.cpu_s(name) - cpu0[name]) / (t1 - t0) for name in cpu0}
    bench_cpu = (time.process_time() - bench_cpu0) / (t1 - t0)
    for name in workers:  # the statuses that close the window
        statuses.wait(name, lambda s: s.t_send > t1)
    for name in workers:
        procs.stop(name)

    rows = [_worker_row(name, site, n, statuses.seen.get(name, []), tap.of([name], 0, math.inf), t0, t1, cpu[name])
            for name, (site, n) in workers.items()]  # fmt: skip
    expected, missing = sum(r["frames_expected"] for r in rows), sum(r["frames_missing"] for r in rows)
    window = tap.of(workers, t0, t1)
    p50, p99 = _percentiles_ms([f[0] - f[4] for f in window])
    size = float(np.mean([f[5] for f in window])) if window else math.nan
    return {
        "bytes_per_frame": size,
        "mbit_per_s_per_kite": size * 8 * FPS / 1e6,
        "loss_fraction_100_kites": missing / expected if expected else math.nan,
        "kites": plan.kites,
        "kites_seen": sum(r["kites_seen"] for r in rows),
        "duration_s": t1 - t0,
        "warmup_s": plan.warmup_s,
        "frames_expected": expected,
        "frames_received": expected - missing,
        "frames_missing": missing,
        "frames_at_60_fps": plan.kites * FPS * (t1 - t0),
        "frames_sent_by_workers": sum(r["frames_sent"] for r in rows),
        "frames_received_of_sent": sum(r["frames_received_of_sent"] for r in rows),
        "frame_latency_ms_p50_loaded": p50,
        "frame_latency_ms_p99_loaded": p99,
        "realtime_factor_min": min((r["realtime_factor_min"] for r in rows if r["statuses"]), default=None),
        "behind": any(r["behind"] for r in rows),
        "router_cpu_fraction": cpu["router"],
        "bench_cpu_fraction": bench_cpu,
        "workers": rows,
    }


def _worker_row(name: str, site: str, kites: int, seen: list[codec.Status], frames, t0: float, t1: float,
                cpu: float) -> dict:  # fmt: skip
    """One worker over the window [t0, t1]: seq gaps in what arrived, its statuses' view, sent against received.

    ``frames``: every frame of the worker that arrived; ``seen``: its statuses.
    """
    seqs: dict[str, list[int]] = {}
    for f in frames:
        if t0 <= f[0] <= t1:
            seqs.setdefault(f[2], []).append(f[3])
    losses = [sequence.count(s) for s in seqs.values()]
    expected, received = sum(c.expected for c in losses), sum(c.received for c in losses)
    inside = [s for s in seen if t0 <= s.t_send <= t1 + STATUS_PERIOD + 0.1]  # the last closes the window
    first, last = (inside[0], inside[-1]) if len(inside) >= 2 else (None, None)
    return {
        "worker": name,
        "site": site,
        "kites": kites,
        "kites_seen": len(seqs),
        "frames_expected": expected,
        "frames_missing": expected - received,
        "statuses": len(inside),
        "realtime_factor_min": min((s.realtime_factor for s in inside), default=None),
        "realtime_factor_mean": float(np.mean([s.realtime_factor for s in inside])) if inside else None,
        "behind": any(s.behind for s in inside),
        "load_mean": float(np.mean([s.load for s in inside])) if inside else None,
        "frames_sent": last.frames_sent - first.frames_sent if first else 0,
        "frames_received_of_sent": sum(1 for f in frames if first and first.t_send < f[4] <= last.t_send),
        "cpu_fraction": cpu,
    }


def measure(plan: Plan, progress) -> dict:
    result = {"fps": FPS, "encoding": codec.STREAM_ENCODING, "key_every": codec.KEY_EVERY,
              "plan": dataclasses.asdict(plan)}  # fmt: skip
    result.update(encoding_error(plan.encoding_frames, progress))
    with tempfile.TemporaryDirectory(prefix="kites-bench-network-") as tmp, Processes(Path(tmp)) as procs:
        endpoint = procs.router()
        with fabric.open_session("client", connect=[endpoint]) as session:
            tap = FrameTap()
            frames = session.declare_subscriber(keys.STREAMS_ALL, tap)
            try:
                statuses = Statuses(session)
                result.update(wind_and_frames(plan, procs, endpoint, session, tap, statuses, progress))
                result.update(loss(plan, procs, endpoint, tap, statuses, progress))
            finally:
                frames.undeclare()  # before the session closes: a callback left declared hangs the exit
    wind_p99, loss_fraction = result["wind_latency_ms_p99"], result["loss_fraction_100_kites"]
    result["floors"] = {
        "mbit_per_s_per_kite_le_0_25": result["mbit_per_s_per_kite"] <= FLOOR_MBIT_PER_KITE,
        "max_encoding_error_le_1mm": result["max_encoding_error_m"] <= FLOOR_ENCODING_ERROR_M,
        "wind_latency_p99_le_5ms": wind_p99 is not None and wind_p99 <= FLOOR_WIND_P99_MS,
        "loss_lt_0_1_percent": loss_fraction < FLOOR_LOSS,  # False for nan
    }
    return result


# -- output -------------------------------------------------------------------------------------


def print_tables(result: dict) -> None:
    f = result["floors"]
    t = release.table(f"Kites over Zenoh on loopback, one `kites router`, {os.cpu_count()} cores", "measure", "value",
                      "floor", "met")  # fmt: skip

    def row(label: str, value: str, floor: str = "", met: bool | None = None) -> None:
        t.add_row(label, value, floor, "" if met is None else fmt(met))

    def pair(low, high) -> str:
        return f"{fmt(low)} / {fmt(high)}"

    row(f"wind latency p50 / p99 (ms), {result['winds_applied']} of {result['winds_sent']} winds applied",
        pair(result["wind_latency_ms_p50"], result["wind_latency_ms_p99"]), f"p99 <= {FLOOR_WIND_P99_MS:g}",
        f["wind_latency_p99_le_5ms"])  # fmt: skip
    row("  the slowest wind (ms)", fmt(result["wind_latency_ms_max"]))
    row(f"frame latency p50 / p99 (ms), {result['frame_latency_kites']} kites",
        pair(result["frame_latency_ms_p50"], result["frame_latency_ms_p99"]))  # fmt: skip
    row(f"  the same with {result['kites']} kites",
        pair(result["frame_latency_ms_p50_loaded"], result["frame_latency_ms_p99_loaded"]))  # fmt: skip
    row(f"bytes per kite frame (stream, 5 x 50 points), {result['kites']} kites", fmt(result["bytes_per_frame"], 4))
    row("  3 kites on one worker", fmt(result["bytes_per_frame_3_kites"], 4))
    row("  one kite in gusts, in process", fmt(result["bytes_per_frame_gusty"], 4))
    row(f"Mbit/s per kite at {FPS:g} fps", fmt(result["mbit_per_s_per_kite"]), f"<= {FLOOR_MBIT_PER_KITE:g}",
        f["mbit_per_s_per_kite_le_0_25"])  # fmt: skip
    row(f"largest encoding error (mm), {result['encoding_frames']} frames in gusts",
        fmt(1e3 * result["max_encoding_error_m"]), f"<= {FLOOR_ENCODING_ERROR_M * 1e3:g}",
        f["max_encoding_error_le_1mm"])  # fmt: skip
    row(f"frames lost, {result['kites']} kites at {FPS:g} fps for {result['duration_s']:.1f} s",
        f"{fmt(100 * result['loss_fraction_100_kites'])} % ({result['frames_missing']} of {result['frames_expected']})",
        f"< {FLOOR_LOSS * 100:g} %", f["loss_lt_0_1_percent"])  # fmt: skip
    row("  sent (the workers' statuses) / of those received",
        pair(result["frames_sent_by_workers"], result["frames_received_of_sent"]))  # fmt: skip
    row("  slowest realtime factor; behind", f"{fmt(result['realtime_factor_min'])}; {fmt(result['behind'])}",
        "~1; no")  # fmt: skip
    row("  CPU of the router / of this process, watching (of a core)",
        pair(result["router_cpu_fraction"], result["bench_cpu_fraction"]))  # fmt: skip
    release.console.print(t)

    w = release.table("Workers during the loss window", "worker", "kites", "realtime factor min / mean", "behind",
                      "loop load", "CPU (of a core)", "lost / expected", "sent / received")  # fmt: skip
    for r in result["workers"]:
        w.add_row(r["worker"], str(r["kites"]), pair(r["realtime_factor_min"], r["realtime_factor_mean"]),
                  fmt(r["behind"]), fmt(r["load_mean"]), fmt(r["cpu_fraction"]),
                  pair(r["frames_missing"], r["frames_expected"]),
                  pair(r["frames_sent"], r["frames_received_of_sent"]))  # fmt: skip
    release.console.print(w)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    release.add_common_arguments(parser, "50 winds and a 5 s loss window instead of 200 and 10 s (under a minute)")


def run(args: argparse.Namespace) -> int:
    def note(plan: Plan) -> str:
        return f"; {plan.kites} kites for the loss, {plan.winds} winds"

    return release.run_planned(args, (SMOKE, QUICK, FULL), measure, print_tables, note)
