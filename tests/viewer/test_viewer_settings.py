"""`kites viewer` takes its Zenoh settings from --cfg: a --cfg naming the router's endpoint wins over --connect."""

from __future__ import annotations

import subprocess
import sys

from tests import rig


def test_a_viewer_reaches_the_router_its_cfg_names(tmp_path, router):
    out = tmp_path / "viewer.out"
    nowhere = rig.endpoint_at(rig.free_port())
    with open(out, "wb") as stdout:
        proc = subprocess.Popen([sys.executable, "-m", "piece.cli", "viewer", "--connect", nowhere, "--port",
                                 str(rig.free_port()), "--cfg", f'connect/endpoints:["{router.endpoint}"]'],
                                cwd=rig.ROOT, stdin=subprocess.DEVNULL, stdout=stdout,
                                stderr=subprocess.STDOUT)  # fmt: skip
    try:
        # It serves only once its session is open: on the router, since nothing listens at --connect.
        rig.wait_until(lambda: "viewer: http://" in out.read_text() or proc.poll() is not None, 60)
        assert proc.poll() is None, out.read_text()
        assert "cannot reach" not in out.read_text()
    finally:
        assert rig.stop(proc, timeout=15) == 0, out.read_text()
