"""An NFQUEUE delay line: holds each packet of one netfilter queue for a set time, then accepts it.

This kernel has no netem, so ``kites netlab`` delays a link with an iptables rule on the
receiving namespace's INPUT (``-j NFQUEUE --queue-num N``) and one of these per queue,
run inside that namespace:

    ip netns exec kites-display python -m deploy.delay --queue 1 --control /run/kites-netlab/delay-1.json

Packets are released in arrival order (a link does not reorder), each at
``arrival + delay``; the delay is read from the control file (``{"delay_ms": 50}``) every
``POLL`` s, so a running lab can change it. Uses the ``NetfilterQueue`` package (bindings for
libnetfilter_queue). One thread: verdicts are given on the thread that receives.
"""

from __future__ import annotations

import argparse
import json
import select
import signal
import sys
import time
from collections import deque
from pathlib import Path

POLL = 0.2  # s between looks at the control file
MAX_HELD = 20_000  # packets; beyond this the oldest are let through early rather than the queue overflowing


# What to say when NetfilterQueue cannot be imported: it is the `netlab` extra, and builds against the C library.
NEEDS = (
    "needs the netfilterqueue package for its packet delay: "
    "pip install 'kites[netlab]' (it builds against Debian's libnetfilter-queue-dev)"
)


def netfilterqueue_missing() -> bool:
    """Whether NetfilterQueue cannot be imported: not installed, or its libnetfilter_queue is not."""
    try:
        import netfilterqueue  # noqa: F401
    except ImportError:
        return True
    return False


def _read_delay(path: Path, current: float) -> float:
    try:
        return max(0.0, float(json.loads(path.read_text())["delay_ms"])) / 1e3
    except (OSError, ValueError, KeyError, TypeError):
        return current


def run_queue(queue: int, control: Path) -> int:
    from netfilterqueue import NetfilterQueue

    held: deque = deque()  # (release at, monotonic s; packet)
    delay = _read_delay(control, 0.0)
    stop = []

    def on_packet(packet) -> None:
        release = time.monotonic() + delay
        if held and held[-1][0] > release:
            release = held[-1][0]  # a shorter delay set meanwhile must not reorder the link
        held.append((release, packet))

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.append(True))
    nfq = NetfilterQueue()
    nfq.bind(queue, on_packet, max_len=MAX_HELD)
    fd = nfq.get_fd()
    print(f"kites delay: queue {queue} delaying {delay * 1e3:g} ms", flush=True)
    next_poll = time.monotonic() + POLL
    try:
        while not stop:
            now = time.monotonic()
            while held and (held[0][0] <= now or len(held) > MAX_HELD):
                held.popleft()[1].accept()
            wait = min(next_poll, held[0][0] if held else next_poll) - now
            try:
                ready, _, _ = select.select([fd], [], [], max(wait, 0.0))
            except InterruptedError:
                continue
            if ready:
                nfq.run(block=False)
            if time.monotonic() >= next_poll:
                delay = _read_delay(control, delay)
                next_poll = time.monotonic() + POLL
    finally:
        for _, packet in held:
            packet.accept()
        nfq.unbind()
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m deploy.delay", description=__doc__.split("\n")[0])
    parser.add_argument("--queue", type=int, required=True, help="netfilter queue number")
    parser.add_argument("--control", type=Path, required=True, help='JSON file {"delay_ms": ...}, re-read every 0.2 s')
    args = parser.parse_args(argv)
    if netfilterqueue_missing():
        print(f"kites delay: {NEEDS}", file=sys.stderr)
        return 2
    return run_queue(args.queue, args.control)


if __name__ == "__main__":
    sys.exit(main())
