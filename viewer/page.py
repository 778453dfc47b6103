"""The page a browser loads: viser's client, with a script of ours for a kiosk or CAVE browser.

``viewer/kiosk.js`` runs before viser's own script and changes two things of viser 1.1.1's
page (``WebsocketInterface.tsx`` and ``WebsocketClientWorker.ts``):

- viser's page retries a lost connection only while ``document.hasFocus()`` is true
  (``shouldRetry = !isConnected && document.hasFocus()``). A display whose browser window is
  not the active one (a kiosk, a CAVE wall driven by one machine, a second monitor) would
  stay dark for ever after the viewer restarts. The script makes the page's
  ``document.hasFocus()`` answer true (viser calls it nowhere else); the browser's own answer
  stays as ``document.kitesHasFocus()``.
- viser's page opens a new socket every second while disconnected and closes the one before,
  opened or not. Chromium counts every closed try as failed and, after about thirty, holds
  each new socket back one to five seconds, longer than the second it is given: a page whose
  viewer was gone 35 s stayed dark for 167 s after the viewer served again. The script lets
  one try out at a time, made once a plain request for ``PROBE`` is answered.

viser serves its client from the folder it was built into and has no option for another;
``viser_server`` serves a copy of its ``index.html`` (the build is that one file) with the
script added, and ``PROBE``, from a temporary folder removed by ``close_page``
(``viewer.viser_seam``'s ``server_with_page`` does the serving).
"""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

# Debian's chromium, as the benchmarks, the fault harness and the browser tests drive it
# headless (playwright with executable_path: its own browser download cannot be had here).
CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
                 "--disable-sync", "--no-first-run"]  # fmt: skip
KIOSK_SCRIPT = "<script>" + (Path(__file__).with_name("kiosk.js")).read_text() + "</script>"
PROBE = "kites-alive"  # what kiosk.js asks for before it lets a socket be tried (a small file, 200)
MARK = "<head>"


def patched_index(original: str, extra: str = "") -> str:
    """viser's index.html with ``KIOSK_SCRIPT`` (then ``extra``) first in its head; ValueError if it has no head."""
    at = original.find(MARK)
    if at < 0:
        raise ValueError("viser's client index.html has no <head>: cannot add the kiosk script")
    at += len(MARK)
    return original[:at] + KIOSK_SCRIPT + extra + original[at:]


def page_file(path: str) -> str:
    """The file in the page's folder that serves ``path`` (``/wall/front`` -> ``wall/front.html``)."""
    return path.strip("/") + ".html"


def viser_server(host: str, port: int, label: str | None = None, verbose: bool = False,
                 pages: dict[str, str] | None = None, documents: dict[str, str] | None = None):  # fmt: skip
    """A ``viser.ViserServer`` whose page is ``patched_index`` of viser's; its folder is ``server.kites_page``.

    ``pages``: more pages of viser's client, each a path without a suffix (``/wall/front``) and
    what goes into its head after the kiosk script. Each folder they are in has ``PROBE`` too,
    since the kiosk script asks for it relative to the page. ``documents``: pages of their own (a path
    without a suffix and the whole HTML), e.g. a frame of two viser pages side by side.
    """
    from viewer import viser_seam

    folder = Path(tempfile.mkdtemp(prefix="kites-page-"))
    try:
        original = (viser_seam.client_build() / "index.html").read_text()
        (folder / "index.html").write_text(patched_index(original))
        (folder / PROBE).write_text("kites viewer\n")
        for path, extra in (pages or {}).items():
            file = folder / page_file(path)
            file.parent.mkdir(parents=True, exist_ok=True)
            file.write_text(patched_index(original, extra))
            (file.parent / PROBE).write_text("kites viewer\n")
        for path, html in (documents or {}).items():
            file = folder / page_file(path)
            file.parent.mkdir(parents=True, exist_ok=True)
            file.write_text(html)
        served = {path: page_file(path) for path in [*(pages or {}), *(documents or {})]}
        server = viser_seam.server_with_page(folder, host, port, label=label, verbose=verbose, pages=served)
    except BaseException:
        shutil.rmtree(folder, ignore_errors=True)
        raise
    server.kites_page = folder
    return server


def close_page(server) -> None:
    """Stop ``server`` and remove its page's folder."""
    try:
        server.stop()
    finally:
        folder = getattr(server, "kites_page", None)
        if folder is not None:
            shutil.rmtree(folder, ignore_errors=True)
