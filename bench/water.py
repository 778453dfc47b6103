"""`kites bench water`: scenes/sea-tails.toml by issue 15's water floors, and what the water costs.

- **sea**: the shipped Sea Tails scene, flown as a worker flies it (every flock brought to a
  60 fps clock, guarded) for 60 s (20 s with --quick). After every frame: the guard's events
  (floor: zero), and for the floating tails (free, of a material lighter than the water) each
  point's height over the moving surface under it (floor: within 3 cm once settled, from 5 s on);
  over the second half, each floating tail's drift (the slope of its centre's x) against the
  current's speed (floor: within 10 %), beside the waves' Stokes drift (sum of A^2 k omega d_x)
  a particle on the surface would add. The Teflon tails' depth over the floor, and the moored
  tails' tips.
- **speed**: the capacity benchmark's measure (``bench.capacity.steps_per_second``, float32 at
  the auto step, a frame of steps a call, 2 threads) at 512 free tails with no water, with water
  far below them (its force is not evaluated above the highest crest: it should cost nothing),
  and afloat on the scene's sea (every point wet, two waves), interleaved in rounds; and whether
  the fast tier stepped each (it has every force: no kite falls back to the reference tier).

    kites bench water [--quick] [--json PATH] [--plot PATH]
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
from dataclasses import dataclass

import numba
import numpy as np

from bench import capacity, release
from bench.release import fmt
from fabric import ROOT
from kite.flock import Flock
from kite.scene import load_scene, scene_flocks
from kite.spec import KiteSpec

SCENE = ROOT / "scenes" / "sea-tails.toml"
FPS = 60
SETTLE_S = 5.0
SURFACE_FLOOR_M = 0.03
DRIFT_FLOOR = 0.10


@dataclass(frozen=True)
class Plan:
    seconds: float
    speed_kites: int
    speed_rounds: int
    speed_seconds: float


FULL = Plan(60.0, 512, 5, 3.0)
QUICK = Plan(20.0, 512, 3, 1.5)
SMOKE = Plan(2.0, 64, 1, 0.3)


def stokes_drift_x(water) -> float:
    """m/s along x: the Stokes drift of the waves at the surface, sum of A^2 k omega d_x."""
    return float(sum(w.amplitude**2 * w.k * w.omega * w.direction[0] for w in water.waves))


def measure_sea(plan: Plan, progress) -> dict:
    scene = load_scene(SCENE)
    sea = scene.water
    flocks = scene_flocks(scene)
    for flock, _ in flocks:
        flock.wave_epoch = 0.0
    floating = [
        (flock, k)
        for flock, names in flocks
        for k in range(flock.n_kites)
        if not flock.topology.pinned.size and flock.spec.material_density < sea.density
    ]
    frames = round(plan.seconds * FPS)
    task = progress.add_task(f"sea: {scene.name}, {plan.seconds:g} s", total=frames)
    track, offsets, centres = [], [], {id(f) * 1000 + k: [] for f, k in floating}
    worst = 0.0
    for frame in range(frames):
        t = (frame + 1) / FPS
        for flock, _ in flocks:
            n = round((t - flock.time) / flock.dt)
            if n >= 1:
                flock.step(n)
        now = flocks[0][0].time
        if now >= SETTLE_S:
            heights = []
            for flock, k in floating:
                x = flock.x[k].astype(float)
                dz = x[:, 2] - sea.height(x[:, 0], x[:, 1], now)
                heights.append(dz)
                worst = max(worst, float(np.abs(dz).max()))
            h = np.concatenate(heights)
            offsets.append(np.abs(h))
            if frame % 6 == 0:
                track.append([now, float(h.min()), float(np.percentile(np.abs(h), 99)), float(h.max())])
        if now >= plan.seconds / 2:
            for flock, k in floating:
                centres[id(flock) * 1000 + k].append((now, float(flock.x[k, :, 0].astype(float).mean())))
        progress.advance(task)
    progress.remove_task(task)
    drifts = {}
    for flock, names in flocks:
        for k in range(flock.n_kites):
            key = id(flock) * 1000 + k
            if key in centres and len(centres[key]) > 2:
                c = np.array(centres[key])
                drifts[names[k]] = float(np.polyfit(c[:, 0], c[:, 1], 1)[0])
    current = float(sea.current[0])
    ratios = {name: v / current for name, v in drifts.items()}
    events = int(sum(int(flock.counts.events.sum()) for flock, _ in flocks))
    sinking = {
        names[k]: float(flock.x[k, :, 2].astype(float).max())
        for flock, names in flocks
        for k in range(flock.n_kites)
        if flock.spec.material_density > sea.density
    }
    all_offsets = np.concatenate(offsets) if offsets else np.zeros(1)
    return {
        "scene": str(SCENE.relative_to(ROOT)),
        "seconds": plan.seconds,
        "dt_s": flocks[0][0].dt,
        "kites": sum(f.n_kites for f, _ in flocks),
        "floating_kites": len(floating),
        "guard_events": events,
        "surface": {
            "max_offset_m": worst,
            "p99_offset_m": float(np.percentile(all_offsets, 99)),
            "mean_offset_m": float(all_offsets.mean()),
            "track": track,  # [t, lowest, p99 |offset|, highest]
        },
        "drift": {
            "current_m_s": current,
            "stokes_drift_m_s": stokes_drift_x(sea),
            "by_kite_m_s": drifts,
            "ratio_min": min(ratios.values()) if ratios else None,
            "ratio_max": max(ratios.values()) if ratios else None,
        },
        "sunk_highest_point_m": sinking,
    }


def measure_speed(plan: Plan, progress) -> dict:
    threads = min(2, numba.config.NUMBA_NUM_THREADS)
    scene = load_scene(SCENE)
    sea = scene.water
    spec = KiteSpec(pinned="none")
    heads = [(-10.0 + 2.0 * (k % 16), -20.0 + 1.2 * (k // 16), sea.level) for k in range(plan.speed_kites)]
    kw = dict(heads=heads, headings=[np.pi / 2] * len(heads), integrator=capacity.INTEGRATOR, dtype=capacity.DTYPE)
    flocks = {
        "no water": Flock(spec, **kw),
        "water far below": Flock(spec, water=dataclasses.replace(sea, level=-100.0), **kw),
        "afloat on the sea": Flock(spec, water=sea, **kw),
    }
    for flock in flocks.values():
        flock.step(round(1.0 / flock.dt))  # a second: afloat, every point is wet
    numba.set_num_threads(threads)
    rates, _ = capacity.interleaved(
        flocks, threads, plan.speed_rounds, plan.speed_seconds, progress, f"speed: {plan.speed_kites} kites"
    )
    base = statistics.median(rates["no water"])
    configs = {}
    for name, flock in flocks.items():
        kite_steps = statistics.median(rates[name])
        wet = 0.0
        if flock.water is not None:
            x = flock.x.astype(float)
            wet = float((x[..., 2] < flock.water.height(x[..., 0], x[..., 1], flock.time)).mean())
        configs[name] = {
            "kite_steps_per_s": kite_steps,
            "realtime_kites": kite_steps * flock.dt,
            "ratio": kite_steps / base,
            "round_ratios": [a / b for a, b in zip(rates[name], rates["no water"], strict=True)],
            "fast_tier": flock.uses_blocks(flock.n_kites),
            "wet_points": wet,
        }
    return {"kites": plan.speed_kites, "threads": threads, "configs": configs}


def measure(plan: Plan, progress) -> dict:
    result = {"sea": measure_sea(plan, progress), "speed": measure_speed(plan, progress)}
    sea, speed = result["sea"], result["speed"]["configs"]
    result["floors"] = {
        "zero_guard_events": sea["guard_events"] == 0,
        "floating_within_3cm_of_surface": sea["surface"]["max_offset_m"] <= SURFACE_FLOOR_M,
        "drift_within_10pct_of_current": sea["drift"]["ratio_min"] is not None
        and abs(sea["drift"]["ratio_min"] - 1) <= DRIFT_FLOOR
        and abs(sea["drift"]["ratio_max"] - 1) <= DRIFT_FLOOR,
        "fast_tier_steps_water": all(c["fast_tier"] for c in speed.values()),
    }
    return result


def print_tables(result: dict) -> None:
    console = release.console
    sea = result["sea"]
    t = release.table(f"Sea Tails, {sea['seconds']:g} s ({sea['kites']} kites, dt {sea['dt_s'] * 1e3:.4g} ms)",
                      "measure", "value")  # fmt: skip
    s, d = sea["surface"], sea["drift"]
    t.add_row("guard events", str(sea["guard_events"]))
    t.add_row("floating tails' height over the surface: max |.|", f"{s['max_offset_m'] * 100:.2f} cm")
    t.add_row("  p99 / mean |.|", f"{s['p99_offset_m'] * 1000:.2f} / {s['mean_offset_m'] * 1000:.3f} mm")
    t.add_row("drift / current", f"{fmt(d['ratio_min'], 3)} .. {fmt(d['ratio_max'], 3)} of {d['current_m_s']:g} m/s")
    t.add_row("  the waves' Stokes drift at the surface", f"{d['stokes_drift_m_s'] * 1000:.1f} mm/s")
    for name, z in sea["sunk_highest_point_m"].items():
        t.add_row(f"{name}: highest point", f"{z * 100:.2f} cm over the floor")
    console.print(t)
    sp = result["speed"]
    t = release.table(f"Speed, {sp['kites']} free tails, {sp['threads']} threads", "water", "kite steps/s",
                      "real-time kites", "ratio", "fast tier", "wet")  # fmt: skip
    for name, c in sp["configs"].items():
        t.add_row(name, fmt(c["kite_steps_per_s"], 4), fmt(c["realtime_kites"], 4), fmt(c["ratio"], 3),
                  fmt(c["fast_tier"]), f"{c['wet_points']:.0%}")  # fmt: skip
    console.print(t)
    release.print_floors(result["floors"])


def plot(result: dict, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(15, 4.5), dpi=110)
    sea = result["sea"]
    track = np.array(sea["surface"]["track"]) if sea["surface"]["track"] else np.zeros((0, 4))
    ax = axes[0]
    if len(track):
        ax.fill_between(track[:, 0], track[:, 1] * 100, track[:, 3] * 100, alpha=0.3, label="lowest to highest")
        ax.plot(track[:, 0], track[:, 2] * 100, label="p99 |height over the surface|")
    ax.axhline(SURFACE_FLOOR_M * 100, color="C3", lw=0.8, ls="--", label="floor: 3 cm")
    ax.set_xlabel("s")
    ax.set_ylabel("floating tails' points over the moving surface (cm)")
    ax.legend(fontsize=8)
    ax = axes[1]
    d = sea["drift"]
    names = list(d["by_kite_m_s"])
    ax.bar(names, [d["by_kite_m_s"][n] for n in names])
    ax.axhline(d["current_m_s"], color="k", lw=0.8, label="the current")
    ax.axhspan(d["current_m_s"] * 0.9, d["current_m_s"] * 1.1, color="C2", alpha=0.15, label="floor: within 10 %")
    ax.set_ylabel("drift over the second half (m/s)")
    ax.tick_params(axis="x", labelsize=8)
    ax.legend(fontsize=8)
    ax = axes[2]
    sp = result["speed"]
    cn = list(sp["configs"])
    ax.bar([n.replace(" ", "\n", 1) for n in cn], [sp["configs"][n]["realtime_kites"] for n in cn])
    ax.set_ylabel("kites in real time")
    ax.set_title(f"{sp['kites']} free tails, {sp['threads']} threads", fontsize=10)
    fig.suptitle(f"kites bench water: {sea['scene']}, {sea['seconds']:g} s, {sea['guard_events']} guard events",
                 fontsize=10)  # fmt: skip
    release.save_figure(fig, path)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    release.add_common_arguments(parser, "a 20 s sea and shorter timings")
    parser.add_argument("--plot", metavar="PNG", help="save the three panels to PNG")


def run(args) -> int:
    plan = SMOKE if args.smoke else QUICK if args.quick else FULL
    spec = load_scene(SCENE).kites[0].spec
    result = release.run_benchmark(args, spec, lambda progress: measure(plan, progress), print_tables,
                                   f"; {SCENE.name}")  # fmt: skip
    if args.plot:
        plot(result, args.plot)
    return 0
