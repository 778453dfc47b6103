"""The page a browser loads: viser's client, with one change for a kiosk or CAVE browser.

viser 1.1.1's page retries a lost connection only while ``document.hasFocus()`` is true
(``WebsocketInterface.tsx``: ``shouldRetry = !isConnected && document.hasFocus()``, and the
retry timer starts on a disconnect or a focus event). A display whose browser window is not
the active one (a kiosk, a CAVE wall driven by one machine, a second monitor) therefore stays
dark for ever after the viewer restarts. ``KIOSK_SCRIPT`` runs before viser's own script and
makes that page's ``document.hasFocus()`` answer true, so the page retries every second,
focused or not, and comes back by itself when a viewer serves again. viser calls
``hasFocus`` nowhere else; the browser's own answer stays as ``document.kitesHasFocus()``.

viser serves its client from the folder it was built into and has no option for another;
``viser_server`` serves a copy of its ``index.html`` (the build is that one file) with the
script added, from a temporary folder removed by ``close_page`` (``viewer.viser_seam``'s
``server_with_page`` does the serving).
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
KIOSK_SCRIPT = (
    "<script>/* kites: a kiosk page reconnects without focus (viewer/page.py) */"
    "Document.prototype.kitesHasFocus = Document.prototype.hasFocus;"  # the browser's own answer, kept
    "Document.prototype.hasFocus = function () { return true; };</script>"
)
MARK = "<head>"


def patched_index(original: str) -> str:
    """viser's index.html with ``KIOSK_SCRIPT`` first in its head; ValueError if it has no head."""
    at = original.find(MARK)
    if at < 0:
        raise ValueError("viser's client index.html has no <head>: cannot add the kiosk script")
    at += len(MARK)
    return original[:at] + KIOSK_SCRIPT + original[at:]


def viser_server(host: str, port: int, label: str | None = None, verbose: bool = False):
    """A ``viser.ViserServer`` whose page is ``patched_index`` of viser's; its folder is ``server.kites_page``."""
    from viewer import viser_seam

    folder = Path(tempfile.mkdtemp(prefix="kites-page-"))
    try:
        (folder / "index.html").write_text(patched_index((viser_seam.client_build() / "index.html").read_text()))
        server = viser_seam.server_with_page(folder, host, port, label=label, verbose=verbose)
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
