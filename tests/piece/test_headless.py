"""`kites run` as a real process: what a newcomer reads, of a flight or of a scene file that is wrong."""

from __future__ import annotations

import json
import re
import subprocess
import sys

import pytest

from piece.console import WIDTH
from tests.rig import ROOT

KITES = [sys.executable, "-m", "piece.cli"]


def kites(*argv: str, cwd) -> subprocess.CompletedProcess:
    return subprocess.run([*KITES, *argv], cwd=cwd, stdin=subprocess.DEVNULL,
                          capture_output=True, text=True, timeout=120)  # fmt: skip


@pytest.mark.parametrize(
    "name, text, expected",
    [
        ("nope.toml", None, "error: nope.toml: no such file"),
        ("syntax.toml", "[scene\n", "error: syntax.toml: TOML syntax error: Expected ']' at the end of a table"),
        ("nohead.toml", '[[kites]]\nname = "a"\n',
         "error: nohead.toml: kites[0].head: is required: the head centre [x, y, z] in m"),
    ],
)  # fmt: skip
def test_a_bad_scene_is_one_line_naming_the_file_and_the_key_as_written(tmp_path, name, text, expected):
    if text is not None:
        (tmp_path / name).write_text(text)
    done = kites("run", "--scene", name, "--seconds", "0.1", cwd=tmp_path)
    assert done.returncode == 2, done.stderr
    assert done.stderr.startswith(expected), done.stderr
    assert len(done.stderr.strip().splitlines()) == 1, done.stderr
    assert ": -:" not in done.stderr


def test_piped_the_report_fits_100_columns_with_a_line_a_kite(tmp_path):
    report = tmp_path / "run.json"
    done = kites("run", "--scene", str(ROOT / "scenes" / "igrid2002.toml"), "--seconds", "0.5", "--json", str(report),
                 cwd=tmp_path)  # fmt: skip
    assert done.returncode == 0, done.stderr
    lines = done.stdout.splitlines()
    assert WIDTH == 100 and max(map(len, lines)) <= WIDTH, done.stdout
    rows = [line for line in lines if line.startswith("│")]
    assert not [row for row in rows if re.match(r"│\s+│", row)], done.stdout  # no row wrapped onto a second line
    assert len(rows) == len(json.loads(report.read_text())["kites"]) == 12


def test_the_sea_tails_scene_flies_headless_with_free_kites_reported_where_their_heads_are(tmp_path):
    """Free kites (no pinned point) have no anchor: their head is where their head edge is."""
    out = tmp_path / "sea.json"
    done = kites("run", "--scene", str(ROOT / "scenes" / "sea-tails.toml"), "--seconds", "1", "--json", str(out),
                 cwd=tmp_path)  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert "Warning" not in done.stderr, done.stderr
    report = {k["name"]: k for k in json.loads(out.read_text())["kites"]}
    assert len(report) == 10 and all(k["guard_events"] == 0 for k in report.values())
    head = report["drift-1"]["head"]
    assert abs(head[0] - -9.0) < 0.5 and abs(head[2] - 1.0) < 0.1  # released at (-9, -4.5, 1), afloat
    assert report["teflon-1"]["tail_tip"][2] < 1.0  # sinking
