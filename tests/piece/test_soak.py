"""`kites soak`, short: the whole piece (real `kites up`, router, workers, viewer, one viewer client)
for 18 s in a random wind, and what it reports; a worker killed meanwhile is a crash and a restart."""

from __future__ import annotations

import ast
import json
import os
import re
import signal
import subprocess
import sys
import threading
import time

from tests import rig

SOAK = [sys.executable, "-m", "piece.cli", "soak"]
KEYS = {"minutes", "kites", "non_finite", "guard_events", "crashes", "restarts", "frames_lost_fraction",
        "rss_growth_fraction"}  # fmt: skip
PIECE = {"up", "router", "chicago", "vancouver", "viewer"}


class Soak:
    """`kites soak` as a child process whose output is collected line by line."""

    def __init__(self, *args: str):
        self.proc = subprocess.Popen([*SOAK, *args], cwd=rig.ROOT, stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT, text=True)  # fmt: skip
        self.lines: list[str] = []
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.lines.append(line.rstrip("\n"))

    def children(self, timeout: float = 180.0) -> dict[str, int]:
        """The piece's processes, from the soak's "the piece is up" line."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for line in self.lines:
                if m := re.search(r"the piece is up after \d+ s: (\{.*\})", line):
                    return ast.literal_eval(m[1])
            assert self.proc.poll() is None, "\n".join(self.lines)
            time.sleep(0.1)
        raise AssertionError("the soak did not start the piece:\n" + "\n".join(self.lines))

    def wait_for(self, pattern: str, timeout: float = 120.0) -> str:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if line := next((x for x in self.lines if re.search(pattern, x)), None):
                return line
            assert self.proc.poll() is None, "\n".join(self.lines)
            time.sleep(0.1)
        raise AssertionError(f"no line matching {pattern!r}:\n" + "\n".join(self.lines))

    def finish(self, timeout: float = 240.0) -> int:
        try:
            return self.proc.wait(timeout)
        finally:
            rig.stop(self.proc, timeout=60.0)


def test_a_short_soak_reports_every_field_and_nothing_went_wrong(tmp_path):
    report = tmp_path / "soak.json"
    soak = Soak("--minutes", "0.3", "--kites", "10", "--json", str(report))
    assert soak.finish() == 0, "\n".join(soak.lines)
    result = json.loads(report.read_text())
    assert KEYS <= set(result)
    assert result["kites"] == 10 and result["kites_seen"] == 10
    assert 0.29 <= result["minutes"] <= 0.4
    assert result["non_finite"] == 0
    assert result["crashes"] == 0 and result["restarts"] == 0
    # 10 kites at 60 fps for 18 s is 10,800 frames; a busy machine flies slower, but not this much
    assert result["frames_received"] > 3_000
    assert result["frames_lost_fraction"] < 0.05
    assert result["winds_put"] >= 30  # twice a second
    assert set(result["realtime_factor"]) == {"chicago", "vancouver"}
    assert all(0.2 < r < 1.5 for r in result["realtime_factor"].values())
    assert {p["process"] for p in result["processes"]} == PIECE
    assert all(p["rss_start_mb"] > 10 and p["rss_end_mb"] > 10 for p in result["processes"])
    assert result["rss_growth_fraction"] == max(p["growth_fraction"] for p in result["processes"])
    assert result["viewer_client"]["vertex_updates"] > 0 and result["viewer_client"]["kites_in"] == 10
    assert any("floor (0 non-finite, 0 crashes" in line for line in soak.lines)


def test_a_worker_killed_during_a_soak_is_a_crash_and_a_restart(tmp_path):
    report = tmp_path / "soak.json"
    soak = Soak("--minutes", "0.3", "--kites", "4", "--json", str(report))
    children = soak.children()
    assert PIECE - {"up"} <= set(children)
    soak.wait_for(r"^\s+0\.0 min: ")  # the soak counts from here (once every kite flies)
    time.sleep(1.0)
    os.kill(children["chicago"], signal.SIGKILL)
    assert soak.finish() == 0, "\n".join(soak.lines)
    result = json.loads(report.read_text())
    assert result["crashes"] == 1 and result["restarts"] == 1
    assert result["crashed"][0]["process"] == "chicago" and result["crashed"][0]["status"] == -9
    chicago = next(p for p in result["processes"] if p["process"] == "chicago")
    assert chicago["pids"] == 2 and chicago["pid"] != children["chicago"]  # memory of the restarted one
    assert any("crashes (floor 0)" in line for line in soak.lines)


def test_soak_rejects_bad_values_naming_them():
    for args, word in ((["--minutes", "0"], "--minutes"), (["--minutes", "nan"], "--minutes"),
                       (["--minutes", "1", "--kites", "0"], "--kites"),
                       (["--minutes", "1", "--kites", "4", "--workers", "5"], "--workers")):  # fmt: skip
        bad = subprocess.run([*SOAK, *args], cwd=rig.ROOT, capture_output=True, text=True, timeout=60)
        assert bad.returncode == 2, (args, bad.stdout, bad.stderr)
        assert word in bad.stderr and "Traceback" not in bad.stderr
