"""`kites run` as a real process: what a newcomer reads when a scene file is wrong."""

from __future__ import annotations

import subprocess
import sys

import pytest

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
