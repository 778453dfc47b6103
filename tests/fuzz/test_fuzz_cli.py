"""Bad command lines: an unknown option or a value that is not a number (or is out of range) ends the command
with exit status 2 and one line naming the option, never a traceback.

In this process hypothesis feeds the parser of every command random option names and
non-numbers for its numeric options; a representative set runs as real `kites` processes.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import io
import subprocess
import sys

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from piece.cli import COMMANDS, build_parser
from tests.rig import ROOT

FUZZ = settings(max_examples=50, derandomize=True, database=None, deadline=None,
                suppress_health_check=[HealthCheck.too_slow])  # fmt: skip
KITES = [sys.executable, "-m", "piece.cli"]
SCENE = str(ROOT / "scenes" / "default.toml")
REQUIRED = {"sim": ["--scene", SCENE, "--name", "w"], "run": ["--scene", SCENE]}  # what each needs besides
NUMERIC = [  # (command, option, type)
    ("sim", "--fps", float), ("sim", "--kites", int), ("sim", "--threads", int), ("sim", "--segments", int),
    ("viewer", "--port", int), ("up", "--port", int), ("up", "--kites", int), ("up", "--workers", int),
    ("up", "--exit-after", float), ("run", "--seconds", float),
]  # fmt: skip


def parse(argv: list[str]) -> tuple[int, str]:
    """(exit status, stderr) of parsing ``argv`` as the `kites` command would; 0 if it parses."""
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        try:
            build_parser(argv).parse_args(argv)
        except SystemExit as stop:
            return int(stop.code or 0), err.getvalue()
    return 0, err.getvalue()


def _converts(kind, text: str) -> bool:
    try:
        kind(text)
    except ValueError:
        return False
    return True


@pytest.mark.parametrize("command, option, kind", NUMERIC, ids=[f"{c}{o}" for c, o, _ in NUMERIC])
def test_a_value_that_is_not_a_number_is_refused_by_the_parser(command, option, kind):
    @FUZZ
    @given(st.text(max_size=12).filter(lambda s: not _converts(kind, s)))
    def refused(value):
        status, err = parse([*command.split(), *REQUIRED.get(command, []), option, value])
        assert status == 2, err
        assert option in err and "error:" in err

    refused()


@pytest.mark.parametrize("command, module", [(name, module) for name, module, *_ in COMMANDS])
def test_an_unknown_option_is_refused_by_the_parser(command, module):
    own = argparse.ArgumentParser()
    importlib.import_module(module).add_arguments(own)
    flags = list(own._option_string_actions)

    @settings(FUZZ, max_examples=30)
    @given(st.text(alphabet="abcdefghijklmnopqrstuvwxyz-", min_size=1, max_size=12).map(lambda s: f"--{s}"))
    def refused(option):
        argv = [*command.split(), *REQUIRED.get(command, []), option]
        if "--help".startswith(option):  # an abbreviation of --help asks for help
            return
        status, err = parse(argv)
        if status == 0:  # the name abbreviates one of the command's own flags
            assert any(flag.startswith(option) for flag in flags), option
            return
        assert status == 2, err
        assert "error:" in err and "Traceback" not in err

    refused()


# Run as real processes (in parallel): the exit status and a line of stderr that names the problem.
BAD_LINES = [
    (["router", "--no-such-option"], "unrecognized arguments: --no-such-option"),
    (["sim", *REQUIRED["sim"], "--no-such-option"], "unrecognized arguments: --no-such-option"),
    (["viewer", "--no-such-option"], "unrecognized arguments: --no-such-option"),
    (["up", "--no-such-option"], "unrecognized arguments: --no-such-option"),
    (["sim", *REQUIRED["sim"], "--fps", "fast"], "argument --fps: invalid float value: 'fast'"),
    (["sim", *REQUIRED["sim"], "--fps", "nan"], "--fps: must be a number of frames/s in (0, 1000], got nan"),
    (["sim", *REQUIRED["sim"], "--kites", "-3"], "--kites: must be 1 to 10000, got -3"),
    (["sim", *REQUIRED["sim"], "--key-every", "0"], "--key-every: must be 1 to 600, got 0"),
    (["sim", *REQUIRED["sim"], "--batch-kites", "5000"], "--batch-kites: must be 1 to 4096, got 5000"),
    (["sim", "--scene", SCENE, "--name", "a/b"], "--name: must match [A-Za-z0-9_-]{1,64}, got 'a/b'"),
    (["viewer", "--port", "eighty"], "argument --port: invalid int value: 'eighty'"),
    (["viewer", "--port", "70000"], "kites viewer: --port: must be 0 to 65535, got 70000"),
    (["viewer", "--port", "-5"], "kites viewer: --port: must be 0 to 65535, got -5"),
    (["run", "--scene", SCENE, "--seconds", "inf"], "--seconds: must be a number > 0, got inf"),
    (["up", "--workers", "0"], "--workers: must be 1 to 64, got 0"),
    (["up", "--port", "70000"], "argument --port: must be 0 to 65535, got 70000"),
    (["router", "--listen", "not-an-endpoint"], "--listen: not a Zenoh endpoint"),
    (["run", "--scene", str(ROOT / "pyproject.toml")], "pyproject.toml: build-system: unknown key"),
]


def test_bad_command_lines_exit_2_with_one_line_naming_the_problem_and_no_traceback():
    procs = [(argv, expected, subprocess.Popen([*KITES, *argv], cwd=ROOT, stdin=subprocess.DEVNULL,
                                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True))
             for argv, expected in BAD_LINES]  # fmt: skip
    for argv, expected, proc in procs:
        try:
            out, err = proc.communicate(timeout=120)
        finally:
            proc.kill()
        assert proc.returncode == 2, (argv, proc.returncode, err)
        assert "Traceback" not in err + out, (argv, err)
        assert expected in err, (argv, err, out)
