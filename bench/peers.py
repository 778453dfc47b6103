"""`kites bench peers`: the same kite flown by numpy, Taichi and NVIDIA Warp, written as their
users would write them, against ours.

Same model, integrator (velocity Verlet, our default), dt (its auto step), float32, machine and
run: every implementation gets one ``bench.peers_scene.PeerScene`` and flies the release
scene's kites to ``t_end`` = 1 s in calls of one display frame of steps. Per implementation and
kite count we report

- steps per second (flock steps, each advancing every kite), the median of ``WINDOWS`` windows
  over the flight's calls after the first (and more calls, if the flight was shorter than the
  timing asks), and the CPU time of a kite step (all the process's threads);
- ``compile_s``: the first call (building the kites and one step) with every compiler's cache
  pointed at an empty folder (numba's ``NUMBA_CACHE_DIR``, Taichi's offline cache off, Warp's
  kernel cache dir), except in the test suite's --smoke run;
- ``max_diff_m``: the largest distance of any point from ours at t_end: the evidence that they
  are the same model (ours is the reference, 0 by definition; float32 without our compensated
  sums drifts by tens of micrometres).

Each implementation runs in its own process, so one's threads and compiled code cannot slow
another, and a compile really starts cold. Taichi and Warp are optional (`pip install -e .[peers]`);
the command names whichever is missing and measures the rest.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from bench import release
from bench.peers_scene import INTEGRATOR, peer_scene
from bench.release import FRAME_S, fmt
from kite.spec import KiteSpec

IMPLS = ("ours", "numpy", "taichi", "warp")
# The import each implementation needs beyond our own dependencies.
NEEDS = {"taichi": "taichi", "warp": "warp"}
INSTALL_HINT = "pip install -e .[peers]"
PEER_FLOOR = 1.5  # ours at least this many times the fastest peer at FLOOR_KITES kites
FLOOR_KITES = 100
WINDOWS = 5
CHILD_TIMEOUT_S = 900


@dataclass(frozen=True)
class Plan:
    name: str
    kites: tuple[int, ...]
    t_end: float  # s, simulated, when positions are compared
    seconds: float  # at least this much wall time is timed per row
    cold: bool  # compile with empty caches

    @property
    def spec(self) -> KiteSpec:
        # the peers are written in the paper's air (drag on the absolute velocity, no skin
        # friction), the model they were measured in; ours flies it beside them
        kite = release.quick_kite() if self.name == "smoke" else release.full_kite()
        return kite.replace(air="paper")


PLANS = {
    "full": Plan("full", (1, 100), 1.0, 3.0, True),
    "quick": Plan("quick", (1, 100), 1.0, 1.0, True),
    # For the test suite: a small kite, a few kites, a short flight, warm caches.
    "smoke": Plan("smoke", (1, 4), 0.1, 0.05, False),
}


def missing() -> list[str]:
    """The implementations whose package is not installed."""
    return [impl for impl, module in NEEDS.items() if importlib.util.find_spec(module) is None]


# -- one implementation, in its own process ---------------------------------------------------


class OursKites:
    """Our Flock as a worker flies it: guard on, float32, dt = auto."""

    name = "ours"

    def __init__(self, spec: KiteSpec, n_kites: int):
        self.flock = release.release(spec, INTEGRATOR, "auto", dtype=np.float32, guard=True, n_kites=n_kites)

    def step(self, n_steps: int) -> None:
        self.flock.step(n_steps)

    def positions(self) -> np.ndarray:
        return self.flock.x


def _factory(impl: str, cache_dir: Path, cold: bool):
    """A function (spec, n_kites) -> kites for ``impl``, with its runtime started."""
    if impl == "ours":
        return OursKites
    if impl == "numpy":
        from bench.peers_numpy import NumpyKites

        return lambda spec, k: NumpyKites(peer_scene(spec, k))
    if impl == "taichi":
        from bench import peers_taichi

        peers_taichi.init(cold)
        return lambda spec, k: peers_taichi.TaichiKites(peer_scene(spec, k))
    if impl == "warp":
        from bench import peers_warp

        peers_warp.init(cold, str(cache_dir / "warp"))
        return lambda spec, k: peers_warp.WarpKites(peer_scene(spec, k))
    raise ValueError(f"impl: must be one of {', '.join(IMPLS)}, got {impl!r}")


def _threads(impl: str, n_kites: int) -> int:
    """The threads ``impl`` steps ``n_kites`` kites on."""
    if impl in ("warp", "numpy"):
        return 1  # Warp runs CPU kernels on the calling thread; numpy's element-wise loops are serial
    if impl == "ours" and n_kites == 1:
        return 1  # one kite is stepped on the calling thread (kernels.advance_serial)
    return os.cpu_count() or 1  # numba's and Taichi's thread pools default to every core


def _timed_call(kites, n_steps: int) -> tuple[int, float, float]:
    """(steps, wall s, CPU s of every thread of this process) of ``kites.step(n_steps)``."""
    t0, c0 = time.perf_counter(), time.process_time()
    kites.step(n_steps)
    return n_steps, time.perf_counter() - t0, time.process_time() - c0


def measure_one(impl: str, plan: Plan, out: Path) -> list[dict]:
    """Fly ``impl``'s kites for every kite count of ``plan``; save positions at t_end in ``out``."""
    spec = plan.spec
    dt = peer_scene(spec, 1).dt
    n_total = max(1, round(plan.t_end / dt))
    chunk = max(1, round(FRAME_S / dt))
    start = time.perf_counter()
    make = _factory(impl, out, plan.cold)
    runtime_s = time.perf_counter() - start
    rows = []
    for k in plan.kites:
        t0 = time.perf_counter()
        kites = make(spec, k)
        kites.step(1)
        compile_s = time.perf_counter() - t0
        done, calls = 1, []

        while done < n_total:
            n = min(chunk, n_total - done)
            calls.append(_timed_call(kites, n))
            done += n
        np.save(out / f"{impl}-{k}.npy", np.asarray(kites.positions(), np.float64))
        while sum(c[1] for c in calls) < plan.seconds or len(calls) < WINDOWS:
            calls.append(_timed_call(kites, chunk))
        rates = []
        for window in np.array_split(np.arange(len(calls)), WINDOWS):
            steps = sum(calls[i][0] for i in window)
            rates.append(steps / sum(calls[i][1] for i in window))
        cpu_per_kite_step = sum(c[2] for c in calls) / (k * sum(c[0] for c in calls))
        rows.append(
            {
                "impl": impl,
                "kites": k,
                "steps_per_s": float(np.median(rates)),
                "kite_steps_per_s": k * float(np.median(rates)),
                "compile_s": compile_s + (runtime_s if k == plan.kites[0] else 0.0),
                # What a kite step costs in CPU time, waiting threads included: steadier than the
                # rate on a busy machine, where a parallel call waits for its threads to be scheduled.
                "cpu_us_per_kite_step": 1e6 * cpu_per_kite_step,
                "threads": _threads(impl, k),
                "steps": done,
            }
        )
    return rows


def _child_main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.peers")
    parser.add_argument("impl", choices=IMPLS)
    parser.add_argument("plan", choices=sorted(PLANS))
    parser.add_argument("out", type=Path)
    args = parser.parse_args(argv)
    rows = measure_one(args.impl, PLANS[args.plan], args.out)
    (args.out / f"{args.impl}.json").write_text(json.dumps(rows))
    return 0


def run_child(impl: str, plan: Plan, out: Path) -> list[dict]:
    """``measure_one`` in a fresh interpreter; raises RuntimeError with its output if it fails."""
    env = dict(os.environ)
    if plan.cold:
        env["NUMBA_CACHE_DIR"] = str(out / "numba")
    cmd = [sys.executable, "-m", "bench.peers", impl, plan.name, str(out)]
    root = Path(__file__).resolve().parent.parent
    try:
        proc = subprocess.run(cmd, env=env, cwd=root, capture_output=True, text=True, timeout=CHILD_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        raise RuntimeError(f"{impl}: did not finish within {CHILD_TIMEOUT_S} s") from None
    if proc.returncode != 0:
        tail = "\n".join((proc.stdout + proc.stderr).strip().splitlines()[-15:])
        raise RuntimeError(f"{impl}: exited with status {proc.returncode}:\n{tail}")
    return json.loads((out / f"{impl}.json").read_text())


# -- the command ---------------------------------------------------------------------------------


def measure(plan: Plan, progress) -> dict:
    absent = missing()
    present = [impl for impl in IMPLS if impl not in absent]
    rows, failed = [], {}
    task = progress.add_task("implementations", total=len(present))
    with tempfile.TemporaryDirectory(prefix="kites-peers-") as tmp:
        out = Path(tmp)
        for impl in present:
            progress.update(task, description=f"{impl}: compiling and flying {', '.join(map(str, plan.kites))} kites")
            try:
                rows += run_child(impl, plan, out)
            except RuntimeError as e:
                failed[impl] = str(e)
            progress.advance(task)
        ours = {k: np.load(out / f"ours-{k}.npy") for k in plan.kites if (out / f"ours-{k}.npy").exists()}
        for r in rows:
            x = np.load(out / f"{r['impl']}-{r['kites']}.npy")
            ref = ours.get(r["kites"])
            r["max_diff_m"] = None if ref is None else float(np.linalg.norm(x - ref, axis=2).max())
    spec = plan.spec
    # The float32 noise floor: our own float32 flight against our float64 one.
    x32, x64 = (
        release.fly(spec, INTEGRATOR, release.snap_dt(peer_scene(spec, 1).dt, plan.t_end), t_end=plan.t_end, dtype=t).x
        for t in (np.float32, np.float64)
    )
    at = {(r["impl"], r["kites"]): r["steps_per_s"] for r in rows}
    peers_at = [v for (impl, k), v in at.items() if impl != "ours" and k == FLOOR_KITES]
    ratio = at[("ours", FLOOR_KITES)] / max(peers_at) if ("ours", FLOOR_KITES) in at and peers_at else None
    return {
        "kite": release.kite_record(spec),
        "integrator": INTEGRATOR,
        "dtype": "float32",
        "dt": peer_scene(spec, 1).dt,
        "t_end_s": plan.t_end,
        "plan": asdict(plan),
        "rows": rows,
        "missing": absent,
        "failed": failed,
        "install_hint": INSTALL_HINT,
        "ours_float32_vs_float64_max_diff_m": float(np.linalg.norm(x32 - x64, axis=1).max()),
        "ours_over_fastest_peer_at_100": ratio,
        "floors": {"ours_ge_1.5x_fastest_peer_at_100": None if ratio is None else ratio >= PEER_FLOOR},
    }


def print_tables(result: dict) -> None:
    console = release.console
    console.print(
        f"{result['integrator']}, {result['dtype']}, dt = auto = {result['dt'] * 1e3:.4g} ms, "
        f"positions compared at t = {result['t_end_s']:g} s"
    )
    t = release.table(
        "Peers: the same kite, model, integrator and dt",
        "impl",
        "kites",
        "threads",
        "steps/s",
        "kite-steps/s",
        "CPU us/kite-step",
        "first call (s)",
        "max diff from ours (m)",
    )
    for r in result["rows"]:
        t.add_row(
            r["impl"],
            str(r["kites"]),
            str(r["threads"]),
            fmt(r["steps_per_s"], 4),
            fmt(r["kite_steps_per_s"], 4),
            fmt(r["cpu_us_per_kite_step"], 3),
            fmt(r["compile_s"], 3),
            fmt(r["max_diff_m"], 2),
        )
    console.print(t)
    console.print(f"our float32 flight vs our float64 flight: {fmt(result['ours_float32_vs_float64_max_diff_m'], 2)} m")
    for impl in result["missing"]:
        hint = f"{impl}: not installed, not measured (install the peers with `{result['install_hint']}`)"
        console.print(hint, markup=False)  # "[peers]" is not rich markup
    for impl, why in result["failed"].items():
        console.print(f"{impl} failed: {why}", markup=False, style="red")
    ratio = result["ours_over_fastest_peer_at_100"]
    if ratio is not None:
        met = fmt(result["floors"]["ours_ge_1.5x_fastest_peer_at_100"])
        console.print(f"ours / fastest peer at {FLOOR_KITES} kites: {ratio:.3g}x (floor {PEER_FLOOR:g}x: {met})")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    release.add_common_arguments(parser, "1 s of timing a row instead of 3 (about two minutes)")


def run(args) -> int:
    plan = PLANS["smoke" if args.smoke else "quick" if args.quick else "full"]
    result = release.run_benchmark(args, plan.spec, lambda progress: measure(plan, progress), print_tables)
    return 1 if result["failed"] else 0


if __name__ == "__main__":
    sys.exit(_child_main(sys.argv[1:]))
