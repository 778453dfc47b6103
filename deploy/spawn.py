"""`kites spawn`: start workers on remote hosts over SSH, pointed at the display's router.

    kites spawn --hosts deploy/hosts.toml --connect tcp/display.example.org:7447
    kites spawn --logs                 # the last 50 lines of every spawned worker's log
    kites spawn --stop                 # SIGTERM them (SIGKILL after a timeout)

The hosts file (one ``[[hosts]]`` table per worker)::

    [[hosts]]
    host = "tokyo.example.org"
    port = 22                           # optional
    user = "kites"
    python = "/opt/kites/.venv/bin/python"   # how to run Python there; imports kite, sim, piece
    site = "Tokyo"
    scene = "/opt/kites/scenes/igrid2002.toml"   # a path on that host
    kites = 3                           # optional: 3 copies; default: the scene's kites of site
    name = "tokyo"                      # optional: default from site
    identity = "~/.ssh/kites_ed25519"   # optional ssh key

It uses the real ``ssh`` (key authentication only: BatchMode). For each host, in order: is it
reachable, is there a Python, does it import the package, can it open a Zenoh session on the
router; then the worker is started detached (setsid nohup) with its pid and log in
``~/.local/state/kites/spawn/`` there, and its ``ready`` line waited for. What was started is
recorded in ``~/.local/state/kites/spawn.json`` here, for ``--logs`` and ``--stop``.

Zenoh settings: every ``--cfg KEY:VALUE`` goes to the router check and to every worker. ``--zenoh-config FILE``
is refused with one line: the file is on this host, the workers run on others, and what a configuration file
holds is often of its host (certificates, interfaces); its settings can travel as ``--cfg``.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shlex
import subprocess
import sys
import threading
import time
import tomllib
from dataclasses import asdict, dataclass
from functools import partial
from pathlib import Path

import fabric
from kite import keys

READY_TIMEOUT = 120.0  # s: a first start on a host compiles the numba kernels
STOP_TIMEOUT = 10.0  # s a worker gets after SIGTERM before SIGKILL
PROBE_TIMEOUT = 30.0  # s for one ssh command (connecting is bounded by ConnectTimeout=5)
ROUTER_TIMEOUT_MS = 3000  # how long the remote check waits for the router
REMOTE_DIR = "~/.local/state/kites/spawn"  # on the remote host, expanded by its shell
KEYS = {"host", "port", "user", "python", "site", "scene", "kites", "name", "identity"}


class HostsError(ValueError):
    """The hosts file is unreadable or invalid: names the file, the key and what is allowed."""

    def __init__(self, path: str, key: str, reason: str):
        super().__init__(f"{path}: {key}: {reason}")


class SpawnError(RuntimeError):
    """One host could not start its worker: ``host`` and what failed."""


@dataclass(frozen=True)
class Host:
    host: str
    user: str
    python: str
    site: str
    scene: str
    name: str
    port: int | None = None
    kites: int | None = None
    identity: str | None = None


@dataclass(frozen=True)
class Spawned:
    host: str
    user: str
    port: int | None
    identity: str | None
    name: str
    pid: int
    log: str


def state_file() -> Path:
    return Path(os.environ.get("XDG_STATE_HOME", Path.home() / ".local" / "state")) / "kites" / "spawn.json"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--hosts", type=Path, metavar="HOSTS.toml", help="the hosts to start workers on")
    parser.add_argument(
        "--connect",
        default=fabric.DEFAULT_ENDPOINT,
        metavar="ENDPOINT",
        help=f"the display's router, as seen from the hosts (default {fabric.DEFAULT_ENDPOINT})",
    )
    parser.add_argument("--stop", action="store_true", help="stop the workers spawn started (from its record)")
    parser.add_argument("--logs", action="store_true", help="print the last 50 lines of each spawned worker's log")
    parser.add_argument("--follow", action="store_true", help="after starting (or with --logs), stream the logs")
    parser.add_argument(
        "--ssh-option", action="append", default=[], metavar="OPT", help="extra `ssh -o OPT` (repeatable)"
    )
    parser.add_argument(
        "--ready-timeout",
        type=float,
        default=READY_TIMEOUT,
        metavar="S",
        help=f"seconds to wait for each worker's ready line (default {READY_TIMEOUT:g}: a first start compiles)",
    )
    parser.add_argument(
        "--state",
        type=Path,
        default=None,
        metavar="FILE",
        help="the record of what was started (default ~/.local/state/kites/spawn.json)",
    )
    fabric.add_zenoh_arguments(parser)


# -- the hosts file ------------------------------------------------------------------------------------


def load_hosts(path: Path) -> list[Host]:
    """Parse and check a hosts file; HostsError naming the file, the key and what is allowed."""
    source = str(path)
    try:
        data = tomllib.loads(Path(path).read_text("utf-8"))
    except FileNotFoundError:
        raise HostsError(source, "-", "no such file") from None
    except OSError as e:
        raise HostsError(source, "-", f"cannot be read: {e.strerror or e}") from None
    except UnicodeDecodeError as e:
        raise HostsError(source, "-", f"must be UTF-8 text, byte {e.start} is not") from None
    except tomllib.TOMLDecodeError as e:
        raise HostsError(source, "-", f"TOML syntax error: {' '.join(str(e).split())}") from None
    if set(data) - {"hosts"}:
        raise HostsError(source, sorted(set(data) - {"hosts"})[0], "unknown table; allowed: [[hosts]]")
    tables = data.get("hosts")
    if not isinstance(tables, list) or not tables or not all(isinstance(t, dict) for t in tables):
        raise HostsError(source, "hosts", "must be one or more [[hosts]] tables")
    hosts, names = [], set()
    for i, table in enumerate(tables):
        where = f"hosts[{i}]"
        unknown = sorted(set(table) - KEYS)
        if unknown:
            raise HostsError(source, f"{where}.{unknown[0]}", f"unknown key; allowed: {', '.join(sorted(KEYS))}")

        text, integer = partial(_text, source, where, table), partial(_integer, source, where, table)

        site = text("site")
        name = text("name", required=False) or _slug(site, i)
        try:
            keys.check_name(name, f"{where}.name")
        except keys.BadKey as error:
            raise HostsError(source, f"{where}.name", str(error)) from None
        if name in names:
            raise HostsError(source, f"{where}.name", f"{name!r} is already another host's worker name")
        names.add(name)
        host = Host(host=text("host"), user=text("user"), python=text("python"), site=site, scene=text("scene"),
                    name=name, port=integer("port", 1, 65535), kites=integer("kites", 1, 10_000),
                    identity=text("identity", required=False))  # fmt: skip
        hosts.append(host)
    return hosts


def _text(source: str, where: str, table: dict, key: str, required: bool = True) -> str | None:
    value = table.get(key)
    if value is None and not required:
        return None
    if not isinstance(value, str) or not value.strip():
        raise HostsError(source, f"{where}.{key}", f"must be a non-empty string, got {value!r}")
    return value


def _integer(source: str, where: str, table: dict, key: str, low: int, high: int) -> int | None:
    value = table.get(key)
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
        raise HostsError(source, f"{where}.{key}", f"must be an integer {low} to {high}, got {value!r}")
    return value


def _slug(site: str, index: int) -> str:
    slug = re.sub(r"[^a-z0-9_-]+", "-", site.lower()).strip("-")[:48]
    return slug or f"worker-{index + 1}"


# -- ssh -----------------------------------------------------------------------------------------------


def ssh_argv(target: Host | Spawned, options: list[str], command: str) -> list[str]:
    argv = ["ssh", "-o", "BatchMode=yes", "-o", "ConnectTimeout=5"]
    for option in options:
        argv += ["-o", option]
    if target.identity:
        argv += ["-i", os.path.expanduser(target.identity)]
    if target.port:
        argv += ["-p", str(target.port)]
    return [*argv, f"{target.user}@{target.host}", command]


def ssh(target: Host | Spawned, options: list[str], command: str, timeout: float = PROBE_TIMEOUT):
    """Run ``command`` in the remote shell; SpawnError naming the host if ssh itself failed (255)."""
    try:
        argv = ssh_argv(target, options, command)
        done = subprocess.run(argv, capture_output=True, text=True, timeout=timeout, stdin=subprocess.DEVNULL)
    except subprocess.TimeoutExpired:
        raise SpawnError(f"{target.host}: unreachable: ssh did not finish within {timeout:g} s") from None
    if done.returncode == 255:
        reason = done.stderr.strip().splitlines()[-1] if done.stderr.strip() else "ssh failed"
        raise SpawnError(f"{target.host}: unreachable: {reason}")
    return done


def _last_line(done: subprocess.CompletedProcess) -> str:
    lines = (done.stderr or done.stdout).strip().splitlines()
    return fabric.zenoh_reason(lines[-1]) if lines else f"exit status {done.returncode}"


# Run there as `python -c ROUTER_CHECK ENDPOINT [--cfg KEY:VALUE ...]`: the host's own zenoh checks the settings
# (exit status 2, argparse's) and then opens a session with them, as the worker will.
ROUTER_CHECK = (
    "import argparse, sys; import fabric\n"
    "parser = argparse.ArgumentParser(prog='kites spawn check')\n"
    "parser.add_argument('endpoint')\n"
    "fabric.add_zenoh_arguments(parser)\n"
    "args = parser.parse_args()\n"
    "try:\n"
    "    fabric.open_session('client', args.endpoint, connect_timeout_ms={ms}, settings=args.zenoh_settings).close()\n"
    "except Exception as e:\n"
    "    sys.exit(f'cannot open a Zenoh session on {{args.endpoint}}: {{e}}')\n"
)


def worker_command(host: Host, endpoint: str, zenoh_settings: fabric.Settings = fabric.NO_SETTINGS) -> list[str]:
    """The `kites sim` command line a host runs: its worker, on ``endpoint``, with the --cfg settings."""
    sim = [host.python, "-m", "piece.cli", "sim", "--connect", endpoint, "--scene", host.scene,
           "--name", host.name, "--site", host.site]  # fmt: skip
    sim += ["--kites", str(host.kites)] if host.kites is not None else ["--kites-of", host.site]
    return sim + zenoh_settings.argv()


def start(
    host: Host,
    endpoint: str,
    options: list[str],
    ready_timeout: float,
    zenoh_settings: fabric.Settings = fabric.NO_SETTINGS,
) -> Spawned:
    """Probe ``host``, check the router from there, start its worker and wait for ready."""
    py = shlex.quote(host.python)
    done = ssh(host, options, f"{py} -c 'import sys; print(sys.version)'")
    if done.returncode != 0:
        raise SpawnError(f"{host.host}: no Python: {host.python}: {_last_line(done)}")
    done = ssh(host, options, f"{py} -c 'import kite, sim, piece'")
    if done.returncode != 0:
        raise SpawnError(f"{host.host}: no package: {host.python} cannot import kite, sim, piece: {_last_line(done)}")
    check = [ROUTER_CHECK.format(ms=ROUTER_TIMEOUT_MS), endpoint, *zenoh_settings.argv()]
    done = ssh(host, options, f"{py} -c {shlex.join(check)}")
    if done.returncode == 2:
        raise SpawnError(f"{host.host}: Zenoh settings refused there: {_last_line(done)}")
    if done.returncode != 0:
        raise SpawnError(f"{host.host}: router unreachable from there: {_last_line(done)}")
    sim = worker_command(host, endpoint, zenoh_settings)
    log, pid = f"{REMOTE_DIR}/{host.name}.log", f"{REMOTE_DIR}/{host.name}.pid"
    # No job control in a non-interactive shell: the background job is not a group leader, so
    # setsid calls setsid() and execs nohup, which execs Python: $! is the worker's pid.
    command = (
        f"mkdir -p {REMOTE_DIR} || exit 1; PYTHONUNBUFFERED=1 setsid nohup {shlex.join(sim)} >{log} 2>&1 </dev/null & "
        f"echo $! >{pid}; echo $!; echo {log}"
    )
    done = ssh(host, options, command)
    out = done.stdout.split()
    if done.returncode != 0 or len(out) != 2 or not out[0].isdigit():
        raise SpawnError(f"{host.host}: the worker did not start: {_last_line(done)}")
    spawned = Spawned(host.host, host.user, host.port, host.identity, host.name, int(out[0]), out[1])
    watch = (
        f"if grep -q ': ready' {log}; then echo ready; elif kill -0 {spawned.pid} 2>/dev/null; then echo running; "
        f"else echo exited; tail -n 3 {log}; fi"
    )
    deadline = time.monotonic() + ready_timeout
    while True:
        done = ssh(host, options, watch)
        word, _, rest = done.stdout.strip().partition("\n")
        if word == "ready":
            return spawned
        if word == "exited":
            last = rest.strip().splitlines()[-1] if rest.strip() else "no output"
            raise SpawnError(f"{host.host}: worker {host.name} exited: {last}")
        if time.monotonic() > deadline:
            stop_one(spawned, options)
            raise SpawnError(f"{host.host}: worker {host.name} not ready within {ready_timeout:g} s (stopped it)")
        time.sleep(1.0)


def stop_one(spawned: Spawned, options: list[str], timeout: float = STOP_TIMEOUT) -> str:
    """SIGTERM the worker, wait up to ``timeout`` s, then SIGKILL: "stopped", "killed" or "gone"."""
    pid, tries = spawned.pid, max(1, int(timeout / 0.2))
    command = (
        f"kill -0 {pid} 2>/dev/null || {{ echo gone; exit 0; }}; kill -TERM {pid}; "
        f"for i in $(seq {tries}); do kill -0 {pid} 2>/dev/null || {{ echo stopped; exit 0; }}; sleep 0.2; done; "
        f"kill -KILL {pid}; echo killed"
    )
    return ssh(spawned, options, command, timeout=timeout + PROBE_TIMEOUT).stdout.strip() or "unknown"


# -- the record here -----------------------------------------------------------------------------------


def read_record(path: Path) -> list[Spawned]:
    try:
        return [Spawned(**entry) for entry in json.loads(path.read_text())]
    except FileNotFoundError:
        return []


def write_record(path: Path, spawned: list[Spawned]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps([asdict(s) for s in spawned], indent=2))


def _table(rows: list[tuple[str, str, str, str]]) -> None:
    widths = [max(len(r[i]) for r in rows) for i in range(3)]
    for row in rows:
        print(f"  {row[0]:<{widths[0]}}  {row[1]:<{widths[1]}}  {row[2]:<{widths[2]}}  {row[3]}", flush=True)


def follow(spawned: list[Spawned], options: list[str]) -> None:
    """Stream every worker's log, each line prefixed with its name, until Ctrl-C."""
    # -tt: a remote terminal, so the remote tail gets SIGHUP when this ssh ends instead of lingering.
    procs = [
        subprocess.Popen(
            ["ssh", "-tt", *ssh_argv(s, options, f"tail -n 50 -F {s.log}")[1:]],
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            text=True,
        )  # fmt: skip
        for s in spawned
    ]

    def pump(name: str, stream) -> None:
        for line in iter(stream.readline, ""):
            print(f"{name:>12} | {line.rstrip()}", flush=True)

    for s, proc in zip(spawned, procs, strict=True):
        threading.Thread(target=pump, args=(s.name, proc.stdout), daemon=True).start()
    try:
        for proc in procs:
            proc.wait()
    finally:
        for proc in procs:
            proc.terminate()


def run(args: argparse.Namespace) -> int:
    record = args.state or state_file()
    options = args.ssh_option
    if args.stop:
        spawned, rows, left = read_record(record), [("host", "worker", "pid", "result")], []
        for s in spawned:
            try:
                rows.append((s.host, s.name, str(s.pid), stop_one(s, options)))
            except SpawnError as error:
                rows.append((s.host, s.name, str(s.pid), f"FAILED: {error}"))
                left.append(s)
        if not spawned:
            print(f"kites spawn: nothing to stop ({record} lists no workers)")
            return 0
        _table(rows)
        write_record(record, left)
        return 1 if left else 0
    if args.logs and not args.hosts:
        spawned = read_record(record)
        if args.follow:
            follow(spawned, options)
            return 0
        for s in spawned:
            print(f"== {s.name} on {s.host}: {s.log}", flush=True)
            try:
                print(ssh(s, options, f"tail -n 50 {s.log}").stdout, end="", flush=True)
            except SpawnError as error:
                print(f"kites spawn: {error}", file=sys.stderr)
        return 0
    if not args.hosts:
        print("kites spawn: --hosts HOSTS.toml is needed (or --stop, --logs)", file=sys.stderr)
        return 2
    if args.zenoh_settings.file:
        print(f"kites spawn: --zenoh-config: {args.zenoh_settings.file} is a file on this host and the workers run "
              "on others: pass its settings as --cfg KEY:VALUE (each goes to every worker)",
              file=sys.stderr)  # fmt: skip
        return 2
    try:
        hosts = load_hosts(args.hosts)
    except HostsError as error:
        print(f"kites spawn: {error}", file=sys.stderr)
        return 2
    started, rows = read_record(record), [("host", "worker", "site", "status")]
    failed = 0
    for host in hosts:
        print(f"kites spawn: {host.name} on {host.user}@{host.host} ...", flush=True)
        try:
            running = [o for o in started if (o.host, o.port, o.name) == (host.host, host.port, host.name)]
            if running:
                raise SpawnError(f"{host.host}: {host.name} already spawned (pid {running[0].pid}); "
                                 "kites spawn --stop first")  # fmt: skip
            s = start(host, args.connect, options, args.ready_timeout, args.zenoh_settings)
        except SpawnError as error:
            failed += 1
            print(f"kites spawn: {error}", file=sys.stderr, flush=True)
            rows.append((host.host, host.name, host.site, f"FAILED: {error}"))
            continue
        started = [o for o in started if (o.host, o.port, o.name) != (s.host, s.port, s.name)] + [s]
        write_record(record, started)
        rows.append((host.host, host.name, host.site, f"started, pid {s.pid}, log {s.log}"))
    _table(rows)
    if args.follow:
        follow([s for s in started if s.name in {h.name for h in hosts}], options)
    return 1 if failed else 0
