"""`kites sim` as real processes against a real `kites router` (and zenohd where installed), on 127.0.0.1."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zenoh

from kite import codec, keys
from kite.scene import load_scene
from sim.main import kites_of, replicate
from tests import rig
from tests.sim.workers import WORKER_COMMAND, Watch, WorkerProcess, receive, start_worker, wait_ready

STORED_WIND = (-2.5, 4.0, 0.5)  # m/s; the default scene's own wind is (0, 1.5, 0)


def one_kite_scene(tmp_path: Path, kite: str, **scene) -> Path:
    """A scene file with one kite named ``kite`` (kite names are global: each worker needs its own)."""
    settings = "".join(f"{k} = {json.dumps(v)}\n" for k, v in scene.items())
    path = tmp_path / f"{kite}.toml"
    path.write_text(f'[scene]\n{settings}\n[[kites]]\nname = "{kite}"\nhead = [0.0, 0.0, 2.5]\n')
    return path


def put_wind(session: zenoh.Session, velocity) -> None:
    session.put(keys.WIND, codec.encode_wind(velocity, "test", time.time()))


def control(session: zenoh.Session, worker: str, request: dict) -> dict:
    replies = list(session.get(keys.control(worker), payload=codec.encode_map(request), timeout=5.0))
    assert len(replies) == 1, replies
    return codec.decode_map(replies[0].ok.payload.to_bytes())


def head_of(frame: codec.Frame) -> np.ndarray:
    """The head centre: the mean of the two pinned head corners, points (0, 0) and (rows - 1, 0)."""
    return frame.positions[[0, (frame.rows - 1) * frame.cols]].astype(float).mean(axis=0)


def rejected(status: codec.Status, key: str) -> dict[str, int]:
    return status.rejected.get(key, {})


@dataclass
class Sky:
    """A router, worker w1 flying the default scene (started after the wind was stored), a watch on it."""

    router: rig.Router
    worker: WorkerProcess
    watch: Watch
    first_status: codec.Status
    tmp: Path


@pytest.fixture(scope="module")
def sky(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("sky")
    router = rig.start_router(tmp)
    try:
        with rig.client(router.endpoint) as session:
            put_wind(session, STORED_WIND)
            rig.wait_until(lambda: keys.WIND in rig.get_all(session, keys.WIND))
        worker = start_worker(tmp, router.endpoint, "w1")
        try:
            with Watch(router.endpoint, "w1") as watch:
                yield Sky(router, worker, watch, watch.wait_status(), tmp)
        finally:
            assert rig.stop(worker.proc) == 0, worker.output()
            assert "Traceback" not in worker.err.read_text(), worker.output()
    finally:
        rig.stop(router.proc)


# -- wind -----------------------------------------------------------------------------------


def test_a_late_joiner_flies_in_the_stored_wind(sky):
    assert sky.first_status.wind == tuple(STORED_WIND)
    assert sky.first_status.kites == ("kite-1", "kite-2", "kite-3")
    assert sky.first_status.connected is True


def test_the_worker_follows_every_wind_change(sky):
    with rig.client(sky.router.endpoint) as session:
        for velocity in ((3.0, 0.0, 0.0), (0.0, -2.0, 1.0)):
            put_wind(session, velocity)
            sky.watch.wait_status(lambda s, v=velocity: s.wind == tuple(v))


def test_the_status_times_every_applied_wind_from_its_sender(sky):
    with rig.client(sky.router.endpoint) as session:
        before = sky.watch.wait_status()
        n_before = before.wind_latency_ms.n
        for i in range(5):
            put_wind(session, (0.5 * i, 1.0, 0.0))  # stamped with time.time()
            time.sleep(0.01)
        session.put(keys.WIND, codec.encode_wind((0.0, 1.0, 0.0)))  # no timestamp: applied, not timed
        status = sky.watch.wait_status(lambda s: s.wind_applied >= before.wind_applied + 6)
    assert status.wind == (0.0, 1.0, 0.0)
    latency = status.wind_latency_ms
    assert latency.n == min(n_before + 5, 1000)
    assert 0 < latency.p50 <= latency.p99 <= latency.max  # ms: applied after it was put, one clock


def test_frames_say_which_wind_they_were_computed_in(sky):
    before = sky.watch.wait_frame("kite-1")
    assert before.wind_time is not None  # the stored wind's time: the sky stored one, stamped, before w1 started
    stamp = time.time()
    with rig.client(sky.router.endpoint) as session:
        session.put(keys.WIND, codec.encode_wind((0.5, 2.0, 0.0), "test", stamp))
        after = sky.watch.wait_frame("kite-1", lambda f: f.wind_time == stamp)
    assert before.wind_time < stamp <= after.t_send  # the wind's latency, as a client measures it
    assert after.seq > before.seq


def test_the_wind_latency_is_empty_until_a_live_wind_arrives(sky):
    # the stored wind a worker starts in has no latency: nobody just put it
    assert sky.first_status.wind_applied == 0
    assert sky.first_status.wind_latency_ms == codec.WindLatency(None, None, None, 0)


BAD_WINDS = [
    ("non-finite:velocity", msgpack.packb({"v": 1, "velocity": [float("nan"), 0.0, 0.0]})),
    ("non-finite:velocity", msgpack.packb({"v": 1, "velocity": [0.0, float("inf"), 0.0]})),
    ("range:velocity", msgpack.packb({"v": 1, "velocity": [1e9, 0.0, 0.0]})),
    ("shape", msgpack.packb({"v": 1, "velocity": [1.0, 2.0]})),
    ("field:velocity", msgpack.packb({"v": 1, "velocity": "a gale"})),
    ("not-msgpack", b"\xc1\xc1 not msgpack"),
    ("unknown-field", msgpack.packb({"v": 1, "velocity": [5.0, 0.0, 0.0], "gust": 9.0})),
]


def test_bad_winds_are_counted_and_the_kites_fly_on(sky):
    good = codec.encode_wind((1.0, 1.0, 0.0), "test", time.time())
    with rig.client(sky.router.endpoint) as session:
        session.put(keys.WIND, good)
        before = sky.watch.wait_status(lambda s: s.wind == (1.0, 1.0, 0.0))
        seq = sky.watch.wait_frame("kite-1").seq
        expected = dict(rejected(before, keys.WIND))
        for reason, payload in BAD_WINDS:
            session.put(keys.WIND, payload)
            expected[reason] = expected.get(reason, 0) + 1
        session.delete(keys.WIND)  # refused like a bad put: the wind is only ever replaced
        expected["delete"] = expected.get("delete", 0) + 1
        status = sky.watch.wait_status(lambda s: rejected(s, keys.WIND) == expected)
        assert rig.get_all(session, keys.WIND) == {keys.WIND: good}  # the storage kept it too
    assert status.wind == (1.0, 1.0, 0.0)  # the last good wind
    assert status.guard_events == 0
    later = sky.watch.wait_frame("kite-1", lambda f: f.seq > seq + 30)
    assert np.all(np.isfinite(later.positions))


# -- commands -------------------------------------------------------------------------------


def test_a_grab_moves_the_kites_head(sky):
    with rig.client(sky.router.endpoint) as session:
        target = np.array([0.5, -1.2, 3.0])
        session.put(keys.anchor("w1", "kite-1"), codec.encode_anchor(target, origin="test"))
        frame = sky.watch.wait_frame("kite-1", lambda f: np.allclose(head_of(f), target, atol=0.002))
        assert frame.positions[-1, 0] > 1.0  # the tail still trails along +x
        session.put(keys.anchor("w1", "ghost"), codec.encode_anchor(target))
        status = sky.watch.wait_status(lambda s: rejected(s, keys.anchor("w1", "ghost")))
    assert rejected(status, keys.anchor("w1", "ghost")) == {"unknown-kite": 1}
    assert status.anchors >= 1


def test_imagery_changes_reach_the_scene_entry(sky):
    with rig.client(sky.router.endpoint) as session:
        entry = codec.decode_map(rig.get_all(session, keys.scene("kite-2"))[keys.scene("kite-2")])
        assert (entry["worker"], entry["imagery"], entry["spec"]["rows"]) == ("w1", "matisse-confetti", 5)
        session.put(keys.imagery("w1", "kite-2"), codec.encode_imagery("matisse-stripes"))

        def imagery():
            value = rig.get_all(session, keys.scene("kite-2")).get(keys.scene("kite-2"))
            return value and codec.decode_map(value)["imagery"] == "matisse-stripes"

        rig.wait_until(imagery)
        session.put(keys.imagery("w1", "kite-2"), codec.encode_map({"imagery": "no spaces, please"}))
        status = sky.watch.wait_status(lambda s: rejected(s, keys.imagery("w1", "kite-2")))
    assert rejected(status, keys.imagery("w1", "kite-2")) == {"field:imagery": 1}


def test_kites_are_added_and_removed_at_run_time(sky):
    with rig.client(sky.router.endpoint) as session:
        ok = {"v": 1, "ok": True, "error": None}
        assert control(session, "w1", {"op": "add", "kite": {"name": "kite-9", "head": [0, 3, 2.5]}}) == ok
        narrow = {"name": "narrow", "head": [0, -3, 2.5], "rows": 3, "imagery": "matisse-waves"}
        assert control(session, "w1", {"op": "add", "kite": narrow}) == ok  # another spec: a flock of its own
        assert sky.watch.wait_frame("kite-9").rows == 5
        assert sky.watch.wait_frame("narrow").rows == 3
        status = sky.watch.wait_status()
        assert {"kite-9", "narrow"} <= set(status.kites)
        entry = codec.decode_map(rig.get_all(session, keys.scene("narrow"))[keys.scene("narrow")])
        assert (entry["worker"], entry["imagery"], entry["spec"]["rows"]) == ("w1", "matisse-waves", 3)

        again = control(session, "w1", {"op": "add", "kite": {"name": "kite-9", "head": [0, 3, 2.5]}})
        assert again["ok"] is False and "kite-9 already flies here" in again["error"]
        bad = control(session, "w1", {"op": "add", "kite": {"name": "k", "head": [0, 0, 1], "k_bend": -1}})
        assert bad["ok"] is False and "kite.k_bend: must be a finite number > 0" in bad["error"]

        for name in ("kite-9", "narrow"):
            assert control(session, "w1", {"op": "remove", "kite": name}) == ok
        status = sky.watch.wait_status()
        assert status.kites == ("kite-1", "kite-2", "kite-3")
        assert keys.scene("kite-9") not in rig.get_all(session, keys.SCENE_ALL)
        missing = control(session, "w1", {"op": "remove", "kite": "kite-9"})
        assert missing["ok"] is False and "does not fly here" in missing["error"]
    counts = rejected(status, keys.control("w1"))
    assert counts == {"duplicate-kite": 1, "spec": 1}


# -- frames ------------------------------------------------------------------------------------


def decode_frame_by_hand(payload: bytes) -> tuple[dict, np.ndarray]:
    """A frame decoded from kite/codec.py's docstring alone, without kite.codec: (fields, (rows*cols, 3) positions)."""
    d = msgpack.unpackb(payload, raw=False)
    rows, cols = d["rows"], d["cols"]
    if d["enc"] == "f32":
        return d, np.frombuffer(d["pos"], "<f4").reshape(rows * cols, 3)
    D = np.frombuffer(d["res"], np.int8).astype(np.int64).reshape(-1)
    escaped = np.flatnonzero(D == -128)
    D[escaped] = np.frombuffer(d["ext"], "<i4")
    D = D.reshape(rows, cols, 3)
    Q = np.zeros_like(D)
    Q[0, 0] = D[0, 0]
    Q[0, 1] = D[0, 1] + Q[0, 0]
    for c in range(2, cols):
        Q[0, c] = D[0, c] + 2 * Q[0, c - 1] - Q[0, c - 2]
    Q[1, 0] = D[1, 0] + Q[0, 0]
    for r in range(2, rows):
        Q[r, 0] = D[r, 0] + 2 * Q[r - 1, 0] - Q[r - 2, 0]
    for r in range(1, rows):
        for c in range(1, cols):
            Q[r, c] = D[r, c] + Q[r, c - 1] + Q[r - 1, c] - Q[r - 1, c - 1]
    return d, (np.array(d["origin"]) + d["q"] * Q).reshape(rows * cols, 3)


@pytest.mark.parametrize("encoding", ["dpcm8", "f32"])
def test_a_plain_zenoh_subscriber_decodes_frames(sky, encoding):
    worker = None
    if encoding == "f32":
        scene = one_kite_scene(sky.tmp, "plain-f32")
        worker = start_worker(sky.tmp, sky.router.endpoint, "w-f32", scene, "--encoding", "f32")
    name, kite, head = ("w1", "kite-3", (0.0, 1.0, 2.5)) if worker is None else ("w-f32", "plain-f32", (0, 0, 2.5))
    try:
        with rig.client(sky.router.endpoint) as session:
            frames = session.declare_subscriber(keys.FRAMES_ALL, zenoh.handlers.RingChannel(64))
            while str((sample := receive(frames)).key_expr) != keys.frame(name, kite):
                pass
    finally:
        if worker is not None:
            assert rig.stop(worker.proc) == 0
    payload = sample.payload.to_bytes()
    fields, positions = decode_frame_by_hand(payload)
    assert (fields["v"], fields["worker"], fields["kite"], fields["enc"]) == (codec.FRAME_VERSION, name, kite, encoding)
    assert (fields["rows"], fields["cols"], positions.shape) == (5, 50, (250, 3))
    assert fields["t_sim"] > 0 and abs(fields["t_send"] - time.time()) < 5
    reference = codec.decode_frame(payload)
    assert reference.seq == fields["seq"]
    np.testing.assert_allclose(positions, reference.positions, atol=1e-5)
    np.testing.assert_allclose(positions[[0, 200]].mean(axis=0), head, atol=0.002)  # the pinned head corners
    assert np.ptp(positions[:, 0]) > 5  # a 9 m tail


# -- processes ---------------------------------------------------------------------------------


def test_a_killed_worker_leaves_liveliness_within_a_second(sky):
    scene = one_kite_scene(sky.tmp, "kill-kite")
    with rig.client(sky.router.endpoint) as session:
        alive = session.liveliness().declare_subscriber(keys.alive_sim("w-kill"), zenoh.handlers.RingChannel(16))
        worker = start_worker(sky.tmp, sky.router.endpoint, "w-kill", scene)
        try:
            assert receive(alive).kind == zenoh.SampleKind.PUT
            os.kill(worker.proc.pid, signal.SIGKILL)
            killed = time.monotonic()
            gone = receive(alive)
            elapsed = time.monotonic() - killed
        finally:
            rig.stop(worker.proc)
    assert gone.kind == zenoh.SampleKind.DELETE
    assert elapsed < 1.0, f"the token went {elapsed:.3f} s after SIGKILL"


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_a_signal_stops_the_worker_cleanly(sky, sig):
    kite = f"stop-{sig.name}"
    scene = one_kite_scene(sky.tmp, kite)
    with rig.client(sky.router.endpoint) as session:
        alive = session.liveliness().declare_subscriber(keys.alive_sim(kite), zenoh.handlers.RingChannel(16))
        worker = start_worker(sky.tmp, sky.router.endpoint, kite, scene)
        try:
            assert receive(alive).kind == zenoh.SampleKind.PUT
            assert keys.scene(kite) in rig.get_all(session, keys.SCENE_ALL)
            os.kill(worker.proc.pid, sig)
            status = worker.proc.wait(5.0)
        finally:
            rig.stop(worker.proc)
        assert status == 0, worker.output()
        assert receive(alive).kind == zenoh.SampleKind.DELETE
        rig.wait_until(lambda: keys.scene(kite) not in rig.get_all(session, keys.SCENE_ALL))
    assert "Traceback" not in worker.err.read_text(), worker.output()


IGRID = rig.ROOT / "scenes" / "igrid2002.toml"


def test_kites_of_flies_only_that_sites_kites(sky):
    worker = start_worker(sky.tmp, sky.router.endpoint, "w-tokyo", IGRID, "--site", "Tokyo", "--kites-of", "Tokyo")
    try:
        with Watch(sky.router.endpoint, "w-tokyo") as watch:
            status = watch.wait_status()
            assert status.kites == ("tokyo-1", "tokyo-2", "tokyo-3")
            assert watch.wait_frame("tokyo-2").rows == 5
        with rig.client(sky.router.endpoint) as session:
            entries = rig.get_all(session, keys.SCENE_ALL)
        assert {k for k, v in entries.items() if codec.decode_map(v)["worker"] == "w-tokyo"} == {
            keys.scene(f"tokyo-{i}") for i in (1, 2, 3)
        }
    finally:
        assert rig.stop(worker.proc) == 0, worker.output()


def test_kites_of_with_kites_copies_that_sites_first_kite():
    scene = replicate(kites_of(load_scene(IGRID), "Vancouver"), 2)
    assert [(k.name, k.site) for k in scene.kites] == [("vancouver-1-0", "Vancouver"), ("vancouver-1-1", "Vancouver")]
    assert kites_of(load_scene(rig.ROOT / "scenes" / "default.toml"), "").kites  # no site given: site ""


def refused_worker(*args: str) -> subprocess.CompletedProcess:
    """`kites sim` with ``args``, run to its exit (30 s at the most), its output captured as text."""
    return subprocess.run([*WORKER_COMMAND, *args], cwd=rig.ROOT, capture_output=True, text=True, timeout=30)


def test_kites_of_a_site_without_kites_is_one_line_naming_the_option_and_status_2():
    result = refused_worker("--scene", str(IGRID), "--name", "w", "--kites-of", "Mars")
    assert result.returncode == 2
    assert result.stderr.strip().splitlines() == [
        f"kites sim: {IGRID}: --kites-of: no kite has site 'Mars'; "
        "the scene's sites are 'Chicago', 'Vancouver', 'Tokyo', 'Virginia'"
    ]


def test_a_bad_scene_is_one_line_and_status_2(tmp_path):
    scene = tmp_path / "bad.toml"
    scene.write_text('[[kites]]\nname = "k"\nhead = [0, 0]\n')
    result = refused_worker("--scene", str(scene), "--name", "w")
    assert result.returncode == 2
    assert result.stderr.strip().splitlines() == [
        f"kites sim: {scene}: kites[0].head: must be 3 finite numbers [x, y, z] in m, got [0, 0]"
    ]


def test_workers_wait_for_the_router_and_survive_its_restart(tmp_path):
    port = rig.free_port()
    endpoint = rig.endpoint_at(port)
    state = tmp_path / "router.msgpack"
    names = ("w-r1", "w-r2")
    workers = [start_worker(tmp_path, endpoint, n, one_kite_scene(tmp_path, f"{n}-kite"), wait=False) for n in names]
    router = None
    try:
        time.sleep(1.0)  # the workers start before the router and wait for it
        router = rig.start_router(tmp_path, state=state, port=port)
        for worker in workers:
            wait_ready(worker)
        with rig.client(endpoint) as session:
            put_wind(session, STORED_WIND)
            rig.wait_until(lambda: keys.WIND in rig.get_all(session, keys.WIND))
        watches = [Watch(endpoint, n) for n in names]
        try:
            last = []
            for watch, n in zip(watches, names, strict=True):
                watch.wait_status(lambda s: s.wind == tuple(STORED_WIND))
                last.append(watch.wait_frame(f"{n}-kite"))
            assert rig.stop(router.proc) == 0
            down = time.monotonic()
            time.sleep(0.5)
            router = rig.start_router(tmp_path, state=state, port=port)
            outage = time.monotonic() - down
            for watch, n, before in zip(watches, names, last, strict=True):
                status = watch.wait_status(lambda s: s.reconnects >= 1 and s.connected, timeout=15.0)
                assert status.wind == tuple(STORED_WIND)  # flown through the outage, and still stored
                after = watch.wait_frame(f"{n}-kite", lambda f, seq=before.seq: f.seq > seq)
                # it kept flying (and counting frames) while no router was there to carry them
                assert after.t_sim - before.t_sim > outage
                assert after.seq - before.seq == pytest.approx((after.t_sim - before.t_sim) * 60, abs=1)
            with rig.client(endpoint) as session:
                assert codec.decode_wind(rig.get_all(session, keys.WIND)[keys.WIND]).velocity == STORED_WIND
                put_wind(session, (0.0, 0.0, -1.0))  # the subscriptions came back with the router
                for watch in watches:
                    watch.wait_status(lambda s: s.wind == (0.0, 0.0, -1.0))
        finally:
            for watch in watches:
                watch.session.close()
    finally:
        for worker in workers:
            assert rig.stop(worker.proc) == 0, worker.output()
        if router is not None:
            rig.stop(router.proc)


def test_an_overloaded_worker_slows_down_instead_of_spiralling(sky):
    # dt = 1 us: 16,667 steps a frame, several frame periods of work each
    scene = one_kite_scene(sky.tmp, "heavy-kite", dt=1e-6)
    worker = start_worker(sky.tmp, sky.router.endpoint, "w-heavy", scene)
    try:
        with Watch(sky.router.endpoint, "w-heavy") as watch:
            status = watch.wait_status(lambda s: s.frames_sent > 2)
            assert status.behind is True
            assert 0 < status.realtime_factor < 0.6
            assert status.lag_s <= 0.1 + 1e-9
            frames = [watch.wait_frame("heavy-kite")]
            frames.append(watch.wait_frame("heavy-kite"))
            # each frame still flies exactly one frame period of sim time
            assert frames[1].t_sim - frames[0].t_sim == pytest.approx((frames[1].seq - frames[0].seq) / 60, abs=1e-5)
            with rig.client(sky.router.endpoint) as session:
                put_wind(session, (0.0, 0.0, 2.0))
                watch.wait_status(lambda s: s.wind == (0.0, 0.0, 2.0), timeout=5.0)  # still obeys
    finally:
        assert rig.stop(worker.proc) == 0, worker.output()


def test_the_guard_catches_an_unstable_kite_and_the_status_says_which(sky):
    # dt = 20 ms is 30 times verlet's stable step for this kite; the guard's dt / 16 is still too long
    scene = one_kite_scene(sky.tmp, "wild-kite", dt=0.02)
    worker = start_worker(sky.tmp, sky.router.endpoint, "w-wild", scene)
    try:
        with Watch(sky.router.endpoint, "w-wild") as watch:
            status = watch.wait_status(lambda s: s.unrecovered > 0)
            assert status.guard_events >= status.unrecovered
            assert status.guard["wild-kite"].unrecovered > 0
            frame = watch.wait_frame("wild-kite")
            assert np.all(np.isfinite(frame.positions))  # frozen at its last good state, never NaN
    finally:
        assert rig.stop(worker.proc) == 0, worker.output()


# -- zenohd -----------------------------------------------------------------------------------


def test_the_worker_flies_against_zenohd(tmp_path):
    endpoint = rig.endpoint_at(rig.free_port())
    config = rig.ROOT / "router" / "zenohd.json5"  # with the storage-manager plugin, as tests/router does
    with rig.zenohd_running(config, tmp_path / "zenohd.log", endpoint, "-l", endpoint):
        with rig.client(endpoint) as session:
            put_wind(session, STORED_WIND)
            rig.wait_until(lambda: keys.WIND in rig.get_all(session, keys.WIND))
        worker = start_worker(tmp_path, endpoint, "w-zenohd", one_kite_scene(tmp_path, "zenohd-kite"))
        try:
            with Watch(endpoint, "w-zenohd") as watch:
                assert watch.wait_status().wind == tuple(STORED_WIND)  # zenohd's storage served it
                frame = watch.wait_frame("zenohd-kite")
                assert math.isfinite(frame.t_sim) and frame.rows == 5
                with rig.client(endpoint) as session:
                    put_wind(session, (1.0, 0.0, 0.0))
                watch.wait_status(lambda s: s.wind == (1.0, 0.0, 0.0))
        finally:
            assert rig.stop(worker.proc) == 0, worker.output()
