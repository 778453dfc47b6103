"""deploy/zenohd/quic-display-router.json5 in a real zenohd: QUIC with mutual TLS over loopback.

The router runs the shipped configuration (only paths and ports changed); clients open their
sessions the way `kites sim --zenoh-config deploy/quic-client.json5` does (fabric.config on
the shipped client file, paths and endpoint changed). A client with the Kites CA's certificate
gets a frame through to a subscriber on the router's loopback TCP; one without a certificate, and
one whose certificate another CA signed, are refused while connecting.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import threading
import time
from pathlib import Path

import pytest
import zenoh

import fabric
from kite import codec, keys
from tests import rig

DEPLOY = rig.ROOT / "deploy" / "zenohd"


def _shipped(name: str, changes: dict[str, str], to: Path) -> Path:
    """The shipped configuration ``name`` with ``changes`` made (each must be there), written to ``to``."""
    text = (DEPLOY / name).read_text()
    for old, new in changes.items():
        assert old in text, f"{name} no longer has {old!r}"
        text = text.replace(old, new)
    to.write_text(text)
    return to


class Router:
    def __init__(self, tmp: Path, tls_dir: Path, quic: str, tcp: str):
        self.tmp, self.tls_dir, self.quic, self.tcp = tmp, tls_dir, quic, tcp

    def client_settings(self, name: str, tls_dir: Path | None = None) -> fabric.Settings:
        """quic-client.json5 showing ``name``'s certificate from ``tls_dir`` (default: the Kites CA's)."""
        tls_dir = tls_dir or self.tls_dir
        path = _shipped("../quic-client.json5", {"/etc/kites/tls/ca.pem": str(self.tls_dir / "ca.pem"),
                                              "/etc/kites/tls/tokyo": str(tls_dir / name),
                                              "quic/display.example.org:7448": self.quic},
                        self.tmp / f"client-{name}-{tls_dir.name}.json5")  # fmt: skip
        return fabric.Settings(file=path)


@pytest.fixture(scope="module")
def router(tmp_path_factory):
    rig.zenohd()
    if shutil.which("openssl") is None:
        rig.missing("openssl is needed for the test certificates (apt-get install openssl)")
    tmp = tmp_path_factory.mktemp("quic")
    for tls_dir, names in ((tmp / "tls", ("tokyo",)), (tmp / "other-ca", ("tokyo",))):
        subprocess.run(["sh", str(DEPLOY / "make-test-certs.sh"), str(tls_dir), "localhost", *names],
                       check=True, capture_output=True, timeout=60)  # fmt: skip
    quic_port, tcp_port = rig.free_port(), rig.free_port()  # a free TCP port; QUIC takes the same number on UDP
    config = _shipped("quic-display-router.json5", {"/etc/kites/tls": str(tmp / "tls"),
                                                    "quic/0.0.0.0:7448": f"quic/localhost:{quic_port}",
                                                    "tcp/127.0.0.1:7447": rig.endpoint_at(tcp_port)},
                      tmp / "router.json5")  # fmt: skip
    with rig.zenohd_running(config, tmp / "zenohd.log", rig.endpoint_at(tcp_port)):
        yield Router(tmp, tmp / "tls", f"quic/localhost:{quic_port}", rig.endpoint_at(tcp_port))


def test_a_client_with_the_kites_ca_certificate_gets_a_frame_through_over_quic(router):
    frame = codec.encode_frame("tokyo", "tokyo-1", 7, 0.0, time.time(), 2, 3, [[0.0, 0.0, float(i)] for i in range(6)])
    got = threading.Event()
    seqs: list[int] = []

    def on_frame(sample) -> None:
        seqs.append(codec.decode_frame_header(sample.payload.to_bytes()).seq)
        got.set()

    settings = router.client_settings("tokyo")
    conf = fabric.config("client", settings=settings)
    assert fabric.endpoints(conf, "connect") == [router.quic]  # the file's endpoint: nothing else to reach
    with fabric.open_session("client", router.tcp) as display, zenoh.open(conf) as worker:
        subscriber = display.declare_subscriber(keys.FRAMES_ALL, on_frame)
        try:
            assert worker.info.routers_zid(), "the QUIC client has no router"
            publisher = worker.declare_publisher(keys.frame("tokyo", "tokyo-1"))
            deadline = time.monotonic() + 5
            while not got.is_set() and time.monotonic() < deadline:  # until the subscription has reached it
                publisher.put(frame)
                got.wait(0.1)
            publisher.undeclare()
        finally:
            subscriber.undeclare()
    assert seqs and seqs[0] == 7, "no frame crossed the QUIC link in 5 s"


@pytest.mark.parametrize("who", ["no certificate", "another CA's certificate"])
def test_a_client_without_a_kites_certificate_is_refused(router, who):
    settings = router.client_settings("tokyo", None if who == "no certificate" else router.tmp / "other-ca")
    conf = fabric.config("client", settings=settings)
    if who == "no certificate":
        for key in ("connect_certificate", "connect_private_key"):
            conf.insert_json5(f"transport/link/tls/{key}", "null")
        conf.insert_json5("transport/link/tls/enable_mtls", "false")
    assert json.loads(conf.get_json("transport/link/tls/enable_mtls")) is (who != "no certificate")
    with pytest.raises(zenoh.ZError, match="Unable to connect"):  # the handshake failed, not the configuration
        zenoh.open(conf).close()
