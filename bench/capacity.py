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

Sleeping (kite.flock, "Sleeping"): the same search on flocks in still air of which half the kites
sleep (hung at rest and stepped until they fall asleep) and half fly (released flat beside
them, they swing down for tens of seconds, awake through every timing), and what a sleeping
kite costs against a flying one: a flock of ``Plan.sleeping_kites`` kites all asleep against
the same number flying, per kite and step call; and, as a timing the machine's load cannot tilt,
the real-time number of kites flying against twice as many half asleep, interleaved.

Flocks of 32 kites a thread or more step in blocks of 64 (``kite.flock.steps_in_blocks``) in the
fast tier, kite/native's C block step, where this machine could build it, else one kite at a time
in the reference tier; each row names its kernel. The real-time setting's error is measured for
one kite flown alone and for a block of 64 in the fast tier.

The distance from this CPU's limits: the flops and bytes of one kite step are counted from the
kernels' loops (``kite.model.step_cost``, from the forces' table) and, at each row's rate,
compared with peaks measured here and now by small numba loops on the
same threads: FMA chains (the compute peak numba's code reaches; the C block step may pass it,
its adds running beside its FMAs), and a triad a = b + s c in arrays sized for L1, for L2 and for memory.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass

import numba
import numpy as np
from numba import njit, prange

from bench import accuracy, release
from bench.release import FRAME_S, T_END, fmt
from kite import native
from kite.flock import Flock, steps_in_blocks
from kite.model import LANES, step_cost
from kite.spec import KiteSpec
from kite.stability import auto_dt
from kite.topology import build_topology

INTEGRATOR = "verlet"  # Flock's default
DTYPE = np.float32  # Flock's default
MIDPOINT_FLOOR = 60_000  # flock steps/s, one kite, one core
REALTIME_FLOOR = 500  # kites (issue 7)
REALTIME_ERROR_FLOOR_M = 1e-3
SLEEPING_COST_FLOOR = 0.1  # a sleeping kite's cost over a flying one's (issue 15)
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
    peak_seconds: float = 0.2  # each peak measurement runs about this long (the best of PEAK_REPEATS)
    memory_floats: int = 32 << 20  # float32 elements per triad array for the memory bandwidth (128 MB)
    sleeping_kites: int = 2 * LANES  # kites of each flock timed for a sleeping kite's cost


def full_plan() -> Plan:
    return Plan(
        release.full_kite(), (1, 10, 100, 1000), (1, 2), 2.0, (1, 2000), 0.02, accuracy.full_sweep().reference_dt, T_END
    )


def quick_plan() -> Plan:
    # The default kite still (capacity is about it); shorter timings, a coarser search and a
    # reference at 10 us (RK4's truncation error there is ~1e-19 m, far below verlet's).
    return Plan(release.full_kite(), (1, 10, 100, 1000), (1, 2), 0.5, (1, 2000), 0.05, release.snap_dt(1e-5), T_END)


def smoke_plan() -> Plan:
    """For the test suite: a small kite, a few kites (and a block of them), moments of timing."""
    t_end = 0.25
    reference_dt = release.snap_dt(1e-5, t_end)
    return Plan(release.quick_kite(), (1, 4, LANES), (1, 2), 0.05, (1, 16), 0.5, reference_dt, t_end, 0.02, 1 << 20)


@dataclass(frozen=True)
class Rate:
    """Flock steps per wall-clock second over the windows of one timing."""

    median: float  # what we report: robust to a burst of other work on the machine
    best: float  # the least disturbed window
    asleep: int  # kites of the flock asleep after the timing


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
    return Rate(float(np.median(rates)), max(rates), flock.n_asleep)


def interleaved(flocks: dict[str, Flock], threads: int, rounds: int, seconds: float, progress, label: str):
    """``steps_per_second`` of each flock in ``rounds`` rounds, the order turning each round (so that
    the machine's drift falls on every flock alike), as kite steps/s: ({name: [median of each
    round]}, {name: [best window of each round]})."""
    rates: dict[str, list[float]] = {name: [] for name in flocks}
    bests: dict[str, list[float]] = {name: [] for name in flocks}
    task = progress.add_task(f"{label}, {threads} threads, interleaved", total=rounds * len(flocks))
    names = list(flocks)
    for r in range(rounds):
        for name in names if r % 2 == 0 else names[::-1]:
            flock = flocks[name]
            rate = steps_per_second(flock.spec, INTEGRATOR, flock.n_kites, threads, seconds, flock=flock)
            rates[name].append(flock.n_kites * rate.median)
            bests[name].append(flock.n_kites * rate.best)
            progress.advance(task)
    progress.remove_task(task)
    return rates, bests


ROW = 64  # kites a row in ``still_air``


def still_air(spec: KiteSpec, asleep: int, flying: int) -> Flock:
    """A flock in still air of ``asleep`` kites hung at rest and stepped a frame at a time until
    they all sleep (kite.sleep: about 1.2 s of sim time), then ``flying`` kites released flat
    beside them, which swing down for tens of seconds (awake through any timing here). Both
    in rows of ``ROW`` kites 1 m apart along y, the rows 2 m apart along x (the flying kites'
    beyond the hung ones by a tail's length); the guard on, as a worker flies. Rows, not one line:
    float32 positions 1 km out have a spacing of 0.12 mm, and there a hung kite's round-off moved
    its points by 9 of them (1.1 mm) a second, so the last 27 of 1,052 kites in one line never
    settled."""
    hung = [(release.HEAD[0] - 2.0 * (k // ROW), release.HEAD[1] + k % ROW, release.HEAD[2]) for k in range(asleep)]
    flock = Flock(spec, heads=hung, integrator=INTEGRATOR, dtype=DTYPE, guard=True)
    for k, head in enumerate(hung):
        flock.hang(k, head)
    chunk = max(1, round(FRAME_S / flock.dt))
    while flock.n_asleep < asleep:
        if flock.time > 10.0:
            raise RuntimeError(f"{asleep - flock.n_asleep} of {asleep} hung kites did not fall asleep in 10 s")
        flock.step(chunk)
    for k in range(flying):
        flock.add_kite((release.HEAD[0] + spec.length_m + 1.0 + 2.0 * (k // ROW), release.HEAD[1] + k % ROW,
                        release.HEAD[2]))  # fmt: skip
    return flock


def sleeping_cost(spec: KiteSpec, n_kites: int, threads: int, seconds: float) -> dict:
    """A sleeping kite's cost against a flying one's in still air: ``n_kites`` kites all asleep and
    ``n_kites`` all flying, each flock's wall time a step call over its kites."""
    flocks = {"asleep": still_air(spec, n_kites, 0), "flying": still_air(spec, 0, n_kites)}
    rates = {name: steps_per_second(spec, INTEGRATOR, n_kites, threads, seconds, flock=f) for name, f in flocks.items()}
    chunk = max(1, round(FRAME_S / flocks["flying"].dt))
    per_call = {name: chunk / rate.median for name, rate in rates.items()}  # s a step call
    return {
        "kites": n_kites,
        "threads": threads,
        "s_per_call_asleep": per_call["asleep"],
        "s_per_call_flying": per_call["flying"],
        "asleep_after": rates["asleep"].asleep,
        "flying_asleep_after": rates["flying"].asleep,
        "ratio": per_call["asleep"] / per_call["flying"],
    }


# -- this CPU's limits ------------------------------------------------------------------------

_PEAK = dict(cache=True, fastmath=True, error_model="numpy", nogil=True)
PEAK_REPEATS = 3
FMA_CHAIN = 16  # dependent FMAs per element per pass in _fma_chains
L1_FLOATS = 2 * 1024  # per thread and array: 3 arrays of 8 KB stay in a 48 KB L1
L2_FLOATS = 32 * 1024  # 3 arrays of 128 KB: past L1, well inside a 2 MB L2


@njit(parallel=True, **_PEAK)
def _fma_chains(y, a, b, passes):
    """Each element of y (one row per thread) through FMA_CHAIN dependent FMAs per pass. The
    elements are independent chains, enough of them to keep every FMA unit busy."""
    for t in prange(y.shape[0]):
        row = y[t]
        for _ in range(passes):
            for i in range(row.shape[0]):
                v = row[i]
                v = v * a + b
                v = v * a + b
                v = v * a + b
                v = v * a + b
                v = v * a + b
                v = v * a + b
                v = v * a + b
                v = v * a + b
                v = v * a + b
                v = v * a + b
                v = v * a + b
                v = v * a + b
                v = v * a + b
                v = v * a + b
                v = v * a + b
                v = v * a + b
                row[i] = v


@njit(parallel=True, **_PEAK)
def _triad(a, b, c, s, passes):
    """a = b + s c over each thread's row of (T, n) arrays, ``passes`` times."""
    for t in prange(a.shape[0]):
        at, bt, ct = a[t], b[t], c[t]
        for _ in range(passes):
            for i in range(at.shape[0]):
                at[i] = bt[i] + s * ct[i]


def _best_rate(run, work: float, seconds: float) -> float:
    """``work`` units / s of ``run(passes)``: passes doubled until a call lasts ``seconds`` (so a parallel
    call's start-up is a small part of it), then the best of PEAK_REPEATS calls."""
    run(1)  # compile (or load the cache) and touch the memory
    passes, elapsed = 1, 0.0
    while passes < 1 << 40:
        t0 = time.perf_counter()
        run(passes)
        elapsed = time.perf_counter() - t0
        if elapsed >= seconds:
            break
        passes *= 2
    best = work * passes / elapsed
    for _ in range(PEAK_REPEATS - 1):
        t0 = time.perf_counter()
        run(passes)
        best = max(best, work * passes / (time.perf_counter() - t0))
    return best


def measure_peaks(threads: int, seconds: float, memory_floats: int) -> dict:
    """This CPU's compute peak (float32 flop/s) and triad bandwidths (bytes/s) on ``threads`` threads."""
    numba.set_num_threads(threads)
    f32 = np.float32
    y = np.ones((threads, 4096), f32)
    peaks = {"threads": threads}
    peaks["flop_s"] = _best_rate(lambda n: _fma_chains(y, f32(0.999), f32(1e-3), n), 2 * FMA_CHAIN * y.size, seconds)
    for level, n in (("l1", L1_FLOATS), ("l2", L2_FLOATS), ("memory", max(1, memory_floats // threads))):
        a, b, c = (np.full((threads, n), 1.0, f32) for _ in range(3))
        # A triad moves 12 bytes an element: two loads and a store (write-allocate not counted).
        run = lambda passes, a=a, b=b, c=c: _triad(a, b, c, f32(0.5), passes)  # noqa: E731
        peaks[f"{level}_bytes_s"] = _best_rate(run, 12 * a.size, seconds)
    return peaks


def limits(spec: KiteSpec, rows: list[dict], peaks: dict[int, dict], frame_steps: int) -> dict:
    """Each row's distance from the peaks: flop/s and bytes/s reached, as fractions of the measured peaks."""
    topo = build_topology(spec)
    itemsize = np.dtype(DTYPE).itemsize
    fast_rsqrt = np.dtype(DTYPE) == np.float32  # the fast tier's 1/|d|: the estimate and a Newton step
    cost = {
        "per kite": step_cost(spec, topo, "reference", itemsize),
        "blocks": step_cost(spec, topo, "fast", itemsize, fast_rsqrt),
    }
    # Between calls only x, its compensation and v live in memory: each call reads and writes them
    # once in the kernel and once more in the guard's backup copy.
    state_bytes = 4 * 9 * topo.n_points * itemsize / frame_steps
    out = []
    for r in rows:
        peak = peaks[r["threads"]]
        rate = r["kite_steps_per_s"]
        blocks = block_kernel() == "native" and steps_in_blocks(INTEGRATOR, r["kites"], r["threads"])
        kernel = "blocks" if blocks else "per kite"
        flops, core_bytes = cost[kernel]
        kernel = f"blocks ({block_kernel()})" if kernel == "blocks" else kernel
        out.append(
            {
                "kites": r["kites"],
                "threads": r["threads"],
                "kernel": kernel,
                "flop_s": flops * rate,
                "flop_fraction": flops * rate / peak["flop_s"],
                "core_bytes_s": core_bytes * rate,
                "l1_fraction": core_bytes * rate / peak["l1_bytes_s"],
                "l2_fraction": core_bytes * rate / peak["l2_bytes_s"],
                "state_bytes_s": state_bytes * rate,
                "memory_fraction": state_bytes * rate / peak["memory_bytes_s"],
            }
        )
    return {
        "flops_per_kite_step": cost["per kite"][0],
        "core_bytes_per_kite_step": cost["per kite"][1],
        "block_flops_per_kite_step": cost["blocks"][0],
        "block_core_bytes_per_kite_step": cost["blocks"][1],
        "state_bytes_per_kite_step": state_bytes,
        "peaks": [peaks[t] for t in sorted(peaks)],
        "rows": out,
    }


def doubled_by_sleep(spec: KiteSpec, n_kites: int, threads: int, seconds: float, rounds: int = 3) -> dict:
    """Flock steps/s of ``2 n_kites`` kites half asleep (``still_air``) over those of ``n_kites`` kites
    all flying (the release scene), interleaved in ``rounds`` (the order alternating), so that the
    machine's slow minutes fall on both: 1 when a sleeping kite costs nothing."""
    flocks = {
        "flying": release.release(spec, INTEGRATOR, "auto", dtype=DTYPE, guard=True, n_kites=n_kites),
        "half asleep": still_air(spec, n_kites, n_kites),
    }
    rates: dict[str, list[float]] = {name: [] for name in flocks}
    for r in range(rounds):
        for name in list(flocks) if r % 2 == 0 else list(flocks)[::-1]:
            rates[name].append(steps_per_second(spec, INTEGRATOR, n_kites, threads, seconds, flock=flocks[name]).median)
    ratios = [h / f for h, f in zip(rates["half asleep"], rates["flying"], strict=True)]
    return {
        "kites_flying": n_kites,
        "threads": threads,
        "steps_per_s_flying": rates["flying"],
        "steps_per_s_half_asleep": rates["half asleep"],
        "asleep_after": flocks["half asleep"].n_asleep,
        "ratio": float(np.median(ratios)),
    }


def realtime_kites(
    plan: Plan, rate_at, needed: float, progress, span: tuple[int, int] | None = None, start: int | None = None,
    what: str = "real-time search",
) -> tuple[int, bool, list[dict]]:  # fmt: skip
    """The largest K in ``span`` (``plan.realtime_range``) whose flock makes ``needed`` steps/s; bisection
    on K from ``start`` (100, clamped to the span).

    Returns (K, whether K is only a lower bound because the span's top kept up, the points tried).
    """
    tried: list[dict] = []
    task = progress.add_task(what, total=None)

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
                "kites_asleep": rate.asleep,
            }
        )
        progress.update(task, description=f"{what}: K = {k} {'keeps up' if ok else 'falls behind'}")
        return ok

    lo, hi = span or plan.realtime_range
    # Start from the middle of the decades the answer usually lies in.
    start = min(max(100 if start is None else start, lo), hi)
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


def block_kernel() -> str:
    """What steps the benchmark's blocks: "native" (kite/native's C block step), or "none"
    where it could not be built (every kite then steps alone in the reference tier)."""
    return "none" if native.block_step(DTYPE) is None else "native"


def block_error(spec: KiteSpec, dt: float, t_end: float, x_ref: np.ndarray) -> float | None:
    """The largest RMS error at ``t_end`` among a block of LANES release kites flown together in
    the fast tier, each against the reference moved to its head (the scene is the same for
    every kite, 1 m apart); None if one was not stable or there is no fast tier here."""
    flock = release.release(spec, INTEGRATOR, dt, dtype=DTYPE, guard=True, n_kites=LANES)
    n_total, chunk = max(1, round(t_end / dt)), max(1, round(FRAME_S / dt))
    if not flock.uses_blocks(LANES):
        return None
    for done in range(0, n_total, chunk):
        flock.step(min(chunk, n_total - done))
    if flock.counts.events.any() or not np.isfinite(flock.x).all():
        return None
    x = flock.x.astype(np.float64)
    return max(release.rms_error(x[k] - (0.0, float(k), 0.0), x_ref) for k in range(LANES))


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
        # Half asleep: a sleeping kite costs next to nothing, so the answer lies near twice the
        # one above; the search starts there and its span ends at four times it.
        lo, hi = plan.realtime_range
        half_span = (max(2, lo), max(4, min(2 * hi, 4 * found)))

        def half_asleep(k: int) -> Rate:
            return steps_per_second(spec, INTEGRATOR, k, most, plan.seconds, flock=still_air(spec, k // 2, k - k // 2))

        half_found, half_lower_bound, half_search = realtime_kites(
            plan, half_asleep, 1.0 / dt, progress, span=half_span, start=2 * found, what="real-time search, half asleep"
        )
        task = progress.add_task("a sleeping kite's cost", total=None)
        sleeping = sleeping_cost(spec, plan.sleeping_kites, most, plan.seconds)
        progress.update(task, description=f"{max(found, 1)} kites flying against twice as many half asleep")
        doubled = doubled_by_sleep(spec, max(found, 1), most, plan.seconds)
        progress.remove_task(task)

        task = progress.add_task("this CPU's peaks", total=len(plan.threads))
        peaks = {}
        for threads in plan.threads:
            peaks[threads] = measure_peaks(threads, plan.peak_seconds, plan.memory_floats)
            progress.advance(task)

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
    # The search's flocks step in blocks: their kernel's error, which may round differently.
    error_blocks = block_error(spec, error_dt, plan.t_end, x_ref)
    errors = (error, error_blocks)
    worst = None if None in errors else max(errors)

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
        "realtime_kites_half_asleep": int(half_found),
        "realtime_kites_half_asleep_is_lower_bound": half_lower_bound,
        "realtime_half_asleep_search": half_search,
        "sleeping_cost": sleeping,
        "sleeping_cost_ratio": sleeping["ratio"],
        "doubled_by_sleep": doubled,
        "realtime_rms_error_m": error,
        "realtime_rms_error_m_float64": error64,
        "realtime_rms_error_m_blocks": error_blocks,
        "block_kernel": block_kernel(),
        "block_kernel_status": native.status().reason,
        "realtime_error": {"dt": error_dt, "t_end_s": plan.t_end, "reference_dt": plan.reference_dt},
        "limits": limits(spec, rows, peaks, max(1, round(FRAME_S / dt))),
        "midpoint_steps_per_s_1_kite_1_thread": best_midpoint,
        "midpoint_steps_per_s_1_kite_1_thread_by_dtype": midpoint,
        "midpoint_dt": auto_dt(spec, "midpoint"),
        "floors": {
            "realtime_kites_ge_500": found >= REALTIME_FLOOR,
            "realtime_rms_error_le_1mm": worst is not None and worst <= REALTIME_ERROR_FLOOR_M,
            "midpoint_ge_60000": best_midpoint >= MIDPOINT_FLOOR,
            "sleeping_cost_le_tenth": sleeping["ratio"] <= SLEEPING_COST_FLOOR,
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

    for title, points in (
        ("Real-time search (most threads)", result["realtime_search"]),
        ("Real-time search, half the flock asleep in still air (most threads)", result["realtime_half_asleep_search"]),
    ):
        s = release.table(title, "kites", "asleep", "steps/s", "kite-steps/s", "keeps up")
        for p in points:
            s.add_row(
                str(p["kites"]),
                str(p["kites_asleep"]),
                fmt(p["steps_per_s"], 4),
                fmt(p["kite_steps_per_s"], 4),
                fmt(p["realtime"]),
            )
        console.print(s)

    lim = result["limits"]
    caption = (
        f"one kite step: {lim['flops_per_kite_step']:,} flops and {lim['core_bytes_per_kite_step']:,} bytes loaded "
        f"and stored by the core one kite at a time, {lim['block_flops_per_kite_step']:,} and "
        f"{lim['block_core_bytes_per_kite_step']:,} in blocks of {LANES} kites "
        f"({result['block_kernel']}; rows of {LANES // 2} kites a thread "
        f"or more), {lim['state_bytes_per_kite_step']:,.0f} bytes of state to and from memory. "
        "Peaks measured now: "
        + "; ".join(
            f"{p['threads']} thread{'s' * (p['threads'] > 1)}: {p['flop_s'] / 1e9:.3g} GFLOP/s (FMA), triad L1 "
            f"{p['l1_bytes_s'] / 1e9:.3g}, L2 {p['l2_bytes_s'] / 1e9:.3g}, memory {p['memory_bytes_s'] / 1e9:.3g} GB/s"
            for p in lim["peaks"]
        )
    )
    d = release.table(
        "Distance from this CPU's limits",
        "kites",
        "threads",
        "GFLOP/s",
        "of FMA peak",
        "core GB/s",
        "of L1 triad",
        "of L2 triad",
        "state GB/s",
        "of memory triad",
        caption=caption,
    )
    for r in lim["rows"]:
        d.add_row(
            str(r["kites"]),
            str(r["threads"]),
            fmt(r["flop_s"] / 1e9, 3),
            f"{r['flop_fraction']:.1%}",
            fmt(r["core_bytes_s"] / 1e9, 3),
            f"{r['l1_fraction']:.1%}",
            f"{r['l2_fraction']:.1%}",
            fmt(r["state_bytes_s"] / 1e9, 3),
            f"{r['memory_fraction']:.1%}",
        )
    console.print(d)

    e = result["realtime_error"]
    f = result["floors"]
    m = result["midpoint_steps_per_s_1_kite_1_thread_by_dtype"]
    summary = release.table("Capacity", "measure", "value", "floor", "met")
    bound = " (lower bound: the search's top)" if result["realtime_kites_is_lower_bound"] else ""
    summary.add_row(
        "kites in real time" + bound,
        str(result["realtime_kites"]),
        f">= {REALTIME_FLOOR}",
        fmt(f["realtime_kites_ge_500"]),
    )
    bound = " (lower bound: the search's top)" if result["realtime_kites_half_asleep_is_lower_bound"] else ""
    summary.add_row("  half of them asleep in still air" + bound, str(result["realtime_kites_half_asleep"]), "", "")
    twice = result["doubled_by_sleep"]
    summary.add_row(
        f"  steps/s of {2 * twice['kites_flying']} kites half asleep over {twice['kites_flying']} flying, interleaved",
        fmt(twice["ratio"], 3),
        "",
        "",
    )
    c = result["sleeping_cost"]
    summary.add_row(
        f"a sleeping kite's cost over a flying one's ({c['kites']} kites each: "
        f"{c['s_per_call_asleep'] * 1e6:.3g} us a call asleep, {c['s_per_call_flying'] * 1e3:.3g} ms flying)",
        fmt(result["sleeping_cost_ratio"], 2),
        f"<= {SLEEPING_COST_FLOOR:g}",
        fmt(f["sleeping_cost_le_tenth"]),
    )
    summary.add_row(
        f"RMS error of that setting at t = {e['t_end_s']:g} s, one kite (m)",
        fmt(result["realtime_rms_error_m"], 3),
        f"<= {REALTIME_ERROR_FLOOR_M:g}",
        fmt(f["realtime_rms_error_le_1mm"]),
    )
    summary.add_row(
        f"  the worst of {LANES} kites in a block ({result['block_kernel']}) (m)",
        fmt(result["realtime_rms_error_m_blocks"], 3),
        f"<= {REALTIME_ERROR_FLOOR_M:g}",
        "",
    )
    summary.add_row("  one kite in float64 (m)", fmt(result["realtime_rms_error_m_float64"], 3), "", "")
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
