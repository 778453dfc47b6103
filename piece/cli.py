"""The `kites` command: one entry point, a subcommand per role.

Each subcommand lives in the module that owns its meaning and exposes two functions,
``add_arguments(parser)`` and ``run(args) -> int`` (the exit status); this file only wires
them up, so a new subcommand is one line in ``COMMANDS``.
"""

from __future__ import annotations

import argparse
import importlib
import sys

# (name, module, one-line help, example); nested commands name their parent with a space.
# fmt: off
COMMANDS = [
    ("up", "piece.up", "run the whole piece on this machine: router, a worker per site, the viewer",
     "kites up --scene scenes/igrid2002.toml --port 8080"),
    ("warm", "piece.warm", "compile the physics kernels once (./kites does it after installing)",
     "kites warm"),
    ("run", "piece.headless", "fly a scene headless and report what the kites did",
     "kites run --scene scenes/default.toml --seconds 10"),
    ("bench accuracy", "bench.accuracy", "error and cost of every integrator over a sweep of dt",
     "kites bench accuracy --quick --json out/accuracy.json --plot out/frontier.png"),
    ("bench capacity", "bench.capacity", "steps per second for 1 to 1000 kites, and how many fly in real time",
     "kites bench capacity --quick --json out/capacity.json"),
    ("bench ab", "bench.ab", "this tree's physics timed against another commit's, interleaved in one run",
     "kites bench ab --against HEAD~1 --kites 1000 --threads 1"),
    ("bench peers", "bench.peers", "one kite in numpy, Taichi and Warp beside ours: speed, compile time, agreement",
     "kites bench peers --quick --json out/peers.json"),
    ("bench air", "bench.air", "the relative air and the floor against the paper's: headings, reversal, rest, speed",
     "kites bench air --quick --json out/air.json --plot out/air.png"),
    ("bench water", "bench.water", "scenes/sea-tails.toml by the water's floors, and what the water costs",
     "kites bench water --quick --json out/water.json --plot out/water.png"),
    ("bench collisions", "bench.collisions", "a crowd in a turning wind, with and without contacts, on 1 and 2 workers",
     "kites bench collisions --quick --json out/collisions.json --plot out/collisions.png"),
    ("router", "router.main", "the Zenoh router the others meet at, with the storage that keeps the wind and the scene",
     "kites router --listen tcp/127.0.0.1:7447 --state ~/.local/state/kites/router.msgpack"),
    ("sim", "sim.main", "a worker: fly a scene's kites in real time and stream their frames over a router",
     "kites sim --connect tcp/127.0.0.1:7447 --scene scenes/default.toml --name w1"),
    ("viewer", "viewer.main", "the browser scene standing in for the CAVE: kites, wind wand, tracked cameras, HUD",
     "kites viewer --connect tcp/127.0.0.1:7447 --port 8080"),
    ("bench network", "bench.network", "wind and frame latency, bytes and loss of the kites' traffic through a router",
     "kites bench network --quick --json out/network.json"),
    ("bench viewer", "bench.viewer", "server CPU and bytes per second of the viewer for 12, 100 and 500 kites",
     "kites bench viewer --quick --json out/viewer.json"),
    ("bench skip", "bench.skip", "bytes per second a worker sends when a display sees all its kites, and half",
     "kites bench skip --quick --json out/skip.json"),
    ("bench display", "bench.display", "the most kites the display chain (router, viewer, a client) carries at 60 fps",
     "kites bench display --quick --json out/display.json"),
    ("bench replay", "bench.replay", "kites record and replay against the live piece: lossless, on time, keeping up",
     "kites bench replay --quick --json out/replay.json --plot out/replay.png"),
    ("bench cave", "bench.cave", "the CAVE's wall pages in chromium against the off-axis projection; head to redraw",
     "kites bench cave --quick --json out/cave.json --plot out/cave.png"),
    ("bench e2e", "bench.e2e", "the most kites `kites up` keeps at real time and 60 fps, with one client",
     "kites bench e2e --quick --json out/e2e.json"),
    ("record", "tape.record", "record every sample of a live piece into an MCAP file, with progress and a summary",
     "kites record --out show.mcap --seconds 600"),
    ("replay", "tape.replay", "play a recording into a router on its own schedule, as the live piece was",
     "kites replay show.mcap --speed 1 --loop"),
    ("export", "tape.export", "a recording as a page that plays in a browser with no router and no worker",
     "kites export show.mcap --out show/ --from 10 --to 40"),
    ("osc", "cave.osc", "Open Sound Control into the key space: wind, head, grab, release, imagery from show control",
     "kites osc --listen 9000 --connect tcp/127.0.0.1:7447"),
    ("netlab", "deploy.netlab", "the 2002 network on one machine: a namespace per site, links with delay, loss, rate",
     "kites netlab --preset igrid2002 --link Tokyo:delay=200ms,loss=2%"),
    ("spawn", "deploy.spawn", "start workers on other hosts over SSH, pointed at the display's router, or --stop them",
     "kites spawn --hosts hosts.toml --connect tcp/display.example.org:7447"),
    ("soak", "piece.soak", "run the whole piece for N minutes in a random wind; report crashes, loss, memory growth",
     "kites soak --minutes 60 --kites 100 --json docs/bench/soak.json"),
    ("chaos", "piece.chaos", "kill, restart, cut and freeze parts of a live piece and measure how it recovers",
     "kites chaos --quick --json docs/bench/chaos.json"),
    ("stress", "bench.stress", "which stiffness, dt, wind and mass settings stay stable, with and without the guard",
     "kites stress --quick --json out/stress.json"),
]
# fmt: on

# What each group of nested commands holds, for `kites --help`; its members are read from COMMANDS.
GROUPS = {"bench": "the benchmarks"}

DESCRIPTION = """\
Kites: cloth-like kite tails simulated by worker processes, streamed over Eclipse Zenoh and
flown in a browser scene standing in for a CAVE (after "Kites flying in and out of space",
iGrid 2002)."""


def _formatter(prog):
    return argparse.RawDescriptionHelpFormatter(prog, max_help_position=32)


def _selected(argv: list[str]) -> str | None:
    """The COMMANDS name that argv asks for (its first one or two words), if any."""
    words = [a for a in argv if not a.startswith("-")][:2]
    for n in (2, 1):
        name = " ".join(words[:n])
        if len(words) >= n and any(name == c[0] for c in COMMANDS):
            return name
    return None


def _group_help(group: str) -> str:
    """``group``'s line in `kites --help`: what it holds, then its subcommands by name."""
    members = [name.split()[1] for name, *_ in COMMANDS if name.startswith(f"{group} ")]
    return f"{GROUPS[group]}: {', '.join(members)}"


def build_parser(argv: list[str] | None = None) -> argparse.ArgumentParser:
    """The whole command tree; only the chosen subcommand's module is imported.

    Importing every module up front would make each process (a router, a worker) pay for
    numba and viser, and make one broken module break every command.
    """
    selected = _selected(sys.argv[1:] if argv is None else argv)
    examples = "\n".join(f"  {example}" for _, _, _, example in COMMANDS)
    parser = argparse.ArgumentParser(
        prog="kites", description=DESCRIPTION, epilog=f"examples:\n{examples}", formatter_class=_formatter
    )
    top = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    groups: dict[str, argparse._SubParsersAction] = {}
    for name, module_name, help_text, example in COMMANDS:
        words = name.split()
        subparsers = top
        if len(words) == 2:
            if words[0] not in groups:
                group = top.add_parser(words[0], help=_group_help(words[0]), formatter_class=_formatter)
                groups[words[0]] = group.add_subparsers(dest="subcommand", metavar="WHAT", required=True)
            subparsers = groups[words[0]]
        sub = subparsers.add_parser(
            words[-1],
            help=help_text,
            description=f"{help_text[0].upper()}{help_text[1:]}.",
            epilog=f"example:\n  {example}",
            formatter_class=_formatter,
        )
        if name == selected:
            module = importlib.import_module(module_name)
            module.add_arguments(sub)
            sub.set_defaults(_run=module.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser(argv)
    args = parser.parse_args(argv)
    try:
        return int(args._run(args) or 0)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
