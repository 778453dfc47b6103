"""deploy/zenohd/tls-display-router.json5 in a real zenohd: mutual TLS, and access control by certificate.

zenohd runs the shipped configuration (only its paths and ports changed) with its storage of
the wind and the scene; Python clients show certificates from deploy/zenohd/make-test-certs.sh
whose common names are display, chicago (worker a), tokyo (worker b) and stranger (a valid
certificate no rule names). Every "nothing arrived" is checked causally: the denied message
is followed, on the same session, by an allowed one, and only once that one has arrived is
the denied one's absence asserted (a session's messages at one priority arrive in order).
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import subprocess
import time
from pathlib import Path

import pytest
import zenoh

from kite import codec, keys
from tests import rig
from tests.fuzz.payloads import DISPLAY_STATUS, STATUS
from tests.sim import workers

DEPLOY = rig.ROOT / "deploy" / "zenohd"
CONFIG = DEPLOY / "tls-display-router.json5"
NAMES = ("display", "chicago", "tokyo", "stranger")


class Router:
    def __init__(self, tls_dir: Path, tls: str, tcp: str):
        self.tls_dir, self.tls, self.tcp = tls_dir, tls, tcp

    def client(self, name: str | None) -> zenoh.Session:
        """A client over TLS showing ``name``'s certificate (None: none), or over loopback TCP for "tcp"."""
        conf = zenoh.Config()
        conf.insert_json5("mode", '"client"')
        conf.insert_json5("scouting/multicast/enabled", "false")
        if name == "tcp":
            conf.insert_json5("connect/endpoints", json.dumps([self.tcp]))
            return zenoh.open(conf)
        conf.insert_json5("connect/endpoints", json.dumps([self.tls]))
        conf.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(self.tls_dir / "ca.pem")))
        if name is not None:
            conf.insert_json5("transport/link/tls/enable_mtls", "true")
            conf.insert_json5("transport/link/tls/connect_certificate", json.dumps(str(self.tls_dir / f"{name}.pem")))
            conf.insert_json5("transport/link/tls/connect_private_key",
                              json.dumps(str(self.tls_dir / f"{name}-key.pem")))  # fmt: skip
        return zenoh.open(conf)


@pytest.fixture(scope="module")
def router(tmp_path_factory):
    rig.zenohd()
    if shutil.which("openssl") is None:
        rig.missing("openssl is needed for the test certificates (apt-get install openssl)")
    tmp = tmp_path_factory.mktemp("acl")
    tls_dir = tmp / "tls"
    subprocess.run(["sh", str(DEPLOY / "make-test-certs.sh"), str(tls_dir), "localhost", *NAMES],
                   check=True, capture_output=True, timeout=60)  # fmt: skip
    tls_port, tcp_port = rig.free_port(), rig.free_port()
    text = CONFIG.read_text()
    for old, new in {"/etc/kites/tls": str(tls_dir), "tls/0.0.0.0:7448": f"tls/localhost:{tls_port}",
                     "tcp/127.0.0.1:7447": f"tcp/127.0.0.1:{tcp_port}"}.items():  # fmt: skip
        assert old in text, old
        text = text.replace(old, new)
    config = tmp / "router.json5"
    config.write_text(text)
    with rig.zenohd_running(config, tmp / "zenohd.log", rig.endpoint_at(tcp_port)):
        yield Router(tls_dir, f"tls/localhost:{tls_port}", rig.endpoint_at(tcp_port))


class Inbox:
    """A callback subscriber's samples by key, with a wait; undeclared on leaving."""

    def __init__(self, session: zenoh.Session, expr: str):
        self.got: list[tuple[str, bytes]] = []
        self._sub = session.declare_subscriber(expr, lambda s: self.got.append((str(s.key_expr), s.payload.to_bytes())))

    def __enter__(self) -> Inbox:
        time.sleep(0.3)  # the declaration reaches the router and the publishers' sessions
        return self

    def __exit__(self, *_exc) -> None:
        self._sub.undeclare()

    def keys(self) -> list[str]:
        return [k for k, _ in self.got]

    def wait_for(self, key: str, timeout: float = 5.0) -> None:
        rig.wait_until(lambda: key in self.keys(), timeout)


def stored_wind(session: zenoh.Session) -> codec.Wind | None:
    values = rig.get_all(session, keys.WIND)
    return codec.decode_wind(values[keys.WIND]) if keys.WIND in values else None


def status_of(worker: str, *kites: str) -> bytes:
    return codec.encode_status(dataclasses.replace(STATUS, worker=worker, kites=kites))


def _marker(session: zenoh.Session, worker: str) -> str:
    """Put an allowed status on ``worker``'s own key; the key to wait for."""
    key = keys.status(worker)
    session.put(key, status_of(worker))
    return key


def test_a_client_without_a_certificate_cannot_connect(router):
    with pytest.raises(zenoh.ZError):
        router.client(None).close()


def test_only_the_display_sets_the_stored_wind(router):
    with router.client("display") as display, router.client("chicago") as chicago, router.client("tcp") as local:
        display.put(keys.WIND, codec.encode_wind((2.0, 0.0, 0.0), "display"))
        rig.wait_until(lambda: (w := stored_wind(display)) is not None and w.origin == "display")
        with Inbox(display, keys.WIND) as winds, Inbox(display, keys.STATUS_ALL) as status:
            for who, session in (("chicago", chicago), ("stranger", None)):
                if session is None:
                    with router.client("stranger") as stranger:
                        stranger.put(keys.WIND, codec.encode_wind((9.0, 0.0, 0.0), who))
                        stranger.put(keys.status("stranger"), status_of("stranger"))
                        time.sleep(0.5)  # the stranger may publish nothing: no marker can pass
                    continue
                session.put(keys.WIND, codec.encode_wind((9.0, 0.0, 0.0), who))
                session.delete(keys.WIND)  # nor may it take the wind away
                status.wait_for(_marker(session, who))
            assert winds.got == [], "a worker's or a stranger's wind reached the display"
            assert stored_wind(local).origin == "display", "a denied wind replaced the stored one"
            assert keys.status("stranger") not in status.keys()
            # The worker hears the wind (subscribe and get) and the display's own processes on
            # this host (loopback TCP) count as the display.
            assert stored_wind(chicago).velocity == (2.0, 0.0, 0.0)
            local.put(keys.WIND, codec.encode_wind((0.0, 3.0, 0.0), "local"))
            rig.wait_until(lambda: [codec.decode_wind(p).origin for _, p in winds.got] == ["local"])
            rig.wait_until(lambda: stored_wind(chicago).origin == "local")


def test_a_worker_publishes_only_under_its_own_keys(router):
    frame = codec.encode_frame(
        "chicago", "chicago-1", 0, 0.0, time.time(), 2, 3, [[0.0, 0.0, float(i)] for i in range(6)]
    )
    with router.client("display") as display, router.client("chicago") as chicago, router.client("tokyo") as tokyo:
        with Inbox(display, "kites/**") as seen, Inbox(tokyo, "kites/sim/tokyo/**") as tokyo_hears:
            chicago.put(keys.frame("chicago", "chicago-1"), frame)
            chicago.put(keys.scene("chicago-1"), codec.encode_map({"kite": "chicago-1", "worker": "chicago"}))
            chicago.put(keys.frame("tokyo", "tokyo-1"), frame)  # as worker b: denied
            chicago.put(keys.status("tokyo"), status_of("tokyo", "tokyo-1"))
            chicago.put(keys.anchor("tokyo", "tokyo-1"), codec.encode_anchor((0.0, 0.0, 9.0)))
            chicago.put(keys.scene("tokyo-1"), codec.encode_map({"kite": "tokyo-1", "worker": "chicago"}))
            chicago.put(keys.camera("display-1"), codec.encode_camera((0, 0, 1), (1, 0, 0, 0), 1.0, (0, 0, 0)))
            chicago.put(keys.display_status("display"), codec.encode_display_status(DISPLAY_STATUS))  # as a viewer
            seen.wait_for(_marker(chicago, "chicago"))
            assert seen.keys() == [keys.frame("chicago", "chicago-1"), keys.scene("chicago-1"), keys.status("chicago")]
            assert tokyo_hears.got == []
            stored = rig.get_all(display, keys.SCENE_ALL)
            assert set(stored) == {keys.scene("chicago-1")}, "a worker stored a scene entry of another's kite"
            # What the display sends a worker reaches it: a grab of tokyo's kite.
            display.put(keys.anchor("tokyo", "tokyo-1"), codec.encode_anchor((0.0, 0.0, 2.0), origin="display"))
            tokyo_hears.wait_for(keys.anchor("tokyo", "tokyo-1"))
            assert codec.decode_anchor(tokyo_hears.got[0][1]).origin == "display"


def test_a_real_worker_behind_its_site_router_flies_and_cannot_set_the_wind(router, tmp_path):
    """tls-site-router.json5 (tokyo's certificate) linked to the display's router, a real `kites sim`
    named tokyo behind it: its frames and scene entries reach the display, the display's wind reaches
    its kites, and a wind put at the site stops at the display's router."""
    text = (DEPLOY / "tls-site-router.json5").read_text()
    site_port = rig.free_port()
    for old, new in {"/etc/kites/tls": str(router.tls_dir), "tls/display.example.org:7448": router.tls,
                     "tcp/0.0.0.0:7447": rig.endpoint_at(site_port)}.items():  # fmt: skip
        assert old in text, old
        text = text.replace(old, new)
    site_endpoint = rig.endpoint_at(site_port)
    with zenoh.open(zenoh.Config.from_json5(text)), router.client("display") as display:
        with Inbox(display, "kites/**") as seen:
            worker = workers.start_worker(tmp_path, site_endpoint, "tokyo", rig.ROOT / "scenes" / "igrid2002.toml",
                                          "--site", "Tokyo", "--kites-of", "Tokyo")  # fmt: skip
            try:
                seen.wait_for(keys.frame("tokyo", "tokyo-1"), timeout=10)
                rig.wait_until(lambda: keys.scene("tokyo-1") in rig.get_all(display, keys.SCENE_ALL))
                display.put(keys.WIND, codec.encode_wind((0.0, 4.0, 0.0), "display", time.time()))
                with workers.Watch(site_endpoint, "tokyo") as watch:
                    watch.wait_status(lambda s: s.wind == (0.0, 4.0, 0.0), timeout=10)
                    with rig.client(site_endpoint) as at_site:  # someone on the site's network
                        at_site.put(keys.WIND, codec.encode_wind((0.0, -7.0, 0.0), "site", time.time()))
                        # The site's own worker hears it (the site's router is not the display's) ...
                        watch.wait_status(lambda s: s.wind == (0.0, -7.0, 0.0), timeout=10)
                        status_key = _marker(at_site, "tokyo")
                    seen.wait_for(status_key)
                # ... but the display's router drops it: the stored wind and the display are untouched.
                assert [codec.decode_wind(p).origin for k, p in seen.got if k == keys.WIND] == ["display"]
                assert stored_wind(display).origin == "display"
            finally:
                rig.stop(worker.proc)
