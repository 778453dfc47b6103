"""Layers point one way: the rooms below the command layer never import it (nor the benchmarks),
and the core imports nothing of the rooms above it."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# room -> the top-level packages it must not import
FORBIDDEN = {
    "kite": {"fabric", "sim", "router", "viewer", "deploy", "piece", "bench", "tape", "cave"},
    "fabric": {"sim", "router", "viewer", "deploy", "piece", "bench", "tape", "cave"},
    "sim": {"router", "viewer", "deploy", "piece", "bench", "tape", "cave"},
    "router": {"sim", "viewer", "deploy", "piece", "bench", "tape", "cave"},
    "viewer": {"sim", "router", "deploy", "piece", "bench", "tape"},  # it draws the walls of cave's installations
    "deploy": {"piece", "bench", "tape", "cave"},
    "tape": {"sim", "router", "deploy", "piece", "bench", "cave"},  # it may use the viewer's scene (kites export)
    "cave": {"sim", "router", "viewer", "deploy", "piece", "bench", "tape"},
}


def imported_packages(path: Path) -> set[str]:
    """The top-level packages a file imports, anywhere in it (deferred imports count too)."""
    tree = ast.parse(path.read_text(), str(path))
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names |= {alias.name.split(".")[0] for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module.split(".")[0])
    for node in ast.walk(tree):  # code run in a child by text, e.g. spawn's check
        if isinstance(node, ast.Constant) and isinstance(node.value, str) and "import " in node.value:
            for line in node.value.replace(";", "\n").splitlines():
                words = line.split()
                if len(words) >= 2 and words[0] in ("import", "from"):
                    names.add(words[1].split(".")[0])
    return names


@pytest.mark.parametrize("room", sorted(FORBIDDEN))
def test_a_room_imports_nothing_above_it(room):
    wrong = {
        str(path.relative_to(ROOT)): sorted(imported_packages(path) & FORBIDDEN[room])
        for path in sorted((ROOT / room).rglob("*.py"))
    }
    assert not {k: v for k, v in wrong.items() if v}


def test_the_check_sees_a_deferred_import_and_one_in_a_child_script(tmp_path):
    source = tmp_path / "mod.py"
    source.write_text("def f():\n    from piece import up\n\nCODE = 'import sys; from bench import viewer'\n")
    assert {"piece", "bench", "sys"} <= imported_packages(source)
