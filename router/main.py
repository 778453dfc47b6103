"""`kites router`: the Zenoh router the others meet at, hosting the wind storage (kiteServer).

It runs Zenoh's router in this process (the Python runtime has a router mode) and the
storage of ``router.storage`` on it, prints one line saying where it listens and where the
state lives, and runs until SIGINT or SIGTERM. Then it undeclares the storage's subscribers
and queryables, writes the state and closes the session, in that order, and exits 0. Its session
configuration comes from ``fabric.config`` like every other process's (``--zenoh-config``, ``--cfg``). Exit
status 2: a --listen that is not a Zenoh endpoint, or a bad Zenoh setting; 1: it cannot listen there (the port is
taken), or cannot read the state file (a directory, no permission), or could not write it
when stopping.
"""

from __future__ import annotations

import argparse
import errno
import logging
import os
import re
import select
import signal
import socket
import sys
from pathlib import Path

import zenoh

import fabric
from router.storage import Storage

log = logging.getLogger("kites.router")

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


def default_state_path() -> Path:
    """``$XDG_STATE_HOME/kites/router.msgpack``, or ``~/.local/state/kites/router.msgpack``."""
    base = os.environ.get("XDG_STATE_HOME") or Path.home() / ".local" / "state"
    return Path(base) / "kites" / "router.msgpack"


class StopSignals:
    """SIGINT and SIGTERM, caught from entering until leaving, so the main thread can wait for one.

    The signal's number reaches a socket through ``signal.set_wakeup_fd``, whichever thread
    the kernel delivers it to (Zenoh runs threads of its own), so ``wait`` blocks without
    polling and cannot miss a signal that arrived before it was called. Leaving restores the
    previous handlers: a second Ctrl-C during a slow shutdown interrupts as usual.
    """

    def __enter__(self) -> StopSignals:
        self._read, self._write = socket.socketpair()
        self._read.setblocking(False)
        self._write.setblocking(False)
        self._old_fd = signal.set_wakeup_fd(self._write.fileno(), warn_on_full_buffer=False)
        self._old = {sig: signal.signal(sig, lambda *_: None) for sig in STOP_SIGNALS}
        return self

    def wait(self) -> signal.Signals:
        """Block until a stop signal arrives; which one."""
        while True:
            select.select([self._read], [], [])
            try:
                data = self._read.recv(64)
            except BlockingIOError:
                continue
            for number in reversed(data):
                if number in STOP_SIGNALS:
                    return signal.Signals(number)

    def __exit__(self, *_exc) -> None:
        for sig, handler in self._old.items():
            signal.signal(sig, handler)
        signal.set_wakeup_fd(self._old_fd)
        self._read.close()
        self._write.close()


# In zenoh's "cannot listen" error: the endpoint it failed on and the OS error.
_BOUND_TO = re.compile(r"bound to (\S+): \[")
_OS_ERROR = re.compile(r"\(os error (\d+)\)")


def cannot_listen(error: zenoh.ZError, listen: list[str]) -> str:
    """One plain line for a session that could not listen, e.g. "cannot listen on tcp/127.0.0.1:7447: address in use".

    zenoh's message names the endpoint and the OS error among the paths of its Rust sources; this keeps the
    first two and drops the paths.
    """
    text = str(error)
    bound, os_error = _BOUND_TO.search(text), _OS_ERROR.search(text)
    where = bound[1] if bound else ", ".join(listen)
    if os_error is None:
        return f"cannot listen on {where}: {fabric.zenoh_reason(error)}"
    number = int(os_error[1])
    reason = "address in use" if number == errno.EADDRINUSE else os.strerror(number).lower()
    return f"cannot listen on {where}: {reason}"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--listen",
        action="extend",
        nargs="+",
        metavar="ENDPOINT",
        help=f"Zenoh endpoint(s) to listen on (default: the Zenoh settings' listen/endpoints, else "
        f"{fabric.DEFAULT_ENDPOINT}); repeatable",
    )
    parser.add_argument(
        "--state",
        type=Path,
        metavar="PATH",
        help=f"the storage's state file (default {default_state_path()})",
    )
    fabric.add_zenoh_arguments(parser)


def run(args: argparse.Namespace) -> int:
    if not logging.getLogger().handlers:
        logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    zenoh.init_log_from_env_or("error")
    state = (args.state or default_state_path()).expanduser()
    # Signals are caught from here on, so a SIGTERM during start-up still stops cleanly.
    with StopSignals() as stop:
        try:
            config = fabric.config("router", listen=args.listen, settings=args.zenoh_settings)
        except zenoh.ZError as error:
            print(f"kites router: --listen: not a Zenoh endpoint: {fabric.zenoh_reason(error)}", file=sys.stderr)
            return 2
        listen = fabric.endpoints(config, "listen")
        try:
            session = zenoh.open(config)
        except zenoh.ZError as error:
            print(f"kites router: {cannot_listen(error, listen)}", file=sys.stderr)
            return 1
        with session:
            try:
                storage = Storage(session, state)
            except OSError as error:
                print(f"kites router: cannot read the state file {state}: {error}", file=sys.stderr)
                return 1
            with storage:
                print(
                    f"kites router: listening on {', '.join(listen)}; state in {state} ({len(storage)} values)",
                    flush=True,
                )
                received = stop.wait()
                log.info("%s: stopping", received.name)
        if storage.rejections.total:
            log.info("dropped %d messages: %s", storage.rejections.total, storage.rejections.as_dict())
        if not storage.saved:
            print(f"kites router: stopped, but the last values could not be written to {state}", file=sys.stderr)
            return 1
        log.info("stopped; %d values in %s", len(storage), state)
    return 0
