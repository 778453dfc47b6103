"""The viewer binds 127.0.0.1 unless told otherwise (viser's own default is every interface), and `kites up` says so."""

from __future__ import annotations

import re
import socket
import subprocess
import sys

import pytest

from tests import rig
from tests.piece.test_up import Up


def outside_address() -> str:
    """This host's address on its network (not loopback); the route is looked up, nothing is sent."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.connect(("10.255.255.255", 1))
        except OSError:
            pytest.fail("this host has no network interface but loopback: nothing to check the bind against")
        address = s.getsockname()[0]
    assert not address.startswith("127."), address
    return address


def reachable(host: str, port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.settimeout(2.0)
        return s.connect_ex((host, port)) == 0


def test_kites_up_says_where_the_viewer_binds_and_the_network_cannot_reach_it(tmp_path):
    up = Up(tmp_path, "--kites", "1", "--workers", "1")
    try:
        line = up.wait_for(r"^kites up: the viewer binds ")
        assert line == (
            "kites up: the viewer binds 127.0.0.1: only this machine can open it (--host 0.0.0.0 lets the network in)"
        )
        url = up.wait_for(r"^kites up: open http://")
        port = int(re.search(r"http://127\.0\.0\.1:(\d+)", url)[1])
        assert reachable("127.0.0.1", port)
        assert not reachable(outside_address(), port), "the viewer answers on the network without --host"
    finally:
        assert up.stop() == 0


def test_a_viewer_told_to_bind_every_interface_is_reachable_from_the_network(tmp_path, router):
    port = rig.free_port()
    out = tmp_path / "viewer.out"
    with open(out, "wb") as stdout:
        proc = subprocess.Popen([sys.executable, "-m", "piece.cli", "viewer", "--connect", router.endpoint, "--host",
                                 "0.0.0.0", "--port", str(port)], cwd=rig.ROOT, stdin=subprocess.DEVNULL,
                                stdout=stdout, stderr=subprocess.STDOUT)  # fmt: skip
    try:
        rig.wait_until(lambda: "viewer: http://" in out.read_text() or proc.poll() is not None, 60)
        assert proc.poll() is None, out.read_text()
        served = int(re.search(r"viewer: http://0\.0\.0\.0:(\d+)", out.read_text())[1])
        assert reachable(outside_address(), served)
    finally:
        assert rig.stop(proc, timeout=15) == 0
