"""`kites bench air`: what the relative air and the floor do, against the paper's air, by issue 15's floors.

- **headings**: eight kites hung straight down at rest from heads 12 m up (clear of any floor),
  their head edges turned to headings 0, 45, ... 315 degrees (0: the wind along +x meets the
  tail face-on; 90: edge-on, along its width), in a 4 m/s wind along +x; after 10 s each tip's
  downwind offset (the mean x of the tail's last column minus the head's). Floor: with the relative air the smallest
  is at least a third of the largest. Both airs, and for the edge-on tail (heading 90 degrees:
  it hangs with the wind along its width) the same flight with one air force at a time, which
  says which effect moves it.
- **tilt**: a tail hung at headings 0 (face-on) and 90 (edge-on) at 1 and 4 m/s, flown until it
  settles; its tilt from the vertical (head to the mean tip) in both airs, beside what a straight
  sheet would settle at: under the model's own linear laws, and under a flat plate in real air
  (quadratic pressure 0.5 rho C_D u_n^2 with C_D = 1.17 across it, and the laminar skin friction
  of a plate as long as the tail is wide, 0.61 m, along it). A straight sheet settles where the
  load normal to it cancels gravity's: face-on (k_n U cos a = rho_A g sin a for a linear law k_n;
  0.5 rho C_D U^2 cos^2 a for the quadratic), edge-on swinging in its own plane (k_t U = rho_A g
  tan a). The same sum with the quadratic pressure in the model's place answers whether that law
  would change what a visitor sees.
- **reversal**: the eight kites settled in the 4 m/s wind, which then reverses; the time until
  the mean tip offset changes sign. Floor: at least twice as fast with the relative air.
- **floor**: the iGrid 2002 scene (its floor at z = 0) for 60 s in a turning wind (one turn in
  30 s, 0.2 to 2 m/s), checked after every frame for the deepest point below the floor (floor:
  1 mm); then still air, and after 60 s (the tails settle: each hangs as an overdamped pendulum,
  and where it meets the floor the lying tail is drawn in slowly) the mean frame-to-frame speed
  of the points resting on the floor over 5 s (floor: 1 mm/s), their jitter (how much a point's
  velocity changes from one frame to the next: a smooth creep has none), and the track of both
  while they settle; the
  auto step with and without the floor (floor: unchanged), and the largest stable step measured
  on the settled kites with and without it.
- **speed**: the capacity benchmark's measure (``bench.capacity.steps_per_second``, the release
  scene in float32 at the auto step, a frame of steps a call, 2 threads) at 512 kites with the
  relative air and the floor against the paper's air without it, interleaved in rounds; the kites
  kept in real time are kite-steps/s x dt. Floor: at least 0.85 of it, with the fast tier
  stepping every force (no kite falls back to the reference tier).

    kites bench air [--quick] [--json PATH] [--plot PATH]
"""

from __future__ import annotations

import argparse
import math
import statistics
from dataclasses import dataclass

import numba
import numpy as np

from bench import capacity, release
from bench.release import FRAME_S, fmt
from fabric import ROOT
from kite import native
from kite.flock import Flock
from kite.planes import floor
from kite.scene import load_scene, scene_flocks
from kite.spec import AIR_DENSITY, AIR_KINEMATIC_VISCOSITY, KiteSpec
from kite.stability import auto_dt

AIRS = ("relative", "paper")
HEADINGS_DEG = tuple(range(0, 360, 45))
HEAD = (0.0, 0.0, 12.0)  # m: a 9.14 m tail hangs clear of any floor
GAP = 3.0  # m between heads, along y
FLAT_PLATE_CD = 1.17  # a flat plate across the flow (Hoerner)
IGRID = ROOT / "scenes" / "igrid2002.toml"
FLOOR_DEPTH_M = 1e-3
REST_SPEED = 1e-3  # m/s
SPREAD_FLOOR = 1 / 3
REVERSAL_FLOOR = 2.0
SPEED_FLOOR = 0.85
SPEED_KITES = 512


@dataclass(frozen=True)
class Plan:
    headings_s: float  # s in the wind before the offsets are read
    tilt_s: float  # s a tilt flight settles
    reversal_settle_s: float
    reversal_max_s: float
    floor_s: float  # s of the iGrid scene in the turning wind
    rest_settle_s: float
    rest_measure_s: float
    stable_flight_s: float  # s each step of the stable-step bisection flies
    stable_bisections: int
    speed_kites: int
    speed_rounds: int
    speed_seconds: float  # per timing


FULL = Plan(10.0, 30.0, 10.0, 15.0, 60.0, 60.0, 5.0, 2.0, 5, SPEED_KITES, 8, 1.5)
QUICK = Plan(10.0, 15.0, 10.0, 15.0, 30.0, 20.0, 2.0, 1.0, 3, SPEED_KITES, 4, 1.0)
SMOKE = Plan(1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.1, 1, 64, 1, 0.2)


def frame_steps(flock: Flock) -> int:
    return max(1, round(FRAME_S / flock.dt))


def fly(flock: Flock, seconds: float, each_frame=None) -> None:
    """``seconds`` of flight in calls of a display frame; ``each_frame(t)`` after each."""
    n = frame_steps(flock)
    for _ in range(max(1, round(seconds / (n * flock.dt)))):
        flock.step(n)
        if each_frame is not None:
            each_frame(flock.time)


def tips(flock: Flock) -> np.ndarray:
    """(K, 3) the mean of each kite's last column (its tip edge), m."""
    cols = flock.topology.cols
    return flock.x[:, cols - 1 :: cols].astype(np.float64).mean(axis=1)


def heads_of(flock: Flock) -> np.ndarray:
    return flock.anchors.astype(np.float64).mean(axis=1)


def heading_flock(spec: KiteSpec, speed: float, headings=HEADINGS_DEG) -> Flock:
    """Kites hung straight down from heads 12 m up, their head edges across ``headings`` (degrees
    from +x: 0 meets the wind along +x face-on, 90 edge-on), at rest, in ``speed`` along +x."""
    heads = [(HEAD[0], HEAD[1] + GAP * k, HEAD[2]) for k in range(len(headings))]
    flock = Flock(
        spec, heads=heads, headings=[math.radians(h) for h in headings], dtype=np.float64, wind=(speed, 0.0, 0.0)
    )
    for k, head in enumerate(heads):
        flock.hang(k, head)
    return flock


def offsets(flock: Flock) -> np.ndarray:
    """(K,) each tip's downwind (x) offset from its head, m."""
    return tips(flock)[:, 0] - heads_of(flock)[:, 0]


def tilts_deg(flock: Flock) -> np.ndarray:
    """(K,) the angle of head to tip from the vertical, degrees."""
    d = tips(flock) - heads_of(flock)
    return np.degrees(np.arctan2(np.hypot(d[:, 0], d[:, 1]), -d[:, 2]))


# -- the straight sheet's tilt ------------------------------------------------------------------


def _solve(balance, lo: float = 0.0, hi: float = math.pi / 2) -> float:
    """The angle in [lo, hi] where ``balance(a)`` (decreasing) crosses zero, by bisection; degrees."""
    for _ in range(80):
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if balance(mid) > 0 else (lo, mid)
    return math.degrees((lo + hi) / 2)


def sheet_tilts(spec: KiteSpec, speed: float) -> dict:
    """The tilt (degrees from vertical) a straight sheet of ``spec`` settles at in a wind ``speed``:
    under the model's linear laws in each air, under a flat plate in real air, and under the
    relative air with a quadratic pressure in place of the linear one."""
    weight = spec.total_mass / (spec.width_m * spec.length_m) * spec.gravity  # N/m^2
    drag = spec.mu_drag * spec.n_points / (spec.width_m * spec.length_m)  # N s/m^3, the drag per area
    mu_w, mu_t = spec.wind_coefficient, spec.replace(air="relative").mu_skin
    re_width = speed * spec.width_m / AIR_KINEMATIC_VISCOSITY
    real_skin = AIR_DENSITY * 1.328 / math.sqrt(re_width) * speed * speed  # N/m^2, both faces, laminar
    q = 0.5 * AIR_DENSITY * FLAT_PLATE_CD * speed * speed

    def face(linear, quadratic=0.0):
        return _solve(lambda a: linear * speed * math.cos(a) + quadratic * math.cos(a) ** 2 - weight * math.sin(a))

    def edge(load):
        return math.degrees(math.atan2(load, weight))

    return {
        "face_on": {
            "model_relative": face(mu_w + drag),
            "model_paper": face(mu_w),
            "flat_plate": face(0.0, q),
            "relative_with_quadratic_pressure": face(drag, q),
        },
        "edge_on": {
            "model_relative": edge((drag + mu_t) * speed),
            "model_paper": 0.0,
            "flat_plate": edge(real_skin),
            "relative_with_quadratic_pressure": edge((drag + mu_t) * speed),
        },
    }


# -- the measurements --------------------------------------------------------------------------


def measure_headings(plan: Plan, progress) -> dict:
    task = progress.add_task("headings: 8 kites, 4 m/s", total=len(AIRS) + 4)
    out = {}
    for air in AIRS:
        flock = heading_flock(KiteSpec(air=air), 4.0)
        fly(flock, plan.headings_s)
        off = offsets(flock)
        out[air] = {
            "offset_m": dict(zip(map(str, HEADINGS_DEG), off.tolist(), strict=True)),
            "smallest_over_largest": float(off.min() / off.max()),
            "guard_events": int(flock.counts.events.sum()),
        }
        progress.advance(task)
    # The edge-on tail with one air force at a time: which of them moves it.
    alone = {
        "paper: pressure, drag on v": KiteSpec(air="paper"),
        "relative: pressure, drag on v - w": KiteSpec(skin_friction=0.0),
        "relative: drag on v - w alone": KiteSpec(skin_friction=0.0, wind_coefficient=0.0),
        "relative: all (pressure, drag on v - w, skin friction)": KiteSpec(),
    }
    edge = {}
    for name, spec in alone.items():
        flock = heading_flock(spec, 4.0, headings=(90,))
        fly(flock, plan.headings_s)
        edge[name] = float(offsets(flock)[0])
        progress.advance(task)
    out["edge_on_by_force_m"] = edge
    progress.remove_task(task)
    return out


def measure_tilt(plan: Plan, progress) -> dict:
    task = progress.add_task("tilt: face-on and edge-on, 1 and 4 m/s", total=2 * len(AIRS))
    rows = []
    for speed in (1.0, 4.0):
        predicted = sheet_tilts(KiteSpec(), speed)
        measured = {}
        for air in AIRS:
            flock = heading_flock(KiteSpec(air=air), speed, headings=(0, 90))
            fly(flock, plan.tilt_s)
            measured[air] = tilts_deg(flock).tolist()
            progress.advance(task)
        for k, side in enumerate(("face_on", "edge_on")):
            row = {"speed_m_s": speed, "side": side, "relative_deg": measured["relative"][k]}
            row["paper_deg"] = measured["paper"][k]
            rows.append(row | {f"{n}_deg": v for n, v in predicted[side].items()})
    progress.remove_task(task)
    return {"settle_s": plan.tilt_s, "rows": rows}


def measure_reversal(plan: Plan, progress) -> dict:
    task = progress.add_task("reversal at 4 m/s", total=len(AIRS))
    out = {}
    for air in AIRS:
        flock = heading_flock(KiteSpec(air=air), 4.0)
        fly(flock, plan.reversal_settle_s)
        before = float(offsets(flock).mean())
        flock.set_wind((-4.0, 0.0, 0.0))
        start, track = flock.time, [(0.0, before)]

        def record(t, flock=flock, start=start, track=track):
            track.append((t - start, float(offsets(flock).mean())))

        fly(flock, plan.reversal_max_s, record)
        flipped = next((t for t, m in track if m * before < 0), None)
        out[air] = {
            "mean_offset_before_m": before,
            "seconds_to_change_sign": flipped,
            "track": track[:: max(1, len(track) // 300)],
        }
        progress.advance(task)
    progress.remove_task(task)
    paper, relative = out["paper"]["seconds_to_change_sign"], out["relative"]["seconds_to_change_sign"]
    out["paper_over_relative"] = None if paper is None or relative is None else paper / relative
    return out


def turning_wind(t: float) -> tuple[float, float, float]:
    """One turn in 30 s, speed 0.2 to 2 m/s over 20 s."""
    speed = 1.1 - 0.9 * math.cos(2 * math.pi * t / 20.0)
    heading = 2 * math.pi * t / 30.0
    return (speed * math.cos(heading), speed * math.sin(heading), 0.0)


def largest_stable_dt(flocks: list[Flock], planes, lo: float, hi: float, plan: Plan) -> float:
    """Bisect the step on copies of ``flocks``' states (with ``planes``): stable while no guard
    event in ``plan.stable_flight_s`` of still air."""

    def stable(dt: float) -> bool:
        for source in flocks:
            flock = Flock(
                source.spec,
                heads=heads_of(source),
                headings=source.headings,
                dt=dt,
                dtype=source.dtype,
                guard=False,
                planes=planes,
                sleep=False,  # in still air a settled kite would sleep, and a sleeping one never fails
            )
            flock._x[:], flock._xl[:], flock._v[:] = source._x, source._xl, source._v
            flock.anchors[:] = source.anchors
            fly(flock, plan.stable_flight_s)
            if flock.counts.events.any():
                return False
        return True

    for _ in range(plan.stable_bisections):
        mid = math.sqrt(lo * hi)
        lo, hi = (mid, hi) if stable(mid) else (lo, mid)
    return lo


def measure_floor(plan: Plan, progress) -> dict:
    scene = load_scene(IGRID)
    (plane,) = scene.planes
    flocks = [flock for flock, _ in scene_flocks(scene)]
    for flock in flocks:
        flock.sleep = False  # the resting tails' speed and jitter are the physics', not frozen by sleeping
    total = plan.floor_s + plan.rest_settle_s + plan.rest_measure_s
    task = progress.add_task("floor: iGrid 2002 scene", total=total)
    deepest, frames = 0.0, 0
    for _ in range(round(plan.floor_s * scene.fps)):
        t = flocks[0].time
        for flock in flocks:
            flock.set_wind(turning_wind(t))
            flock.step(frame_steps(flock))
            deepest = max(deepest, float(plane.depth(flock.x).max()))
        frames += 1
        progress.advance(task, 1 / scene.fps)
    for flock in flocks:
        flock.set_wind((0.0, 0.0, 0.0))
    # Still air: every second, each point's speed from one frame to the next; the points within
    # 1 mm of the floor are the resting ones. The tails settle for tens of seconds (their drag,
    # 20 1/s, makes them an overdamped pendulum, and the catenary from a head to where its tail
    # lies slides in slowly): ``track`` shows that settling; the floor is read after it.
    track, speeds, jitters = [], [], []
    for second in range(round(plan.rest_settle_s + plan.rest_measure_s)):
        for _ in range(round(scene.fps) - 2):
            for flock in flocks:
                flock.step(frame_steps(flock))
        on, speed, jitter = [], [], []
        for flock in flocks:
            frame_s = frame_steps(flock) * flock.dt
            x0 = flock.x.astype(np.float64)
            flock.step(frame_steps(flock))
            x1 = flock.x.astype(np.float64)
            flock.step(frame_steps(flock))
            x2 = flock.x.astype(np.float64)
            on.append(plane.depth(flock.x) > -1e-3)
            speed.append(np.linalg.norm(x2 - x1, axis=2) / frame_s)
            jitter.append(np.linalg.norm(x2 - 2 * x1 + x0, axis=2) / frame_s)  # a smooth creep has none
        on, speed, jitter = np.concatenate(on), np.concatenate(speed), np.concatenate(jitter)
        resting, shaking = speed[on], jitter[on]
        stats = (
            [float(resting.mean()), float(np.median(resting)), float(shaking.mean())] if len(resting) else [None] * 3
        )
        track.append([second + 1, int(on.sum()), *stats])
        if second >= plan.rest_settle_s:
            speeds.extend(resting.tolist())
            jitters.extend(shaking.tolist())
        progress.advance(task, 1.0)
    progress.remove_task(task)
    spec = flocks[0].spec
    dt = flocks[0].dt
    bare = Flock(spec, heads=[(0.0, 0.0, 3.0)], integrator=scene.integrator, dt=scene.dt)
    task = progress.add_task("largest stable step, with and without the floor", total=None)
    stable = {
        name: largest_stable_dt(flocks, planes, 0.9 * dt, 1.6 * dt, plan)
        for name, planes in (("with_floor", scene.planes), ("without_floor", ()))
    }
    progress.remove_task(task)
    return {
        "scene": str(IGRID.relative_to(ROOT)),
        "seconds": plan.floor_s,
        "frames": frames,
        "wind": "one turn in 30 s, 1.1 - 0.9 cos(2 pi t / 20 s) m/s",
        "deepest_below_floor_m": max(deepest, 0.0),
        "guard_events": int(sum(f.counts.events.sum() for f in flocks)),
        "rest": {
            "settle_s": plan.rest_settle_s,
            "measured_s": plan.rest_measure_s,
            "points_resting": track[-1][1],
            "mean_speed_m_s": float(np.mean(speeds)) if speeds else None,
            "median_speed_m_s": float(np.median(speeds)) if speeds else None,
            "mean_jitter_m_s": float(np.mean(jitters)) if jitters else None,
            "track": {
                "columns": [
                    "still air s",
                    "points within 1 mm of the floor",
                    "their mean speed m/s",
                    "median m/s",
                    "mean jitter m/s (the change of a point's velocity from one frame to the next)",
                ],
                "rows": track,
            },
        },
        "auto_dt_with_floor": dt,
        "auto_dt_without_floor": bare.dt,
        "largest_stable_dt": stable,
    }


BASE, WITH, RESTING = "paper air, no floor", "relative air and the floor", "relative air, tails resting on the floor"


def measure_speed(plan: Plan, progress) -> dict:
    """The capacity benchmark's flock (the release scene) in the paper's air without a floor and
    in the relative air over the floor at z = 0, and a third: the same kites hung from heads 2.6 m
    up with their tails lying on the floor (two thirds of the points on it), the projection's worst
    case. Timed in rounds, the order turning each round; a round's ratio is against the base."""
    threads = min(2, numba.config.NUMBA_NUM_THREADS)
    floor_ = (floor(0.0),)
    kw = dict(dtype=capacity.DTYPE, guard=True, n_kites=plan.speed_kites)
    heads = [(release.HEAD[0], release.HEAD[1] + k, 2.6) for k in range(plan.speed_kites)]
    flocks = {
        BASE: release.release(KiteSpec(air="paper"), capacity.INTEGRATOR, "auto", **kw),
        WITH: release.release(KiteSpec(), capacity.INTEGRATOR, "auto", planes=floor_, **kw),
        RESTING: Flock(
            KiteSpec(),
            heads=heads,
            integrator=capacity.INTEGRATOR,
            dtype=capacity.DTYPE,
            guard=True,
            planes=floor_,
            sleep=False,  # what tails resting on the floor cost to step
        ),
    }
    for k, head in enumerate(heads):
        flocks[RESTING].hang(k, head, floor=0.0)
    numba.set_num_threads(threads)
    fast = {name: flock.uses_blocks(flock.n_kites) for name, flock in flocks.items()}
    rates, bests = capacity.interleaved(
        flocks, threads, plan.speed_rounds, plan.speed_seconds, progress, f"speed: {plan.speed_kites} kites"
    )
    rows = {}
    for name, flock in flocks.items():
        kite_steps = statistics.median(rates[name])
        on_floor = float(np.mean([(p.depth(flock.x) > -1e-3).mean() for p in flock.planes])) if flock.planes else 0.0
        rows[name] = {
            "kite_steps_per_s": kite_steps,
            "rounds": rates[name],
            "rounds_best": bests[name],
            "dt": flock.dt,
            "realtime_kites": kite_steps * flock.dt,
            "fast_tier": fast[name],
            "guard_events": int(flock.counts.events.sum()),
            "points_on_the_floor": on_floor,
            "deepest_below_floor_m": max(0.0, max((float(p.depth(flock.x).max()) for p in flock.planes), default=0.0)),
        }
        if name != BASE:
            ratios = [a / b for a, b in zip(rates[name], rates[BASE], strict=True)]
            rows[name] |= {
                "ratio_per_round": ratios,
                "ratio": statistics.median(ratios),
                "ratio_of_best": max(bests[name]) / max(bests[BASE]),
            }
    return {
        "kites": plan.speed_kites,
        "threads": threads,
        "cpu": cpu_model(),
        "fast_tier_status": native.status().reason,
        "configs": rows,
        "ratio": rows[WITH]["ratio"],
    }


def cpu_model() -> str:
    from bench.ab import cpu_model as model

    return model()


def measure(plan: Plan, progress) -> dict:
    headings = measure_headings(plan, progress)
    tilt = measure_tilt(plan, progress)
    reversal = measure_reversal(plan, progress)
    floor_ = measure_floor(plan, progress)
    speed = measure_speed(plan, progress)
    relative_ratio = headings["relative"]["smallest_over_largest"]
    speeds = speed["configs"]
    return {
        "headings": headings,
        "tilt": tilt,
        "reversal": reversal,
        "floor": floor_,
        "speed": speed,
        "floors": {
            "headings_smallest_over_largest_ge_third": relative_ratio >= SPREAD_FLOOR,
            "reversal_relative_at_least_twice_as_fast": (reversal["paper_over_relative"] or 0) >= REVERSAL_FLOOR,
            "floor_deepest_le_1mm": floor_["deepest_below_floor_m"] <= FLOOR_DEPTH_M,
            "floor_resting_speed_lt_1mm_s": (floor_["rest"]["mean_speed_m_s"] or 0) < REST_SPEED,
            "floor_auto_dt_unchanged": floor_["auto_dt_with_floor"] == floor_["auto_dt_without_floor"],
            "speed_ratio_ge_0_85": speed["ratio"] >= SPEED_FLOOR,
            "fast_tier_runs_every_force": all(r["fast_tier"] for r in speeds.values()),
        },
    }


# -- output -------------------------------------------------------------------------------------


TILT_COLUMNS = (
    "relative_deg", "paper_deg", "model_relative_deg", "model_paper_deg", "flat_plate_deg",
    "relative_with_quadratic_pressure_deg",
)  # fmt: skip


def print_tables(result: dict) -> None:
    console = release.console
    h = result["headings"]
    t = release.table("Downwind tip offset after 10 s in 4 m/s along +x (m)", "heading (deg)", *AIRS)
    for heading in map(str, HEADINGS_DEG):
        t.add_row(heading, *(fmt(h[air]["offset_m"][heading], 3) for air in AIRS))
    t.add_row("smallest / largest", *(fmt(h[air]["smallest_over_largest"], 3) for air in AIRS))
    console.print(t)
    t = release.table("The edge-on tail (heading 90), one air force at a time", "forces", "offset (m)")
    for name, value in h["edge_on_by_force_m"].items():
        t.add_row(name, fmt(value, 3))
    console.print(t)
    t = release.table(
        "Tilt from the vertical (degrees)",
        "case",
        "relative",
        "paper",
        "sheet, relative",
        "sheet, paper",
        "flat plate",
        "quadratic pressure",
    )
    for r in result["tilt"]["rows"]:
        t.add_row(f"{r['side'].replace('_', '-')} {r['speed_m_s']:g} m/s", *(fmt(r[key], 3) for key in TILT_COLUMNS))
    console.print(t)
    rev = result["reversal"]
    t = release.table("Wind reversed at 4 m/s: time for the mean tip offset to change sign", "air", "seconds")
    for air in AIRS:
        t.add_row(air, fmt(rev[air]["seconds_to_change_sign"], 3))
    t.add_row("paper / relative", fmt(rev["paper_over_relative"], 3))
    console.print(t)
    f = result["floor"]
    t = release.table(f"Floor: {f['scene']}, {f['seconds']:g} s in a turning wind", "measure", "value")
    t.add_row("deepest point below the floor, any frame (m)", fmt(f["deepest_below_floor_m"], 3))
    t.add_row("guard events", str(f["guard_events"]))
    t.add_row(f"points resting on the floor in still air (of {12 * 250})", str(f["rest"]["points_resting"]))
    t.add_row(
        f"their mean speed after {f['rest']['settle_s']:g} s, frame to frame (m/s)", fmt(f["rest"]["mean_speed_m_s"], 3)
    )
    t.add_row("their jitter, the change of their speed frame to frame (m/s)", fmt(f["rest"]["mean_jitter_m_s"], 3))
    t.add_row(
        "auto dt with / without the floor (ms)",
        f"{f['auto_dt_with_floor'] * 1e3:.6g} / {f['auto_dt_without_floor'] * 1e3:.6g}",
    )
    s = f["largest_stable_dt"]
    t.add_row(
        "largest stable dt with / without the floor (ms)",
        f"{s['with_floor'] * 1e3:.4g} / {s['without_floor'] * 1e3:.4g}",
    )
    console.print(t)
    sp = result["speed"]
    t = release.table(
        f"Speed: {sp['kites']} kites, {sp['threads']} threads ({sp['cpu']})",
        "physics",
        "kite steps/s",
        "real-time kites",
        "ratio (of best)",
        "fast tier",
    )
    for name, r in sp["configs"].items():
        ratio = "" if name == BASE else f"{r['ratio']:.3f} ({r['ratio_of_best']:.3f})"
        t.add_row(name, fmt(r["kite_steps_per_s"], 4), fmt(r["realtime_kites"], 4), ratio, fmt(r["fast_tier"]))
    console.print(t)
    release.print_floors(result["floors"])


def plot(result: dict, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(11, 8), dpi=110)
    ax = axes[0, 0]
    width = 18
    for i, air in enumerate(AIRS):
        values = [result["headings"][air]["offset_m"][str(h)] for h in HEADINGS_DEG]
        ax.bar(np.array(HEADINGS_DEG) + (i - 0.5) * width, values, width, label=f"{air} air")
    ax.set_xticks(HEADINGS_DEG)
    ax.set_xlabel("heading (degrees): 0 the wind meets the tail face-on, 90 edge-on")
    ax.set_ylabel("downwind tip offset after 10 s (m)")
    ax.set_title("4 m/s along +x", fontsize=10)
    ax.legend(fontsize=8)
    ax = axes[0, 1]
    for air in AIRS:
        track = np.array(result["reversal"][air]["track"])
        ax.plot(track[:, 0], track[:, 1], label=f"{air} air")
    ax.axhline(0, color="gray", lw=0.8)
    ax.set_xlabel("seconds after the wind reverses")
    ax.set_ylabel("mean downwind tip offset (m)")
    ax.set_title("4 m/s reversed", fontsize=10)
    ax.legend(fontsize=8)
    ax = axes[1, 0]
    rows = result["tilt"]["rows"]
    labels = [f"{r['side'].replace('_', '-')}\n{r['speed_m_s']:g} m/s" for r in rows]
    x = np.arange(len(rows))
    for i, (key, name) in enumerate(
        (("relative_deg", "relative air"), ("paper_deg", "paper air"), ("flat_plate_deg", "flat plate, real air"))
    ):
        ax.bar(x + (i - 1) * 0.27, [r[key] for r in rows], 0.27, label=name)
    ax.set_xticks(x, labels, fontsize=8)
    ax.set_ylabel("tilt from the vertical (degrees)")
    ax.set_title("A hanging tail's tilt", fontsize=10)
    ax.legend(fontsize=8)
    ax = axes[1, 1]
    sp = result["speed"]
    names = list(sp["configs"])
    ax.bar(
        [n.replace(", ", ",\n") for n in names],
        [sp["configs"][n]["realtime_kites"] for n in names],
        color=["C1", "C0", "C2"],
    )
    ax.tick_params(axis="x", labelsize=8)
    ax.set_ylabel("kites in real time (kite steps/s x dt)")
    ax.set_title(f"{sp['kites']} kites, {sp['threads']} threads: ratio {sp['ratio']:.3f}", fontsize=10)
    f = result["floor"]
    rest = f["rest"]["mean_speed_m_s"]
    fig.suptitle(
        f"kites bench air: the iGrid scene on its floor, deepest {f['deepest_below_floor_m'] * 1e3:.3g} mm below it, "
        f"resting points {'-' if rest is None else f'{rest * 1e3:.3g}'} mm/s",
        fontsize=10,
    )
    release.save_figure(fig, path)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    release.add_common_arguments(parser, "shorter flights and timings (about a minute)")
    parser.add_argument("--plot", metavar="PNG", help="save the four panels to PNG")


def run(args) -> int:
    plan = SMOKE if args.smoke else QUICK if args.quick else FULL
    note = (
        f"; the default air ({KiteSpec().air}) against the paper's, {auto_dt(KiteSpec(), 'verlet') * 1e3:.4g} ms steps"
    )
    result = release.run_benchmark(args, KiteSpec(), lambda progress: measure(plan, progress), print_tables, note)
    if args.plot:
        plot(result, args.plot)
    return 0
