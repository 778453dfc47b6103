"""README.md against the code it describes: the command table's options and what `./kites test` installs."""

from __future__ import annotations

import argparse
import importlib
import re

import pytest

from piece.cli import COMMANDS
from tests.rig import ROOT

README = (ROOT / "README.md").read_text()
MODULES = {name: module for name, module, *_ in COMMANDS}
# `| \`kites viewer [--connect EP] [--port 8080]\` | ...`: one row of the command table, one command
ROWS = [m[1] for m in re.finditer(r"^\| `kites ([a-z][^`/]*)` \|", README, re.MULTILINE)]


def _options(row: str) -> list[tuple[str, bool]]:
    """(option, shown in brackets) for each ``--option`` of a table row."""
    options, depth = [], 0
    for token in re.findall(r"\[|\]|--[a-z-]+", row):
        if token in "[]":
            depth += 1 if token == "[" else -1
        else:
            options.append((token, depth > 0))
    return options


@pytest.mark.parametrize("row", ROWS, ids=[row.split(" [")[0].split(" --")[0] for row in ROWS])
def test_the_command_table_brackets_exactly_the_options_a_command_can_do_without(row):
    name = next(n for n in sorted(MODULES, key=len, reverse=True) if row == n or row.startswith(f"{n} "))
    parser = argparse.ArgumentParser()
    importlib.import_module(MODULES[name]).add_arguments(parser)
    for option, bracketed in _options(row):
        action = parser._option_string_actions[option]
        if bracketed:
            assert not action.required, f"{option} is required by `kites {name}`: show it without brackets"
        else:
            assert action.default is None, f"{option} defaults to {action.default!r}: show it as [{option} ...]"


def test_the_command_table_names_every_benchmark():
    row = next(line for line in README.splitlines() if line.startswith("| `kites bench "))
    shown = re.match(r"\| `kites bench ([^`]+)`", row)[1].split(" / ")
    assert shown == [name.split()[1] for name in MODULES if name.startswith("bench ")]


def test_the_readme_names_every_debian_package_kites_test_installs():
    packages = re.findall(r"need\+=\(([a-z0-9.+-]+)\)", (ROOT / "kites").read_text())
    assert "chromium" in packages and "libnetfilter-queue-dev" in packages
    paragraph = next(p for p in README.split("\n\n") if p.startswith("`./kites test` also installs"))
    assert not [p for p in packages if f"`{p}`" not in paragraph], paragraph
