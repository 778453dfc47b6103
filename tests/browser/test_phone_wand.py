"""The phone's wand (viewer/phone.py) in a real chromium, over the TLS option, against a real viewer and
router: the page's orientation, emulated through chromium's DevTools protocol (playwright has no
device-orientation option of its own), turns the stored wind."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
import urllib.request

import numpy as np
import pytest

from kite import codec, keys
from tests import rig
from tests.browser import screen
from viewer.phone import BadOrientation, top_edge, wind_of


@pytest.fixture(scope="module")
def phone(tmp_path_factory):
    """(the router, the wand's https URL): a viewer serving /wand with a self-signed pair made for it."""
    tmp = tmp_path_factory.mktemp("phone")
    router = rig.start_router(tmp)
    port = rig.free_port()
    env = dict(os.environ, HOME=str(tmp))  # the self-signed pair goes to this HOME's ~/.cache/kites/tls
    out = tmp / "viewer.out"
    with open(out, "wb") as stdout, open(tmp / "viewer.err", "wb") as stderr:
        argv = [sys.executable, "-m", "piece.cli", "viewer", "--connect", router.endpoint, "--port",
                str(rig.free_port()), "--phone-port", str(port), "--tls", "self-signed"]  # fmt: skip
        viewer = subprocess.Popen(argv, cwd=rig.ROOT, env=env, stdin=subprocess.DEVNULL, stdout=stdout, stderr=stderr)
    try:
        rig.wait_until(lambda: "the phone's wand at" in out.read_text() or viewer.poll() is not None, 90)
        assert viewer.poll() is None, (tmp / "viewer.err").read_text()[-2000:]
        assert (tmp / ".cache" / "kites" / "tls" / "kites-wand.crt").is_file()
        yield router, f"https://127.0.0.1:{port}/wand"
    finally:
        rig.stop(viewer, timeout=15)
        rig.stop(router.proc)


def stored(session) -> codec.Wind | None:
    got = rig.get_all(session, keys.WIND)
    return codec.decode_wind(got[keys.WIND]) if keys.WIND in got else None


def test_the_phones_orientation_turns_the_stored_wind_within_half_a_second(phone):
    router, url = phone
    with rig.client(router.endpoint) as session, screen.chromium() as browser:
        context = browser.new_context(ignore_https_errors=True, viewport={"width": 390, "height": 800})
        page = context.new_page()
        page.goto(url)
        assert "Kites: the wind wand" in page.content()
        devtools = context.new_cdp_session(page)
        page.click("#start")
        turns = [((90.0, 0.0, 0.0), (-4.0, 0.0, 0.0)), ((0.0, 90.0, 0.0), (0.0, 0.0, 4.0)),
                 ((180.0, 0.0, 0.0), (0.0, -4.0, 0.0))]  # fmt: skip
        for (alpha, beta, gamma), expected in turns:
            started = time.monotonic()
            devtools.send("DeviceOrientation.setDeviceOrientationOverride", {"alpha": alpha, "beta": beta,
                                                                             "gamma": gamma})  # fmt: skip

            def turned(e=expected):
                wind = stored(session)
                return wind is not None and np.allclose(wind.velocity, e, atol=0.05) and wind

            wind = rig.wait_until(turned, 5.0, 0.01)
            took = time.monotonic() - started
            assert wind.origin == "phone"
            assert took < 0.5, f"the stored wind turned {took:.2f} s after the phone did"
        page.fill("#speed", "10")  # the slider: the speed, along the same direction
        page.dispatch_event("#speed", "input")
        rig.wait_until(lambda: (w := stored(session)) is not None and np.allclose(w.velocity, (0.0, -10.0, 0.0),
                                                                                  atol=0.05), 5.0)  # fmt: skip
        assert "wind" in page.text_content("#state")
        context.close()


def test_a_bad_orientation_is_refused_with_its_reason_and_changes_nothing(phone):
    router, url = phone
    import ssl

    insecure = ssl.create_default_context()
    insecure.check_hostname, insecure.verify_mode = False, ssl.CERT_NONE
    with rig.client(router.endpoint) as session:
        before = rig.get_all(session, keys.WIND).get(keys.WIND)
        for body in (b'{"alpha": "north", "beta": 0, "gamma": 0, "speed": 4}', b"[1, 2]", b"not json",
                     b'{"alpha": 0, "beta": 0, "gamma": 0, "speed": 1e9}', b'{"alpha": NaN}'):  # fmt: skip
            request = urllib.request.Request(url + "/orientation", data=body, method="POST")
            with pytest.raises(urllib.error.HTTPError) as e:
                urllib.request.urlopen(request, context=insecure, timeout=5)
            assert e.value.code == 400 and json.loads(e.value.read())["ok"] is False
        time.sleep(0.3)
        assert rig.get_all(session, keys.WIND).get(keys.WIND) == before
        with pytest.raises(urllib.error.HTTPError) as e:
            urllib.request.urlopen(url.replace("/wand", "/other"), context=insecure, timeout=5)
        assert e.value.code == 404


def test_the_top_edge_is_where_the_wind_blows():
    assert top_edge(0, 0, 0) == pytest.approx((0, 1, 0))  # flat, top to the north: +y
    assert top_edge(90, 0, 0) == pytest.approx((-1, 0, 0), abs=1e-12)  # turned a quarter anticlockwise: west
    assert top_edge(0, 90, 0) == pytest.approx((0, 0, 1), abs=1e-12)  # pointed up
    assert top_edge(0, 0, 90) == pytest.approx((0, 1, 0), abs=1e-12)  # rolled about its own long axis: the same
    assert wind_of({"alpha": 0, "beta": 0, "gamma": 0, "speed": 3}) == pytest.approx((0, 3, 0))
    with pytest.raises(BadOrientation, match="gamma: a number from -90 to 90"):
        wind_of({"alpha": 0, "beta": 0, "gamma": 120, "speed": 3})


def test_tls_without_a_phone_port_and_a_missing_certificate_are_one_line():
    cases = ((["--tls", "self-signed"], "give --phone-port too"),
             (["--phone-port", "0", "--tls", "/no/cert", "/no/key"], "CERT /no/cert: no such file"))  # fmt: skip
    for extra, says in cases:
        done = subprocess.run([sys.executable, "-m", "piece.cli", "viewer", "--connect", "tcp/127.0.0.1:1", *extra],
                              cwd=rig.ROOT, capture_output=True, text=True, timeout=60)  # fmt: skip
        assert done.returncode == 2 and says in done.stderr and "Traceback" not in done.stderr, done.stderr


def test_holding_the_button_takes_the_kite_the_phone_points_at_and_its_head_follows_the_phone(phone, tmp_path):
    from tests.sim import workers
    from viewer.wand import POSITION

    router, url = phone
    worker = workers.start_worker(tmp_path, router.endpoint, "phone-grab")  # scenes/default.toml's three kites
    try:
        with workers.Watch(router.endpoint, "phone-grab") as watch, screen.chromium() as browser:
            head = watch.wait_frame("kite-1", timeout=15).positions.reshape(5, 50, 3)[:, 0].mean(axis=0)
            context = browser.new_context(ignore_https_errors=True, viewport={"width": 390, "height": 800})
            page = context.new_page()
            page.goto(url)
            devtools = context.new_cdp_session(page)
            page.click("#start")
            # pointed up from the wand: kite-1's head, (0, -1, 2.5), is the nearest to that aim
            devtools.send("DeviceOrientation.setDeviceOrientationOverride", {"alpha": 0, "beta": 90, "gamma": 0})

            def holding():
                page.dispatch_event("#grab", "pointerdown")
                time.sleep(0.2)
                return "holding kite-1" in page.text_content("#state")

            rig.wait_until(holding, 20, 0.3)  # once the viewer draws the worker's kites
            r = float(np.linalg.norm(np.asarray(head) - np.asarray(POSITION)))
            devtools.send("DeviceOrientation.setDeviceOrientationOverride", {"alpha": 0, "beta": 60, "gamma": 0})
            target = np.asarray(POSITION) + r * np.array([0.0, 0.5, np.sqrt(3) / 2])

            def head_at(f):
                return np.linalg.norm(f.positions.reshape(5, 50, 3)[:, 0].mean(axis=0) - target) < 0.05

            watch.wait_frame("kite-1", head_at, 10)
            page.dispatch_event("#grab", "pointerup")
            rig.wait_until(lambda: "let go" in page.text_content("#state"), 5)
            context.close()
    finally:
        rig.stop(worker.proc, timeout=15)


def test_a_connection_that_never_finishes_its_handshake_holds_no_other_back(tmp_path):
    import socket
    import ssl

    from viewer.phone import PhoneWand, self_signed

    wand = PhoneWand("127.0.0.1", 0, lambda velocity, origin: None, self_signed(tmp_path))
    silent = socket.create_connection(("127.0.0.1", wand.port))  # connects, never says a word
    try:
        insecure = ssl.create_default_context()
        insecure.check_hostname, insecure.verify_mode = False, ssl.CERT_NONE
        started = time.monotonic()
        with urllib.request.urlopen(f"https://127.0.0.1:{wand.port}/wand", context=insecure, timeout=5) as page:
            assert page.status == 200 and b"the wind wand" in page.read()
        assert time.monotonic() - started < 2.0
    finally:
        silent.close()
        wand.close()
