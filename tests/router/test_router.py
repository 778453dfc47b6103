"""`kites router` as a real process: clients put and get over TCP on 127.0.0.1, the router restarts."""

import signal
import socket
import subprocess
import time
from datetime import UTC, datetime, timedelta

import pytest
import zenoh

from kite import codec, keys
from router.storage import load_state
from tests import rig

PROBE = keys.scene("probe")


def wind_at(endpoint: str) -> codec.Wind | None:
    with rig.client(endpoint) as session:
        values = rig.get_all(session, keys.WIND)
    return codec.decode_wind(values[keys.WIND]) if keys.WIND in values else None


def put_and_settle(session, puts: list[tuple[str, bytes]], n: int) -> None:
    """Put ``puts`` in order, then a probe; return once the router has stored the probe.

    The router handles one link's messages in order, so once the probe is stored every put
    before it has been stored or dropped.
    """
    for key, payload in puts:
        session.put(key, payload)
    session.put(PROBE, codec.encode_map({"n": n}))
    rig.wait_until(lambda: rig.get_all(session, PROBE).get(PROBE) == codec.encode_map({"n": n}))


def test_a_stored_wind_is_served_to_a_fresh_client(router):
    with rig.client(router.endpoint) as session:
        put_and_settle(session, [(keys.WIND, codec.encode_wind((3.0, -1.5, 0.25), "test", 1.7e9))], 1)
    wind = wind_at(router.endpoint)
    assert wind == codec.Wind((3.0, -1.5, 0.25), "test", 1.7e9)


BAD_WINDS = {
    "non-finite:velocity": codec.encode_wind((float("nan"), 0.0, 0.0)),
    "not-msgpack": b"\xc1 not msgpack",
    "shape": codec.encode_map({"velocity": [1.0, 2.0]}),
    "field:velocity": codec.encode_map({"speed": 4.0}),
}


def test_a_bad_or_stale_wind_does_not_replace_the_stored_one(router, tmp_path):
    good = codec.encode_wind((2.0, 0.0, 0.0), "good")
    with rig.client(router.endpoint) as session:
        put_and_settle(session, [(keys.WIND, good)], 0)
        for n, bad in enumerate(BAD_WINDS.values(), 1):
            put_and_settle(session, [(keys.WIND, bad)], n)
            assert rig.get_all(session, keys.WIND) == {keys.WIND: good}
        # a put stamped 10 s ago arrives after the good one, which the router stamped on arrival
        earlier = zenoh.Timestamp(datetime.now(UTC) - timedelta(seconds=10), b"\x01")
        session.put(keys.WIND, codec.encode_wind((9.0, 0.0, 0.0), "late"), timestamp=earlier)
        put_and_settle(session, [], 99)
        assert rig.get_all(session, keys.WIND) == {keys.WIND: good}
    err = rig.router_output(tmp_path, router.port)[1]
    for reason in [*BAD_WINDS, "stale"]:
        assert f"dropped a message on kites/wind: {reason}" in err


def test_a_wind_with_a_field_it_does_not_have_is_refused_not_stored(router, tmp_path):
    good = codec.encode_wind((2.0, 0.0, 0.0), "good", 1.7e9)
    with rig.client(router.endpoint) as session:
        put_and_settle(session, [(keys.WIND, good)], 0)
        extra = codec.encode_map({"velocity": [5.0, 0.0, 0.0], "origin": "new", "gust_s": 3.0})
        put_and_settle(session, [(keys.WIND, extra)], 1)
        assert rig.get_all(session, keys.WIND) == {keys.WIND: good}
    assert "dropped a message on kites/wind: unknown-field: gust_s" in rig.router_output(tmp_path, router.port)[1]


def test_a_delete_never_takes_the_wind_away_and_is_counted(router, tmp_path):
    good = codec.encode_wind((0.0, 3.0, 0.0), "good", 1.7e9)
    entry = codec.encode_map({"kite": "a"})
    with rig.client(router.endpoint) as session:
        put_and_settle(session, [(keys.WIND, good), (keys.scene("a"), entry)], 0)
        session.delete(keys.WIND)
        put_and_settle(session, [], 1)
        assert rig.get_all(session, keys.WIND) == {keys.WIND: good}
        session.delete("kites/**")  # takes every scene entry (the probe's too), never the wind
        rig.wait_until(lambda: not rig.get_all(session, keys.SCENE_ALL))
        assert rig.get_all(session, "kites/**") == {keys.WIND: good}
    err = rig.router_output(tmp_path, router.port)[1]
    assert "dropped a message on kites/wind: delete: the wind is only ever replaced" in err
    rig.stop(router.proc)  # and what the state file keeps
    assert set(load_state(tmp_path / "router.msgpack")) == {keys.WIND}


def test_scene_entries_are_listed_under_the_scene_wildcard_and_deleted_by_it(router):
    entries = {keys.scene(name): codec.encode_map({"rows": 5, "cols": 50, "name": name}) for name in ("a", "b-2")}
    with rig.client(router.endpoint) as session:
        put_and_settle(session, list(entries.items()) + [("kites/scene/a/b", codec.encode_map({}))], 1)
        listed = rig.get_all(session, keys.SCENE_ALL)
        assert listed == {**entries, PROBE: codec.encode_map({"n": 1})}
        assert rig.get_all(session, "kites/**").keys() == {*entries, PROBE}
        session.delete(keys.SCENE_ALL)
        rig.wait_until(lambda: not rig.get_all(session, keys.SCENE_ALL))


def test_values_survive_a_restart(tmp_path):
    state = tmp_path / "router.msgpack"
    wind = codec.encode_wind((1.0, 2.0, 3.0), "before", 1.7e9)
    scene = codec.encode_map({"rows": 5})
    first = rig.start_router(tmp_path, state)
    try:
        with rig.client(first.endpoint) as session:
            put_and_settle(session, [(keys.WIND, wind), (keys.scene("a"), scene)], 1)
    finally:
        status = rig.stop(first.proc)
    assert status == 0
    assert set(load_state(state)) == {keys.WIND, keys.scene("a"), PROBE}
    second = rig.start_router(tmp_path, state)
    try:
        assert "(3 values)" in rig.router_output(tmp_path, second.port)[0]
        with rig.client(second.endpoint) as session:
            assert rig.get_all(session, keys.WIND) == {keys.WIND: wind}
            assert rig.get_all(session, keys.scene("a")) == {keys.scene("a"): scene}
    finally:
        status = rig.stop(second.proc)
    assert status == 0


def test_values_written_while_running_survive_a_crash(tmp_path):
    state = tmp_path / "router.msgpack"
    wind = codec.encode_wind((4.0, 0.0, -1.0), "before-crash")
    first = rig.start_router(tmp_path, state)
    try:
        with rig.client(first.endpoint) as session:
            put_and_settle(session, [(keys.WIND, wind)], 1)
        # written within the debounce interval (0.2 s), not only on a clean stop
        rig.wait_until(lambda: state.exists() and keys.WIND in load_state(state), timeout=3.0)
    finally:
        first.proc.kill()
        first.proc.wait(5)
    second = rig.start_router(tmp_path, state)
    try:
        assert wind_at(second.endpoint) == codec.decode_wind(wind)
    finally:
        status = rig.stop(second.proc)
    assert status == 0


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_a_stop_signal_exits_0_within_seconds_and_frees_the_port(router, sig):
    with rig.client(router.endpoint) as session:
        put_and_settle(session, [], 1)  # a session has come and gone: there is something to close
    t0 = time.monotonic()
    assert rig.stop(router.proc, timeout=5.0, sig=sig) == 0
    assert time.monotonic() - t0 < 5.0
    with socket.socket() as s:  # nothing is left listening (closed connections may linger in TIME_WAIT)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind(("127.0.0.1", router.port))
        s.listen()


def test_a_corrupt_state_file_is_set_aside_and_the_router_starts_empty(tmp_path):
    state = tmp_path / "router.msgpack"
    state.write_bytes(b"\x00 this is not a state file")
    running = rig.start_router(tmp_path, state)
    try:
        err = rig.router_output(tmp_path, running.port)[1]
        assert f"{state}: not a msgpack file" in err and f"{state}.corrupt" in err
        assert (tmp_path / "router.msgpack.corrupt").read_bytes() == b"\x00 this is not a state file"
        assert wind_at(running.endpoint) is None
        with rig.client(running.endpoint) as session:  # and it works
            put_and_settle(session, [(keys.WIND, codec.encode_wind((1.0, 0.0, 0.0)))], 1)
        assert wind_at(running.endpoint).velocity == (1.0, 0.0, 0.0)
    finally:
        status = rig.stop(running.proc)
    assert status == 0
    assert keys.WIND in load_state(state)


def test_a_taken_endpoint_is_one_plain_line_naming_it(tmp_path):
    with socket.socket() as holder:
        holder.bind(("127.0.0.1", 0))
        holder.listen()
        endpoint = rig.endpoint_at(holder.getsockname()[1])
        done = subprocess.run([*rig.ROUTER_COMMAND, "--listen", rig.endpoint_at(rig.free_port()), endpoint,
                               "--state", str(tmp_path / "router.msgpack")],
                              capture_output=True, text=True, timeout=60)  # fmt: skip
    assert done.returncode == 1
    assert done.stderr == f"kites router: cannot listen on {endpoint}: address in use\n"


def _router_with(tmp_path, *words: str) -> tuple[subprocess.Popen, str]:
    """`kites router` with ``words``, its state in tmp_path: the process and its ready line, once it printed it."""
    out, err = tmp_path / "router-with.out", tmp_path / "router-with.err"
    with open(out, "wb") as stdout, open(err, "wb") as stderr:
        proc = subprocess.Popen([*rig.ROUTER_COMMAND, "--state", str(tmp_path / "router.msgpack"), *words],
                                cwd=rig.ROOT, stdin=subprocess.DEVNULL, stdout=stdout, stderr=stderr)  # fmt: skip
    try:
        rig.wait_until(lambda: rig.READY in out.read_text() or proc.poll() is not None, 30)
        assert proc.poll() is None, err.read_text()
    except BaseException:
        rig.stop(proc)
        raise
    return proc, out.read_text().splitlines()[0]


def _reachable(endpoint: str) -> bool:
    try:
        with rig.client(endpoint):
            return True
    except zenoh.ZError:
        return False


def test_a_router_listens_where_a_cfg_says_and_the_cfg_wins_over_listen(tmp_path):
    flag, cfg = rig.endpoint_at(rig.free_port()), rig.endpoint_at(rig.free_port())
    proc, line = _router_with(tmp_path, "--listen", flag, "--cfg", f'listen/endpoints:["{cfg}"]')
    try:
        assert line.startswith(f"{rig.READY}{cfg}; state in ")
        rig.wait_for_router(cfg)
        with rig.client(cfg) as session:  # and it is the router with the storage
            put_and_settle(session, [], 1)
        assert not _reachable(flag)
    finally:
        assert rig.stop(proc) == 0


def test_a_router_listens_where_its_zenoh_config_file_says(tmp_path):
    endpoint = rig.endpoint_at(rig.free_port())
    config = tmp_path / "router.json5"
    config.write_text(f'{{ listen: {{ endpoints: ["{endpoint}"] }} }}\n')
    proc, line = _router_with(tmp_path, "--zenoh-config", str(config))
    try:
        assert line.startswith(f"{rig.READY}{endpoint}; state in ")
        rig.wait_for_router(endpoint)
    finally:
        assert rig.stop(proc) == 0
