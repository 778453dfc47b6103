"""A worker's Zenoh session: opening it, what the worker declares on it, and whether a router is there.

    session = open_client(client_config("tcp/127.0.0.1:7447", settings), stop)   # None once stopped
    link = Link(session, "w1")       # command subscribers, the control queryable, the status publisher
    link.announce()                  # the liveliness token, once the worker flies
    for sample in drain(link.anchors): ...
    link.undeclare()                 # before the session closes

The subscribers and the queryable use ring channels, drained once a frame on the loop thread
(``drain``): Zenoh's threads only queue, a command is applied whole between two steps, and a
ring channel bounds the work a flood of commands can cause per frame (the oldest are dropped).
The wind's subscriber (``sim.wind``) and the frames' publishers (``sim.frames``) are declared
by their own pieces.

**Reconnection** (measured with zenoh 1.10.2): a client session whose router restarts
reconnects by itself (zenoh retries every 1 s, backing off to 4 s) and re-declares its
subscribers, queryable, publishers and liveliness token; nothing needs reopening. The worker
notices a router come back (``Router.check``: ``session.info.routers_zid()``, checked every
frame, 0.4 us) and then puts its scene entries again (a router may have restarted empty) and
asks the storage for the wind again (it may have changed while the worker was away). Until the
first connection ``zenoh.open`` fails at once; ``open_client`` retries every second
(``fabric.open_with_retries``).
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Iterator

import zenoh

import fabric
from kite import keys

log = logging.getLogger("kites.sim")

OPEN_RETRY = 1.0  # s between attempts to reach the router before the first connection
OPEN_TIMEOUT_MS = 1000  # how long one attempt waits for the router
COMMAND_QUEUE = 256  # samples per subscriber between two frames; older ones are dropped
CONTROL_QUEUE = 64


def client_config(connect: str | None, settings: fabric.Settings) -> zenoh.Config:
    """The worker's session configuration: the router at ``connect`` (None: where ``settings``
    say, else ``fabric.DEFAULT_ENDPOINT``), each attempt waiting ``OPEN_TIMEOUT_MS``."""
    return fabric.config("client", connect, connect_timeout_ms=OPEN_TIMEOUT_MS, settings=settings)


def open_client(conf: zenoh.Config, stop: threading.Event) -> zenoh.Session | None:
    """A client session on ``conf`` (``client_config``), retried every ``OPEN_RETRY`` s and never
    given up; None once ``stop`` is set. The first failure is logged once, naming the endpoints."""
    where = ", ".join(fabric.endpoints(conf, "connect"))

    def on_wait(error: zenoh.ZError) -> None:
        log.warning("no router at %s yet (%s); retrying every %g s", where, fabric.zenoh_reason(error), OPEN_RETRY)

    return fabric.open_with_retries(conf, stop, every=OPEN_RETRY, on_wait=on_wait)


class Link:
    """What a worker listens to and says on its session, but the wind and the frames; see the module docstring."""

    def __init__(self, session: zenoh.Session, worker: str):
        self.session = session
        self.worker = worker
        ring = zenoh.handlers.RingChannel
        self.anchors = session.declare_subscriber(keys.anchors_of(worker), ring(COMMAND_QUEUE))
        self.imagery = session.declare_subscriber(keys.imagery_of(worker), ring(COMMAND_QUEUE))
        self.control = session.declare_queryable(keys.control(worker), ring(CONTROL_QUEUE))
        self.cameras = session.declare_subscriber(keys.CAMERAS_ALL, ring(COMMAND_QUEUE))
        self.displays = session.liveliness().declare_subscriber(keys.ALIVE_DISPLAYS, ring(COMMAND_QUEUE), history=True)
        self.status = session.declare_publisher(keys.status(worker))
        self.token: zenoh.LivelinessToken | None = None

    def announce(self) -> None:
        """Declare the worker alive (``kites/alive/sim/<worker>``): from ready to stop."""
        self.token = self.session.liveliness().declare_token(keys.alive_sim(self.worker))

    def undeclare(self) -> None:
        """The token first (the worker is gone before it stops listening), then everything else."""
        if self.token is not None:
            self.token.undeclare()
            self.token = None
        for entity in (self.anchors, self.imagery, self.cameras, self.displays, self.control, self.status):
            entity.undeclare()


class Router:
    """Whether the worker reaches a router, and how often it found one again; see "Reconnection"."""

    def __init__(self, worker: str, connect: str):
        self.worker = worker
        self.connect = connect
        self.connected = False
        self.reconnects = 0

    def start(self, session: zenoh.Session) -> None:
        """The first look, on a new session: not a reconnection."""
        self.connected = bool(session.info.routers_zid())

    def check(self, session: zenoh.Session, wind) -> bool:
        """Look (0.4 us); True when a router came back since the last look. ``wind``: flown meanwhile, to say so."""
        connected = bool(session.info.routers_zid())
        if connected == self.connected:
            return False
        self.connected = connected
        if not connected:
            log.warning("%s: lost the router at %s; flying on in wind %s", self.worker, self.connect, list(wind))
            return False
        self.reconnects += 1
        log.info("%s: reconnected to %s", self.worker, self.connect)
        return True


def drain(handler) -> Iterator:
    """What a channel holds now, without waiting."""
    while (item := handler.try_recv()) is not None:
        yield item
