"""The viewer's page: viser's client with the kiosk script first in its head, served by viser."""

import urllib.request

import pytest

from viewer.page import KIOSK_SCRIPT, PROBE, close_page, patched_index, viser_server


def test_the_kiosk_script_goes_first_in_the_head():
    page = patched_index("<!doctype html><html><head><script src=app.js></script></head></html>")
    assert page.index(KIOSK_SCRIPT) < page.index("app.js")
    assert page.count(KIOSK_SCRIPT) == 1
    assert f'const PROBE = "{PROBE}";' in KIOSK_SCRIPT  # the file the viewer serves is the one the script asks for


def test_a_page_without_a_head_is_refused_by_name():
    with pytest.raises(ValueError, match="no <head>"):
        patched_index("<html><body></body></html>")


def test_the_viewer_serves_viser_s_page_with_the_script_and_removes_its_copy():
    server = viser_server("127.0.0.1", 0)
    folder = server.kites_page
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{server.get_port()}/", timeout=10) as response:
            page = response.read().decode()
        assert KIOSK_SCRIPT in page and "Viser client" in page  # viser's own page, patched
        # what the kiosk script asks for before it lets its page try a socket
        with urllib.request.urlopen(f"http://127.0.0.1:{server.get_port()}/{PROBE}?t=1", timeout=10) as response:
            assert response.status == 200 and response.read() == b"kites viewer\n"
    finally:
        close_page(server)
    assert not folder.exists()
