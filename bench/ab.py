"""`kites bench ab`: this tree's physics against another commit's, built and timed interleaved.

A restructuring keeps its speed only if it is timed against the old build on the same machine
at the same minutes: this machine's speed wanders by up to 1.6x from minute to minute, so two
separate runs compare the minutes, not the builds. ``--against REF`` checks REF out into a
temporary git worktree; each round then times a flock in a fresh process from each tree, the
order alternating (old-new, new-old, ...), so a slow minute falls on both. Each tree compiles
into its own caches (numba's ``__pycache__`` beside its sources, kite/native's library by its
sources' hash), and a warm-up process per tree compiles before the timed rounds.

The flock is the capacity benchmark's: the release scene (bench.release) in float32 with the
default integrator at dt = "auto", one display frame of steps a call, timed by
``bench.capacity.steps_per_second`` from each tree's own code: the median of its windows, and
the best (the least disturbed). Each round gives the ratio new / old of both; the verdict is
the median of the rounds' ratios.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

from rich.table import Table

from bench import release

TREE = Path(__file__).resolve().parents[1]

# Run in each tree with its own code: only what both old and new trees have (the Flock API and
# bench.capacity.steps_per_second).
CHILD = """
import json, sys
from bench import capacity, release
spec = release.full_kite().replace(spring_damping={damping!r})
rate = capacity.steps_per_second(spec, "verlet", {kites}, {threads}, {seconds})
print("AB " + json.dumps({{"kite_steps_per_s": {kites} * rate.median, "best": {kites} * rate.best}}))
"""


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def run_child(tree: Path, kites: int, threads: int, seconds: float, damping: float) -> dict:
    code = CHILD.format(kites=kites, threads=threads, seconds=seconds, damping=damping)
    env = {**os.environ, "PYTHONPATH": str(tree), "NUMBA_NUM_THREADS": str(threads)}
    done = subprocess.run([sys.executable, "-c", code], cwd=tree, env=env, capture_output=True, text=True, timeout=1800)
    lines = [line for line in done.stdout.splitlines() if line.startswith("AB ")]
    if done.returncode != 0 or not lines:
        tail = "\n".join(done.stderr.strip().splitlines()[-8:])
        raise RuntimeError(f"the timing in {tree} failed (exit {done.returncode}):\n{tail}")
    return json.loads(lines[-1][3:])


def worktree(ref: str, into: Path) -> Path:
    path = into / "against"
    done = subprocess.run(
        ["git", "-C", str(TREE), "worktree", "add", "--detach", str(path), ref], capture_output=True, text=True
    )
    if done.returncode != 0:
        raise RuntimeError(f"git worktree add {ref}: {done.stderr.strip()}")
    return path


def compare(ref: str, kites: int, threads: int, rounds: int, seconds: float, damping: float, progress) -> dict:
    with tempfile.TemporaryDirectory(prefix="kites-ab-") as tmp:
        old = worktree(ref, Path(tmp))
        try:
            trees = {"old": old, "new": TREE}
            for name, tree in trees.items():
                progress(f"warm-up ({name}: compiling)")
                run_child(tree, kites, threads, min(seconds, 0.5), damping)
            rows = []
            for r in range(rounds):
                order = ("old", "new") if r % 2 == 0 else ("new", "old")
                row = {"round": r + 1, "order": "-".join(order)}
                for name in order:
                    progress(f"round {r + 1}/{rounds}: {name}")
                    timing = run_child(trees[name], kites, threads, seconds, damping)
                    row[name], row[f"{name}_best"] = timing["kite_steps_per_s"], timing["best"]
                row["ratio"] = row["new"] / row["old"]
                row["ratio_best"] = row["new_best"] / row["old_best"]
                rows.append(row)
        finally:
            subprocess.run(["git", "-C", str(TREE), "worktree", "remove", "--force", str(old)], capture_output=True)
    return {
        "against": ref,
        "against_commit": subprocess.run(
            ["git", "-C", str(TREE), "rev-parse", ref], capture_output=True, text=True
        ).stdout.strip(),
        "cpu": cpu_model(),
        "kites": kites,
        "threads": threads,
        "spring_damping": damping,
        "seconds_per_timing": seconds,
        "rows": rows,
        "old_median_kite_steps_per_s": statistics.median(r["old"] for r in rows),
        "new_median_kite_steps_per_s": statistics.median(r["new"] for r in rows),
        "median_ratio": statistics.median(r["ratio"] for r in rows),
        "old_best_kite_steps_per_s": max(r["old_best"] for r in rows),
        "new_best_kite_steps_per_s": max(r["new_best"] for r in rows),
        "median_ratio_best": statistics.median(r["ratio_best"] for r in rows),
    }


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--against", default="HEAD", help="the commit to time this tree against (default HEAD)")
    parser.add_argument("--kites", type=int, default=1000, help="kites in the flock (default 1000)")
    parser.add_argument("--threads", type=int, default=1, help="numba threads (default 1)")
    parser.add_argument("--rounds", type=int, default=6, help="timings of each tree, interleaved (default 6)")
    parser.add_argument("--seconds", type=float, default=3.0, help="length of one timing (default 3 s)")
    parser.add_argument("--spring-damping", type=float, default=0.0, help="the kites' spring damping, N s/m")
    parser.add_argument("--json", type=Path, help="write the result here")


def run(args) -> int:
    for name in ("kites", "threads", "rounds"):
        if getattr(args, name) < 1:
            print(f"kites bench ab: --{name}: must be >= 1, got {getattr(args, name)}", file=sys.stderr)
            return 2
    if not (args.seconds > 0 and args.spring_damping >= 0):
        print("kites bench ab: --seconds must be > 0 and --spring-damping >= 0", file=sys.stderr)
        return 2
    console = release.console
    with console.status("bench ab") as status:
        try:
            result = compare(
                args.against, args.kites, args.threads, args.rounds, args.seconds, args.spring_damping,
                lambda what: status.update(f"bench ab: {what}"),
            )  # fmt: skip
        except RuntimeError as e:
            console.print(f"kites bench ab: {e}")
            return 1
    table = Table(title=f"{args.kites} kites, {args.threads} thread(s), kite-steps/s ({result['cpu']})")
    for col in ("round", "order", f"old ({args.against})", "new (this tree)", "new / old", "best: new / old"):
        table.add_column(col, justify="right")
    for r in result["rows"]:
        table.add_row(
            str(r["round"]), r["order"], f"{r['old']:,.0f}", f"{r['new']:,.0f}", f"{r['ratio']:.3f}",
            f"{r['ratio_best']:.3f}",
        )  # fmt: skip
    table.add_row(
        "median", "", f"{result['old_median_kite_steps_per_s']:,.0f}",
        f"{result['new_median_kite_steps_per_s']:,.0f}", f"{result['median_ratio']:.3f}",
        f"{result['median_ratio_best']:.3f}",
    )  # fmt: skip
    console.print(table)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2) + "\n")
    return 0
