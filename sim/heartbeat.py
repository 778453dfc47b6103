"""A line every few seconds while something slow lasts, so that whoever waits on a process's output
(``kites up`` gives up on a starting child that says nothing for 120 s) sees that it is alive.

    with Heartbeat(sys.stdout, 10.0, lambda s: f"kites sim w1: still compiling ({s:.0f} s)"):
        compile_everything()

The lines come from a daemon thread that touches nothing but ``out``; none comes after the block.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import TextIO


class Heartbeat:
    """Prints ``line(seconds so far)`` on ``out`` every ``period`` s while the ``with`` block runs."""

    def __init__(self, out: TextIO, period: float, line: Callable[[float], str], name: str = "heartbeat"):
        self.out = out
        self.period = period
        self.line = line
        self.name = name
        self._done = threading.Event()
        self._thread: threading.Thread | None = None

    def __enter__(self) -> Heartbeat:
        started = time.monotonic()

        def beat() -> None:
            while not self._done.wait(self.period):
                print(self.line(time.monotonic() - started), file=self.out, flush=True)

        self._done.clear()
        self._thread = threading.Thread(target=beat, name=self.name, daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *_exc) -> None:
        self._done.set()
        self._thread.join()  # a line being printed is finished, and no other follows
