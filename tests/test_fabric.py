"""fabric: the Zenoh settings of a command line (parsed, checked, in their order of precedence) and opening a
session with retries, against real routers and real `kites` processes."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import threading
import time

import hypothesis
import pytest
import zenoh
from hypothesis import strategies as st

import fabric
from tests import rig

KITES = [sys.executable, "-m", "piece.cli"]
QUEUE = "transport/link/tx/queue/size/interactive_high"


def settings(*argv: str) -> fabric.Settings:
    """What ``add_zenoh_arguments`` makes of ``argv``."""
    parser = argparse.ArgumentParser()
    fabric.add_zenoh_arguments(parser)
    return parser.parse_args(list(argv)).zenoh_settings


def value(conf: zenoh.Config, key: str):
    return json.loads(conf.get_json(key))


@pytest.fixture
def queue_file(tmp_path):
    """A zenoh configuration file that sets the INTERACTIVE_HIGH queue to 4 and a client's endpoint."""
    path = tmp_path / "zenoh.json5"
    path.write_text(
        "{ // JSON5, as zenoh reads it\n"
        '  connect: { endpoints: ["tcp/127.0.0.1:7001"] },\n'
        "  transport: { link: { tx: { queue: { size: { interactive_high: 4 } } } } },\n"
        "}\n"
    )
    return path


# -- precedence ------------------------------------------------------------------------------------------


def test_without_settings_kites_defaults_apply():
    client, router = fabric.config("client"), fabric.config("router")
    assert value(client, QUEUE) == 8
    assert value(client, "scouting/multicast/enabled") is False
    assert fabric.endpoints(client, "connect") == [fabric.DEFAULT_ENDPOINT]
    assert fabric.endpoints(router, "listen") == [fabric.DEFAULT_ENDPOINT]
    assert value(router, "mode") == "router"


def test_a_files_value_is_kept_over_the_kites_default_and_the_other_defaults_still_apply(queue_file):
    conf = fabric.config("client", settings=settings("--zenoh-config", str(queue_file)))
    assert value(conf, QUEUE) == 4
    assert fabric.endpoints(conf, "connect") == ["tcp/127.0.0.1:7001"]
    assert value(conf, "scouting/multicast/enabled") is False  # the file leaves it at zenoh's default


def test_the_process_flags_beat_the_file(queue_file):
    conf = fabric.config("client", "tcp/127.0.0.1:7002", settings=settings("--zenoh-config", str(queue_file)))
    assert fabric.endpoints(conf, "connect") == ["tcp/127.0.0.1:7002"]
    assert value(conf, QUEUE) == 4


def test_cfg_beats_the_file_and_the_flags_and_the_last_cfg_of_a_key_wins(queue_file):
    given = settings("--cfg", f"{QUEUE}:16", "--zenoh-config", str(queue_file),
                     "--cfg", 'connect/endpoints:["tcp/127.0.0.1:7003"]', "--cfg", f"{QUEUE}:32")  # fmt: skip
    assert given == fabric.Settings(queue_file, ((QUEUE, "16"), ("connect/endpoints", '["tcp/127.0.0.1:7003"]'),
                                                 (QUEUE, "32")))  # fmt: skip
    conf = fabric.config("client", "tcp/127.0.0.1:7002", connect_timeout_ms=500, settings=given)
    assert value(conf, QUEUE) == 32
    assert fabric.endpoints(conf, "connect") == ["tcp/127.0.0.1:7003"]
    assert value(conf, "connect/timeout_ms") == 500  # what no --cfg names stays the process's
    moved = fabric.config("client", settings=settings("--cfg", "connect/timeout_ms:900", "--cfg", "mode:'peer'"))
    assert value(moved, "connect/timeout_ms") == 900
    assert value(moved, "mode") == "peer"


def test_settings_given_to_a_child_are_the_same_settings_with_the_file_made_absolute(queue_file, monkeypatch):
    monkeypatch.chdir(queue_file.parent)
    given = settings("--zenoh-config", queue_file.name, "--cfg", 'listen/endpoints:["tcp/127.0.0.1:7004"]')
    assert given.file == queue_file and given.file.is_absolute()
    assert settings(*given.argv()) == given
    assert fabric.NO_SETTINGS.argv() == []


# -- bad settings stop the command while its line is parsed --------------------------------------------


SCENE = str(rig.ROOT / "scenes" / "default.toml")
STANDIN = [sys.executable, "-m", "bench.standin"]
BAD = [  # (command line, how its one line of stderr starts); {tmp}: the test's directory
    ([*KITES, "router", "--cfg", "nocolon"], "kites router: error: argument --cfg: expected KEY:VALUE, e.g. "
     "transport/link/tx/queue/size/interactive_high:16, got 'nocolon'"),
    ([*KITES, "router", "--zenoh-config", "{tmp}"], "kites router: error: argument --zenoh-config: {tmp}: not a file"),
    ([*KITES, "router", "--zenoh-config", "{tmp}/broken.json5"], "kites router: error: argument --zenoh-config: "
     "{tmp}/broken.json5: expected array, boolean, null, number, object, or string (line 1, column 22)"),
    ([*KITES, "sim", "--scene", SCENE, "--name", "w", "--cfg", f"{QUEUE}:lots"],
     f"kites sim: error: argument --cfg: {QUEUE}: zenoh refuses 'lots': expected array, "),
    ([*KITES, "viewer", "--cfg", "no/such/setting:1"],
     "kites viewer: error: argument --cfg: no/such/setting: zenoh refuses '1': unknown key"),
    ([*KITES, "up", "--zenoh-config", "{tmp}/missing.json5"],
     "kites up: error: argument --zenoh-config: {tmp}/missing.json5: no such file"),
    ([*KITES, "netlab", "--cfg", f"{QUEUE}:"], "kites netlab: error: argument --cfg: expected KEY:VALUE"),
    ([*STANDIN, "--kites", "1", "--cfg", "nocolon"], "python -m bench.standin: error: argument --cfg: expected"),
    ([*KITES, "spawn", "--cfg", ":16"], "kites spawn: error: argument --cfg: expected KEY:VALUE"),
]  # fmt: skip


def test_a_bad_setting_is_exit_2_and_one_line_naming_it_without_zenohs_source_paths(tmp_path):
    (tmp_path / "broken.json5").write_text("{ transport: { link: ")
    procs = []
    for argv, expected in BAD:
        argv = [word.replace("{tmp}", str(tmp_path)) for word in argv]
        proc = subprocess.Popen(argv, cwd=rig.ROOT, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True)  # fmt: skip
        procs.append((argv, expected.replace("{tmp}", str(tmp_path)), proc))
    for argv, expected, proc in procs:
        try:
            out, err = proc.communicate(timeout=120)
        finally:
            proc.kill()
        assert proc.returncode == 2, (argv, err)
        last = err.strip().splitlines()[-1]
        assert last.startswith(expected), (argv, err)
        assert [line for line in err.splitlines() if "error:" in line] == [last], err  # one line says what
        assert ".rs:" not in err and "Traceback" not in err and out == "", (argv, err)


@hypothesis.settings(max_examples=200, derandomize=True, database=None, deadline=None)
@hypothesis.given(st.sampled_from([QUEUE, "connect/endpoints", "mode", "scouting/multicast/enabled", "no/such", "/",
                                   "a//b", ""]), st.text(max_size=24))  # fmt: skip
def test_any_cfg_is_taken_as_given_or_refused_in_argparses_one_line(key, text):
    try:
        assert fabric.zenoh_pair(f"{key}:{text}") == (key, text)
    except argparse.ArgumentTypeError as error:  # anything else (a zenoh panic) would be a traceback
        assert "\n" not in str(error) and ".rs:" not in str(error), error


# -- opening with retries ---------------------------------------------------------------------------------


def test_a_session_opens_once_a_late_router_appears(tmp_path):
    port = rig.free_port()
    waits: list[zenoh.ZError] = []
    started = threading.Event()
    routers: list[rig.Router] = []

    def late_router() -> None:
        time.sleep(1.5)
        started.set()
        routers.append(rig.start_router(tmp_path, port=port))

    thread = threading.Thread(target=late_router)
    t0 = time.monotonic()
    thread.start()
    try:
        conf = fabric.config("client", rig.endpoint_at(port))
        session = fabric.open_with_retries(conf, threading.Event(), every=0.2, give_up_after=60, on_wait=waits.append)
        assert session is not None
        with session:
            assert started.is_set() and time.monotonic() - t0 >= 1.5
            assert list(session.info.routers_zid())  # a session on the router, not one on its own
        assert len(waits) == 1 and isinstance(waits[0], zenoh.ZError)  # said once, however many tries
    finally:
        thread.join(60)
        for router in routers:
            rig.stop(router.proc)


def test_with_no_router_it_gives_up_on_time_with_zenohs_error():
    conf = fabric.config("client", rig.endpoint_at(rig.free_port()))
    t0 = time.monotonic()
    with pytest.raises(zenoh.ZError):
        fabric.open_with_retries(conf, threading.Event(), every=0.3, give_up_after=1.0)
    assert 1.0 <= time.monotonic() - t0 < 2.5


def test_the_stop_event_ends_the_wait_promptly():
    conf = fabric.config("client", rig.endpoint_at(rig.free_port()))
    stop = threading.Event()
    threading.Timer(0.5, stop.set).start()
    t0 = time.monotonic()
    assert fabric.open_with_retries(conf, stop, every=30.0) is None  # never gives up by itself
    assert 0.5 <= time.monotonic() - t0 < 1.5
