"""`kites stress`: which stiffness, dt, wind and mass combinations stay stable, with and without the guard.

Every combination flies the release scene (bench.release) for a short while, in float32 as the
simulation workers do, once with guard=False and once with guard=True. The wind blows along
the scene's direction (0, 2, 1) at the given speed. All three spring kinds take the same k;
the drag rate stays 20 1/s whatever the mass. A flight is stable when it ends finite, with no
spring past twice its rest length and no kite frozen by the guard (without the guard, any
guard event freezes the kite, so that is: no event at all).

Then, per stiffness and mass, the largest stable step without the guard, by bisection, against
the one kite.stability predicts for that kite.
"""

from __future__ import annotations

import argparse
import math
from dataclasses import dataclass

import numpy as np

from bench import release
from bench.release import WIND, fmt, with_stiffness_and_mass
from kite.integrators import INTEGRATORS
from kite.spec import KiteSpec
from kite.stability import predicted_stable_dt, stiffest_mode

DTYPE = np.float32
WIND_DIRECTION = tuple(np.asarray(WIND) / np.linalg.norm(WIND))
SCENE_WIND_M_S = float(np.linalg.norm(WIND))
# implicit_euler has no predicted limit: its search starts at the paper's 5 ms and gives up above the cap.
IMPLICIT_START_S = 0.005
IMPLICIT_CAP_S = 0.05


@dataclass(frozen=True)
class Grid:
    spec: KiteSpec
    ks: tuple[float, ...]  # N/m, all three spring kinds
    masses: tuple[float, ...]  # kg a point
    winds: tuple[float, ...]  # m/s
    dts: tuple[float, ...]  # s
    t_flight: float  # s
    bisection_steps: int


def full_grid() -> Grid:
    t = 1.0
    dts = tuple(release.snap_dt(d, t) for d in (5e-5, 1e-4, 2e-4, 5e-4, 1e-3, 2e-3, 5e-3, 1e-2))
    return Grid(release.full_kite(), (100, 300, 1000, 3000, 10_000), (0.25e-3, 1e-3, 4e-3), (0, 10, 20, 30), dts, t, 6)


def quick_grid() -> Grid:
    t = 1.0
    dts = tuple(release.snap_dt(d, t) for d in (1e-4, 5e-4, 2e-3))
    return Grid(release.full_kite(), (100, 1000, 10_000), (0.25e-3, 4e-3), (0, 30), dts, t, 4)


def smoke_grid() -> Grid:
    """For the test suite: one kite, two winds, two steps, a quarter second."""
    t = 0.25
    dts = tuple(release.snap_dt(d, t) for d in (2e-4, 4e-3))
    return Grid(release.quick_kite(), (1000,), (1e-3,), (0, 10), dts, t, 2)


def wind_vector(speed: float) -> tuple[float, float, float]:
    return tuple(speed * c for c in WIND_DIRECTION)


def predicted(spec: KiteSpec, integrator: str) -> float | None:
    mode = stiffest_mode(spec)
    return predicted_stable_dt(integrator, mode.omega, mode.damping_rate)


def observed_stable_dt(spec: KiteSpec, integrator: str, grid: Grid, on_chunk) -> tuple[float | None, str]:
    """Largest stable step without the guard at the scene's wind, by bisection around the prediction."""
    guess = predicted(spec, integrator)
    flights = 0

    def is_stable(dt: float) -> bool:
        nonlocal flights
        flights += 1
        return release.fly(
            spec, integrator, dt, t_end=grid.t_flight, dtype=DTYPE, wind=WIND, on_chunk=lambda f: on_chunk(f / 10)
        ).stable

    def snap(dt: float) -> float:
        return release.snap_dt(dt, grid.t_flight)

    cap = IMPLICIT_CAP_S if guess is None else math.inf
    start = IMPLICIT_START_S if guess is None else guess
    # Bracket: a stable step below, an unstable one above, moving by 4x at a time.
    lo, hi = snap(start / 2), None
    for _ in range(6):
        if is_stable(lo):
            break
        lo, hi = snap(lo / 4), lo
    else:
        return None, "unstable at every step tried"
    if hi is None:
        hi = snap(max(2 * start, 2 * lo))
        for _ in range(6):
            if not is_stable(hi):
                break
            lo, hi = hi, snap(hi * 4)
            if lo >= cap:
                return lo, f"stable at every step tried (the search stops past {cap * 1e3:g} ms): a lower bound"
        else:
            return lo, "stable at every step tried: a lower bound"
    found = release.largest_stable_dt(is_stable, lo, hi, grid.bisection_steps, grid.t_flight)
    return found, f"bisection, {flights} flights"


def measure(grid: Grid, integrators: tuple[str, ...], progress) -> dict:
    specs = {(k, m): with_stiffness_and_mass(grid.spec, k, m) for k in grid.ks for m in grid.masses}
    cases = [
        (integrator, k, m, wind, dt, guard)
        for integrator in integrators
        for (k, m) in specs
        for wind in grid.winds
        for dt in grid.dts
        for guard in (False, True)
    ]
    cases.sort(key=lambda c: c[4])  # the smallest steps are the longest flights: start them first

    def fly_case(case, on_chunk):
        integrator, k, m, wind, dt, guard = case
        # A guarded flight runs to the end whatever happens: what the guard does later is the point.
        return release.fly(
            specs[(k, m)],
            integrator,
            dt,
            t_end=grid.t_flight,
            dtype=DTYPE,
            guard=guard,
            wind=wind_vector(wind),
            stop_early=not guard,
            on_chunk=on_chunk,
        )

    def bisect_case(case, on_chunk):
        integrator, k, m = case
        return observed_stable_dt(specs[(k, m)], integrator, grid, on_chunk)

    flights = {}
    stable_dt = []
    with release.case_pool() as pool:
        for case, flight in release.run_cases(pool, progress, "flights", cases, fly_case):
            flights[case] = flight
        limits = [(i, k, m) for i in integrators for (k, m) in specs]
        for (integrator, k, m), (observed, how) in release.run_cases(pool, progress, "bisections", limits, bisect_case):
            guess = predicted(specs[(k, m)], integrator)
            stable_dt.append(
                {
                    "integrator": integrator,
                    "k": k,
                    "point_mass_kg": m,
                    "wind_m_s": SCENE_WIND_M_S,
                    "predicted_stable_dt": guess,
                    "observed_stable_dt": observed,
                    "observed_from": how,
                    "ratio": guess / observed if guess and observed and how.startswith("bisection") else None,
                }
            )
    stable_dt.sort(key=lambda r: (integrators.index(r["integrator"]), r["k"], r["point_mass_kg"]))

    rows = []
    for integrator in integrators:
        for k, m in specs:
            for wind in grid.winds:
                for dt in grid.dts:
                    bare, guarded = (
                        flights[(integrator, k, m, wind, dt, False)],
                        flights[(integrator, k, m, wind, dt, True)],
                    )
                    rows.append(
                        {
                            "integrator": integrator,
                            "k": k,
                            "dt": dt,
                            "wind_m_s": wind,
                            "point_mass_kg": m,
                            "stable_without_guard": bare.stable,
                            "stable_with_guard": guarded.stable,
                            "guard_events": guarded.events,
                            "unrecovered": guarded.unrecovered,
                            "cpu_s_without_guard": bare.cpu_s,
                            "cpu_s_with_guard": guarded.cpu_s,
                            "max_stretch_without_guard": bare.max_stretch,
                            "max_stretch_with_guard": guarded.max_stretch,
                            "sim_s_without_guard": bare.sim_s,
                        }
                    )
    return {
        "kite": release.kite_record(grid.spec),
        "dtype": np.dtype(DTYPE).name,
        "t_flight_s": grid.t_flight,
        "wind_direction": list(WIND_DIRECTION),
        "stable_stretch": release.STABLE_STRETCH,
        "ratio_is": "predicted_stable_dt / observed_stable_dt",
        "rows": rows,
        "stable_dt": stable_dt,
    }


def _mark(row: dict) -> str:
    if row["stable_without_guard"]:
        return "o"
    return "g" if row["stable_with_guard"] else "x"


def print_tables(result: dict, grid: Grid, integrators: tuple[str, ...]) -> None:
    console = release.console
    console.print(
        f"{result['dtype']}, {result['t_flight_s']:g} s flights, wind along {tuple(round(c, 3) for c in WIND)} at "
        f"{', '.join(f'{w:g}' for w in grid.winds)} m/s"
    )
    by = {(r["integrator"], r["k"], r["point_mass_kg"], r["wind_m_s"], r["dt"]): r for r in result["rows"]}
    caption = (
        f"each cell: one mark per wind ({', '.join(f'{w:g}' for w in grid.winds)} m/s): o stable without the guard, "
        "g stable only with the guard, x unstable even with it"
    )
    for integrator in integrators:
        t = release.table(
            f"Stability: {integrator}", "k (N/m), mass (g)", *(f"{dt * 1e3:.3g} ms" for dt in grid.dts), caption=caption
        )
        for k in grid.ks:
            for m in grid.masses:
                t.add_row(
                    f"{k:g}, {m * 1e3:g}",
                    *("".join(_mark(by[(integrator, k, m, w, dt)]) for w in grid.winds) for dt in grid.dts),
                )
        console.print(t)
    s = release.table(
        f"Largest stable dt without the guard (wind {SCENE_WIND_M_S:.3g} m/s)",
        "integrator",
        "k (N/m)",
        "mass (g)",
        "predicted (ms)",
        "observed (ms)",
        "predicted / observed",
        "how",
    )
    for r in result["stable_dt"]:
        s.add_row(
            r["integrator"],
            f"{r['k']:g}",
            f"{r['point_mass_kg'] * 1e3:g}",
            fmt(None if r["predicted_stable_dt"] is None else r["predicted_stable_dt"] * 1e3, 4),
            fmt(None if r["observed_stable_dt"] is None else r["observed_stable_dt"] * 1e3, 4),
            fmt(r["ratio"], 3),
            r["observed_from"],
        )
    console.print(s)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    release.add_common_arguments(parser, "3 stiffnesses, 2 masses, 2 winds, 3 steps (under two minutes)")
    parser.add_argument(
        "--integrators",
        default="verlet",
        metavar="NAMES",
        help=f"comma-separated, from {', '.join(INTEGRATORS)} (default: verlet)",
    )


def run(args) -> int:
    integrators = tuple(name.strip() for name in args.integrators.split(",") if name.strip())
    unknown = [name for name in integrators if name not in INTEGRATORS]
    if unknown or not integrators:
        release.console.print(f"--integrators: must be names from {', '.join(INTEGRATORS)}, got {args.integrators!r}")
        return 2
    grid = smoke_grid() if args.smoke else quick_grid() if args.quick else full_grid()
    release.run_benchmark(
        args,
        grid.spec,
        lambda progress: measure(grid, integrators, progress),
        lambda result: print_tables(result, grid, integrators),
        note="; k and mass varied as below",
    )
    return 0
