"""Real Zenoh processes for tests: a free port, a `kites router` subprocess, waiting for it, stopping it.

Every wait here is bounded; a router that does not come up raises with its stderr, and
``stop`` kills what does not stop by itself. Loopback only.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import NamedTuple

import zenoh

import fabric

ROOT = Path(__file__).resolve().parents[1]
ROUTER_COMMAND = (sys.executable, "-m", "piece.cli", "router")
READY = "kites router: listening on "


class Router(NamedTuple):
    proc: subprocess.Popen
    endpoint: str

    @property
    def port(self) -> int:
        return int(self.endpoint.rsplit(":", 1)[1])


class Sample:
    """What a Zenoh callback reads of a sample (key, kind, payload bytes, attachment): for driving a callback
    directly."""

    def __init__(self, key: str, payload: bytes, kind: zenoh.SampleKind = zenoh.SampleKind.PUT,
                 attachment: bytes | None = None):  # fmt: skip
        self.key_expr, self._payload, self.kind, self.attachment = key, payload, kind, attachment

    @property
    def payload(self):
        return self

    def to_bytes(self) -> bytes:
        return self._payload


def router_output(tmp_path: Path, port: int) -> tuple[str, str]:
    """(stdout, stderr) so far of the router ``start_router(tmp_path, ...)`` started on ``port``."""
    return (tmp_path / f"router-{port}.out").read_text(), (tmp_path / f"router-{port}.err").read_text()


free_port = fabric.free_port


endpoint_at = fabric.endpoint_at


def client(endpoint: str) -> zenoh.Session:
    """A client session on ``endpoint`` (use it in a ``with``); fails at once if nothing listens."""
    return fabric.open_session("client", connect=[endpoint])


def wait_for_router(endpoint: str, timeout: float = 10.0) -> None:
    """Return once a client session can open on ``endpoint``; TimeoutError after ``timeout`` s."""
    deadline = time.monotonic() + timeout
    while True:
        try:
            with client(endpoint):
                return
        except zenoh.ZError as error:
            if time.monotonic() > deadline:
                raise TimeoutError(f"no router at {endpoint} after {timeout} s: {error}") from None
            time.sleep(0.05)


def start_router(tmp_path: Path, state: Path | None = None, port: int | None = None, timeout: float = 20.0) -> Router:
    """Start `kites router` listening on 127.0.0.1 with its state in ``state`` (default tmp_path/router.msgpack).

    Returns once the router has printed its ready line (after its storage is declared) and a
    client can connect. Its stdout and stderr go to ``tmp_path/router-<port>.out`` and ``.err``
    (see ``router_output``; a restart on the same port overwrites them). With no ``port``,
    a free one is picked (and another if that one was taken in the meantime).
    """
    state = state or tmp_path / "router.msgpack"
    for attempt in range(3):
        chosen = port or free_port()
        endpoint = endpoint_at(chosen)
        out, err = tmp_path / f"router-{chosen}.out", tmp_path / f"router-{chosen}.err"
        with open(out, "wb") as stdout, open(err, "wb") as stderr:
            proc = subprocess.Popen(
                [*ROUTER_COMMAND, "--listen", endpoint, "--state", str(state)],
                cwd=ROOT,
                stdin=subprocess.DEVNULL,
                stdout=stdout,
                stderr=stderr,
            )
        deadline = time.monotonic() + timeout
        try:
            while READY not in out.read_text():
                if proc.poll() is not None:
                    break
                if time.monotonic() > deadline:
                    raise TimeoutError(f"kites router did not start within {timeout} s:\n{err.read_text()}")
                time.sleep(0.05)
            else:
                wait_for_router(endpoint, max(1.0, deadline - time.monotonic()))
                return Router(proc, endpoint)
        except BaseException:
            stop(proc)
            raise
        if port is None and "cannot listen" in err.read_text() and attempt < 2:
            continue  # someone took the free port between our look and the router's bind
        raise RuntimeError(f"kites router exited with {proc.returncode}:\n{err.read_text()}")
    raise AssertionError("unreachable")


@contextlib.contextmanager
def router_running(tmp_path: Path, state: Path | None = None, port: int | None = None):
    """``start_router`` as a context manager: the ``Router`` inside, stopped (SIGTERM) on leaving."""
    running = start_router(tmp_path, state, port)
    try:
        yield running
    finally:
        stop(running.proc)


def stop(proc: subprocess.Popen, timeout: float = 5.0, sig: int = signal.SIGTERM) -> int | None:
    """Send ``sig`` and wait up to ``timeout`` s: the exit status, or None if it had to be killed."""
    if proc.poll() is not None:
        return proc.returncode
    os.kill(proc.pid, sig)
    try:
        return proc.wait(timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(timeout)
        return None


# Where router/install-zenohd.sh puts zenohd and the storage plugin it loads.
ZENOHD_CACHE = Path(os.environ.get("KITES_ZENOHD_CACHE", "/var/cache/kites/zenohd"))
ZENOHD_PLUGIN = "libzenoh_plugin_storage_manager.so"


def zenohd() -> Path:
    """The installed zenohd, with its storage plugin; says what is missing (``missing``) otherwise."""
    binary = ZENOHD_CACHE / "bin" / "zenohd"
    if not binary.exists() or not (ZENOHD_CACHE / "lib" / ZENOHD_PLUGIN).exists():
        missing(f"zenohd is not installed in {ZENOHD_CACHE}: run router/install-zenohd.sh (about 20 minutes)")
    return binary


class Zenohd:
    """A running zenohd (``zenohd_running``); ``stopped`` is its exit status once the block ends (None: killed)."""

    def __init__(self, proc: subprocess.Popen):
        self.proc = proc
        self.stopped: int | None = None


@contextlib.contextmanager
def zenohd_running(config: Path, log_path: Path, endpoint: str, *args: str):
    """zenohd -c ``config`` ``args`` (its log in ``log_path``) until the block ends, stopped by SIGTERM;
    AssertionError with the log's end if ``endpoint`` does not answer within 20 s."""
    command = [str(zenohd()), "-c", str(config), *args, "--plugin-search-dir", str(ZENOHD_CACHE / "lib")]
    with open(log_path, "wb") as log:
        running = Zenohd(subprocess.Popen(command, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT))
    try:
        try:
            wait_for_router(endpoint, timeout=20)
        except TimeoutError:
            raise AssertionError(f"zenohd did not start:\n{log_path.read_text()[-3000:]}") from None
        yield running
    finally:
        running.stopped = stop(running.proc)


def wait_until(predicate, timeout: float = 5.0, interval: float = 0.02):
    """Poll ``predicate`` until it returns something truthy (returned), or raise TimeoutError."""
    deadline = time.monotonic() + timeout
    while True:
        result = predicate()
        if result:
            return result
        if time.monotonic() > deadline:
            raise TimeoutError(f"not true within {timeout} s: {predicate}")
        time.sleep(interval)


def get_all(session: zenoh.Session, selector: str, timeout: float = 2.0) -> dict[str, bytes]:
    """Every value ``get`` returns for ``selector``, by key (errors raise)."""
    values = {}
    for reply in session.get(selector, timeout=timeout):
        if reply.ok is None:
            raise AssertionError(f"get {selector}: error reply {reply.err.payload.to_bytes()!r}")
        values[str(reply.ok.key_expr)] = reply.ok.payload.to_bytes()
    return values


def missing(reason: str) -> None:
    """A test's prerequisite is not installed: skip with the reason on a developer's machine, but
    fail under CI, whose test command installs everything (a skip there would hide a gap)."""
    import pytest

    if os.environ.get("CI"):
        pytest.fail(f"{reason} (CI installs it through ./kites test: see its output)")
    pytest.skip(reason)
