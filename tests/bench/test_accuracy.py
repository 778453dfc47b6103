"""`kites bench accuracy`'s tables, rendered from a real result (docs/bench/accuracy.json), not run."""

from __future__ import annotations

import re
import subprocess
import sys

from piece.console import WIDTH
from tests.rig import ROOT

PRINT_TABLES = "import json, sys; from bench import accuracy; accuracy.print_tables(json.load(open(sys.argv[1])))"


def test_piped_the_tables_fit_100_columns_with_a_line_a_row():
    done = subprocess.run([sys.executable, "-c", PRINT_TABLES, str(ROOT / "docs" / "bench" / "accuracy.json")],
                          cwd=ROOT, stdin=subprocess.DEVNULL, capture_output=True, text=True, timeout=60)  # fmt: skip
    assert done.returncode == 0, done.stderr
    lines = done.stdout.splitlines()
    assert WIDTH == 100 and max(map(len, lines)) <= WIDTH, done.stdout
    assert not [row for row in lines if re.match(r"│\s+│", row)], done.stdout  # no row wrapped onto a second line
    for title in ("Observed order per integrator", "Largest stable dt per integrator (ms)"):
        start = next(i for i, line in enumerate(lines) if line.strip() == title)
        rows = [line.split("│")[1].strip() for line in lines[start:] if line.startswith("│")][:6]
        assert rows == ["euler", "symplectic_euler", "midpoint", "verlet", "rk4", "implicit_euler"], done.stdout
