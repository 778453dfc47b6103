"""A page whose viewer was gone for more than half a minute finds it again as soon as it serves.

viser 1.1.1's page, left alone, opens a socket every second while disconnected and closes the
one before. Chromium counts each closed try as failed and, after about thirty of them, holds every
new socket back one to five seconds, so each is closed again before it opens: measured with
viser's retry alone, a page whose viewer was gone 60 s was still dark 240 s after the viewer came
back (with viewer/kiosk.js: 1.2 s). The kiosk script lets one try out at a time, made once the
viewer answers a plain request (``viewer.page.PROBE``), which chromium does not count.

The viewer here is ``viewer.page.viser_server`` in a process of its own, killed (SIGKILL, as in
a crash) and started again on the same port.
"""

from __future__ import annotations

import subprocess
import sys
import time

import pytest

from fabric import free_port
from tests import rig
from tests.browser import screen

DOWN_S = 35.0  # past the thirty failed tries after which chromium holds new sockets back
BACK_S = 15.0  # the page's retry comes every second; the rest is a loaded machine's slack
SERVE = """
import sys, time
from viewer.page import viser_server
server = viser_server("127.0.0.1", int(sys.argv[1]))
server.scene.add_box("/box", color=(200, 40, 40), dimensions=(1.0, 1.0, 1.0))
print("serving", flush=True)
while True:
    time.sleep(1.0)
"""


def serve(port: int) -> subprocess.Popen:
    process = subprocess.Popen([sys.executable, "-c", SERVE, str(port)], cwd=rig.ROOT, stdout=subprocess.PIPE,
                               stderr=subprocess.DEVNULL, text=True)  # fmt: skip
    for line in process.stdout:  # viser prints its own banner first
        if line.strip() == "serving":
            return process
    process.kill()
    raise RuntimeError(f"the page's server on port {port} did not start (exit {process.wait()})")


def test_a_page_finds_its_viewer_again_after_a_35_s_absence():
    try:
        from playwright.sync_api import sync_playwright
    except ImportError as error:
        pytest.fail(f"the browser tests need playwright (pip install playwright): {error}")
    port = free_port()
    server = serve(port)
    try:
        with sync_playwright() as playwright:
            browser = screen.launch(playwright)
            page = browser.new_page()
            page.goto(f"http://127.0.0.1:{port}/")
            page.wait_for_selector(screen.CONNECTED, timeout=60000)
            server.kill()
            server.wait()
            page.wait_for_selector(screen.CONNECTED, state="detached", timeout=30000)
            time.sleep(DOWN_S)
            server = serve(port)
            back = time.monotonic()
            page.wait_for_selector(screen.CONNECTED, timeout=(BACK_S + 60.0) * 1000)  # to say how late
            back_s = time.monotonic() - back
            browser.close()
        assert back_s <= BACK_S, f"the page found its viewer again {back_s:.1f} s after it served (floor {BACK_S} s)"
    finally:
        server.kill()
        server.wait()
