"""`kites osc` as a show-control desk drives it: a python-osc client sending UDP to a real `kites osc`,
through a real router, to a real worker and the router's storage."""

from __future__ import annotations

import math
import os
import random
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from pythonosc.osc_bundle_builder import IMMEDIATELY, OscBundleBuilder
from pythonosc.osc_message_builder import OscMessageBuilder
from pythonosc.udp_client import SimpleUDPClient

from kite import codec, keys
from tests import rig
from tests.sim import workers

WORKER = "osc-worker"
KITE = "kite-2"  # of scenes/default.toml, head at (0, 0, 2.5)


def head_of(frame: codec.Frame) -> np.ndarray:
    """The head's centre: the mean of its two pinned corners (points (0, 0) and (rows - 1, 0)), which sit
    on the anchor; the free points between them sag as the tail pulls, more or less as it lies."""
    edge = frame.positions.reshape(frame.rows, frame.cols, 3)[:, 0]
    return (edge[0] + edge[-1]) / 2


@pytest.fixture(scope="module")
def piece(tmp_path_factory):
    """(router, worker, osc process, its UDP port, a client session)."""
    tmp = tmp_path_factory.mktemp("osc")
    router = rig.start_router(tmp)
    procs = [router.proc]
    try:
        worker = workers.start_worker(tmp, router.endpoint, WORKER)
        procs.append(worker.proc)
        port = rig.free_port()
        out = tmp / "osc.out"
        with open(out, "wb") as stdout, open(tmp / "osc.err", "wb") as stderr:
            osc = subprocess.Popen([sys.executable, "-m", "piece.cli", "osc", "--listen", str(port), "--connect",
                                    router.endpoint, "--cave", "room"], cwd=rig.ROOT, stdin=subprocess.DEVNULL,
                                   stdout=stdout, stderr=stderr)  # fmt: skip
        procs.append(osc)
        rig.wait_until(lambda: "kites osc: listening" in out.read_text() or osc.poll() is not None, 30)
        assert osc.poll() is None, (tmp / "osc.err").read_text()
        assert "3 kites known" in out.read_text()
        with rig.client(router.endpoint) as session:
            yield router, worker, osc, port, session, tmp
        assert rig.stop(osc, timeout=15) == 0, (tmp / "osc.err").read_text()[-2000:]  # it stops cleanly, saying so
        assert "kites osc: stopped;" in out.read_text() and "Traceback" not in (tmp / "osc.err").read_text()
    finally:
        for proc in reversed(procs):
            rig.stop(proc, timeout=15)


def stored_wind(session) -> tuple[float, ...] | None:
    got = rig.get_all(session, keys.WIND)
    return codec.decode_wind(got[keys.WIND]).velocity if keys.WIND in got else None


def test_wind_in_its_three_forms_reaches_the_storage(piece):
    _, _, _, port, session, _ = piece
    client = SimpleUDPClient("127.0.0.1", port)
    for args, expected in [([1.0, 2.0, 0.5], (1.0, 2.0, 0.5)), ([0.0, 3.0, 0.0, 6.0], (0.0, 6.0, 0.0)),
                           ([90.0, 4], (0.0, 4.0, 0.0)), ([3, 4, 0], (3.0, 4.0, 0.0))]:  # fmt: skip
        client.send_message("/kites/wind", args)
        rig.wait_until(lambda e=expected: stored_wind(session) is not None
                       and np.allclose(stored_wind(session), e, atol=1e-9), 5)  # fmt: skip


def test_a_head_pose_goes_out_on_the_caves_key_normalised(piece):
    _, _, _, port, session, _ = piece
    got = []
    sub = session.declare_subscriber(keys.head("room"), lambda s: got.append(codec.decode_head(s.payload.to_bytes())))
    try:
        time.sleep(0.3)
        SimpleUDPClient("127.0.0.1", port).send_message("/kites/head", [0.5, -0.2, 1.7, 2.0, 0.0, 0.0, 0.0])
        pose = rig.wait_until(lambda: got[-1] if got else None, 5)
    finally:
        sub.undeclare()
    assert pose.position == pytest.approx((0.5, -0.2, 1.7)) and pose.wxyz == pytest.approx((1.0, 0.0, 0.0, 0.0))
    assert pose.origin == "osc"


def test_grab_moves_the_kites_head_in_its_frames_and_release_brings_it_back(piece):
    router, _, _, port, _, _ = piece
    client = SimpleUDPClient("127.0.0.1", port)
    with workers.Watch(router.endpoint, WORKER) as watch:
        home = head_of(watch.wait_frame(KITE, timeout=10))
        target = home + np.array([0.0, 0.0, 0.8])
        for k in range(1, 11):  # a hand moving up over half a second
            client.send_message("/kites/grab", [KITE, *(home + k * 0.08 * np.array([0, 0, 1])).tolist()])
            time.sleep(0.05)
        watch.wait_frame(KITE, lambda f: np.linalg.norm(head_of(f) - target) < 0.02, 10)
        client.send_message("/kites/release", [KITE])
        watch.wait_frame(KITE, lambda f: np.linalg.norm(head_of(f) - home) < 0.02, 10)


def test_imagery_switches_the_kites_imagery(piece):
    _, _, _, port, session, _ = piece
    SimpleUDPClient("127.0.0.1", port).send_message("/kites/imagery", [KITE, "matisse-leaves"])

    def imagery():
        payload = rig.get_all(session, keys.scene(KITE)).get(keys.scene(KITE))
        return payload is not None and codec.decode_scene_entry(payload, KITE).imagery == "matisse-leaves"

    rig.wait_until(imagery, 10)


def malformed(rng: random.Random) -> bytes:
    """One bad datagram of many kinds: not OSC at all, a known address with wrong arguments, an unknown one."""
    kind = rng.randrange(8)
    if kind == 0:
        return os.urandom(rng.randrange(0, 200))
    if kind == 1:  # an OSC-looking header cut short
        return b"/kites/wind\x00,fff\x00\x00\x00\x00" + os.urandom(rng.randrange(0, 11))
    b = OscMessageBuilder(address=rng.choice(["/kites/wind", "/kites/head", "/kites/grab", "/kites/release",
                                              "/kites/imagery", "/kites/nothing", "/", "/kites/wind/x"]))  # fmt: skip
    values = [float("nan"), float("inf"), 1e9, -1e9, 0.0, "kite-2", "no such kite", "a b", b"\x00\xff", True, 7]
    for _ in range(rng.randrange(0, 9)):
        b.add_arg(rng.choice(values))
    msg = b.build().dgram
    if kind == 2:  # the same inside a bundle
        bundle = OscBundleBuilder(IMMEDIATELY)
        bundle.add_content(b.build())
        return bundle.build().dgram
    if kind == 3:  # a type tag that lies about the arguments
        return msg.replace(b",", b",ffffffff", 1)
    return msg


def test_a_thousand_malformed_packets_change_nothing_and_crash_nothing(piece):
    router, _, osc, port, session, tmp = piece
    client = SimpleUDPClient("127.0.0.1", port)
    client.send_message("/kites/wind", [0.5, 0.5, 0.0])
    rig.wait_until(lambda: stored_wind(session) == pytest.approx((0.5, 0.5, 0.0)), 5)
    before = rig.get_all(session, keys.WIND)[keys.WIND]
    rng = random.Random(19)
    sock = client._sock
    sent = 0
    for _ in range(1000):
        datagram = malformed(rng)
        # a few random ones happen to be well formed (e.g. /kites/wind with three 0.0): leave those out
        if _well_formed(datagram):
            continue
        sock.sendto(datagram, ("127.0.0.1", port))
        sent += 1
        if sent % 100 == 0:
            time.sleep(0.02)
    assert sent > 900
    time.sleep(1.0)
    assert osc.poll() is None, (tmp / "osc.err").read_text()[-2000:]
    assert rig.get_all(session, keys.WIND)[keys.WIND] == before
    # still listening, and each refusal had a reason in the log
    client.send_message("/kites/wind", [0.0, 1.0, 0.0])
    rig.wait_until(lambda: stored_wind(session) == pytest.approx((0.0, 1.0, 0.0)), 5)
    log = (tmp / "osc.err").read_text()
    assert "not-osc" in log and "arguments" in log and "address" in log and "Traceback" not in log


def _well_formed(datagram: bytes) -> bool:
    """Whether the bridge would apply ``datagram`` (so the malformed test skips it)."""
    from pythonosc.osc_packet import OscPacket

    from cave.osc import head_of as read_head
    from cave.osc import wind_of

    try:
        messages = [m.message for m in OscPacket(datagram).messages]
    except Exception:
        return False
    for m in messages:
        try:
            if m.address == "/kites/wind":
                wind_of(list(m.params))
                return True
            if m.address == "/kites/head":
                read_head(list(m.params))
                return True
            if m.address in ("/kites/grab", "/kites/release", "/kites/imagery") and m.params and m.params[0] == KITE:
                return True
        except codec.Rejected:
            continue
    return False


def test_unreadable_arguments_are_refused_with_their_reason():
    from cave.osc import head_of as read_head
    from cave.osc import wind_of

    with pytest.raises(codec.Rejected, match="non-finite"):
        wind_of([1.0, float("nan"), 0.0])
    with pytest.raises(codec.Rejected, match="range:wind"):
        wind_of([1e6, 0.0, 0.0])
    with pytest.raises(codec.Rejected, match="arguments"):
        wind_of(["x", 1.0, 0.0])
    with pytest.raises(codec.Rejected, match="range:direction"):
        wind_of([0.0, 0.0, 0.0, 5.0])
    with pytest.raises(codec.Rejected, match="range:quaternion"):
        read_head([0.0, 0.0, 1.7, 0.0, 0.0, 0.0, 0.0])
    with pytest.raises(codec.Rejected, match="arguments"):
        wind_of([True, 0.0, 0.0])  # an OSC true is not a number


def test_a_port_in_use_is_one_line(tmp_path: Path):
    import socket

    taken = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    taken.bind(("127.0.0.1", 0))
    try:
        done = subprocess.run([sys.executable, "-m", "piece.cli", "osc", "--listen", str(taken.getsockname()[1])],
                              cwd=rig.ROOT, capture_output=True, text=True, timeout=60)  # fmt: skip
    finally:
        taken.close()
    assert done.returncode == 2 and "cannot listen on udp" in done.stderr and "Traceback" not in done.stderr


def test_send_puts_each_kites_head_and_tip_out_as_osc(piece, tmp_path):
    """Show control's return path: a second bridge with --send, and a python-osc server receiving."""
    from pythonosc.dispatcher import Dispatcher
    from pythonosc.osc_server import ThreadingOSCUDPServer

    router, _, _, _, _, _ = piece
    got: dict[str, list] = {}
    dispatcher = Dispatcher()
    dispatcher.map("/kites/state", lambda _address, kite, *values: got.setdefault(kite, []).append(values))
    server = ThreadingOSCUDPServer(("127.0.0.1", 0), dispatcher)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    out = tmp_path / "send.out"
    with open(out, "wb") as stdout, open(tmp_path / "send.err", "wb") as stderr:
        proc = subprocess.Popen([sys.executable, "-m", "piece.cli", "osc", "--listen", "0", "--connect",
                                 router.endpoint, "--send", f"127.0.0.1:{server.server_address[1]}", "--send-hz", "20"],
                                cwd=rig.ROOT, stdin=subprocess.DEVNULL, stdout=stdout, stderr=stderr)  # fmt: skip
    try:
        rig.wait_until(lambda: len(got) == 3 and all(len(v) >= 10 for v in got.values()), 30)
    finally:
        assert rig.stop(proc, timeout=15) == 0, (tmp_path / "send.err").read_text()[-2000:]
        server.shutdown()
    assert sorted(got) == ["kite-1", "kite-2", "kite-3"]
    head_x, head_y, head_z, tip_x, tip_y, tip_z = got["kite-2"][-1]
    assert abs(head_x) < 0.5 and abs(head_y) < 0.5 and 1.5 < head_z < 3.5  # scenes/default.toml: head (0, 0, 2.5)
    assert math.dist((head_x, head_y, head_z), (tip_x, tip_y, tip_z)) > 3.0  # a 9 m tail hangs away from its head
