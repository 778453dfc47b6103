"""`kites bench accuracy`: error and cost of every integrator over a sweep of dt.

For each integrator and step, the release scene (bench.release) is flown to t = 2 s in float64
without the guard; the RMS position error against a converged reference, the CPU seconds per
simulated second and whether the flight stayed stable are recorded. Per integrator we then fit
the observed order of convergence, bisect for the largest stable step and compare it with the
step kite.stability predicts.

Round-off matters here. The scene's flight is sensitive: between t = 0.6 and 0.9 s a small
perturbation grows about 4000x, so the kernels' float64 round-off accumulates to ~1e-10 m in
a few thousand steps and ~1e-8 m over the 800,000 steps of a 2.5 us run, more than RK4's own
truncation error below ~0.5 ms. Hence the reference is RK4 at a step several times below the
sweep's smallest, but with Kahan-compensated state updates (using the kernels' forces through
Flock.forces and nothing else of them), and RK4 is run once more through that integrator at
its larger steps, to tell the method's order from the kernels' round-off.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from dataclasses import dataclass

import numpy as np
from rich.table import Table

from bench import release
from bench.release import HEAD, HEADING, T_END, WIND, Flight, fly, fmt
from kite.integrators import INTEGRATORS, project_planes
from kite.planes import Plane
from kite.scene import SceneError, load_scene
from kite.spec import KiteSpec
from kite.stability import predicted_stable_dt, stiffest_mode
from kite.water import Water

THEORY_ORDER = {"euler": 1, "symplectic_euler": 1, "midpoint": 2, "verlet": 2, "rk4": 4, "implicit_euler": 1}

# The asymptotic range, where error ~ C dt^p and the order can be read off. Above ~1 cm the
# error is no longer a small perturbation of the true flight (near a stability limit it is a
# growing mode, not truncation). Below, two floors: the reference's own error (we require 100x
# it, so the reference contributes < 1 % of the error) and the round-off every kernel run
# accumulates, which grows with its number of steps and does not shrink with dt (on the
# default kite it reaches ~1e-9 m at 10 us). The kernels' RK4 measures that round-off: with at
# least half as many steps (dt' <= 2 dt) its truncation error is far below the other methods',
# so the smallest such RK4 error bounds a run's round-off from above (within the factor the
# step count makes); we require 10x that bound.
ASYMPTOTIC_MAX_M = 1e-2
REFERENCE_FACTOR = 100.0
ROUNDOFF_FACTOR = 10.0
COMPENSATED_MAX_STEPS = 20_000  # the compensated RK4 check runs at ~80 us a step


@dataclass(frozen=True)
class Sweep:
    """What one accuracy run measures."""

    spec: KiteSpec
    integrators: tuple[str, ...]
    dts: tuple[float, ...]  # s, every integrator
    extra_dts: dict[str, tuple[float, ...]]  # s, more steps for some integrators (see full_sweep)
    reference_dt: float  # s
    t_end: float
    bisection_steps: int
    # Where the kite is released and what it flies in: the release scene's, or a scene file's
    # first kite's (``on_scene``).
    wind: tuple[float, float, float] = WIND
    head: tuple[float, float, float] = HEAD
    heading: float = HEADING
    planes: tuple[Plane, ...] = ()
    water: Water | None = None
    scene: str | None = None

    @property
    def setting(self) -> dict:
        """The keywords of ``release.fly`` and ``reference`` that place the kite."""
        return {"wind": self.wind, "head": self.head, "heading": self.heading, "planes": self.planes,
                "water": self.water}  # fmt: skip

    def dts_for(self, integrator: str) -> tuple[float, ...]:
        return tuple(sorted(set(self.dts) | set(self.extra_dts.get(integrator, ()))))


def full_sweep() -> Sweep:
    # Euler's stable step on the default kite is ~2 us (dt <= gamma / omega^2), so its own
    # sweep starts at 0.5 us. RK4's truncation error rises above the kernels' round-off
    # (~1e-10 to 1e-9 m) only in the last factor of two below its stability limit (~1 ms), so
    # its sweep is refined there. The reference runs 4x below the common sweep's 10 us.
    return Sweep(
        spec=release.full_kite(),
        integrators=INTEGRATORS,
        dts=release.log_dts(1e-5, 1e-2, 8),
        extra_dts={"euler": release.log_dts(5e-7, 1e-5, 6), "rk4": release.log_dts(4.2e-4, 1e-3, 24)},
        reference_dt=release.snap_dt(2.5e-6),
        t_end=T_END,
        bisection_steps=6,
    )


def quick_sweep() -> Sweep:
    # The 3 x 12 kite: Euler stable below ~14 us, everything ~7x cheaper per step.
    return Sweep(
        spec=release.quick_kite(),
        integrators=INTEGRATORS,
        dts=release.log_dts(1e-5, 1e-2, 4),
        extra_dts={"euler": release.log_dts(2e-6, 1e-5, 3)},
        reference_dt=release.snap_dt(5e-6),
        t_end=T_END,
        bisection_steps=4,
    )


def smoke_sweep() -> Sweep:
    """For the test suite: two integrators, two steps, a quarter second."""
    t_end = 0.25
    return Sweep(
        spec=release.quick_kite(),
        integrators=("euler", "rk4"),
        dts=(release.snap_dt(5e-6, t_end), release.snap_dt(1e-5, t_end)),
        extra_dts={},
        reference_dt=release.snap_dt(2.5e-6, t_end),
        t_end=t_end,
        bisection_steps=2,
    )


# -- the reference ------------------------------------------------------------------------


def on_scene(sweep: Sweep, path: str) -> Sweep:
    """``sweep`` on a scene file's first kite: its spec (the scene's air included), head, heading,
    wind, planes and water. Raises SceneError."""
    scene = load_scene(path)
    kite = scene.kites[0]
    return dataclasses.replace(
        sweep,
        spec=kite.spec,
        wind=scene.wind,
        head=kite.head,
        heading=kite.heading,
        planes=scene.planes,
        water=scene.water,
        scene=path,
    )


def reference(spec: KiteSpec, dt: float, t_end: float = T_END, wind=WIND, on_chunk=None, **where) -> np.ndarray:
    """(N, 3) float64 positions of the release scene at ``t_end``: RK4 at ``dt`` with Kahan-summed updates.

    The forces are the kernels' own (``Flock.forces``), so the reference differs from a kernel run
    only in how the integration is carried out. Pinned points have zero acceleration and stay put.
    ``where``: the head, heading and planes of ``release.release``; over planes each step ends
    with the kernels' projection (``integrators.project_planes``), as every kernel step does.
    """
    flock = release.release(spec, "rk4", dt, wind=wind, **where)
    x, v = flock.x[0].astype(np.float64), flock.v[0].astype(np.float64)
    inv_mass = flock.topology.inv_mass[:, None]  # (N, 1), 0 on pinned points
    probe = x + 1.0
    flock.x[0] = probe
    if not np.array_equal(flock.x[0], probe):
        raise RuntimeError("Flock.x is no longer a writable view: the reference cannot set the state")

    def acc(xs: np.ndarray, vs: np.ndarray, t: float) -> np.ndarray:
        flock.x[0] = xs
        flock.v[0] = vs
        return flock.forces(t)[0] * inv_mass

    cx, cv = np.zeros_like(x), np.zeros_like(v)  # Kahan compensation: the low bits the sums lost
    n_total = max(1, round(t_end / dt))
    chunk = max(1, round(release.FRAME_S / dt))
    h, hh, h6 = dt, dt / 2, dt / 6
    for done in range(n_total):
        t0 = done * h  # the waves' time
        a1 = acc(x, v, t0)
        v2 = v + hh * a1
        a2 = acc(x + hh * v, v2, t0 + hh)
        v3 = v + hh * a2
        a3 = acc(x + hh * v2, v3, t0 + hh)
        v4 = v + h * a3
        a4 = acc(x + h * v3, v4, t0 + h)
        dx = h6 * (v + 2 * v2 + 2 * v3 + v4) - cx
        t = x + dx
        cx = (t - x) - dx
        x = t
        dv = h6 * (a1 + 2 * a2 + 2 * a3 + a4) - cv
        t = v + dv
        cv = (t - v) - dv
        v = t
        if flock.planes:
            xs, vs = np.ascontiguousarray(x.T), np.ascontiguousarray(v.T)
            project_planes(xs, vs, flock._g, flock.params(dt))
            touched = np.any(xs.T != x, axis=1)
            cx[touched], cv[touched] = 0.0, 0.0  # what the projection moved is not owed a rounding
            x, v = xs.T.copy(), vs.T.copy()
        if on_chunk is not None and (done + 1) % chunk == 0:
            on_chunk(chunk / n_total)
    if not np.all(np.isfinite(x)):
        raise RuntimeError(f"the reference (compensated rk4 at dt = {dt:g} s) blew up")
    return x


# -- the measurement -----------------------------------------------------------------------


def observed_order(points: list[tuple[float, float]]) -> float | None:
    """Least-squares slope of log error against log dt; None with fewer than two points."""
    if len(points) < 2:
        return None
    dt, err = np.log([p[0] for p in points]), np.log([p[1] for p in points])
    return float(np.polyfit(dt, err, 1)[0])


def roundoff_bound(rows: list[dict], integrator: str, dt: float) -> float:
    """An upper estimate of the round-off a kernel run at ``dt`` carries: the smallest error of a
    stable kernel RK4 run (not this run) with at least half as many steps; 0 if there is none."""
    errors = [
        r["rms_error_m"]
        for r in rows
        if r["integrator"] == "rk4"
        and r["stable"]
        and r["rms_error_m"] is not None
        and r["dt"] <= 2 * dt * (1 + 1e-9)
        and not (integrator == "rk4" and r["dt"] == dt)
    ]
    return min(errors, default=0.0)


def summarize(sweep: Sweep, rows: list[dict], max_stable: dict, reference_error: float) -> dict:
    summary = {}
    mode = stiffest_mode(sweep.spec)
    for integrator in sweep.integrators:
        mine = [r for r in rows if r["integrator"] == integrator]
        predicted = predicted_stable_dt(integrator, mode.omega, mode.damping_rate)
        used = []
        for r in mine:
            err = r["rms_error_m"]
            if not r["stable"] or err is None:
                continue
            if predicted and r["dt"] > predicted:
                # Past the predicted limit a run that lasts 2 s still carries a slowly growing
                # mode (explicit Euler at 4.7 us: 3e-4 m against 4e-7 m at 3.3 us); its error
                # is that growth, not truncation.
                continue
            floor = max(REFERENCE_FACTOR * reference_error, ROUNDOFF_FACTOR * roundoff_bound(rows, integrator, r["dt"]))
            if floor <= err <= ASYMPTOTIC_MAX_M:
                used.append((r["dt"], err))
        order = observed_order(used)
        observed, bound = max_stable[integrator]
        summary[integrator] = {
            "order": order,
            "theory_order": THEORY_ORDER[integrator],
            "order_within_0_2": None if order is None else abs(order - THEORY_ORDER[integrator]) <= 0.2,
            "order_dts": [p[0] for p in used],
            "max_stable_dt": observed,
            "max_stable_dt_from": bound,
            "predicted_stable_dt": predicted,
            # Only a bisected limit is a measurement to compare with; a sweep edge is a bound.
            "predicted_over_observed": predicted / observed if predicted and bound.startswith("bisection") else None,
        }
    return summary


def _bracket(rows: list[dict], integrator: str) -> tuple[float | None, float | None]:
    """The largest stable sweep step and the smallest unstable one above it."""
    mine = sorted((r["dt"], r["stable"]) for r in rows if r["integrator"] == integrator)
    stable = [dt for dt, ok in mine if ok]
    if not stable:
        return None, None
    lo = max(stable)
    above = [dt for dt, ok in mine if not ok and dt > lo]
    return lo, min(above, default=None)


def measure(sweep: Sweep, progress) -> dict:
    spec, t_end = sweep.spec, sweep.t_end
    refs: dict[str, np.ndarray] = {}
    flights: dict[tuple[str, float], Flight] = {}

    def work(case, on_chunk):
        kind, integrator, dt = case
        if kind == "reference":
            return reference(spec, dt, t_end, on_chunk=on_chunk, **sweep.setting)
        return fly(spec, integrator, dt, t_end=t_end, on_chunk=on_chunk, **sweep.setting)

    # The references first: they are the longest cases.
    cases = [("reference", "rk4", sweep.reference_dt), ("reference", "rk4", 2 * sweep.reference_dt)]
    runs = [(i, dt) for i in sweep.integrators for dt in sweep.dts_for(i)]
    cases += [("flight", i, dt) for i, dt in sorted(runs, key=lambda c: c[1])]
    with release.case_pool() as pool:
        for (kind, integrator, dt), result in release.run_cases(pool, progress, "flights", cases, work):
            if kind == "reference":
                refs["fine" if dt == sweep.reference_dt else "coarse"] = result
            else:
                flights[(integrator, dt)] = result
        x_ref = refs["fine"]
        # Not divided by 2^4 - 1 as Richardson would: at these steps the difference is round-off,
        # not truncation, so the whole difference is the honest estimate.
        reference_error = release.rms_error(refs["coarse"], x_ref)
        rows = []
        for integrator, dt in runs:
            f = flights[(integrator, dt)]
            rows.append(
                {
                    "integrator": integrator,
                    "dt": dt,
                    "rms_error_m": release.rms_error(f.x, x_ref) if f.stable else None,
                    "cpu_s_per_sim_s": f.cpu_s_per_sim_s,
                    "stable": f.stable,
                    "steps": f.steps,
                    "sim_s": f.sim_s,
                    "max_stretch": f.max_stretch,
                    "events": f.events,
                }
            )

        # Bisect for the largest stable step of each method that has a bracket, in parallel.
        bisections: list[dict] = []
        max_stable: dict[str, tuple[float | None, str]] = {}
        todo = []
        for integrator in sweep.integrators:
            lo, hi = _bracket(rows, integrator)
            if lo is None:
                max_stable[integrator] = (None, "no stable step in the sweep")
            elif hi is None:
                max_stable[integrator] = (lo, "sweep edge: stable at every step tried, a lower bound")
            else:
                todo.append((integrator, lo, hi))

        # RK4 again, through the compensated reference integrator: the same method and forces
        # without the kernels' round-off, so its order separates the method from the round-off.
        # Only steps of at most COMPENSATED_MAX_STEPS: it runs in Python.
        compensated_dts = [
            r["dt"]
            for r in rows
            if r["integrator"] == "rk4" and r["stable"] and t_end / r["dt"] <= COMPENSATED_MAX_STEPS * (1 + 1e-9)
        ]
        todo += [("rk4 compensated", dt, None) for dt in compensated_dts]

        def second(case, on_chunk):
            integrator, lo, hi = case
            if integrator == "rk4 compensated":
                return reference(spec, lo, t_end, on_chunk=on_chunk, **sweep.setting)
            tried = []

            def is_stable(dt):
                ok = fly(
                    spec,
                    integrator,
                    dt,
                    t_end=t_end,
                    on_chunk=lambda f: on_chunk(f / sweep.bisection_steps),
                    **sweep.setting,
                ).stable
                tried.append({"integrator": integrator, "dt": dt, "stable": ok})
                return ok

            return release.largest_stable_dt(is_stable, lo, hi, sweep.bisection_steps, t_end), tried

        compensated = []
        for (integrator, lo, _), result in release.run_cases(pool, progress, "bisections, rk4 check", todo, second):
            if integrator == "rk4 compensated":
                compensated.append({"dt": lo, "rms_error_m": release.rms_error(result, x_ref)})
            else:
                dt, tried = result
                max_stable[integrator] = (dt, f"bisection, {sweep.bisection_steps} steps")
                bisections += tried
        compensated.sort(key=lambda r: r["dt"])

    summary = summarize(sweep, rows, max_stable, reference_error)
    if "rk4" in summary:
        used = [
            (r["dt"], r["rms_error_m"])
            for r in compensated
            if REFERENCE_FACTOR * reference_error <= r["rms_error_m"] <= ASYMPTOTIC_MAX_M
        ]
        summary["rk4"]["order_without_roundoff"] = observed_order(used)
        summary["rk4"]["order_without_roundoff_dts"] = [p[0] for p in used]
    return {
        "kite": release.kite_record(spec),
        "t_end_s": t_end,
        "wind_m_s": list(sweep.wind),
        "scene": sweep.scene,
        "head": list(sweep.head),
        "heading": sweep.heading,
        "planes": [dataclasses.asdict(p) for p in sweep.planes],
        "water": None if sweep.water is None else dataclasses.asdict(sweep.water),
        # points of the reference on a plane at t_end (within 1 um): where contact may cost an order
        "reference_points_on_planes": int(sum((p.depth(x_ref) > -1e-6).sum() for p in sweep.planes)),
        "dtype": "float64",
        "reference_dt": sweep.reference_dt,
        "reference": {
            "method": "rk4, Kahan-compensated state updates, kernel forces",
            "dt": sweep.reference_dt,
            "error_estimate_m": reference_error,
        },
        "asymptotic_range_m": {
            "max": ASYMPTOTIC_MAX_M,
            "reference_factor": REFERENCE_FACTOR,
            "roundoff_factor": ROUNDOFF_FACTOR,
        },
        "rows": rows,
        "bisections": bisections,
        "rk4_compensated": compensated,
        "summary": summary,
    }


# -- output --------------------------------------------------------------------------------


def _pivot(result: dict, title: str, cell) -> Table:
    integrators = list(result["summary"])
    t = release.table(title, "dt (ms)", *integrators)
    dts = sorted({r["dt"] for r in result["rows"]})
    by = {(r["integrator"], r["dt"]): r for r in result["rows"]}
    for dt in dts:
        t.add_row(f"{dt * 1e3:.4g}", *(cell(by[(i, dt)]) if (i, dt) in by else "" for i in integrators))
    return t


def print_tables(result: dict) -> None:
    console = release.console
    where = f"{result['scene']}'s first kite, " if result.get("scene") else ""
    console.print(
        f"{where}wind {tuple(result['wind_m_s'])} m/s, released horizontal, flown to t = {result['t_end_s']:g} s, "
        "float64"
    )
    if result.get("planes"):
        console.print(
            f"{len(result['planes'])} plane(s); {result['reference_points_on_planes']} points of the reference on one "
            "at t_end: where points touch, the projection is first order (an order below theory is the contact's)"
        )
    if result.get("water"):
        console.print(
            f"water at z = {result['water']['level']:g} m with {len(result['water']['waves'])} wave(s): a point's "
            "wet fraction has a kink where it meets the surface and where it is wholly wet, so the force is only "
            "continuous there (an order below theory for midpoint and rk4 is the water's)"
        )
    ref = result["reference"]
    console.print(
        f"reference: {ref['method']}; dt {ref['dt'] * 1e6:.3g} us, error about {ref['error_estimate_m']:.2g} m"
    )
    console.print(
        _pivot(
            result, "RMS position error at t_end (m)", lambda r: fmt(r["rms_error_m"], 3) if r["stable"] else "unstable"
        )
    )
    console.print(_pivot(result, "CPU s per simulated s", lambda r: fmt(r["cpu_s_per_sim_s"], 3)))
    rk4 = result["summary"].get("rk4", {})
    caption = None
    if rk4.get("order_without_roundoff") is not None:
        dts = rk4["order_without_roundoff_dts"]
        caption = (
            f"rk4 through the compensated integrator (no kernel round-off): order {rk4['order_without_roundoff']:.3g} "
            f"over dt {dts[0] * 1e3:.3g} to {dts[-1] * 1e3:.3g} ms ({len(dts)} points)"
        )
    # Two tables, not one of nine columns: that one ran to 143 columns, past a 100-column log.
    order = release.table("Observed order per integrator", "integrator", "order", "theory", "fitted over dt (ms)",
                          caption=caption)  # fmt: skip
    stable = release.table("Largest stable dt per integrator (ms)", "integrator", "observed", "found by", "predicted",
                           "predicted / observed")  # fmt: skip
    for integrator, s in result["summary"].items():
        fitted = s["order_dts"]
        order.add_row(
            integrator,
            fmt(s["order"], 3),
            str(s["theory_order"]),
            f"{fitted[0] * 1e3:.3g} to {fitted[-1] * 1e3:.3g} ({len(fitted)})" if fitted else "-",
        )
        stable.add_row(
            integrator,
            fmt(None if s["max_stable_dt"] is None else s["max_stable_dt"] * 1e3, 4),
            s["max_stable_dt_from"].split(":")[0],
            fmt(None if s["predicted_stable_dt"] is None else s["predicted_stable_dt"] * 1e3, 4),
            fmt(s["predicted_over_observed"], 3),
        )
    console.print(order)
    console.print(stable)


def plot_frontier(result: dict, path: str) -> None:
    """Error against cost, log-log, one line per integrator (stable steps only)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 5.5), dpi=120)
    for integrator in result["summary"]:
        pts = sorted(  # in dt order, so each line traces its sweep even where timings are noisy
            (r["dt"], r["cpu_s_per_sim_s"], r["rms_error_m"])
            for r in result["rows"]
            if r["integrator"] == integrator and r["stable"] and r["rms_error_m"]
        )
        if pts:
            ax.loglog([p[1] for p in pts], [p[2] for p in pts], "o-", ms=3.5, label=integrator)
    ax.axhline(result["reference"]["error_estimate_m"], color="gray", ls=":", lw=1, label="reference error estimate")
    ax.set_xlabel("cost: CPU seconds per simulated second (one core)")
    ax.set_ylabel(f"RMS position error at t = {result['t_end_s']:g} s (m)")
    kite = result["kite"]
    ax.set_title(
        f"Accuracy/cost frontier, stable steps only\n{kite['rows']} x {kite['cols']} kite, "
        f"{kite['point_mass_kg'] * 1e3:.3g} g a point, k = {kite['k_structural']:g} N/m, float64",
        fontsize=10,
    )
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    release.save_figure(fig, path)


# -- the command ---------------------------------------------------------------------------


def add_arguments(parser: argparse.ArgumentParser) -> None:
    release.add_common_arguments(parser, "the 3 x 12 kite and a coarser sweep (under two minutes)")
    parser.add_argument("--plot", metavar="PNG", help="save the error/cost frontier to PNG")
    parser.add_argument(
        "--scene", metavar="FILE", help="the sweep on a scene file's first kite (its spec, head, heading, wind, planes)"
    )


def run(args) -> int:
    sweep = smoke_sweep() if args.smoke else quick_sweep() if args.quick else full_sweep()
    if args.scene:
        try:
            sweep = on_scene(sweep, args.scene)
        except SceneError as error:
            print(f"error: {error}", file=sys.stderr)  # one line, unwrapped
            return 2
    result = release.run_benchmark(args, sweep.spec, lambda progress: measure(sweep, progress), print_tables)
    if args.plot:
        plot_frontier(result, args.plot)
    return 0
