"""`kites warm` compiles every path a flock takes; `kites up` waits for a child that says it is alive."""

from __future__ import annotations

import io
import subprocess
import sys
import threading
import time

import numpy as np

from kite.scene import parse_scene
from piece import up
from sim import worker as sim_worker
from tests import rig


def test_warm_compiles_every_path_of_a_float32_flock_in_one_process():
    code = (
        "import numpy as np; from kite import collide, kernels; from piece.warm import warm; warm(('float32',), print);"
        "sig = lambda f: [str(s[0]) for s in f.signatures];"
        "print('CONTACTS', len(collide.resolve.signatures), len(collide.find_candidates.signatures),"
        " len(collide.resolve_edges.signatures));"
        "print('SIGS', sig(kernels.advance_serial), sig(kernels.advance), sig(kernels.advance_blocks))"
    )
    done = subprocess.run([sys.executable, "-c", code], cwd=rig.ROOT, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    assert "the physics kernels (float32: one kite, kites in parallel, a block, contacts)" in done.stdout
    resolve, find, edges = map(int, done.stdout.split("CONTACTS ", 1)[1].split()[:3])
    assert resolve >= 1 and find >= 1 and edges >= 1  # the contact kernels too (kite/collide.py), edges' as well
    serial, parallel, blocks = done.stdout.split("SIGS ", 1)[1].split("] [")
    assert "float32" in serial and "float32" in parallel  # the flock's state arrays
    assert blocks.strip("[]'\n")  # the C step's dispatcher was compiled


def test_kites_warm_says_what_it_did_and_ends_with_done():
    done = subprocess.run(
        [sys.executable, "-m", "piece.cli", "warm"], cwd=rig.ROOT, capture_output=True, text=True, timeout=600
    )
    assert done.returncode == 0, done.stderr
    lines = done.stdout.splitlines()
    assert lines[0].startswith("kites warm: compiling the kernels") and lines[-1].startswith("kites warm: done in ")
    assert any("the fast tier: compiled" in line for line in lines)


def _child(script: str) -> up.Child:
    child = up.Child("talker", [sys.executable, "-c", script], "ready")
    up._start(child)
    return child


def test_up_waits_for_a_starting_child_that_keeps_saying_what_it_does(monkeypatch):
    monkeypatch.setattr(up, "READY_TIMEOUT", 0.6)
    # 2 s to get ready, far past the timeout, but a line every 0.2 s
    child = _child("import time\nfor i in range(10):\n    print('compiling', i, flush=True); time.sleep(0.2)\n"
                         "print('ready', flush=True); time.sleep(5)")  # fmt: skip
    errors: list[str] = []
    try:
        assert up._wait_ready(child, threading.Event(), errors) and not errors
    finally:
        up._stop(child)


def test_up_gives_up_on_a_starting_child_that_stays_silent(monkeypatch, capsys):
    monkeypatch.setattr(up, "READY_TIMEOUT", 0.6)
    child = _child("import time\nprint('starting', flush=True)\ntime.sleep(5)\nprint('ready', flush=True)")
    errors: list[str] = []
    started = time.monotonic()
    try:
        assert not up._wait_ready(child, threading.Event(), errors)
    finally:
        up._stop(child)
    assert time.monotonic() - started < 4 and errors == ["talker said nothing for 0.6 s while starting"]


def test_a_compiling_worker_says_so_every_few_seconds(monkeypatch):
    scene = parse_scene('[[kites]]\nname = "a"\nhead = [0.0, 0.0, 3.0]\n', "warm.toml")
    out = io.StringIO()
    w = sim_worker.Worker(scene, "w1", out=out)
    monkeypatch.setattr(sim_worker, "WARM_UP_NOTE", 0.1)
    flock = w.fleet.batches[0].flock
    real_step = flock.step

    def slow_step(n: int = 1) -> int:  # a compile that lasts half a second
        time.sleep(0.5)
        return real_step(n)

    monkeypatch.setattr(flock, "step", slow_step)
    w.warm_up()
    notes = [line for line in out.getvalue().splitlines() if "still compiling the physics kernels" in line]
    assert len(notes) >= 2 and notes[0].startswith("kites sim w1: ")
    assert np.all(np.isfinite(flock.x))
    time.sleep(0.3)
    assert len([ln for ln in out.getvalue().splitlines() if "still compiling" in ln]) == len(notes)  # it stopped
