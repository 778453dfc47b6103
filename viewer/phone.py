"""The wand on a phone: a page at ``/wand`` whose orientation aims the wind and whose slider sets its speed.

    kites viewer --phone-port 8443 --tls self-signed     # then open https://<this host>:8443/wand on the phone

Every visitor carries a wand: the phone. The page listens to the phone's orientation
(``deviceorientation``: alpha, beta, gamma, the W3C device orientation angles) once a tap on its
button allows it (iOS asks, and gives orientation only to a page served over HTTPS), and sends it
with the slider's speed, at most 20 times a second, to this small web server beside viser's (viser
serves plain HTTP and only files). The wind blows where the phone's top edge points: the device's
+y axis turned by the rotation Rz(alpha) Rx(beta) Ry(gamma) of the spec, in the earth's frame
(x east, y north, z up), taken as the scene's (+y the front wall's side). Lying flat with its top
towards north, the phone blows along +y; pointed up, straight up. Each wind goes through the
viewer's own rate-limited put, with the origin ``phone``.

TLS: ``--tls CERT KEY`` (files), or ``--tls self-signed``, a pair generated with ``openssl`` into
``~/.cache/kites/tls/`` (kept for the next start, so a phone accepts it once). A browser warns of a
self-signed certificate: on the phone, open the page, choose to proceed (Safari: "Show Details",
"visit this website"), then tap the button.

**Grab.** While the page's "hold to grab" button is held, the phone is a rod from the wand (in the
room, ``viewer.wand.POSITION``): the kite whose head is nearest the phone's aim (the smallest angle
seen from the wand) is taken, and its head follows the rod's tip, at the distance it was from the
wand, as the phone turns; letting go leaves it there (as the viewer's grab does).
"""

from __future__ import annotations

import json
import logging
import math
import ssl
import subprocess
import sys
import threading
from collections.abc import Callable
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import numpy as np

log = logging.getLogger("kites.viewer.phone")

SPEED_MAX = 30.0
ORIGIN = "phone"
TLS_FOLDER = Path.home() / ".cache" / "kites" / "tls"
MAX_BODY = 1024

PAGE = """<!doctype html>
<html><head><meta charset="utf-8"><meta name="viewport" content="width=device-width, initial-scale=1">
<title>Kites: the wand</title>
<style>
 body { font-family: sans-serif; margin: 0; padding: 1.5em; background: #f4f2ec; color: #222; }
 h1 { font-size: 1.4em; } button { font-size: 1.3em; padding: 0.8em 1.2em; width: 100%; }
 input[type=range] { width: 100%; } #state { margin-top: 1em; font-family: monospace; }
</style></head>
<body>
<h1>Kites: the wind wand</h1>
<p>Point the top of the phone where the wind should blow.</p>
<button id="start">Start the wand</button>
<p><label for="speed">wind speed: <span id="speedValue">4</span> m/s</label>
<input id="speed" type="range" min="0" max="30" step="0.5" value="4"></p>
<p><button id="grab">hold to grab a kite</button></p>
<div id="state">waiting for a tap</div>
<script>
const state = document.getElementById("state");
const speed = document.getElementById("speed");
let last = null, sentAt = 0, pending = false;
speed.addEventListener("input", () => { document.getElementById("speedValue").textContent = speed.value; send(); });
function send() {
  if (last === null) return;
  const now = performance.now();
  if (now - sentAt < 50) {  // 20 a second at most; the last one is always sent
    if (!pending) { pending = true; setTimeout(() => { pending = false; send(); }, 50); }
    return;
  }
  sentAt = now;
  const body = JSON.stringify({alpha: last.alpha, beta: last.beta, gamma: last.gamma, speed: Number(speed.value)});
  fetch("wand/orientation", {method: "POST", body: body, headers: {"Content-Type": "application/json"}})
    .then(r => r.json()).then(j => { state.textContent = j.ok ? "wind " + j.wind.map(c => c.toFixed(1)).join(", ")
                                                                : "refused: " + j.error; })
    .catch(e => { state.textContent = "no viewer: " + e; });
}
let holding = false, grabbedAt = 0, grabPending = false;
function grab(hold) {
  if (last === null) return;
  const now = performance.now();
  if (hold && now - grabbedAt < 50) {  // 20 a second at most, the last one always sent
    if (!grabPending) { grabPending = true; setTimeout(() => { grabPending = false; if (holding) grab(true); }, 50); }
    return;
  }
  grabbedAt = now;
  const body = JSON.stringify({alpha: last.alpha, beta: last.beta, gamma: last.gamma, hold: hold});
  fetch("wand/grab", {method: "POST", body: body, headers: {"Content-Type": "application/json"}})
    .then(r => r.json()).then(j => { state.textContent = j.ok ? (j.kite ? "holding " + j.kite : "let go")
                                                                : "refused: " + j.error; })
    .catch(e => { state.textContent = "no viewer: " + e; });
}
const grabButton = document.getElementById("grab");
grabButton.addEventListener("pointerdown", () => { holding = true; grab(true); });
for (const end of ["pointerup", "pointercancel", "pointerleave"]) {
  grabButton.addEventListener(end, () => { if (holding) { holding = false; grab(false); } });
}
function listen() {
  window.addEventListener("deviceorientation", (e) => {
    if (e.alpha === null) return;
    last = {alpha: e.alpha, beta: e.beta, gamma: e.gamma};
    if (holding) grab(true); else send();
  });
  state.textContent = "move the phone";
}
document.getElementById("start").addEventListener("click", () => {
  if (typeof DeviceOrientationEvent !== "undefined" && typeof DeviceOrientationEvent.requestPermission === "function") {
    DeviceOrientationEvent.requestPermission().then(p => p === "granted" ? listen() : (state.textContent = "denied"));
  } else { listen(); }
});
</script></body></html>
"""


def top_edge(alpha: float, beta: float, gamma: float) -> np.ndarray:
    """(3,) unit: where the device's top edge points in the earth's frame (x east, y north, z up), from
    its orientation in degrees (W3C DeviceOrientation: the frame turned by Rz(alpha) Rx(beta) Ry(gamma))."""
    a, b, g = (math.radians(v) for v in (alpha, beta, gamma))
    rz = np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])
    rx = np.array([[1, 0, 0], [0, math.cos(b), -math.sin(b)], [0, math.sin(b), math.cos(b)]])
    ry = np.array([[math.cos(g), 0, math.sin(g)], [0, 1, 0], [-math.sin(g), 0, math.cos(g)]])
    return rz @ rx @ ry @ np.array([0.0, 1.0, 0.0])


class BadOrientation(ValueError):
    """A page's message that does not say an orientation (and speed), with the field that is wrong."""


def aim_of(body: dict) -> np.ndarray:
    """(3,) unit: where a page's message says the phone points (BadOrientation naming a bad field)."""
    values = _read(body, ANGLES)
    return top_edge(values["alpha"], values["beta"], values["gamma"])


ANGLES = (("alpha", -360, 360), ("beta", -180, 180), ("gamma", -90, 90))


def _read(body: dict, fields) -> dict[str, float]:
    values = {}
    for name, lo, hi in fields:
        v = body.get(name)
        if type(v) not in (int, float) or not math.isfinite(v) or not lo <= v <= hi:
            raise BadOrientation(f"{name}: a number from {lo} to {hi}, got {str(v)[:20]!r}")
        values[name] = float(v)
    return values


def wind_of(body: dict) -> tuple[float, float, float]:
    """The wind a page's message asks for: ``speed`` m/s along the top edge (BadOrientation naming the field)."""
    values = _read(body, (*ANGLES, ("speed", 0, SPEED_MAX)))
    d = top_edge(values["alpha"], values["beta"], values["gamma"])
    return tuple(float(c) for c in values["speed"] * d)


class _Server(ThreadingHTTPServer):
    def handle_error(self, request, client_address) -> None:
        """A connection that fails (a TLS handshake refused, a phone gone mid-request): one line, no traceback."""
        error = sys.exc_info()[1]
        log.info("the phone's wand: a connection from %s failed: %s", client_address[0], type(error).__name__)


class PhoneWand:
    """The ``/wand`` page and its orientation messages, on ``host:port`` (HTTPS with ``tls``); each wind
    asked for goes to ``send(velocity, origin)``."""

    def __init__(self, host: str, port: int, send: Callable[[tuple[float, float, float], str], None],
                 tls: tuple[Path, Path] | None = None,
                 grab: Callable[[np.ndarray | None], str | None] | None = None):  # fmt: skip
        """``grab(aim)``: hold (or go on holding) the kite nearest ``aim``, its head at the rod's tip, and
        return its name (None: no kite); ``grab(None)``: let go."""
        self.send = send
        self.grab = grab
        self.received = 0
        self.refused = 0
        wand = self

        class Handler(BaseHTTPRequestHandler):
            timeout = 10.0  # s: a connection that says nothing is closed, not held

            def setup(self) -> None:
                # TLS's handshake here, in this connection's own thread, not in the listening one's
                # accept (where one client that never finished it would hold every other back)
                self.request.settimeout(self.timeout)
                if isinstance(self.request, ssl.SSLSocket):
                    self.request.do_handshake()
                super().setup()

            def log_message(self, *_args) -> None:  # not every request on the console
                pass

            def _reply(self, status: int, body: bytes, kind: str) -> None:
                self.send_response(status)
                self.send_header("Content-Type", kind)
                self.send_header("Content-Length", str(len(body)))
                self.send_header("Cache-Control", "no-store")
                self.end_headers()
                self.wfile.write(body)

            def do_GET(self) -> None:  # noqa: N802 (http.server's name)
                if self.path.split("?")[0] in ("/wand", "/wand/", "/"):
                    self._reply(200, PAGE.encode(), "text/html; charset=utf-8")
                else:
                    self._reply(404, b"not here: the wand is at /wand\n", "text/plain")

            def do_POST(self) -> None:  # noqa: N802
                path = self.path.split("?")[0]
                if path not in ("/wand/orientation", "/wand/grab") or (path == "/wand/grab" and wand.grab is None):
                    self._reply(404, b"{}", "application/json")
                    return
                try:
                    length = int(self.headers.get("Content-Length", "0"))
                    if not 0 < length <= MAX_BODY:
                        raise BadOrientation(f"a body of 1 to {MAX_BODY} bytes, got {length}")
                    body = json.loads(self.rfile.read(length))
                    if not isinstance(body, dict):
                        raise BadOrientation("a JSON object")
                    if path == "/wand/grab":
                        if type(body.get("hold")) is not bool:
                            raise BadOrientation("hold: true or false")
                        aim = aim_of(body) if body["hold"] else None
                    else:
                        velocity = wind_of(body)
                except (BadOrientation, ValueError) as e:
                    wand.refused += 1
                    self._reply(400, json.dumps({"ok": False, "error": str(e)[:200]}).encode(), "application/json")
                    return
                wand.received += 1
                if path == "/wand/grab":
                    reply = {"ok": True, "kite": wand.grab(aim)}
                else:
                    wand.send(velocity, ORIGIN)
                    reply = {"ok": True, "wind": velocity}
                self._reply(200, json.dumps(reply).encode(), "application/json")

        self._server = _Server((host, port), Handler)
        self._server.daemon_threads = True
        if tls is not None:
            context = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
            context.load_cert_chain(str(tls[0]), str(tls[1]))
            self._server.socket = context.wrap_socket(self._server.socket, server_side=True,
                                                      do_handshake_on_connect=False)  # fmt: skip
        self.scheme = "https" if tls is not None else "http"
        self.port = self._server.server_address[1]
        self._thread = threading.Thread(target=self._server.serve_forever, name="kites-phone", daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._server.shutdown()
        self._server.server_close()


def self_signed(folder: Path = TLS_FOLDER) -> tuple[Path, Path]:
    """A certificate and key for this machine, made once with openssl (RuntimeError if it cannot)."""
    cert, key = folder / "kites-wand.crt", folder / "kites-wand.key"
    if cert.is_file() and key.is_file():
        return cert, key
    folder.mkdir(parents=True, exist_ok=True)
    try:
        subprocess.run(["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "3650", "-subj",
                        "/CN=kites-wand", "-keyout", str(key), "-out", str(cert)], check=True, capture_output=True,
                       timeout=60)  # fmt: skip
    except (OSError, subprocess.SubprocessError) as e:
        raise RuntimeError(f"could not make a self-signed certificate with openssl: {e}") from None
    key.chmod(0o600)
    return cert, key


class RodGrab:
    """The phone as a rod from ``origin`` (the wand): ``__call__(aim)`` as ``PhoneWand``'s ``grab``.

    ``kites()`` gives the kites that can be taken, each (name, its head); ``move(kite, head)`` puts the
    kite's anchor (rate-limited by the caller)."""

    def __init__(self, origin, kites: Callable[[], list[tuple[str, tuple[float, float, float]]]],
                 move: Callable[[str, tuple[float, float, float]], None]):  # fmt: skip
        self.origin = np.asarray(origin, float)
        self.kites, self.move = kites, move
        self.held: tuple[str, float] | None = None  # (kite, its distance from the origin)
        self._lock = threading.Lock()

    def __call__(self, aim: np.ndarray | None) -> str | None:
        with self._lock:
            if aim is None:
                self.held = None
                return None
            if self.held is None:
                best = None
                for kite, head in self.kites():
                    offset = np.asarray(head, float) - self.origin
                    r = float(np.linalg.norm(offset))
                    if r < 1e-6:
                        continue
                    angle = math.acos(max(-1.0, min(1.0, float(offset @ aim) / r)))
                    if best is None or angle < best[0]:
                        best = (angle, kite, r)
                if best is None:
                    return None
                self.held = (best[1], best[2])
            kite, r = self.held
            self.move(kite, tuple(float(c) for c in self.origin + r * aim))
            return kite
