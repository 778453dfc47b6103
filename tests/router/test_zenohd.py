"""router/zenohd.json5 and router/install-zenohd.sh: zenohd in the role of `kites router`.

The config is checked with zenoh's own parser (the Python package embeds zenoh 1.10.2's), and
against kite/keys.py; zenohd itself runs only where router/install-zenohd.sh has installed it.
"""

import json
import os
import subprocess
from pathlib import Path

import zenoh

import fabric as session_config
from kite import codec, keys
from tests import rig

ROUTER = Path(__file__).resolve().parents[2] / "router"
CONFIG = ROUTER / "zenohd.json5"
INSTALL = ROUTER / "install-zenohd.sh"
DEFAULT_CACHE = "/var/cache/kites/zenohd"
PLUGIN = rig.ZENOHD_PLUGIN


def test_the_zenohd_config_holds_the_stored_keys_in_memory_on_the_default_endpoint():
    config = zenoh.Config.from_file(str(CONFIG))

    def get(key):  # zenoh returns JSON text
        return json.loads(config.get_json(key))

    assert get("mode") == "router"
    assert get("listen/endpoints") == [session_config.DEFAULT_ENDPOINT]
    assert get("plugins_loading/enabled") is True
    assert f"{DEFAULT_CACHE}/lib" in get("plugins_loading/search_dirs")
    storages = get("plugins/storage_manager/storages").values()
    assert sorted(s["key_expr"] for s in storages) == sorted(keys.STORED)
    assert all(s["volume"] == "memory" for s in storages)


def test_the_install_script_parses_and_shares_the_config_default_cache():
    subprocess.run(["bash", "-n", str(INSTALL)], check=True, timeout=10)
    assert f"KITES_ZENOHD_CACHE:-{DEFAULT_CACHE}}}" in INSTALL.read_text()


def test_the_install_script_does_nothing_when_both_are_cached(tmp_path):
    (tmp_path / "bin").mkdir()
    (tmp_path / "lib").mkdir()
    zenohd = tmp_path / "bin" / "zenohd"
    zenohd.write_text("#!/bin/sh\necho zenohd v1.10.2\n")
    zenohd.chmod(0o755)
    (tmp_path / "lib" / PLUGIN).write_bytes(b"")
    env = {**os.environ, "KITES_ZENOHD_CACHE": str(tmp_path), "PATH": "/usr/bin:/bin"}  # no cargo: it must not build
    done = subprocess.run(["bash", str(INSTALL)], env=env, capture_output=True, text=True, timeout=10)
    assert done.returncode == 0, done.stderr
    assert "already in" in done.stderr


def test_zenohd_with_the_config_stores_the_wind_for_a_late_client(tmp_path):
    endpoint = rig.endpoint_at(rig.free_port())
    with rig.zenohd_running(CONFIG, tmp_path / "zenohd.log", endpoint, "-l", endpoint) as zenohd:
        wind = codec.encode_wind((1.0, 2.0, 0.0), "zenohd")
        with rig.client(endpoint) as session:
            session.put(keys.WIND, wind)
            rig.wait_until(lambda: rig.get_all(session, keys.WIND) == {keys.WIND: wind})
        with rig.client(endpoint) as session:  # a fresh client
            assert rig.get_all(session, keys.WIND) == {keys.WIND: wind}
    assert zenohd.stopped is not None, "zenohd did not stop on SIGTERM"
