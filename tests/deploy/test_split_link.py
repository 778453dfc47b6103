"""fabric.split_link: one session of two links to a router, TCP for reliable messages, UDP for best effort.

Real sessions over loopback; which links a session holds is read from the kernel's socket table
(`ss`), the only place that says which of TCP and UDP zenoh opened.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import threading
import time

import pytest
import zenoh

import fabric
from tests import rig

pytestmark = pytest.mark.skipif(shutil.which("ss") is None, reason="needs ss (iproute2) to see the links")


def _links_to(port: int) -> set[str]:
    """The protocols ("tcp", "udp") of this process's connected sockets to 127.0.0.1:``port``."""
    out = subprocess.run(["ss", "-tunapH"], capture_output=True, text=True, timeout=10).stdout
    return {line.split()[0] for line in out.splitlines()
            if f"pid={os.getpid()}," in line and line.split()[5] == f"127.0.0.1:{port}"}  # fmt: skip


def _router(port: int, pairs: tuple[tuple[str, str], ...]) -> zenoh.Session:
    listen = [f"tcp/127.0.0.1:{port}", f"udp/127.0.0.1:{port}"]
    return fabric.open_session("router", listen=listen, settings=fabric.Settings(pairs=pairs))


def test_a_split_link_holds_a_tcp_and_a_udp_link_and_carries_both_kinds_of_message():
    port = rig.free_port()
    with _router(port, fabric.SPLIT_LINK_ROUTER) as router:
        conf = fabric.config("client", settings=fabric.Settings(pairs=fabric.split_link(f"127.0.0.1:{port}")))
        assert fabric.endpoints(conf, "connect") == [f"tcp/127.0.0.1:{port}?rel=1 + udp/127.0.0.1:{port}?rel=0"]
        got: list[str] = []
        arrived = threading.Event()
        with zenoh.open(conf) as client:
            rig.wait_until(lambda: _links_to(port) == {"tcp", "udp"}, 5)
            subscriber = router.declare_subscriber("split/**", lambda s: (got.append(str(s.key_expr)), arrived.set()))
            try:
                frames = client.declare_publisher("split/frame", reliability=zenoh.Reliability.BEST_EFFORT,
                                                  congestion_control=zenoh.CongestionControl.DROP)  # fmt: skip
                deadline = time.monotonic() + 5
                while "split/frame" not in got and time.monotonic() < deadline:
                    frames.put(b"f")
                    arrived.wait(0.05)
                client.put("split/status", b"s")  # reliable, the default
                rig.wait_until(lambda: "split/status" in got, 5)
                frames.undeclare()
            finally:
                subscriber.undeclare()
        assert "split/frame" in got


def test_a_split_link_client_does_not_open_against_a_router_that_admits_one_link_a_session():
    # zenoh's default max_links is 1: the router refuses the UDP link, and an allOf group opens only
    # when every link is up, so the router's side (SPLIT_LINK_ROUTER) is needed too.
    port = rig.free_port()
    with _router(port, ()):
        pairs = (*fabric.split_link(f"127.0.0.1:{port}"), ("connect/timeout_ms", "2000"))
        with pytest.raises(zenoh.ZError, match="Unable to connect"):
            zenoh.open(fabric.config("client", settings=fabric.Settings(pairs=pairs))).close()


def test_zenohd_with_the_shipped_display_router_configuration_takes_a_split_link(tmp_path):
    rig.zenohd()
    port = rig.free_port()
    text = (rig.ROOT / "deploy" / "zenohd" / "display-router.json5").read_text()
    old = '"tcp/0.0.0.0:7447", "udp/0.0.0.0:7447"'
    assert old in text
    config = tmp_path / "router.json5"
    config.write_text(text.replace(old, f'"tcp/127.0.0.1:{port}", "udp/127.0.0.1:{port}"'))
    with rig.zenohd_running(config, tmp_path / "zenohd.log", rig.endpoint_at(port)):
        conf = fabric.config("client", settings=fabric.Settings(pairs=fabric.split_link(f"127.0.0.1:{port}")))
        got = threading.Event()
        with zenoh.open(conf) as worker, fabric.open_session("client", rig.endpoint_at(port)) as display:
            rig.wait_until(lambda: _links_to(port) >= {"tcp", "udp"}, 5)
            subscriber = display.declare_subscriber("split/frame", lambda _s: got.set())
            try:
                frames = worker.declare_publisher("split/frame", reliability=zenoh.Reliability.BEST_EFFORT)
                deadline = time.monotonic() + 5
                while not got.is_set() and time.monotonic() < deadline:
                    frames.put(b"f")
                    got.wait(0.05)
                frames.undeclare()
            finally:
                subscriber.undeclare()
        assert got.is_set(), "no best-effort frame crossed zenohd from the split link in 5 s"
