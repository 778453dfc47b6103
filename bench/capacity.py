"""`kites bench capacity`: flock steps per second for 1 to 1000 kites on 1 and 2 threads, and how
many kites this machine keeps in real time.

A flock step advances every kite by one dt. The flocks are the release scene (bench.release)
with K kites side by side, in float32 with the default integrator at dt = "auto", stepped one
display frame of steps per call with the guard on, as a simulation worker steps them. Times
are wall-clock (the kernels run on several threads), after a warm-up call that compiles (or
loads the cached compilation) and touches the memory.

Real time: a flock of K kites keeps up when it makes 1/dt flock steps per simulated second,
i.e. K / dt kite-steps per second; we measure at each candidate K rather than extrapolating
from one kite, because memory traffic and thread balance change with K.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass

import numba
import numpy as np

from bench import accuracy, release
from bench.release import FRAME_S, T_END, fmt
from kite.spec import KiteSpec
from kite.stability import auto_dt

INTEGRATOR = "verlet"  # Flock's default
DTYPE = np.float32  # Flock's default
MIDPOINT_FLOOR = 60_000  # flock steps/s, one kite, one core
REALTIME_FLOOR = 200  # kites
REALTIME_ERROR_FLOOR_M = 1e-3
# Each point is timed in this many equal windows and the median window reported: the machine is
# shared, and one burst of someone else's work should not decide a row.
WINDOWS = 5


@dataclass(frozen=True)
class Plan:
    spec: KiteSpec
    kites: tuple[int, ...]
    threads: tuple[int, ...]
    seconds: float  # timed per point
    realtime_range: tuple[int, int]  # the search for the real-time K stays in here
    realtime_tolerance: float  # stop the search when hi - lo <= this fraction of lo
    reference_dt: float  # s, of the accuracy reference for the real-time setting's error
    t_end: float  # s, when that error is measured


def full_plan() -> Plan:
    return Plan(
        release.full_kite(), (1, 10, 100, 1000), (1, 2), 2.0, (1, 2000), 0.02, accuracy.full_sweep().reference_dt, T_END
    )


def quick_plan() -> Plan:
    # The default kite still (capacity is about it); shorter timings, a coarser search and a
    # reference at 10 us (RK4's truncation error there is ~1e-19 m, far below verlet's).
    return Plan(release.full_kite(), (1, 10, 100, 1000), (1, 2), 0.5, (1, 2000), 0.05, release.snap_dt(1e-5), T_END)


def smoke_plan() -> Plan:
    """For the test suite: a small kite, a few kites, moments of timing."""
    t_end = 0.25
    return Plan(release.quick_kite(), (1, 4), (1, 2), 0.05, (1, 16), 0.5, release.snap_dt(1e-5, t_end), t_end)


@dataclass(frozen=True)
class Rate:
    """Flock steps per wall-clock second over the windows of one timing."""

    median: float  # what we report: robust to a burst of other work on the machine
    best: float  # the least disturbed window


def steps_per_second(
    spec: KiteSpec, integrator: str, n_kites: int, threads: int, seconds: float, dtype=DTYPE, flock=None
) -> Rate:
    """Flock steps per second, each advancing all ``n_kites`` kites, at dt = "auto", over ``WINDOWS`` windows."""
    numba.set_num_threads(threads)
    if flock is None:
        flock = release.release(spec, integrator, "auto", dtype=dtype, guard=True, n_kites=n_kites)
    chunk = max(1, round(FRAME_S / flock.dt))
    flock.step(chunk)  # warm-up
    rates = []
    for _ in range(WINDOWS):
        steps, start = 0, time.perf_counter()
        while True:
            flock.step(chunk)
            steps += chunk
            elapsed = time.perf_counter() - start
            if elapsed >= seconds / WINDOWS:
                break
        rates.append(steps / elapsed)
    return Rate(float(np.median(rates)), max(rates))


def realtime_kites(plan: Plan, rate_at, needed: float, progress) -> tuple[int, bool, list[dict]]:
    """The largest K in ``plan.realtime_range`` whose flock makes ``needed`` steps/s; bisection on K.

    Returns (K, whether K is only a lower bound because the range's top kept up, the points tried).
    """
    tried: list[dict] = []
    task = progress.add_task("real-time search", total=None)

    def keeps_up(k: int) -> bool:
        rate = rate_at(k)
        ok = rate.median >= needed
        tried.append(
            {
                "kites": k,
                "steps_per_s": rate.median,
                "steps_per_s_best": rate.best,
                "kite_steps_per_s": k * rate.median,
                "realtime": ok,
            }
        )
        progress.update(task, description=f"real-time search: K = {k} {'keeps up' if ok else 'falls behind'}")
        return ok

    lo, hi = plan.realtime_range
    # Start from the middle of the decades the answer usually lies in.
    start = min(max(100, lo), hi)
    if keeps_up(start):
        lo = start
        if keeps_up(hi):
            progress.remove_task(task)
            return hi, True, tried
    else:
        hi = start
        if not keeps_up(lo):
            progress.remove_task(task)
            return 0, False, tried
    # Invariant: lo keeps up, hi does not.
    while hi - lo > max(1, plan.realtime_tolerance * lo):
        mid = round((lo * hi) ** 0.5)
        mid = min(max(mid, lo + 1), hi - 1)
        if keeps_up(mid):
            lo = mid
        else:
            hi = mid
    progress.remove_task(task)
    return lo, False, tried


def measure(plan: Plan, progress) -> dict:
    spec = plan.spec
    dt = auto_dt(spec, INTEGRATOR)
    threads_before = numba.get_num_threads()
    try:
        rows = []
        task = progress.add_task("steps per second", total=len(plan.kites) * len(plan.threads))
        for k in plan.kites:
            flock = release.release(spec, INTEGRATOR, "auto", dtype=DTYPE, guard=True, n_kites=k)
            for threads in plan.threads:
                progress.update(task, description=f"steps per second: {k} kites, {threads} threads")
                rate = steps_per_second(spec, INTEGRATOR, k, threads, plan.seconds, flock=flock)
                rows.append(
                    {
                        "kites": k,
                        "threads": threads,
                        "steps_per_s": rate.median,
                        "steps_per_s_best": rate.best,
                        "kite_steps_per_s": k * rate.median,
                    }
                )
                progress.advance(task)

        most = max(plan.threads)
        found, lower_bound, search = realtime_kites(
            plan, lambda k: steps_per_second(spec, INTEGRATOR, k, most, plan.seconds), 1.0 / dt, progress
        )

        task = progress.add_task("midpoint, 1 kite, 1 thread", total=2)
        midpoint = {}
        for dtype in (np.float32, np.float64):
            midpoint[np.dtype(dtype).name] = steps_per_second(spec, "midpoint", 1, 1, plan.seconds, dtype=dtype).median
            progress.advance(task)
    finally:
        numba.set_num_threads(threads_before)

    # The real-time setting's error: verlet at the auto step, float32, against the accuracy
    # reference. The step is rounded down to divide t_end exactly (a change of < 0.03 %).
    error_dt = plan.t_end / int(np.ceil(plan.t_end / dt))
    task = progress.add_task("accuracy reference", total=1.0)
    x_ref = accuracy.reference(spec, plan.reference_dt, plan.t_end, on_chunk=lambda f: progress.advance(task, f))
    flight = release.fly(spec, INTEGRATOR, error_dt, t_end=plan.t_end, dtype=DTYPE, guard=True)
    error = release.rms_error(flight.x, x_ref) if flight.stable else None
    # The same setting in float64 separates the integrator's error from float32 round-off.
    flight64 = release.fly(spec, INTEGRATOR, error_dt, t_end=plan.t_end, dtype=np.float64, guard=True)
    error64 = release.rms_error(flight64.x, x_ref) if flight64.stable else None

    best_midpoint = max(midpoint.values())
    return {
        "kite": release.kite_record(spec),
        "integrator": INTEGRATOR,
        "dtype": np.dtype(DTYPE).name,
        "dt": dt,
        "frame_steps": max(1, round(FRAME_S / dt)),
        "seconds_per_point": plan.seconds,
        "rows": rows,
        "realtime_kites": int(found),
        "realtime_kites_is_lower_bound": lower_bound,
        "realtime_needed_steps_per_s": 1.0 / dt,
        "realtime_threads": most,
        "realtime_search": search,
        "realtime_rms_error_m": error,
        "realtime_rms_error_m_float64": error64,
        "realtime_error": {"dt": error_dt, "t_end_s": plan.t_end, "reference_dt": plan.reference_dt},
        "midpoint_steps_per_s_1_kite_1_thread": best_midpoint,
        "midpoint_steps_per_s_1_kite_1_thread_by_dtype": midpoint,
        "midpoint_dt": auto_dt(spec, "midpoint"),
        "floors": {
            "realtime_kites_ge_200": found >= REALTIME_FLOOR,
            "realtime_rms_error_le_1mm": error is not None and error <= REALTIME_ERROR_FLOOR_M,
            "midpoint_ge_60000": best_midpoint >= MIDPOINT_FLOOR,
        },
    }


def print_tables(result: dict) -> None:
    console = release.console
    console.print(
        f"{result['integrator']}, {result['dtype']}, dt = auto = {result['dt'] * 1e3:.4g} ms "
        f"({result['frame_steps']} steps a call), guard on; timed {result['seconds_per_point']:g} s a point"
    )
    t = release.table(
        "Flock steps per second",
        "kites",
        *(f"{n} thread{'s' * (n > 1)}" for n in sorted({r["threads"] for r in result["rows"]})),
        "kite-steps/s (most threads)",
        "x real time (most threads)",
    )
    by = {(r["kites"], r["threads"]): r for r in result["rows"]}
    threads = sorted({r["threads"] for r in result["rows"]})
    for k in sorted({r["kites"] for r in result["rows"]}):
        top = by[(k, threads[-1])]
        t.add_row(
            str(k),
            *(fmt(by[(k, n)]["steps_per_s"], 4) for n in threads),
            fmt(top["kite_steps_per_s"], 4),
            fmt(top["steps_per_s"] * result["dt"], 3),
        )
    console.print(t)

    s = release.table("Real-time search (most threads)", "kites", "steps/s", "kite-steps/s", "keeps up")
    for p in result["realtime_search"]:
        s.add_row(str(p["kites"]), fmt(p["steps_per_s"], 4), fmt(p["kite_steps_per_s"], 4), fmt(p["realtime"]))
    console.print(s)

    e = result["realtime_error"]
    f = result["floors"]
    m = result["midpoint_steps_per_s_1_kite_1_thread_by_dtype"]
    summary = release.table("Capacity", "measure", "value", "floor", "met")
    bound = " (lower bound: the search's top)" if result["realtime_kites_is_lower_bound"] else ""
    summary.add_row(
        "kites in real time" + bound,
        str(result["realtime_kites"]),
        f">= {REALTIME_FLOOR}",
        fmt(f["realtime_kites_ge_200"]),
    )
    summary.add_row(
        f"RMS error of that setting at t = {e['t_end_s']:g} s (m)",
        fmt(result["realtime_rms_error_m"], 3),
        f"<= {REALTIME_ERROR_FLOOR_M:g}",
        fmt(f["realtime_rms_error_le_1mm"]),
    )
    summary.add_row("  the same in float64 (m)", fmt(result["realtime_rms_error_m_float64"], 3), "", "")
    for dtype, rate in m.items():
        summary.add_row(
            f"midpoint steps/s, 1 kite, 1 thread, {dtype}",
            fmt(rate, 4),
            f">= {MIDPOINT_FLOOR}",
            fmt(rate >= MIDPOINT_FLOOR),
        )
    console.print(summary)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    release.add_common_arguments(parser, "0.5 s a point, a coarser search, a coarser reference (under two minutes)")


def run(args) -> int:
    plan = smoke_plan() if args.smoke else quick_plan() if args.quick else full_plan()
    release.run_benchmark(args, plan.spec, lambda progress: measure(plan, progress), print_tables)
    return 0
