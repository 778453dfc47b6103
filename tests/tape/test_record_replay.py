"""`kites record` and `kites replay` on real processes: a real router, a real worker, a real viewer.

One recording is made for the module: a worker flying the default scene's three kites, a wind
put while it records, the worker stopped before the recording ends (its token and its scene
entries go). Every replay goes into a fresh router, where a second `kites record` is the
subscriber that checks what arrived.
"""

from __future__ import annotations

import json
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader

from kite import codec, keys
from tape import format as tape
from tests import rig
from tests.sim import workers

KITES = 3  # scenes/default.toml
WORKER = "tape"
WIND = (0.5, 1.0, 0.0)
RECORD_S = 6.0
WORKER_STOPS_AT_S = 4.5  # after the recorder starts (its first second is its own start-up)


def kites(*words: str) -> list[str]:
    return [sys.executable, "-m", "piece.cli", *words]


def run(*words: str, timeout: float = 120.0) -> subprocess.CompletedProcess:
    return subprocess.run(kites(*words), cwd=rig.ROOT, capture_output=True, text=True, timeout=timeout)


def spawn(out: Path, *words: str) -> subprocess.Popen:
    with open(out, "wb") as stdout, open(out.with_suffix(".err"), "wb") as stderr:
        return subprocess.Popen(kites(*words), cwd=rig.ROOT, stdin=subprocess.DEVNULL, stdout=stdout, stderr=stderr)


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> tuple[Path, dict]:
    """(the file, its summary): RECORD_S s of a worker flying KITES kites, stopped WORKER_STOPS_AT_S s in."""
    tmp = tmp_path_factory.mktemp("record")
    path = tmp / "show.mcap"
    with rig.router_running(tmp) as router, rig.client(router.endpoint) as session:
        worker = workers.start_worker(tmp, router.endpoint, WORKER)
        try:
            time.sleep(0.5)
            recorder = spawn(tmp / "record.out", "record", "--out", str(path), "--connect", router.endpoint,
                             "--seconds", str(RECORD_S), "--json", str(tmp / "summary.json"))  # fmt: skip
            time.sleep(1.5)
            session.put(keys.WIND, codec.encode_wind(WIND, origin="test"))
            time.sleep(WORKER_STOPS_AT_S - 1.5)
            assert rig.stop(worker.proc, timeout=15) == 0
            assert recorder.wait(RECORD_S + 30) == 0, (tmp / "record.err").read_text()
        finally:
            rig.stop(worker.proc)
    return path, json.loads((tmp / "summary.json").read_text())


@pytest.fixture
def replayed(tmp_path):
    """A function: replay a recording with options into a fresh router while `kites record` records what
    arrives there; returns (kites replay's result, the subscriber's file, the router)."""
    stack = []

    def replay(path: Path, *options: str, settle: float = 1.0):
        router = rig.start_router(tmp_path)
        stack.append(router.proc)
        out = tmp_path / f"got-{len(stack)}.mcap"
        sub = spawn(tmp_path / f"sub-{len(stack)}.out", "record", "--out", str(out), "--connect", router.endpoint,
                    "--quiet")  # fmt: skip
        stack.append(sub)
        time.sleep(2.0)  # its subscriptions declared
        done = run("replay", str(path), "--connect", router.endpoint, "--quiet", *options)
        time.sleep(settle)
        sub.send_signal(signal.SIGINT)
        assert sub.wait(30) == 0, (tmp_path / f"sub-{len(stack) - 1}.err").read_text()
        return done, out, router

    yield replay
    for proc in reversed(stack):
        rig.stop(proc)


def test_the_recording_holds_the_piece_and_the_mcap_package_reads_it(recording):
    path, summary = recording
    assert summary["kites"] == KITES and summary["workers"] == 1 and summary["loss"] == 0.0
    assert summary["frames"] > KITES * 60 * 2  # 60 fps for the seconds the worker flew
    assert summary["stored_values_at_start"] == KITES  # the scene entries, asked of the storage
    assert summary["file_bytes"] == path.stat().st_size
    with open(path, "rb") as f:
        reader = make_reader(f)
        assert reader.get_header().profile == "kites"
        stats = reader.get_summary().statistics
        messages = list(reader.iter_messages())
    assert stats.message_count == len(messages) == summary["messages"]
    topics = {channel.topic for _, channel, _ in messages}
    assert {keys.stream(WORKER), keys.status(WORKER), keys.WIND, keys.alive_sim(WORKER)} <= topics
    assert {keys.scene(f"kite-{i}") for i in (1, 2, 3)} <= topics
    assert not any(t.endswith("/frame") for t in topics)  # the per-kite keys are not recorded by default
    times = [m.log_time for _, _, m in messages]
    assert times == sorted(times)
    streams = [(c, m) for _, c, m in messages if c.topic == keys.stream(WORKER)]
    assert streams[0][0].metadata["priority"] == "INTERACTIVE_HIGH" and streams[0][0].message_encoding == "msgpack"
    assert codec.decode_batch_header(streams[0][1].data).worker == WORKER
    # The worker went while recording: its token and its scene entries' deletes are there, in order.
    kinds = [(c.metadata["source"], c.metadata["kind"]) for _, c, _ in messages if c.topic == keys.alive_sim(WORKER)]
    assert kinds == [("liveliness", "put"), ("liveliness", "delete")]
    scene = [c.metadata["kind"] for _, c, _ in messages if c.topic == keys.scene("kite-1")]
    assert scene == ["put", "delete"]


def test_a_replay_sends_every_payload_byte_for_byte_in_order_then_cleans_up(recording, replayed):
    path, _ = recording
    done, got, _ = replayed(path, "--wind", "--json", "/dev/stdout")
    assert done.returncode == 0, done.stderr
    a, b = tape.by_key(path), tape.by_key(got)
    for key, recorded in a.items():
        arrived = b.get(key, [])
        assert [e.data for e in arrived[: len(recorded)]] == [e.data for e in recorded], key
        # each sample goes as it was sent
        assert {e.channel for e in arrived[: len(recorded)]} == {e.channel for e in recorded}, key
    extra = {k: len(v) - len(a.get(k, [])) for k, v in b.items() if len(v) > len(a.get(k, []))}
    assert all(k[2] == "delete" for k in extra), extra  # only the replay's own clean-up, if any
    # on the recorded schedule: each sample's arrival, less the median offset, within a few ms
    offsets = sorted(y.log_time - x.log_time for k in a for x, y in zip(a[k], b.get(k, []), strict=False))
    median = offsets[len(offsets) // 2]
    late = sorted(abs(o - median) / 1e6 for o in offsets)
    assert late[len(late) // 2] < 5.0 and late[-1] < 500.0, late[-10:]


def test_without_wind_the_recorded_wind_stays_out_of_the_storage(recording, replayed):
    path, _ = recording
    done, got, router = replayed(path)
    assert done.returncode == 0, done.stderr
    assert "1 winds not replayed (--wind replays them)" in done.stdout
    assert keys.WIND not in {k for k, _, _ in tape.by_key(got)}
    with rig.client(router.endpoint) as session:
        assert keys.WIND not in rig.get_all(session, keys.WIND)
    done, _, router = replayed(path, "--wind")
    with rig.client(router.endpoint) as session:
        assert codec.decode_wind(rig.get_all(session, keys.WIND)[keys.WIND]).velocity == pytest.approx(WIND)


def test_from_begins_with_the_state_of_that_moment(recording, replayed):
    path, _ = recording
    done, got, _ = replayed(path, "--from", "2", "--json", "/dev/stdout")
    assert done.returncode == 0, done.stderr
    entries = list(tape.read(got))
    first_batch = next(e for e in entries if e.channel.key == keys.stream(WORKER))
    before = entries[: entries.index(first_batch)]
    # the scene entries and the worker's token were up 2 s in: they come first
    assert {keys.scene(f"kite-{i}") for i in (1, 2, 3)} | {keys.alive_sim(WORKER)} <= {e.channel.key for e in before}
    recorded = [e for e in tape.read(path) if e.channel.key == keys.stream(WORKER)]
    t0 = next(iter(tape.read(path))).log_time
    expected = next(e for e in recorded if e.log_time >= t0 + 2e9)
    assert first_batch.data == expected.data
    assert json.loads(done.stdout[done.stdout.index("{") :])["from"] == 2.0


def test_a_viewer_draws_a_replay_with_the_latencies_of_the_recording(recording, tmp_path):
    """The worker is gone; the replay's token and frames are all a viewer needs to draw its kites, and the
    HUD's latency is the recording's, not the seconds since (the replay's attachment)."""
    path, _ = recording
    with rig.router_running(tmp_path) as router, rig.client(router.endpoint) as session:
        viewer = spawn(tmp_path / "viewer.out", "viewer", "--connect", router.endpoint, "--port",
                       str(rig.free_port()), "--viewer-id", "replayed")  # fmt: skip
        statuses = []

        def on_status(sample) -> None:
            statuses.append(codec.decode_display_status(sample.payload.to_bytes()))

        sub = session.declare_subscriber(keys.display_status("replayed"), on_status)
        try:
            rig.wait_until(lambda: "viewer: http://" in (tmp_path / "viewer.out").read_text(), 90)
            time.sleep(1.0)
            replay = spawn(tmp_path / "replay.out", "replay", str(path), "--connect", router.endpoint, "--quiet")
            drawn = rig.wait_until(lambda: next((s for s in statuses if s.kites == KITES), None), 20)
            assert drawn.workers == {WORKER: codec.WorkerDrawn(KITES, drawn.workers[WORKER].site)}
            moving = rig.wait_until(lambda: next((s for s in statuses if s.kites == KITES and s.reception.frames > 30
                                                  and s.reception.latency_ms is not None), None), 10)  # fmt: skip
            # recorded seconds ago: without the replay's shift the latency would be that old
            assert 0 <= moving.reception.latency_ms < 1000, moving.reception
            assert replay.wait(RECORD_S + 30) == 0
            # the worker stopped in the recording: the viewer lets its kites go as it did live
            rig.wait_until(lambda: statuses[-1].kites == 0, 10)
        finally:
            sub.undeclare()
            rig.stop(viewer, timeout=15)


def test_a_loop_plays_again_from_the_start(recording, tmp_path):
    path, _ = recording
    short = tmp_path / "loop"
    router = rig.start_router(tmp_path)
    try:
        proc = subprocess.Popen(kites("replay", str(path), "--from", "1", "--speed", "4", "--loop", "--quiet",
                                      "--connect", router.endpoint, "--json", str(short) + ".json"), cwd=rig.ROOT,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)  # fmt: skip
        time.sleep(3.5)  # 4 s of recording at 4x: a pass a second
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=30)
        assert proc.returncode == 0, err
        result = json.loads(Path(str(short) + ".json").read_text())
        assert result["passes"] >= 2 and result["speed"] == 4.0, out
    finally:
        rig.stop(router.proc)


def test_a_recorder_killed_leaves_a_file_that_replays_up_to_its_last_chunk(tmp_path, replayed):
    with rig.router_running(tmp_path) as router:
        worker = workers.start_worker(tmp_path, router.endpoint, WORKER)
        try:
            path = tmp_path / "killed.mcap"
            recorder = spawn(tmp_path / "killed.out", "record", "--out", str(path), "--connect", router.endpoint)
            time.sleep(4.0)
            recorder.send_signal(signal.SIGKILL)
            recorder.wait(10)
        finally:
            rig.stop(worker.proc)
    tail = tape.Tail()
    entries = list(tape.read(path, tail))
    assert not tail.complete and entries
    seconds = (entries[-1].log_time - entries[0].log_time) / 1e9
    assert seconds > 1.0  # all but at most the last second (and a start-up) was written
    done, got, _ = replayed(path)
    assert done.returncode == 0, done.stderr
    assert "ends without its summary" in done.stdout and "at most its last 1 s" in done.stdout
    batches = [e.data for e in entries if e.channel.key == keys.stream(WORKER)]
    assert [e.data for e in tape.read(got) if e.channel.key == keys.stream(WORKER)] == batches
    # cut mid-chunk: the same, with the bytes after the last whole chunk unreadable
    cut = tmp_path / "cut.mcap"
    shutil.copy(path, cut)
    with open(cut, "r+b") as f:
        f.truncate(int(path.stat().st_size * 0.7))
    tail = tape.Tail()
    assert 0 < len(list(tape.read(cut, tail))) < len(entries) and 0 < tail.lost_bytes
    done = run("replay", str(cut), "--connect", "tcp/127.0.0.1:1", "--quiet")  # no router: it says so after the look
    assert "ends without its summary" in done.stdout and done.returncode == 1


@pytest.mark.parametrize(("words", "says"), [
    (("replay", "/nonexistent.mcap"), "no such file"),
    (("replay", "README.md"), "not an MCAP file"),
    (("record", "--out", "x.mcap", "--keys", "other/**"), "matches no Kites key"),
    (("record", "--out", "x.mcap", "--seconds", "nan"), "must be a number of seconds above 0"),
    (("record", "--out", "README.md"), "exists (--force to overwrite it)"),
    (("replay", "README.md", "--speed", "0"), "must be a number above 0"),
])  # fmt: skip
def test_bad_input_gets_one_line_naming_it(words, says):
    done = run(*words)
    assert done.returncode == 2 and says in done.stderr and "Traceback" not in done.stderr, done.stderr


def test_a_replay_into_a_router_where_its_worker_flies_warns(recording, tmp_path):
    path, _ = recording
    with rig.router_running(tmp_path) as router:
        worker = workers.start_worker(tmp_path, router.endpoint, WORKER)
        try:
            done = run("replay", str(path), "--connect", router.endpoint, "--quiet", "--from", "2")
        finally:
            rig.stop(worker.proc)
    assert done.returncode == 0 and f"warning: {WORKER} already fly on this router" in done.stderr, done.stderr


def test_from_past_the_end_is_refused(recording):
    path, _ = recording
    done = run("replay", str(path), "--from", "99")
    assert done.returncode == 2 and "--from 99: the recording runs from 0 to" in done.stderr


def test_the_replay_mark_carries_the_shift_and_nothing_else_breaks_a_reader():
    assert codec.replay_shift(codec.encode_replay(12.5)) == 12.5
    assert codec.replay_shift(None) == 0.0
    for bad in (b"", b"\xc1", codec.encode_map({"replay": "x"}), codec.encode_map({"replay": float("nan")})):
        assert codec.replay_shift(bad) == 0.0
