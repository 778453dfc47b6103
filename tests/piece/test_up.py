"""`kites up`: the whole piece as real processes (router, a worker per site, the viewer) on loopback."""

from __future__ import annotations

import json
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

from kite import codec, keys
from tests import rig
from tests.sim.workers import Watch

KITES = [sys.executable, "-m", "piece.cli"]
CHILD_LINE = re.compile(r"^\s+(\S+)\s+pid (\d+)\s")


class Up:
    """A running `kites up` whose output is collected line by line."""

    def __init__(self, tmp_path: Path, *extra: str, listen: bool = True, cwd: Path = rig.ROOT):
        """``listen=False`` leaves the router's endpoint to `kites up` (the default, or a free port if taken)."""
        self.endpoint = rig.endpoint_at(rig.free_port()) if listen else None
        self.state_dir = tmp_path / "state"
        argv = [*KITES, "up", *(["--listen", self.endpoint] if listen else []), "--port", str(rig.free_port()),
                "--state-dir", str(self.state_dir), *extra]  # fmt: skip
        self.proc = subprocess.Popen(argv, cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        self.lines: list[str] = []
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.lines.append(line.rstrip("\n"))

    def wait_for(self, pattern: str, timeout: float = 120.0, start: int = 0) -> str:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for line in self.lines[start:]:
                if re.search(pattern, line):
                    return line
            if self.proc.poll() is not None and not any(re.search(pattern, x) for x in self.lines[start:]):
                break
            time.sleep(0.1)
        raise AssertionError(f"no line matching {pattern!r} within {timeout} s; output:\n" + "\n".join(self.lines))

    def children(self) -> dict[str, int]:
        return {m[1]: int(m[2]) for line in self.lines if (m := CHILD_LINE.match(line))}

    def stop(self) -> int | None:
        return rig.stop(self.proc, timeout=40.0)


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def test_up_flies_igrid2002_unattended_and_reports_what_the_viewer_saw(tmp_path):
    report = tmp_path / "up.json"
    up = Up(tmp_path, "--exit-after", "20", "--json", str(report))
    try:
        up.wait_for(r"kites up: open http://127\.0\.0\.1:\d+")
        assert up.proc.wait(90) == 0, "\n".join(up.lines)
    finally:
        up.stop()
    result = json.loads(report.read_text())
    assert result["workers"] == 4
    assert result["kites_seen_by_viewer"] == 12
    assert result["frames_received"] > 12 * 60 * 5  # at least five seconds' worth of 60 fps
    assert result["errors"] == []
    assert 10 < result["viewer_ticks_per_s"] <= 61  # the viewer's own account of its render loop (60 Hz)
    children = up.children()
    assert set(children) == {"router", "chicago", "vancouver", "tokyo", "virginia", "viewer"}
    assert not [name for name, pid in children.items() if alive(pid)]


def test_sigterm_stops_every_child_and_the_wind_survives_in_the_state_file(tmp_path):
    up = Up(tmp_path, "--no-viewer")
    try:
        up.wait_for("kites up: running")
        with rig.client(up.endpoint) as session:
            session.put(keys.WIND, codec.encode_wind((0.0, 4.5, 0.5), origin="test", time=time.time()))
            time.sleep(1.0)  # the storage writes its file at most every 0.2 s
        children = up.children()
        up.proc.send_signal(signal.SIGTERM)
        assert up.proc.wait(60) == 0, "\n".join(up.lines)
    finally:
        up.stop()
    assert "kites up: stopped" in up.lines
    assert not [name for name, pid in children.items() if alive(pid)]
    # The workers stop before the router: no worker line comes after the router's last.
    last_router = max(i for i, line in enumerate(up.lines) if line.lstrip().startswith("router |"))
    assert not [line for line in up.lines[last_router:] if re.match(r"\s*(chicago|tokyo) \|", line)]
    router = rig.start_router(tmp_path, state=up.state_dir / "router.msgpack")
    try:
        with rig.client(router.endpoint) as session:
            stored = rig.get_all(session, keys.WIND)
        assert codec.decode_wind(stored[keys.WIND]).velocity == (0.0, 4.5, 0.5)
    finally:
        rig.stop(router.proc)


def test_a_worker_that_dies_is_restarted_and_up_says_so(tmp_path):
    up = Up(tmp_path, "--no-viewer", "--kites", "2", "--workers", "2")
    try:
        up.wait_for("kites up: running")
        children = up.children()
        assert set(children) == {"router", "chicago", "vancouver"}
        mark = len(up.lines)
        os.kill(children["chicago"], signal.SIGKILL)
        up.wait_for(r"kites up: chicago exited with status -9; restarting", timeout=20, start=mark)
        up.wait_for(r"kites up: restarting chicago \(restart 1\)", timeout=20, start=mark)
        up.wait_for(r"chicago \|.*ready", timeout=90, start=mark)
        assert up.proc.poll() is None
    finally:
        assert up.stop() == 0


def test_up_rejects_bad_options_with_one_line_naming_them(tmp_path):
    bad = subprocess.run([*KITES, "up", "--workers", "3", "--state-dir", str(tmp_path)], cwd=rig.ROOT,
                         capture_output=True, text=True, timeout=60)  # fmt: skip
    assert bad.returncode == 2
    assert "--workers" in bad.stderr and "4 sites" in bad.stderr
    bad = subprocess.run([*KITES, "up", "--exit-after", "-1", "--state-dir", str(tmp_path)], cwd=rig.ROOT,
                         capture_output=True, text=True, timeout=60)  # fmt: skip
    assert bad.returncode == 2 and "--exit-after" in bad.stderr


def test_up_names_a_missing_scene_file_without_a_placeholder_key(tmp_path):
    missing = tmp_path / "nope.toml"
    bad = subprocess.run([*KITES, "up", "--scene", str(missing), "--state-dir", str(tmp_path)], cwd=rig.ROOT,
                         capture_output=True, text=True, timeout=60)  # fmt: skip
    assert bad.returncode == 2
    assert bad.stderr == f"kites up: {missing}: no such file\n"


def test_up_says_when_the_default_endpoint_is_taken_and_which_one_the_router_uses(tmp_path):
    holder = socket.socket()  # holds 7447 as any other program might; if one already does, it is taken all the same
    try:
        holder.bind(("127.0.0.1", 7447))
        holder.listen()
    except OSError:
        pass
    try:
        up = Up(tmp_path, "--no-viewer", "--kites", "1", "--workers", "1", listen=False)
        try:
            line = up.wait_for(r"^kites up: tcp/127\.0\.0\.1:7447 is taken", timeout=60)
            endpoint = re.fullmatch(r"kites up: tcp/127\.0\.0\.1:7447 is taken, so the router listens on "
                                    r"(tcp/127\.0\.0\.1:\d+) \(connect to it with --connect \1\)", line)[1]  # fmt: skip
            assert endpoint != "tcp/127.0.0.1:7447"
            up.wait_for(rf"router \| kites router: listening on {re.escape(endpoint)};", timeout=60)
        finally:
            up.stop()
    finally:
        holder.close()


def command_line(pid: int) -> list[str]:
    return Path(f"/proc/{pid}/cmdline").read_bytes().decode().split("\0")[:-1]


def given(words: list[str], *flags: str) -> bool:
    """Whether ``flags`` stand in ``words`` one after the other."""
    return any(words[i : i + len(flags)] == list(flags) for i in range(len(words)))


def test_up_hands_its_cfg_to_the_workers_and_the_viewer(tmp_path, router):
    # --connect names no router; only a --cfg that reached a child takes it to the test's router.
    cfg = f'connect/endpoints:["{router.endpoint}"]'
    up = Up(tmp_path, "--connect", rig.endpoint_at(rig.free_port()), "--kites", "1", "--workers", "1",
            "--cfg", cfg, listen=False)  # fmt: skip
    try:
        up.wait_for("kites up: running")  # the viewer and the worker each opened a session
        children = up.children()
        assert set(children) == {"chicago", "viewer"}
        assert all(given(command_line(pid), "--cfg", cfg) for pid in children.values())
        with Watch(router.endpoint, "chicago") as watch:
            watch.wait_frame("chicago-0")
    finally:
        assert up.stop() == 0, "\n".join(up.lines)


def test_up_hands_its_zenoh_config_file_to_the_router_and_the_workers_wherever_they_run(tmp_path):
    config = tmp_path / "zenoh.json5"
    config.write_text("{ transport: { link: { tx: { queue: { size: { interactive_high: 16 } } } } } }\n")
    # Named relative to up's own directory; the children run in the checkout, so only an absolute path reaches them.
    up = Up(tmp_path, "--no-viewer", "--kites", "1", "--workers", "1", "--zenoh-config", config.name, cwd=tmp_path)
    try:
        up.wait_for("kites up: running")
        children = up.children()
        assert set(children) == {"router", "chicago"}
        assert all(given(command_line(pid), "--zenoh-config", str(config)) for pid in children.values())
    finally:
        assert up.stop() == 0, "\n".join(up.lines)
