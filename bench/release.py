"""The benchmarks' shared scene: one kite released horizontal in a steady wind, and the plumbing
every benchmark command needs around it (a flight loop, a bisection for the largest stable step,
a two-thread case pool, rich progress and tables, JSON output).

Keeping the scene and the notion of "stable" in one place stops `kites bench accuracy`,
`kites bench capacity` and `kites stress` from silently measuring different things.

The scene: a kite released flat and at rest, its head centre at ``HEAD``, its tail along +x,
in the constant wind ``WIND``; it falls, swings and streams out downwind under gravity, drag
and wind. A flight advances it in calls of one display frame's worth of steps (``FRAME_S``),
as the simulation workers do, and checks it after every call.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ThreadPoolExecutor, as_completed
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numba
import numpy as np
from rich.console import Console
from rich.progress import BarColumn, Progress, SpinnerColumn, TextColumn, TimeElapsedColumn
from rich.table import Table

from kite.flock import Flock
from kite.spec import KiteSpec
from piece.console import stdout_console

HEAD = (0.0, 0.0, 3.0)  # m, the head centre
HEADING = 0.0  # rad: the tail along +x
# m/s: a downdraught with a light breeze along the tail. In the paper's air this was a 2 m/s
# crosswind, (0, 2, 0) (not (0, 2, 1): a crosswind with lift held the tail near a flutter where
# a 1e-10 m disturbance grew 3,700-fold in a third of a second). In the relative air a tail in a
# crosswind flutters, and its flight is chaotic: measured in (0, 2, 0), verlet at the auto step,
# at half of it and at a quarter all ended 4 to 6 cm from the reference at t = 2 s (in (0, 1, 0)
# the same), so the accuracy benchmark measured the flutter, not the integrators. In this wind
# the three ended 7.8, 2.0 and 0.49 um from it: the integrator's second order.
WIND = (0.5, 0.0, -2.0)
T_END = 2.0  # s, simulated
FRAME_S = 1 / 60  # s of simulated time per Flock.step call
# A flight is stable while no spring is longer than this many rest lengths. The scene stretches
# the default kite's springs by under 1 % (a 30 m/s wind on 100 N/m springs: ~30 %), so 2 only
# trips on a blow-up, and long before the guard's own limit (spec.blowup_stretch = 10) does.
STABLE_STRETCH = 2.0

# Tables go to stdout, progress bars to stderr, so `kites bench ... > table.txt` stays clean.
console = stdout_console()
progress_console = Console(stderr=True)


def full_kite() -> KiteSpec:
    """The default kite: 5 x 50 points, 0.61 m x 9.14 m, 1 g a point, k = 1000 N/m."""
    return KiteSpec()


def quick_kite() -> KiteSpec:
    """Same size, areal density, springs and drag rate with 3 x 12 points (7 g a point): its
    stiffest mode is 2.6x slower, so explicit Euler's stable step is 7x larger and --quick
    can afford it."""
    return KiteSpec(rows=3, cols=12)


def describe(spec: KiteSpec) -> str:
    return (
        f"{spec.rows} x {spec.cols} points, {spec.width_m:g} m x {spec.length_m:g} m, "
        f"{spec.mass_per_point * 1e3:.3g} g a point, k = {spec.k_structural:g}/{spec.k_shear:g}/{spec.k_bend:g} N/m, "
        f"drag rate {spec.mu_drag / spec.mass_per_point:.3g} 1/s"
    )


def kite_record(spec: KiteSpec) -> dict:
    """The kite's description for a JSON file."""
    return {
        "rows": spec.rows,
        "cols": spec.cols,
        "width_m": spec.width_m,
        "length_m": spec.length_m,
        "point_mass_kg": spec.mass_per_point,
        "k_structural": spec.k_structural,
        "k_shear": spec.k_shear,
        "k_bend": spec.k_bend,
        "mu_drag": spec.mu_drag,
        "description": describe(spec),
    }


def with_stiffness_and_mass(spec: KiteSpec, k: float, point_mass: float) -> KiteSpec:
    """``spec`` with all three spring kinds at ``k`` N/m and ``point_mass`` kg a point (drag rate unchanged)."""
    return spec.replace(k_structural=k, k_shear=k, k_bend=k, point_mass=point_mass)


def snap_dt(dt: float, t_end: float = T_END) -> float:
    """The step nearest ``dt`` that divides ``t_end`` exactly, so a flight ends on t_end."""
    return t_end / max(1, round(t_end / dt))


def log_dts(lo: float, hi: float, per_decade: int, t_end: float = T_END) -> tuple[float, ...]:
    """Log-spaced steps from ``lo`` to ``hi`` s, each snapped to divide ``t_end``."""
    n = max(1, round(per_decade * math.log10(hi / lo)))
    return tuple(sorted({snap_dt(lo * (hi / lo) ** (i / n), t_end) for i in range(n + 1)}))


def release(
    spec: KiteSpec,
    integrator: str,
    dt: float | str,
    *,
    dtype=np.float64,
    guard: bool = False,
    wind=WIND,
    n_kites: int = 1,
    planes=(),
    water=None,
    head=HEAD,
    heading: float = HEADING,
) -> Flock:
    """The scene's flock: ``n_kites`` kites released horizontal, 1 m apart along y from ``head``
    (over ``planes``; another scene's head, heading, wind and planes for `kites bench accuracy --scene`).

    No kite of it sleeps (kite.flock, "Sleeping"): the benchmarks measure the physics; `kites
    bench capacity` builds its sleeping kites itself."""
    heads = [(head[0], head[1] + i, head[2]) for i in range(n_kites)]
    return Flock(
        spec,
        heads=heads,
        headings=[heading] * n_kites,
        integrator=integrator,
        dt=dt,
        dtype=dtype,
        wind=wind,
        guard=guard,
        planes=planes,
        water=water,
        sleep=False,
    )


@dataclass(frozen=True)
class Flight:
    """How one flight of one kite went."""

    stable: bool  # reached t_end finite, with no unrecovered guard event and no spring past the limit
    x: np.ndarray | None  # (N, 3) float64 positions at t_end, m; None when stopped early
    sim_s: float  # simulated seconds reached
    cpu_s: float  # CPU seconds of this thread spent in Flock.step
    steps: int
    events: int  # guard events: calls in which the kite failed the check at full dt
    unrecovered: int  # calls after which the kite was frozen (with guard=False: every event)
    max_stretch: float  # largest spring length / rest length seen after any call

    @property
    def cpu_s_per_sim_s(self) -> float:
        return self.cpu_s / self.sim_s if self.sim_s > 0 else math.nan


def fly(
    spec: KiteSpec,
    integrator: str,
    dt: float,
    *,
    t_end: float = T_END,
    dtype=np.float64,
    guard: bool = False,
    wind=WIND,
    stretch_limit: float = STABLE_STRETCH,
    stop_early: bool = True,
    on_chunk: Callable[[float], None] | None = None,
    planes=(),
    water=None,
    head=HEAD,
    heading: float = HEADING,
) -> Flight:
    """Fly the scene's kite to ``t_end`` in calls of one frame; stop at the first failed check if ``stop_early``.

    ``dt`` should divide ``t_end`` (see ``snap_dt``). ``on_chunk(fraction)`` is told how much of the
    flight each call did, for a progress bar.
    """
    flock = release(
        spec,
        integrator,
        dt,
        dtype=dtype,
        guard=guard,
        wind=wind,
        planes=planes,
        water=water,
        head=head,
        heading=heading,
    )
    n_total = max(1, round(t_end / dt))
    chunk = max(1, round(FRAME_S / dt))
    done, cpu, max_stretch, ok = 0, 0.0, 1.0, True
    while done < n_total:
        n = min(chunk, n_total - done)
        t0 = time.thread_time()
        flock.step(n)
        cpu += time.thread_time() - t0
        done += n
        finite = bool(np.isfinite(flock.x).all() and np.isfinite(flock.v).all())
        stretch = float(flock.stretch()[0]) if finite else math.inf
        max_stretch = max(max_stretch, stretch)
        if not finite or stretch >= stretch_limit or flock.counts.unrecovered[0] > 0:
            ok = False
        if on_chunk is not None:
            on_chunk(n / n_total)
        if not ok and stop_early:
            if on_chunk is not None:
                on_chunk((n_total - done) / n_total)
            break
    x = flock.x[0].astype(np.float64) if done == n_total else None
    return Flight(
        stable=ok,
        x=x,
        sim_s=done * dt,
        cpu_s=cpu,
        steps=done,
        events=int(flock.counts.events[0]),
        unrecovered=int(flock.counts.unrecovered[0]),
        max_stretch=max_stretch,
    )


def rms_error(x: np.ndarray, reference: np.ndarray) -> float:
    """RMS over the points of the distance between two (N, 3) position arrays, m."""
    return float(np.sqrt(np.mean(np.sum((x - reference) ** 2, axis=1))))


def largest_stable_dt(
    is_stable: Callable[[float], bool], stable_dt: float, unstable_dt: float, steps: int, t_end: float = T_END
) -> float:
    """Bisect (in log dt, on steps that divide ``t_end``) between a stable and an unstable step."""
    lo, hi = stable_dt, unstable_dt
    for _ in range(steps):
        mid = snap_dt(math.sqrt(lo * hi), t_end)
        if mid <= lo or mid >= hi:
            break
        if is_stable(mid):
            lo = mid
        else:
            hi = mid
    return lo


# -- running cases on both cores ---------------------------------------------------------


def _one_numba_thread() -> None:
    # numba's thread count is per calling thread: set it in each worker.
    numba.set_num_threads(1)


@contextmanager
def case_pool(workers: int = 2) -> Iterator[ThreadPoolExecutor]:
    """Threads for independent cases, one numba thread each (the kernels release the GIL)."""
    with ThreadPoolExecutor(workers, initializer=_one_numba_thread) as pool:
        yield pool


def run_cases(pool: ThreadPoolExecutor, progress: Progress, description: str, cases: Iterable, work: Callable):
    """Run ``work(case, on_chunk)`` for every case in ``pool``; yield (case, result) as each finishes.

    Each running case gets its own bar (fed by ``on_chunk``), removed when it finishes; one bar
    counts finished cases.
    """
    cases = list(cases)
    if not cases:
        return
    overall = progress.add_task(description, total=len(cases))

    def job(case):
        task = progress.add_task(f"  {_label(case)}", total=1.0)
        try:
            return work(case, lambda fraction: progress.advance(task, fraction))
        finally:
            progress.remove_task(task)

    futures = {pool.submit(job, case): case for case in cases}
    for future in as_completed(futures):
        progress.advance(overall)
        yield futures[future], future.result()


def _label(case) -> str:
    if isinstance(case, tuple):
        return " ".join(f"{c:.3g}" if isinstance(c, float) else str(c) for c in case)
    return str(case)


# -- output ------------------------------------------------------------------------------


@contextmanager
def progress_bar() -> Iterator[Progress]:
    """The benchmarks' progress display (on stderr)."""
    columns = (
        SpinnerColumn(),
        TextColumn("{task.description}"),
        BarColumn(),
        TextColumn("{task.percentage:>5.1f}%"),
        TimeElapsedColumn(),
    )
    with Progress(*columns, console=progress_console, transient=False) as progress:
        yield progress


def table(title: str, *columns: str, caption: str | None = None) -> Table:
    """A results table; columns after the first are right-aligned numbers."""
    t = Table(title=title, caption=caption, caption_justify="left")
    for i, name in enumerate(columns):
        t.add_column(name, justify="left" if i == 0 else "right")
    return t


def fmt(value, digits: int = 3) -> str:
    """A table cell: numbers to ``digits`` significant figures, None as a dash."""
    if value is None:
        return "-"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        return "nan" if math.isnan(value) else f"{value:.{digits}g}"
    return str(value)


def print_floors(floors: dict[str, bool]) -> None:
    """A benchmark's floors, each with whether it held."""
    t = table("Floors", "floor", "held")
    for name, ok in floors.items():
        t.add_row(name, fmt(ok))
    console.print(t)


def save_figure(fig, path: str | Path) -> None:
    """Lay out a matplotlib figure, write it to ``path`` (creating its folders) and close it."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)


def _plain(value):
    """JSON-ready: numpy scalars to Python, non-finite floats to null."""
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def write_json(path: str | Path, data: dict) -> Path:
    """Write ``data`` as JSON to ``path``, creating its parent folders; non-finite numbers become null."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(_plain(data), indent=2, allow_nan=False) + "\n")
    return path


def run_benchmark(
    args, spec: KiteSpec, measure: Callable, print_tables: Callable[[dict], None], note: str = ""
) -> dict:
    """The frame every benchmark command shares: say which kite, measure under a progress display,
    print the tables, the wall time and how busy the machine was, and write the JSON if asked.

    ``measure(progress)`` returns the result dictionary; the frame adds wall_s, quick and the load.
    """
    console.print(f"kite: {describe(spec)}{note}")
    start, load_before = time.perf_counter(), machine_load()
    with progress_bar() as progress:
        result = measure(progress)
    result["wall_s"] = time.perf_counter() - start
    result["quick"] = bool(args.quick)
    result["load_average_before_after"] = [load_before, machine_load()]
    print_tables(result)
    console.print(
        f"wall time {result['wall_s']:.0f} s; load average (1, 5, 15 min) before {load_before}, "
        f"after {result['load_average_before_after'][1]}, on {os.cpu_count()} cores"
    )
    if args.json:
        write_json(args.json, result)
    return result


def run_planned(args, plans: tuple, measure: Callable, print_tables: Callable[[dict], None],
                note: Callable[[object], str]) -> int:  # fmt: skip
    """A Zenoh benchmark of three plans, ``(smoke, quick, full)``: the one ``args`` ask for, run as
    ``measure(plan, progress)`` in ``run_benchmark``'s frame with Zenoh's own log at errors only;
    ``note(plan)`` follows the kite's line. Exit status 0."""
    import zenoh

    smoke, quick, full = plans
    plan = smoke if args.smoke else quick if args.quick else full
    zenoh.init_log_from_env_or("error")
    run_benchmark(args, full_kite(), lambda progress: measure(plan, progress), print_tables, note(plan))
    return 0


def machine_load() -> list[float]:
    """The 1, 5 and 15 minute load averages: the machine is shared, so results record how busy it was."""
    return [round(x, 2) for x in os.getloadavg()]


def add_common_arguments(parser: argparse.ArgumentParser, quick_help: str) -> None:
    """--quick, --json and the hidden --smoke every benchmark takes."""
    parser.add_argument("--quick", action="store_true", help=quick_help)
    parser.add_argument("--json", metavar="PATH", help="write the results as JSON to PATH (parent folders are created)")
    # A tiny configuration for the test suite; not a benchmark.
    parser.add_argument("--smoke", action="store_true", help=argparse.SUPPRESS)
