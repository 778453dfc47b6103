"""`kites bench collisions`: kites crowded in a turning wind, with and without contacts (kite/collide.py).

The crowd: N default tails in a line across the wind, 0.7 m apart (a 0.61 m tail leaves 9 cm
between neighbours), every other one 1.5 m higher and half a spacing over, over the floor, in a
2 m/s wind that turns once in 20 s (``wind.turn_period``): as it turns, the tails swing into
their neighbours and the upper tier droops onto the lower. Flown as a worker flies it (every flock
brought to a 60 fps clock, guarded, ``sim.fleet.Fleet.step``), as fast as it goes, for each
mode:

- ``off``: no ``[collisions]`` table, the tails pass through each other (the 2002 piece);
- ``within``: ``[collisions]`` with ``within = true``: one worker's kites touch.

After every frame, the measure (``kite.collide.count_penetrating``, not timed): a frame
penetrates if a point of one kite is within half the thickness of another kite's surface, or
crossed one of its faces since the frame before. Reported per row: the share of frames that
penetrate, the frames a second the kites reach (frames over the wall time of the stepping and
the contacts), and the collision work per kite step (the broad and narrow phases), beside what
stepping a frame in parts costs over stepping it in one call: the ``off`` row of the same size
is the uncollided step.

- ``async`` and ``sync`` (between workers, sim/contacts.py): the same crowd split over two real
  `kites sim` workers (every other kite to each, so neighbours are on different workers, each
  worker's kites also touching each other), over one router on loopback (``delay_ms`` 0) and,
  as root with `kites netlab`, over a link of 50 ms and of 130 ms (one site behind the delay, the
  other beside the router: a message between the workers takes the delay one way). Measured from
  the workers' status, watched until both have flown the row's sim seconds (a number of frames,
  at most ``Plan.wall_max`` of wall time): ``remote_penetrating`` (of the frames with the other's
  kites near, the share with a kite inside one of theirs; in sync taken at each frame's start,
  where both workers have the same states), the frames a second the kites reach (60 times the
  real-time factor), the collision work per kite step, and in sync how long a frame waited for
  the other (beside what lockstep allows: a frame per one-way delay, 1/RTT if it waited a round
  trip).

    kites bench collisions [--quick] [--json PATH] [--plot PATH]

JSON: ``{"rows": [{"mode", "delay_ms", "kites", "penetrating_frames", "fps",
"collision_us_per_kite_step", ...}], ...}``.
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from rich.markup import escape

from bench import release
from bench.release import fmt
from kite.collide import Bodies, count_penetrating
from kite.scene import parse_scene
from kite.spec import KiteSpec
from sim.fleet import Fleet

FPS = 60
SPACING = 0.7  # m between heads across the wind
TIER_M = 1.5  # m the upper tier's heads are higher
WIND = 2.0  # m/s
TURN_S = 20.0  # s a turn of the wind
MODES = ("off", "within")
BETWEEN = ("async", "sync")


@dataclass(frozen=True)
class Plan:
    seconds: dict[int, float]  # sim seconds per crowd size, one worker
    # sim seconds watched per crowd size (kites per worker), two workers: a number of frames, not a
    # wall time (a faster build, or a shorter link, would otherwise see more of the flight), at most
    # ``wall_max`` s of wall time (a sync row over a 130 ms link flies at a twentieth of real time)
    between: dict[int, float]
    delays_ms: tuple[float, ...]  # links between the workers (0: loopback; others need root and netlab)
    wall_max: float = 300.0


FULL = Plan({2: 60.0, 64: 60.0, 256: 20.0}, {2: 30.0, 64: 30.0, 256: 20.0}, (0.0, 50.0, 130.0))
QUICK = Plan({2: 12.0, 64: 12.0, 256: 4.0}, {2: 12.0, 64: 12.0}, (0.0, 50.0, 130.0), 150.0)
SMOKE = Plan({2: 0.5, 8: 0.5}, {2: 4.0}, (0.0,), 30.0)


def crowd_scene(kites: int, mode: str, sites: int = 1) -> str:
    """The crowd's scene file text (the module docstring); with ``sites`` 2, every other kite from
    site "A" and "B" (a worker each) and ``mode`` the [collisions] mode between them."""
    lines = [
        '[scene]\nname = "crowd"',
        f"[wind]\nvelocity = [{WIND}, 0.0, 0.0]\nturn_period = {TURN_S}",
        "[[planes]]\npoint = [0.0, 0.0, 0.0]\nnormal = [0.0, 0.0, 1.0]",
    ]
    if mode in BETWEEN:
        lines.append(f'[collisions]\nmode = "{mode}"\nwithin = true')
    elif mode != "off":
        lines.append("[collisions]\nwithin = true")
    for i in range(kites):
        y = (i // 2) * SPACING + 0.5 * SPACING * (i % 2)
        site = f'\nsite = "{"AB"[i % 2]}"' if sites == 2 else ""
        lines.append(f'[[kites]]\nname = "k{i}"{site}\nhead = [0.0, {y:.3f}, {3.0 + TIER_M * (i % 2):.2f}]')
    return "\n\n".join(lines) + "\n"


def fly(kites: int, mode: str, seconds: float, progress=None, task=None) -> dict:
    """One row: the crowd of ``kites`` in ``mode`` for ``seconds`` of sim time."""
    fleet = Fleet(parse_scene(crowd_scene(kites, mode), f"crowd-{kites}-{mode}"))
    fleet.wave_epoch = 0.0  # the turning wind starts along +x, the same in every row
    flock = fleet.batches[0].flock
    period = 1.0 / FPS
    fleet.sim_time += period
    fleet.step()  # compiles (or loads) the kernels outside the timing
    frames = round(seconds * FPS)
    before = flock._x.copy()
    penetrating = worst = kite_steps = 0
    wall = 0.0
    collision0 = fleet.collision_s
    for f in range(frames):
        fleet.sim_time += period
        t0 = time.perf_counter()
        _, ks = fleet.step()
        wall += time.perf_counter() - t0
        kite_steps += ks
        points = count_penetrating([Bodies.of_flock(flock)], [before], cross_only=False)
        np.copyto(before, flock._x)
        penetrating += points > 0
        worst = max(worst, points)
        if progress is not None and f % 30 == 0:
            progress.update(task, completed=f + 1)
    if progress is not None:
        progress.update(task, completed=frames)
    collision_s = fleet.collision_s - collision0
    return {
        "mode": mode,
        "delay_ms": 0.0,
        "kites": kites,
        "seconds": seconds,
        "frames": frames,
        "penetrating_frames": penetrating / max(frames, 1),
        "penetrating_frame_count": int(penetrating),
        "most_penetrating_points": int(worst),
        "fps": frames / wall if wall > 0 else None,
        "collision_us_per_kite_step": 1e6 * collision_s / max(kite_steps, 1),
        "step_us_per_kite_step": 1e6 * (wall - collision_s) / max(kite_steps, 1),
        "total_us_per_kite_step": 1e6 * wall / max(kite_steps, 1),
        "contacts": int(fleet.contacts),
        "guard_events": int(fleet.guard_events),
        "fast_tier": flock.uses_blocks(kites),
    }


def _between_row(mode: str, kites: int, delay_ms: float, seen: dict, wall: float) -> dict:
    """A row of ``mode`` between two workers from their statuses ``seen`` (worker -> list), watched
    for ``wall`` s."""
    last = {w: ss[-1] for w, ss in seen.items() if ss}
    flown = [ss[-1].t - ss[0].t for ss in seen.values() if ss]
    window = {w: ss[len(ss) // 3 :] for w, ss in seen.items() if ss}  # past the start
    rf = [s.realtime_factor for ss in window.values() for s in ss]
    kite_steps = [s.kite_steps_per_s for ss in window.values() for s in ss]
    cost = [s.collision_cost_ms for ss in window.values() for s in ss]
    fps = FPS * statistics.mean(rf) if rf else None
    per_frame = statistics.mean(kite_steps) / fps if kite_steps and fps else None
    waits = [s.lockstep_wait_ms for s in last.values()]
    return {
        "mode": mode,
        "delay_ms": delay_ms,
        "kites": kites,
        "seconds": min(flown) if flown else 0.0,  # of sim time, the slower worker's
        "wall_seconds": wall,
        "penetrating_frames": statistics.mean(s.remote_penetrating for s in last.values()) if last else None,
        "fps": fps,
        "collision_us_per_kite_step": 1e3 * statistics.mean(cost) / per_frame if cost and per_frame else None,
        "remote_kites": max((s.remote_kites for s in last.values()), default=0),
        "lockstep_wait_ms": statistics.mean(waits) if waits and mode == "sync" else None,
        "lockstep_fps_one_way": 1e3 / delay_ms if delay_ms else None,
        "lockstep_fps_rtt": 1e3 / (2 * delay_ms) if delay_ms else None,
        "guard_events": sum(s.guard_events for s in last.values()),
        "workers_reporting": len(last),
    }


def _watch(endpoint: str, seconds: float, wall_max: float, progress, task) -> tuple[dict, float]:
    """Every worker's statuses, through a client of the router at ``endpoint``, until both workers
    have flown ``seconds`` of sim time since they were first heard (or ``wall_max`` s have gone);
    and the wall time that took."""
    from bench.network import Statuses
    from fabric import open_session

    with open_session("client", endpoint) as session:
        statuses = Statuses(session)
        t0 = time.monotonic()
        while time.monotonic() - t0 < wall_max:
            statuses.poll()
            seen = [ss for ss in statuses.seen.values() if ss]
            flown = min((ss[-1].t - ss[0].t for ss in seen), default=0.0) if len(seen) >= 2 else 0.0
            progress.update(task, completed=min(seconds, flown))
            if flown >= seconds:
                break
            time.sleep(0.1)
        statuses.poll()
        return {w: list(ss) for w, ss in statuses.seen.items()}, time.monotonic() - t0


def fly_between(mode: str, kites: int, delay_ms: float, seconds: float, folder: Path, progress,
                wall_max: float = 300.0) -> dict:  # fmt: skip
    """A row of the crowd of ``kites`` per worker on two workers in ``mode``, on loopback (delay 0) or
    over a `kites netlab` link of ``delay_ms``; watched for ``seconds`` of sim time once both fly
    (at most ``wall_max`` s)."""
    from bench.network import Processes

    scene = folder / f"crowd-{mode}-{kites}.toml"
    scene.write_text(crowd_scene(2 * kites, mode, sites=2))
    task = progress.add_task(f"{kites} + {kites} kites, {mode}, {delay_ms:g} ms", total=seconds)
    if delay_ms == 0:
        with Processes(folder) as procs:
            endpoint = procs.router()
            for site in "AB":
                procs.start_worker(site.lower(), endpoint, scene, "--site", site, "--kites-of", site)
            for site in "AB":
                procs.ready(site.lower())
            seen, wall = _watch(endpoint, seconds, wall_max, progress, task)
        return _between_row(mode, kites, delay_ms, seen, wall)
    out = folder / f"netlab-{mode}-{kites}-{delay_ms:g}.out"
    argv = [sys.executable, "-m", "piece.cli", "netlab", "--link", f"A:delay={delay_ms:g}ms", "--link", "B:delay=0ms",
            "--scene", str(scene), "--no-viewer", "--transport", "tcp", "--state-dir", str(folder / "netlab"),
            "--exit-after", str(wall_max + 60)]  # fmt: skip
    with open(out, "w") as log:
        proc = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    try:
        deadline = time.monotonic() + 120
        while "kites netlab: running" not in out.read_text():
            if proc.poll() is not None or time.monotonic() > deadline:
                return {**_between_row(mode, kites, delay_ms, {}, 0.0), "error": out.read_text()[-400:]}
            time.sleep(0.2)
        seen, wall = _watch("tcp/10.77.0.2:7447", seconds, wall_max, progress, task)
    finally:
        proc.terminate()
        try:
            proc.wait(60)
        except subprocess.TimeoutExpired:
            proc.kill()
    return _between_row(mode, kites, delay_ms, seen, wall)


def netlab_missing() -> str | None:
    """Why `kites netlab` cannot run here (not root, no netfilterqueue), or None."""
    import os

    if os.geteuid() != 0:
        return "needs root"
    try:
        import netfilterqueue  # noqa: F401
    except ImportError:
        return "needs the netfilterqueue package (pip install 'kites[netlab]')"
    return None


def measure(plan: Plan, progress) -> dict:
    rows = []
    for kites, seconds in plan.seconds.items():
        for mode in MODES:
            task = progress.add_task(f"{kites} kites, {mode}", total=round(seconds * FPS))
            rows.append(fly(kites, mode, seconds, progress, task))
    missing = netlab_missing()
    with tempfile.TemporaryDirectory(prefix="kites-bench-collisions-") as tmp:
        for delay in plan.delays_ms:
            if delay and missing:
                continue
            for kites, seconds in plan.between.items():
                for mode in BETWEEN:
                    rows.append(fly_between(mode, kites, delay, seconds, Path(tmp), progress, plan.wall_max))
    by = {(r["mode"], r["kites"]): r for r in rows}
    for r in rows:  # what contacts cost against the uncollided step of the same crowd
        off = by.get(("off", r["kites"]))
        r["work_over_uncollided_step"] = (
            (r["total_us_per_kite_step"] - off["total_us_per_kite_step"]) / off["total_us_per_kite_step"]
            if off and r["mode"] == "within" else None
        )  # fmt: skip
    within64 = by.get(("within", 64))
    between = {(r["mode"], r["delay_ms"], r["kites"]): r for r in rows if r["mode"] in BETWEEN}
    result = {"rows": rows, "fps_target": FPS, "spacing_m": SPACING, "wind_m_s": WIND, "turn_period_s": TURN_S,
              "netlab": missing or "ran"}  # fmt: skip
    if within64 is not None:
        result["floors"] = {
            "within: 0 penetrating frames, 64 kites crowded": within64["penetrating_frame_count"] == 0,
            "within: collision work at most half an uncollided step, in blocks": (
                within64["fast_tier"] and within64["work_over_uncollided_step"] <= 0.5
            ),
        }
    floors = result.setdefault("floors", {})

    # Every crowd size that ran: a floor holds only if it holds in each.
    def measured(mode: str, delay: float) -> list[dict]:
        return [
            r for (m, d, _), r in between.items() if (m, d) == (mode, delay) and r["penetrating_frames"] is not None
        ]

    for delay in (0.0, 50.0):
        if rs := measured("sync", delay):
            floors[f"sync: 0 penetrating frames over {delay:g} ms"] = all(r["penetrating_frames"] == 0 for r in rs)
    if rs := measured("async", 0.0):
        floors["async on loopback: under 5 % penetrating frames"] = all(r["penetrating_frames"] < 0.05 for r in rs)
    return result


def print_tables(result: dict) -> None:
    t = release.table(
        f"Crowds in a turning wind ({result['wind_m_s']:g} m/s, a turn in {result['turn_period_s']:g} s)",
        "mode", "kites", "s", "penetrating", "points", "fps", "contacts us", "step us", "over off", "contacts",
        "guard", "blocks", caption="us: per kite step; over off: all the work over the uncollided step's, less 1",
    )  # fmt: skip
    for r in result["rows"]:
        if r["mode"] not in MODES:
            continue
        t.add_row(r["mode"], str(r["kites"]), f"{r['seconds']:g}", f"{r['penetrating_frames']:.1%}",
                  str(r["most_penetrating_points"]), fmt(r["fps"], 3), fmt(r["collision_us_per_kite_step"], 3),
                  fmt(r["step_us_per_kite_step"], 3), fmt(r["work_over_uncollided_step"], 3), str(r["contacts"]),
                  str(r["guard_events"]), fmt(r["fast_tier"]))  # fmt: skip
    release.console.print(t)
    t = release.table("Between two workers (every other kite on each)", "mode", "delay ms", "kites each", "sim s",
                      "wall s", "penetrating", "fps", "contacts us", "waits ms", "lockstep bound fps", "near kites",
                      "guard", caption="penetrating: of the frames with the other's kites near; "
                      "lockstep bound: a frame per one-way delay (per RTT)")  # fmt: skip
    for r in result["rows"]:
        if r["mode"] not in BETWEEN:
            continue
        bound = f"{r['lockstep_fps_one_way']:.3g} ({r['lockstep_fps_rtt']:.3g})" if r["lockstep_fps_one_way"] else "-"
        pen = "-" if r["penetrating_frames"] is None else f"{r['penetrating_frames']:.1%}"
        t.add_row(r["mode"], f"{r['delay_ms']:g}", str(r["kites"]), f"{r['seconds']:.3g}",
                  f"{r.get('wall_seconds', 0.0):.3g}", pen, fmt(r["fps"], 3),
                  fmt(r["collision_us_per_kite_step"], 3), fmt(r["lockstep_wait_ms"], 3), bound,
                  str(r["remote_kites"]), str(r["guard_events"]))  # fmt: skip
    release.console.print(t)
    if result.get("netlab") != "ran":
        why = escape(str(result.get("netlab")))  # its "kites[netlab]" is not rich's markup
        release.console.print(f"the 50 and 130 ms links were not measured: kites netlab {why}")
    if "floors" in result:
        release.print_floors(result["floors"])


def _plot_one_worker(result: dict, rows: list[dict], axes) -> None:
    """The first three panels: penetration, fps and cost of the one-worker crowds."""
    sizes = sorted({r["kites"] for r in rows})
    x = np.arange(len(sizes))
    for j, mode in enumerate(MODES):
        by = {r["kites"]: r for r in rows if r["mode"] == mode}
        for ax, key, scale in ((axes[0], "penetrating_frames", 100), (axes[1], "fps", 1),
                               (axes[2], "total_us_per_kite_step", 1)):  # fmt: skip
            ax.bar(x + (j - 0.5) * 0.4, [(by[s][key] or 0) * scale if s in by else 0 for s in sizes], 0.4,
                   label=mode)  # fmt: skip
    axes[0].set_ylabel("frames with a penetration (%)")
    axes[1].set_ylabel("frames/s reached, one worker")
    axes[1].set_yscale("log")
    axes[1].axhline(result["fps_target"], color="k", lw=0.8, ls="--", label="real time")
    axes[2].set_ylabel("us per kite step, all of it")
    for ax in axes[:3]:
        ax.set_xticks(x, [f"{s} kites" for s in sizes])
        ax.legend(fontsize=8)


def plot(result: dict, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [r for r in result["rows"] if r["mode"] in MODES]
    # --between-only: the panel of the rows between workers alone
    fig, axes = plt.subplots(1, 4 if rows else 1, figsize=(18 if rows else 6, 4.2), dpi=110)
    axes = np.atleast_1d(axes)
    if rows:
        _plot_one_worker(result, rows, axes)
    ax = axes[-1]
    between = [r for r in result["rows"] if r["mode"] in BETWEEN and r["fps"] is not None]
    for mode, marker in zip(BETWEEN, "os", strict=True):
        for kites in sorted({r["kites"] for r in between}):
            pts = sorted((r["delay_ms"], r["fps"]) for r in between if r["mode"] == mode and r["kites"] == kites)
            if pts:
                ax.plot(*zip(*pts, strict=True), marker=marker, label=f"{mode}, {kites} + {kites} kites")
    delays = np.linspace(10, 140, 50)
    ax.plot(delays, 1e3 / delays, "k:", lw=0.8, label="a frame per one-way delay")
    ax.plot(delays, 1e3 / (2 * delays), "k--", lw=0.8, label="a frame per round trip")
    ax.set_xlabel("link between the workers, one way (ms)")
    ax.set_ylabel("frames/s the kites reach")
    ax.set_ylim(0, 65)
    ax.legend(fontsize=7)
    title = "a crowd in a turning wind, without and with contacts; two workers" if rows else "two workers"
    fig.suptitle(f"kites bench collisions: {title} in async and sync", fontsize=10)
    release.save_figure(fig, path)


def _numbers(kind):
    def parse(text: str) -> tuple:
        try:
            values = tuple(kind(v) for v in text.split(","))
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected numbers separated by commas, got {text!r}") from None
        if not values or min(values) < 0:
            raise argparse.ArgumentTypeError(f"expected numbers of at least 0, got {text!r}")
        return values

    return parse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    release.add_common_arguments(parser, "shorter flights (12 s; 4 s at 256 kites)")
    parser.add_argument("--plot", metavar="PNG", help="save the three panels to PNG")
    parser.add_argument("--between-only", action="store_true",
                        help="only the rows between two workers (not the one-worker crowds)")  # fmt: skip
    parser.add_argument("--delays", type=_numbers(float), metavar="MS,...",
                        help="the links between workers to measure, ms (0: loopback; default 0,50,130)")  # fmt: skip
    parser.add_argument("--sizes", type=_numbers(int), metavar="N,...",
                        help="kites per worker in the rows between workers (default 2,64,256)")  # fmt: skip


def run(args) -> int:
    plan = SMOKE if args.smoke else QUICK if args.quick else FULL
    if args.between_only:
        plan = dataclasses.replace(plan, seconds={})
    if args.delays is not None:
        plan = dataclasses.replace(plan, delays_ms=args.delays)
    if args.sizes is not None:
        between = {k: plan.between.get(k, max(plan.between.values())) for k in args.sizes}
        plan = dataclasses.replace(plan, between=between)
    result = release.run_benchmark(args, KiteSpec(), lambda progress: measure(plan, progress), print_tables,
                                   "; a crowd in a turning wind")  # fmt: skip
    if args.plot:
        plot(result, args.plot)
    return 0
