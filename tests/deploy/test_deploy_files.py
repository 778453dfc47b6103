"""deploy/: zenohd configurations parse, units run kites commands, the test CA signs what TLS needs."""

from __future__ import annotations

import json
import re
import shutil
import subprocess

import pytest
import zenoh

from tests.rig import ROOT

DEPLOY = ROOT / "deploy"
CONFIGS = sorted((DEPLOY / "zenohd").glob("*.json5"))
UNITS = sorted((DEPLOY / "systemd").glob("*.service"))


def test_the_deployment_has_its_configurations_and_units():
    assert {p.name for p in CONFIGS} >= {"site-router.json5", "display-router.json5", "tls-display-router.json5",
                                          "tls-site-router.json5", "quic-display-router.json5"}  # fmt: skip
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


def test_the_quic_client_configuration_parses_as_a_client():
    config = zenoh.Config.from_json5((DEPLOY / "quic-client.json5").read_text())
    assert json.loads(config.get_json("mode")) == "client"
    assert json.loads(config.get_json("connect/endpoints"))[0].startswith("quic/")


def test_the_test_ca_signs_the_routers_and_the_clients_certificates(tmp_path):
    """The mutual-TLS configurations in a real zenohd with these certificates: tests/deploy/test_acl.py."""
    if shutil.which("openssl") is None:
        pytest.fail("openssl is needed (apt-get install openssl)")
    tls = tmp_path / "tls"
    done = subprocess.run(["sh", str(DEPLOY / "zenohd" / "make-test-certs.sh"), str(tls), "localhost"],
                          capture_output=True, text=True, timeout=60)  # fmt: skip
    assert done.returncode == 0, done.stderr
    for name, common_name in (("router", "localhost"), ("display", "display"), ("tokyo", "tokyo")):
        done = subprocess.run(["openssl", "verify", "-CAfile", str(tls / "ca.pem"), str(tls / f"{name}.pem")],
                              capture_output=True, text=True, timeout=30)  # fmt: skip
        assert done.returncode == 0, done.stderr
        subject = subprocess.run(["openssl", "x509", "-noout", "-subject", "-in", str(tls / f"{name}.pem")],
                                 capture_output=True, text=True, timeout=30).stdout  # fmt: skip
        assert subject.strip().endswith(f"CN = {common_name}"), subject
    taken = subprocess.run(["sh", str(DEPLOY / "zenohd" / "make-test-certs.sh"), str(tmp_path / "x"), "h", "router"],
                           capture_output=True, text=True, timeout=60)  # fmt: skip
    assert taken.returncode == 2 and "taken" in taken.stderr
