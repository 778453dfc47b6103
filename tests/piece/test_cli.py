"""`kites --help`: the command table as a newcomer first reads it."""

from __future__ import annotations

import re

from piece import cli


def _help(monkeypatch) -> str:
    monkeypatch.setenv("COLUMNS", "200")  # one line per command, so a line can be looked up whole
    return cli.build_parser([]).format_help()


def test_the_bench_line_lists_every_benchmark_by_name(monkeypatch):
    line = next(x for x in _help(monkeypatch).splitlines() if re.match(r"\s+bench\s", x))
    benchmarks = [name.split()[1] for name, *_ in cli.COMMANDS if name.startswith("bench ")]
    assert {"accuracy", "capacity", "peers", "network", "viewer", "skip", "e2e"} <= set(benchmarks)
    assert line.split(None, 1)[1] == f"the benchmarks: {', '.join(benchmarks)}"


def test_the_bench_line_follows_the_command_table(monkeypatch):
    added = ("bench kites-per-watt", "bench.watt", "how many kites a watt flies", "kites bench kites-per-watt")
    monkeypatch.setattr(cli, "COMMANDS", [*cli.COMMANDS, added])
    line = next(x for x in _help(monkeypatch).splitlines() if re.match(r"\s+bench\s", x))
    assert line.endswith(", e2e, kites-per-watt")
