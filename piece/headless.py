"""`kites run`: fly a scene headless, as fast as the machine allows, and report what the kites did."""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn
from rich.table import Table

from kite.integrators import INTEGRATORS
from kite.scene import SceneError, load_scene, scene_flocks
from piece.console import stdout_console
from viewer.imagery import PALETTES


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scene", required=True, type=Path, help="scene file (TOML)")
    parser.add_argument("--seconds", type=float, default=10.0, help="simulated seconds to fly (default 10)")
    parser.add_argument("--integrator", choices=INTEGRATORS, help="override the scene's integrator")
    parser.add_argument("--dt", help='override the scene\'s step: seconds or "auto"')
    parser.add_argument("--json", type=Path, metavar="PATH", help="write the report as JSON")
    parser.add_argument("--snapshot", type=Path, metavar="PNG", help="draw the kites at the end of the flight")


def run(args: argparse.Namespace) -> int:
    console = stdout_console()
    errors = Console(stderr=True, soft_wrap=True)  # one unwrapped line on stderr, for people and scripts
    try:
        scene = load_scene(args.scene)
    except SceneError as error:
        errors.print(f"[red]error:[/red] {escape(str(error))}")  # a reason may hold "[x, y, z]"
        return 2
    if not (args.seconds > 0 and np.isfinite(args.seconds)):
        errors.print(f"[red]error:[/red] --seconds: must be a number > 0, got {args.seconds}")
        return 2
    overrides = {}
    if args.integrator:
        overrides["integrator"] = args.integrator
    if args.dt:
        try:
            overrides["dt"] = args.dt if args.dt == "auto" else float(args.dt)
        except ValueError:
            errors.print(f'[red]error:[/red] --dt: must be seconds or "auto", got {escape(repr(args.dt))}')
            return 2
    if overrides:
        scene = dataclasses.replace(scene, **overrides)
    flocks = scene_flocks(scene)
    frame = 1.0 / scene.fps
    frames = int(np.ceil(args.seconds / frame))
    wall0, cpu0 = time.perf_counter(), time.process_time()
    with Progress(TextColumn("flying"), BarColumn(), TextColumn("{task.completed:.1f}/{task.total:.1f} s"),
                  TimeRemainingColumn(), console=console, transient=True,
                  disable=not console.is_terminal) as progress:  # fmt: skip
        task = progress.add_task("fly", total=frames * frame)
        for _ in range(frames):
            for flock, _names in flocks:
                # as many whole steps as fit in a display frame, at least one
                flock.step(max(1, round(frame / flock.dt)))
            progress.advance(task, frame)
    wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
    kites = []
    for flock, names in flocks:
        stretch = flock.stretch()
        for k, name in enumerate(names):
            kites.append(
                {
                    "name": name,
                    "integrator": flock.integrator,
                    "dt": flock.dt,
                    # the pinned points' anchors, or where a free kite's head edge (column 0) is
                    "head": (flock.anchors[k] if flock.anchors.shape[1] else flock.x[k, :: flock.topology.cols])
                    .mean(axis=0)
                    .tolist(),
                    "tail_tip": flock.x[k, flock.topology.cols - 1].tolist(),
                    "max_stretch": float(stretch[k]),
                    "guard_events": int(flock.counts.events[k]),
                    "unrecovered": int(flock.counts.unrecovered[k]),
                }
            )
    sim_time = frames * frame
    report = {"scene": scene.name, "seconds": sim_time, "wall_s": wall, "cpu_s": cpu,
              "realtime_factor": sim_time / wall, "kites": kites}  # fmt: skip
    table = Table(title=f"{scene.name}: {sim_time:.1f} s flown in {wall:.2f} s ({sim_time / wall:.1f}x real time)")
    for column in ("kite", "integrator", "dt (ms)", "tail tip (m)", "max stretch", "guard events"):
        table.add_column(column)
    for k in kites:
        tip = ", ".join(f"{c:+.2f}" for c in k["tail_tip"])
        table.add_row(k["name"], k["integrator"], f"{k['dt'] * 1e3:.3f}", tip, f"{k['max_stretch']:.3f}",
                      str(k["guard_events"]))  # fmt: skip
    console.print(table)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=2))
    if args.snapshot:
        draw_snapshot(scene, flocks, args.snapshot)
        console.print(f"snapshot: {args.snapshot}")
    return 0


def draw_snapshot(scene, flocks, path: Path) -> None:
    """A still of the kites in the CAVE (a 3.05 m cube), drawn with matplotlib."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    imagery = {k.name: k.spec.imagery for k in scene.kites}
    fig = plt.figure(figsize=(8, 6), dpi=120)
    ax = fig.add_subplot(projection="3d")
    for flock, names in flocks:
        topo = flock.topology
        band = (topo.uv[topo.triangles, 0].mean(axis=1) * 12).astype(int)
        for k, name in enumerate(names):
            palette = PALETTES.get(imagery[name], PALETTES["matisse-bands"])
            polys = flock.x[k][topo.triangles]
            colors = [palette[b % len(palette)] for b in band]
            ax.add_collection3d(Poly3DCollection(polys, facecolors=colors, edgecolors="none", alpha=0.95))
    half = 3.048 / 2
    for a in (-half, half):
        for b in (-half, half):
            ax.plot([a, a], [b, b], [0, 2 * half], color="0.6", lw=0.6)
            ax.plot([a, a], [-half, half], [b + half, b + half], color="0.6", lw=0.6)
            ax.plot([-half, half], [a, a], [b + half, b + half], color="0.6", lw=0.6)
    points = np.concatenate([f.x.reshape(-1, 3) for f, _ in flocks])
    lo, hi = np.minimum(points.min(0), -half), np.maximum(points.max(0), half)
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_zlim(min(lo[2], 0), max(hi[2], 2 * half))
    ax.set_box_aspect(hi - lo, zoom=1.8)
    ax.set_axis_off()
    ax.view_init(elev=28, azim=-60)
    ax.set_title(f"{scene.name}: {sum(f.n_kites for f, _ in flocks)} kites", fontsize=10)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, bbox_inches="tight")
    plt.close(fig)
