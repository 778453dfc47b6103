"""`kites spawn` against a real OpenSSH server: a private sshd on 127.0.0.1 with its own keys.

Installs openssh-server (as root) if it is missing. The worker is started over ssh, its frames
are received at a real router, ``--stop`` ends it; each failure names the host and what failed.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from kite import codec, keys
from tests.rig import ROOT, client, free_port, missing, start_router, stop, wait_until

SSHD = "/usr/sbin/sshd"
VENV_PYTHON = str(ROOT / ".venv" / "bin" / "python")
SCENE = str(ROOT / "scenes" / "default.toml")


def _install_sshd() -> None:
    if os.path.exists(SSHD) and shutil.which("ssh-keygen") and shutil.which("ssh"):
        return
    if os.geteuid() != 0:
        pytest.fail("openssh-server and openssh-client are needed and this is not root: apt-get install them")
    env = dict(os.environ, DEBIAN_FRONTEND="noninteractive")
    done = subprocess.run(["apt-get", "install", "-y", "-qq", "openssh-server", "openssh-client"],
                          capture_output=True, text=True, env=env)  # fmt: skip
    if done.returncode != 0 or not os.path.exists(SSHD):
        pytest.fail(f"could not install openssh-server: {done.stderr.strip()[-500:]}")


@pytest.fixture(scope="module")
def sshd(tmp_path_factory):
    """(port, client key path) of a private sshd accepting only that key, for root."""
    _install_sshd()
    if os.geteuid() != 0:
        missing("the private sshd logs in as root (sshd must run as root to switch user)")
    tmp = tmp_path_factory.mktemp("sshd")
    host_key, client_key = tmp / "host_ed25519", tmp / "client_ed25519"
    for key in (host_key, client_key):
        subprocess.run(["ssh-keygen", "-q", "-t", "ed25519", "-N", "", "-f", str(key)], check=True)
    (tmp / "authorized_keys").write_text(Path(f"{client_key}.pub").read_text())
    port = free_port()
    config = tmp / "sshd_config"
    config.write_text(
        f"ListenAddress 127.0.0.1\nHostKey {host_key}\nAuthorizedKeysFile {tmp / 'authorized_keys'}\n"
        f"PermitRootLogin prohibit-password\nPasswordAuthentication no\nKbdInteractiveAuthentication no\n"
        f"StrictModes no\nUsePAM no\nPidFile {tmp / 'sshd.pid'}\n"
    )
    Path("/run/sshd").mkdir(exist_ok=True)  # privilege separation directory
    proc = subprocess.Popen([SSHD, "-D", "-e", "-f", str(config), "-p", str(port)], stderr=open(tmp / "sshd.err", "w"))
    try:
        wait_until(lambda: proc.poll() is not None or b"listening" in (tmp / "sshd.err").read_bytes(), 10)
        if proc.poll() is not None:
            pytest.fail(f"sshd exited: {(tmp / 'sshd.err').read_text()}")
        yield port, client_key
    finally:
        stop(proc)


def _host(port: int, key: Path, python: str = VENV_PYTHON, **extra) -> str:
    """One [[hosts]] table for root on the private sshd; ``kites=None`` leaves the key out."""
    fields = {"host": "127.0.0.1", "port": port, "user": "root", "python": python, "site": "Tokyo",
              "scene": SCENE, "kites": 1, "identity": str(key), **extra}  # fmt: skip
    lines = ["[[hosts]]"] + [f"{k} = {v!r}" if isinstance(v, int) else f'{k} = "{v}"'
                             for k, v in fields.items() if v is not None]  # fmt: skip
    return "\n".join(lines) + "\n"


def _hosts(tmp: Path, *tables: str) -> Path:
    path = tmp / "hosts.toml"
    path.write_text("\n".join(tables))
    return path


def _spawn_argv(tmp: Path) -> list[str]:
    return [sys.executable, "-m", "piece.cli", "spawn", "--state", str(tmp / "spawn.json"),
            "--ssh-option", "StrictHostKeyChecking=no", "--ssh-option", "UserKnownHostsFile=/dev/null",
            "--ssh-option", "LogLevel=ERROR"]  # fmt: skip


def _spawn(tmp: Path, *words: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([*_spawn_argv(tmp), *words], cwd=ROOT, capture_output=True, text=True, timeout=timeout)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z"


def test_spawned_workers_stream_frames_to_the_router_and_stop_ends_them(sshd, tmp_path):
    port, key = sshd
    igrid = str(ROOT / "scenes" / "igrid2002.toml")
    hosts = _hosts(
        tmp_path,
        _host(port, key),  # one copy of the default scene's first kite, as "tokyo"
        _host(port, key, site="Chicago", scene=igrid, kites=None),  # the scene's kites of Chicago
    )
    router = start_router(tmp_path)
    try:
        with client(router.endpoint) as session:
            frames = []
            sub = session.declare_subscriber(keys.FRAMES_ALL, lambda s: frames.append(codec.decode_frame(s.payload)))
            done = _spawn(tmp_path, "--hosts", str(hosts), "--connect", router.endpoint)
            assert done.returncode == 0, done.stderr
            assert done.stdout.count("started, pid") == 2, done.stdout
            records = json.loads((tmp_path / "spawn.json").read_text())
            assert [r["name"] for r in records] == ["tokyo", "chicago"]
            assert all(_alive(r["pid"]) for r in records)
            wait_until(lambda: {f.worker for f in frames} == {"tokyo", "chicago"}, 30)
            chicago = {f.kite for f in frames if f.worker == "chicago"}
            assert chicago and "tokyo-0" in {f.kite for f in frames if f.worker == "tokyo"}
            again = _spawn(tmp_path, "--hosts", str(hosts), "--connect", router.endpoint)
            assert again.returncode == 1 and "already spawned" in again.stderr
            logs = _spawn(tmp_path, "--logs")
            assert logs.stdout.count(": ready, flying") == 2, logs
            follow = subprocess.Popen([*_spawn_argv(tmp_path), "--logs", "--follow"], cwd=ROOT, text=True,
                                      stdout=subprocess.PIPE, stderr=subprocess.DEVNULL)  # fmt: skip
            lines = []
            threading.Thread(target=lambda: lines.extend(follow.stdout), daemon=True).start()
            wait_until(lambda: sum("ready, flying" in line for line in lines) == 2, 15)
            assert any(line.startswith("     chicago | ") for line in lines)
            follow.send_signal(signal.SIGINT)
            assert follow.wait(10) == 130
            stopped = _spawn(tmp_path, "--stop")
            assert stopped.returncode == 0, stopped.stderr
            assert stopped.stdout.count("stopped") == 2, stopped.stdout
            wait_until(lambda: not any(_alive(r["pid"]) for r in records), 5)
            assert json.loads((tmp_path / "spawn.json").read_text()) == []
            sub.undeclare()
    finally:
        stop(router.proc)


def test_spawned_workers_take_the_cfg_settings_and_reach_the_router_through_them(sshd, tmp_path):
    port, key = sshd
    router = start_router(tmp_path)
    cfg = f'connect/endpoints:["{router.endpoint}"]'
    try:
        with client(router.endpoint) as session:
            frames = []
            sub = session.declare_subscriber(keys.frames_of("tokyo"), lambda s: frames.append(s))
            # --connect names no router: the check there and the worker reach one only through the --cfg.
            done = _spawn(tmp_path, "--hosts", str(_hosts(tmp_path, _host(port, key))),
                          "--connect", f"tcp/127.0.0.1:{free_port()}", "--cfg", cfg)  # fmt: skip
            assert done.returncode == 0, done.stdout + done.stderr
            (record,) = json.loads((tmp_path / "spawn.json").read_text())
            words = Path(f"/proc/{record['pid']}/cmdline").read_bytes().decode().split("\0")
            assert words[words.index("--cfg") + 1] == cfg
            wait_until(lambda: frames, 30)
            assert _spawn(tmp_path, "--stop").returncode == 0
            sub.undeclare()
    finally:
        stop(router.proc)


def _python_without_package() -> str:
    python = shutil.which("python3", path="/usr/bin:/bin")
    if python is None or subprocess.run([python, "-c", "import kite"], capture_output=True, cwd="/").returncode == 0:
        missing("no system python3 that lacks the kites package")
    return python


@pytest.mark.parametrize(
    "case, expected",
    [("wrong port", "unreachable"), ("no python", "no Python"), ("no package", "no package"),
     ("wrong router", "router unreachable from there"),
     ("no scene", "worker tokyo exited: kites sim: /nonexistent/scene.toml: no such file")],
)  # fmt: skip
def test_failures_name_the_host_and_what_failed(sshd, tmp_path, case, expected):
    port, key = sshd
    table = {
        "wrong port": lambda: _host(free_port(), key),
        "no python": lambda: _host(port, key, python="/nonexistent/python"),
        "no package": lambda: _host(port, key, python=_python_without_package()),
        "wrong router": lambda: _host(port, key),
        "no scene": lambda: _host(port, key, scene="/nonexistent/scene.toml"),
    }[case]()
    # Only the worker itself (a missing scene) needs a router; the others fail before, or on none.
    router = start_router(tmp_path) if case == "no scene" else None
    endpoint = router.endpoint if router else f"tcp/127.0.0.1:{free_port()}"
    try:
        started = time.monotonic()
        done = _spawn(tmp_path, "--hosts", str(_hosts(tmp_path, table)), "--connect", endpoint, timeout=60)
        assert done.returncode == 1
        assert f"127.0.0.1: {expected}" in done.stderr, done.stderr
        assert "FAILED" in done.stdout
        assert time.monotonic() - started < 30
        assert not (tmp_path / "spawn.json").exists()  # nothing was recorded as started
    finally:
        if router:
            stop(router.proc)


def test_a_bad_hosts_file_is_one_line_naming_the_key(tmp_path):
    path = tmp_path / "hosts.toml"
    path.write_text('[[hosts]]\nhost = "h"\nuser = "u"\npython = "p"\nsite = "S"\nscene = "s"\nkites = 0\n')
    done = _spawn(tmp_path, "--hosts", str(path))
    assert done.returncode == 2
    assert done.stderr.strip() == f"kites spawn: {path}: hosts[0].kites: must be an integer 1 to 10000, got 0"
    path.write_text('[[hosts]]\nhost = "h"\nflavour = 1\n')
    assert "hosts[0].flavour: unknown key; allowed: " in _spawn(tmp_path, "--hosts", str(path)).stderr


def test_a_zenoh_config_file_is_refused_in_one_line_before_any_host_is_tried(tmp_path):
    config = tmp_path / "zenoh.json5"
    config.write_text("{ scouting: { multicast: { enabled: false } } }\n")
    hosts = _hosts(tmp_path, '[[hosts]]\nhost = "h"\nuser = "u"\npython = "p"\nsite = "S"\nscene = "s"\n')
    done = _spawn(tmp_path, "--hosts", str(hosts), "--zenoh-config", str(config))
    assert done.returncode == 2
    assert done.stderr == (f"kites spawn: --zenoh-config: {config} is a file on this host and the workers run "
                           "on others: pass its settings as --cfg KEY:VALUE (each goes to every worker)\n")  # fmt: skip
    assert done.stdout == "" and not (tmp_path / "spawn.json").exists()
