"""deploy/: zenohd configurations parse, the test CA carries mutual TLS, the ACL keeps the wind the display's."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import time
from pathlib import Path

import pytest
import zenoh

from kite import codec, keys
from tests.fabric import ROOT, free_port, wait_until

DEPLOY = ROOT / "deploy"
CONFIGS = sorted((DEPLOY / "zenohd").glob("*.json5"))
UNITS = sorted((DEPLOY / "systemd").glob("*.service"))


def test_the_deployment_has_its_configurations_and_units():
    assert {p.name for p in CONFIGS} >= {"site-router.json5", "display-router.json5", "tls-display-router.json5",
                                          "tls-site-router.json5", "acl.json5"}  # fmt: skip
    assert {p.name for p in UNITS} == {"kites-router.service", "kites-sim@.service", "kites-viewer.service"}


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.name)
def test_each_zenohd_configuration_parses(path):
    config = zenoh.Config.from_json5(path.read_text())
    assert json.loads(config.get_json("mode")) == "router"


@pytest.mark.parametrize("path", UNITS, ids=lambda p: p.name)
def test_each_unit_runs_a_kites_command_and_restarts_on_failure(path):
    text = path.read_text()
    assert re.search(r"^ExecStart=\S*/kites (router|sim|viewer) ", text, re.M), text
    assert "Restart=on-failure" in text
    if shutil.which("systemd-analyze"):
        done = subprocess.run(["systemd-analyze", "verify", str(path)], capture_output=True, text=True, timeout=60)
        # No kites user or /opt/kites on a test machine: only syntax errors count.
        assert "Unknown section" not in done.stderr and "Unknown key" not in done.stderr, done.stderr


def _certs(tmp_path: Path) -> Path:
    if shutil.which("openssl") is None:
        pytest.fail("openssl is needed (apt-get install openssl)")
    tls = tmp_path / "tls"
    subprocess.run(["sh", str(DEPLOY / "zenohd" / "make-test-certs.sh"), str(tls), "localhost", "site", "stranger"],
                   check=True, capture_output=True, timeout=60)  # fmt: skip
    return tls


def _config(name: str, replace: dict[str, str]) -> zenoh.Config:
    text = (DEPLOY / "zenohd" / name).read_text()
    for old, new in replace.items():
        assert old in text, old
        text = text.replace(old, new)
    return zenoh.Config.from_json5(text)


def _client(endpoint: str, extra: dict) -> zenoh.Session:
    config = zenoh.Config()
    config.insert_json5("mode", '"client"')
    config.insert_json5("connect/endpoints", json.dumps([endpoint]))
    config.insert_json5("scouting/multicast/enabled", "false")
    for key, value in extra.items():
        config.insert_json5(key, json.dumps(value))
    return zenoh.open(config)


def test_the_test_ca_signs_certificates_that_carry_mutual_tls(tmp_path):
    tls = _certs(tmp_path)
    for name in ("display", "site"):
        done = subprocess.run(["openssl", "verify", "-CAfile", str(tls / "ca.pem"), str(tls / f"{name}.pem")],
                              capture_output=True, text=True, timeout=30)  # fmt: skip
        assert done.returncode == 0, done.stderr
    port = free_port()
    router = _config(
        "tls-display-router.json5", {"/etc/kites/tls": str(tls), "tls/0.0.0.0:7448": f"tls/localhost:{port}"}
    )
    endpoint = f"tls/localhost:{port}"

    def tls_of(name: str) -> dict:
        return {"transport/link/tls/root_ca_certificate": str(tls / "ca.pem"), "transport/link/tls/enable_mtls": True,
                "transport/link/tls/connect_certificate": str(tls / f"{name}.pem"),
                "transport/link/tls/connect_private_key": str(tls / f"{name}-key.pem")}  # fmt: skip

    with zenoh.open(router):
        with _client(endpoint, tls_of("site")) as a, _client(endpoint, tls_of("site")) as b:
            got = []
            sub = b.declare_subscriber(keys.WIND, lambda s: got.append(s.payload.to_bytes()))
            try:
                time.sleep(0.3)
                a.put(keys.WIND, codec.encode_wind((1.0, 0.0, 0.0), "site"))
                wait_until(lambda: got, 5)
            finally:
                sub.undeclare()
        no_cert = {"transport/link/tls/root_ca_certificate": str(tls / "ca.pem")}
        with pytest.raises(zenoh.ZError):  # the router asks for a client certificate
            _client(endpoint, no_cert).close()


def test_the_acl_drops_a_sites_wind_and_passes_the_displays(tmp_path):
    users = tmp_path / "users.txt"
    users.write_text("display:display-pw\ntokyo:tokyo-pw\n")
    port = free_port()
    router = _config("acl.json5", {"/etc/kites/users.txt": str(users), "tcp/0.0.0.0:7447": f"tcp/127.0.0.1:{port}"})
    endpoint = f"tcp/127.0.0.1:{port}"

    def login(user: str) -> dict:
        return {"transport/auth/usrpwd/user": user, "transport/auth/usrpwd/password": f"{user}-pw"}

    with zenoh.open(router):
        with _client(endpoint, login("display")) as display, _client(endpoint, login("tokyo")) as tokyo:
            got = []
            sub = display.declare_subscriber(keys.WIND, lambda s: got.append(codec.decode_wind(s.payload.to_bytes())))
            try:
                time.sleep(0.3)
                tokyo.put(keys.WIND, codec.encode_wind((9.0, 0.0, 0.0), "tokyo"))
                with _client(endpoint, login("display")) as wand:
                    wand.put(keys.WIND, codec.encode_wind((2.0, 0.0, 0.0), "display"))
                wait_until(lambda: got, 5)
                time.sleep(0.3)
            finally:
                sub.undeclare()
            assert [w.origin for w in got] == ["display"]
