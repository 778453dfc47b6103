"""A fuzzer at the real processes: `kites router`, `kites sim` and `kites viewer` take PER_KEY malformed
messages on every key they listen on, count each one with a reason, and fly on.

hypothesis (derandomized, so every run sends the same messages) draws a corpus of malformed
payloads per key from tests/fuzz/payloads.py; each is checked in this process to be refused
by the decoder its receiver runs (a malformed payload that a decoder accepted would fail
test_fuzz_decoders.py). The corpus is cycled up to PER_KEY messages per key (payloads over
64 kB go once: huge arrays, 1 MB blobs) and put, with congestion control BLOCK so that the
router drops none, on:

| key | listened to by | what is sent |
|---|---|---|
| ``kites/wind`` | router storage, worker, viewer | malformed winds |
| ``kites/sim/w/<kite>/anchor``, ``.../imagery`` | worker | malformed commands to real kites; good ones |
|   |   | to invented kites (out-of-range ids) and to keys that are not names |
| ``kites/sim/w/control`` (get with a payload) | worker | malformed requests; removing invented kites |
| ``kites/display/<c>/camera`` | worker, viewer | malformed cameras |
| ``kites/sim/ghost/stream``       | viewer | malformed batches from a worker that looks alive |
| ``kites/sim/ghost/status`` | viewer | malformed status |
| ``kites/scene/ghost`` | router storage, viewer | malformed scene entries |
| ``kites/alive/sim/*``, ``kites/alive/display/*`` | viewer; worker (displays) | TOKENS liveliness tokens |
|   |   | whose names are not names |

The worker's command queues hold 256 samples a frame (60 frames/s), so puts are paced at
RATE per key and control queries kept at most CONTROL_WINDOW in flight: every message then
reaches its decoder. Afterwards every process is alive, a good wind still reaches the storage
and the kites, frames still flow, and each process's counters (the worker's status, the
viewer's ``--report``, the router's last log line) rose by exactly what it was sent; the
viewer's batches, which it decodes on arrival, by at least those that are not even a map
and at most what was sent (a best-effort put may be dropped on the way).
"""

from __future__ import annotations

import ast
import json
import re
import subprocess
import sys
import threading
import time
import tomllib
from collections import deque
from dataclasses import dataclass, field

import zenoh
from hypothesis import HealthCheck, Phase, given, settings

from kite import codec, keys
from kite.codec import Rejected
from kite.scene import load_scene
from router.storage import validate
from sim.control import RemoveKite, decode_control
from tests import rig
from tests.fuzz import payloads
from tests.sim import workers
from viewer.feed import parse_entry

PER_KEY = 10_000  # malformed messages per key family
CORPUS = 150  # hypothesis examples drawn per key family (and every truncation of its good payload)
RATE = 1_000  # messages/s per key family: a worker drains its queues (256 each) 60 times a second
# The worker's queues drop their oldest when full (the bound on a flood's work per frame), uncounted:
# on a loaded machine (load 9 on 2 cores) a stall of the worker's loop past 0.25 s loses some.
QUEUE_LOSS = 0.02
CONTROL_WINDOW = 32  # control queries in flight (the worker's queue holds 64)
TOKENS = 500  # liveliness tokens with bad names, of workers and of displays (each a PUT and a DELETE)
HUGE = 64 << 10  # bytes: a payload this big is sent once, not cycled
WORKER = "w"
SCENE = workers.DEFAULT_SCENE
KITES = [k.name for k in load_scene(SCENE).kites]
GHOST = "ghost"  # a worker that the fuzzer makes look alive (its liveliness token), so the viewer decodes its frames
GHOSTS = [f"ghost-{i}" for i in range(8)]  # its kites
VIEWER_READY = "viewer: http://"


def _draw(strategy, n: int) -> list:
    out: list = []

    @settings(max_examples=n, derandomize=True, database=None, deadline=None, phases=[Phase.generate],
              suppress_health_check=list(HealthCheck))  # fmt: skip
    @given(strategy)
    def collect(value):
        out.append(value)

    collect()
    return out


def _refused(decode, payload: bytes) -> bool:
    try:
        decode(payload)
    except Rejected:
        return True
    return False


def _cycled(messages: list[tuple[str, bytes]], n: int) -> list[tuple[str, bytes]]:
    """``messages`` repeated up to ``n`` (each huge one once)."""
    small = [m for m in messages if len(m[1]) <= HUGE]
    huge = [m for m in messages if len(m[1]) > HUGE]
    return huge + [small[i % len(small)] for i in range(n - len(huge))]


def _malformed(kind: str) -> list[bytes]:
    """About CORPUS payloads of ``kind``: every truncation, and each way of breaking it drawn in its share."""
    good = payloads.GOOD[kind]
    return [good[:n] for n in range(len(good))] + [
        p
        for strategy, share in (
            (payloads.bad_field(kind), 0.6),
            (payloads.bad_version(kind), 0.1),
            (payloads.missing_field(kind) if payloads.required(kind) else None, 0.1),
            (payloads.not_a_map(), 0.1),
            (payloads.garbage(), 0.1),
        )  # fmt: skip
        if strategy is not None
        for p in _draw(strategy, int(share * CORPUS))
    ]


@dataclass
class Corpus:
    puts: dict[str, list[tuple[str, bytes]]] = field(default_factory=dict)  # family -> (key, payload)
    control: list[bytes] = field(default_factory=list)
    scene_not_a_map: int = 0  # of the scene puts, those the router's storage refuses too (not a versioned map)
    frames_not_a_map: int = 0  # of the frame puts, those the viewer refuses on arrival for sure


def build_corpus() -> Corpus:
    corpus = Corpus()
    worker_scene = load_scene(SCENE)
    defaults = tomllib.loads(SCENE.read_text()).get("kite", {})

    def malformed(kind: str, decode) -> list[bytes]:
        return [p for p in _malformed(kind) if _refused(decode, p)]

    corpus.puts["wind"] = [(keys.WIND, p) for p in malformed("wind", codec.decode_wind)]
    for kind, decode in (("anchor", codec.decode_anchor), ("imagery", codec.decode_imagery)):
        build = getattr(keys, kind)
        bad = [(build(WORKER, KITES[i % len(KITES)]), p) for i, p in enumerate(malformed(kind, decode))]
        invented = [(build(WORKER, f"no-such-kite-{i}"), payloads.GOOD[kind]) for i in range(100)]
        not_names = [(f"kites/sim/{WORKER}/not.a.name-{i}/{kind}", payloads.GOOD[kind]) for i in range(10)]
        corpus.puts[kind] = bad + invented + not_names
    corpus.puts["camera"] = [(keys.camera("fuzz-cam"), p) for p in malformed("camera", codec.decode_camera)]
    corpus.puts["status"] = [(keys.status(GHOST), p) for p in malformed("status", codec.decode_status)]
    batches = malformed("batch", lambda p: codec.StreamDecoder().decode(p))
    corpus.puts["frame"] = [(keys.stream(GHOST), p) for p in batches]
    scene = [p for p in malformed("scene", lambda p: parse_entry(keys.scene("ghost"), p))]
    corpus.puts["scene"] = [(keys.scene("ghost"), p) for p in scene]

    def control_refused(payload: bytes) -> bool:
        try:
            request = decode_control(payload, worker_scene, defaults)
        except Rejected:
            return True
        return isinstance(request, RemoveKite) and request.name not in KITES

    drawn = _malformed("control")
    removes = [codec.encode_map({"op": "remove", "kite": f"no-such-kite-{i}"}) for i in range(50)]
    corpus.control = [p for p in drawn if control_refused(p)] + removes

    for family, messages in corpus.puts.items():
        assert len(messages) >= 50, f"{family}: only {len(messages)} malformed payloads drawn"
        corpus.puts[family] = _cycled(messages, PER_KEY)
    corpus.control = [m for _, m in _cycled([("", p) for p in corpus.control], PER_KEY)]
    corpus.scene_not_a_map = sum(
        _refused(lambda p: validate(keys.scene("ghost"), p), p) for _, p in corpus.puts["scene"]
    )
    corpus.frames_not_a_map = sum(_refused(codec.decode_map, p) for _, p in corpus.puts["frame"])
    return corpus


def blast_puts(session: zenoh.Session, corpus: Corpus) -> None:
    """Every family's puts, interleaved, each family at RATE messages/s."""
    families = list(corpus.puts.values())
    start = time.perf_counter()
    for i in range(max(len(f) for f in families)):
        for messages in families:
            if i < len(messages):
                key, payload = messages[i]
                session.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)
        if i % 50 == 49 and (ahead := (i + 1) / RATE - (time.perf_counter() - start)) > 0:
            time.sleep(ahead)


def blast_tokens(session: zenoh.Session) -> None:
    """TOKENS liveliness tokens of workers and of displays whose names are not names, declared then withdrawn."""
    alive = session.liveliness()
    tokens = []
    for start in range(0, TOKENS, 50):  # 50 of each a 50 ms: the worker's queue holds 256 a frame
        for i in range(start, min(start + 50, TOKENS)):
            tokens += [alive.declare_token(f"kites/alive/sim/not.a.name-{i}"),
                       alive.declare_token(f"kites/alive/display/not.a.name-{i}")]  # fmt: skip
        time.sleep(0.05)
    for start in range(0, len(tokens), 100):
        for token in tokens[start : start + 100]:
            token.undeclare()
        time.sleep(0.05)


def blast_control(session: zenoh.Session, requests: list[bytes], answers: list[dict]) -> None:
    pending: deque = deque()

    def settle(handler) -> None:
        for reply in handler:
            answers.append(codec.decode_map(reply.ok.payload.to_bytes()) if reply.ok else {"error": "error reply"})

    for payload in requests:
        pending.append(session.get(keys.control(WORKER), payload=payload, timeout=10))
        if len(pending) >= CONTROL_WINDOW:
            settle(pending.popleft())
    while pending:
        settle(pending.popleft())


def start_viewer(tmp_path, endpoint: str) -> tuple[subprocess.Popen, object]:
    out = tmp_path / "viewer.out"
    with open(out, "wb") as stdout, open(tmp_path / "viewer.err", "wb") as stderr:
        proc = subprocess.Popen([sys.executable, "-m", "piece.cli", "viewer", "--connect", endpoint, "--port",
                                 str(rig.free_port()), "--viewer-id", "fuzz-viewer", "--report",
                                 str(tmp_path / "viewer.json")], cwd=rig.ROOT, stdin=subprocess.DEVNULL,
                                stdout=stdout, stderr=stderr)  # fmt: skip
    return proc, out


def _sum(counts: dict[str, dict[str, int]], match) -> int:
    return sum(n for key, reasons in counts.items() if match(key) for n in reasons.values())


def test_every_process_counts_ten_thousand_malformed_messages_a_key_and_flies_on(tmp_path):
    router = rig.start_router(tmp_path)
    procs = [router.proc]
    try:
        worker = workers.start_worker(tmp_path, router.endpoint, WORKER, wait=False)
        viewer, viewer_out = start_viewer(tmp_path, router.endpoint)
        procs += [worker.proc, viewer]
        t0 = time.perf_counter()
        corpus = build_corpus()
        corpus_s = time.perf_counter() - t0
        workers.wait_ready(worker)
        rig.wait_until(lambda: VIEWER_READY in viewer_out.read_text() or viewer.poll() is not None, 60)
        assert viewer.poll() is None, (tmp_path / "viewer.err").read_text()
        with rig.client(router.endpoint) as session:
            token = session.liveliness().declare_token(keys.alive_sim(GHOST))
            watch = workers.Watch(router.endpoint, WORKER)
            try:
                before = watch.wait_status(lambda s: list(s.kites) == KITES, 10)
                assert before.rejected_total == 0, before.rejected
                answers: list[dict] = []
                control = threading.Thread(target=blast_control, args=(session, corpus.control, answers))
                t1 = time.perf_counter()
                control.start()
                blast_puts(session, corpus)
                blast_tokens(session)
                control.join(60)
                blast_s = time.perf_counter() - t1
                sent = {family: len(messages) for family, messages in corpus.puts.items()}
                sent["control"] = len(corpus.control)
                print(
                    f"fuzz: corpus in {corpus_s:.1f} s; sent {sum(sent.values())} messages in {blast_s:.1f} s: {sent}"
                )

                # Every control request was answered, with an error.
                assert len(answers) == sent["control"]
                assert all(a.get("ok") is False and a.get("error") for a in answers)
                # The worker counted every one of its messages that its queues held, each with a reason.
                sent["tokens"] = 2 * TOKENS  # each one's appearance and withdrawal, on each of the two expressions
                expected = sent["wind"] + sent["anchor"] + sent["imagery"] + sent["camera"] + sent["control"]
                expected += sent["tokens"]
                floor = expected - QUEUE_LOSS * (expected - sent["control"])
                status = watch.wait_status(lambda s: s.rejected_total >= floor, 20)
                time.sleep(1.0)  # a status period or two: what is still queued
                status = watch.wait_status(timeout=5)
                rejected = status.rejected
                print(f"fuzz: the worker counted {status.rejected_total} of {expected}: {rejected}")
                assert status.rejected_total <= expected
                assert _sum(rejected, lambda k: k == keys.WIND) >= (1 - QUEUE_LOSS) * sent["wind"]
                assert _sum(rejected, lambda k: k == keys.CAMERAS_ALL) >= (1 - QUEUE_LOSS) * sent["camera"]
                assert _sum(rejected, lambda k: k == keys.ALIVE_DISPLAYS) >= (1 - QUEUE_LOSS) * sent["tokens"]
                control_keys = (keys.control(WORKER), keys.shape(keys.control(WORKER)))  # after 64 keys, by shape
                assert _sum(rejected, lambda k: k in control_keys) == sent["control"]
                assert all(reason for reasons in rejected.values() for reason in reasons)
                assert len(rejected) <= 2 * codec.MAX_COUNTED_KEYS + 1, "the counters grew with the invented keys"

                # Still working: a good wind reaches the storage and the kites, frames flow.
                wind = codec.encode_wind((3.0, 1.0, 0.0), "fuzz", time.time())
                session.put(keys.WIND, wind)
                watch.wait_status(lambda s: s.wind == (3.0, 1.0, 0.0), 10)
                assert rig.get_all(session, keys.WIND) == {keys.WIND: wind}
                for kite in KITES:
                    watch.wait_frame(kite)
                session.delete(keys.scene("ghost"))  # what the router's storage let through (see the report)
            finally:
                watch.__exit__()
                token.undeclare()
        for proc in procs:
            assert proc.poll() is None, f"a process died: {proc.args}"

        assert rig.stop(viewer, timeout=15) == 0
        report = json.loads((tmp_path / "viewer.json").read_text())
        seen = report["rejected"]
        assert sorted(report["kites_shown"]) == sorted(KITES)
        assert _sum(seen, lambda k: k == keys.WIND) == sent["wind"]
        assert _sum(seen, lambda k: k == keys.CAMERAS_ALL) == sent["camera"]
        assert _sum(seen, lambda k: k == keys.STATUS_ALL) == sent["status"]
        assert _sum(seen, lambda k: k == keys.SCENE_ALL) == sent["scene"]
        assert _sum(seen, lambda k: k == keys.ALIVE_SIMS) == sent["tokens"]
        assert _sum(seen, lambda k: k == keys.ALIVE_DISPLAYS) == sent["tokens"]
        frames_counted = _sum(seen, lambda k: k == keys.STREAMS_ALL or k.endswith("/stream") or k == codec.OTHER_KEYS)
        assert corpus.frames_not_a_map <= frames_counted <= sent["frame"]
        print(f"fuzz: the viewer counted {frames_counted} of {sent['frame']} frames (the rest were overtaken)")

        assert rig.stop(worker.proc, timeout=15) == 0
        assert rig.stop(router.proc, timeout=15) == 0
        _, err = rig.router_output(tmp_path, router.port)
        dropped = re.search(r"dropped (\d+) messages: (\{.*\})", err)
        assert dropped, err[-2000:]
        stored = ast.literal_eval(dropped.group(2))
        assert _sum(stored, lambda k: k == keys.WIND) == sent["wind"]
        assert _sum(stored, lambda k: k == keys.scene("ghost")) == corpus.scene_not_a_map
    finally:
        for proc in procs:
            rig.stop(proc)
