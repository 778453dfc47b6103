"""The storage's state file, validation and limits, in-process."""

import logging
import time

import msgpack
import pytest
import zenoh

import fabric as session_config
from kite import codec, keys
from router import storage
from router.storage import CorruptState, Stored, load_or_set_aside, load_state, save_state, validate
from tests import rig

STAMP = "2026-12-13T10:54:00.475442023Z/62b1f40afec3aaa44a15235aa0ac8fa8"


def stored(payload: bytes) -> Stored:
    return Stored(payload, "zenoh/bytes", zenoh.Timestamp.parse_rfc3339(STAMP))


def test_a_saved_state_loads_back_the_same_values(tmp_path):
    path = tmp_path / "sub" / "router.msgpack"
    values = {keys.WIND: stored(codec.encode_wind((1, 2, 3))), keys.scene("a"): stored(codec.encode_map({"x": 1}))}
    save_state(path, values)
    loaded = load_state(path)
    assert {k: v.payload for k, v in loaded.items()} == {k: v.payload for k, v in values.items()}
    assert all(v.encoding == "zenoh/bytes" and v.timestamp.to_string_rfc3339_lossy() == STAMP for v in loaded.values())
    assert [p.name for p in path.parent.iterdir()] == ["router.msgpack"]  # no temporary file left


def test_a_missing_state_file_is_an_empty_storage(tmp_path):
    assert load_state(tmp_path / "none.msgpack") == {}


def entry(payload: bytes, **extra) -> dict:
    return {"payload": payload, "encoding": "zenoh/bytes", "timestamp": None, **extra}


@pytest.mark.parametrize(
    "content, problem",
    [
        (b"\xc1", "not a msgpack file"),
        (msgpack.packb([1, 2]), "not a Kites router state file"),
        (msgpack.packb({"v": 2, "values": {}}), "not a Kites router state file"),
        (msgpack.packb({"v": 1, "values": {keys.WIND: "text"}}), "values.kites/wind: expected a map"),
        (msgpack.packb({"v": 1, "values": {keys.WIND: entry(b"\xc1")}}), "values.kites/wind: not-msgpack"),
        (msgpack.packb({"v": 1, "values": {"kites/other": entry(codec.encode_map({}))}}), "values.kites/other: key"),
        (
            msgpack.packb({"v": 1, "values": {keys.WIND: entry(codec.encode_wind((0, 0, 0)), timestamp="x")}}),
            "values.kites/wind.timestamp",
        ),  # fmt: skip
    ],
)
def test_a_corrupt_state_file_is_an_error_naming_the_file_and_the_problem(tmp_path, content, problem):
    path = tmp_path / "router.msgpack"
    path.write_bytes(content)
    with pytest.raises(CorruptState, match=problem) as error:
        load_state(path)
    assert str(path) in str(error.value)


def test_a_corrupt_state_file_is_moved_aside_without_overwriting_an_earlier_one(tmp_path, caplog):
    path = tmp_path / "router.msgpack"
    for n in (1, 2):
        path.write_bytes(b"\xc1 corrupt %d" % n)
        with caplog.at_level(logging.ERROR):
            assert load_or_set_aside(path) == {}
    assert not path.exists()
    assert (tmp_path / "router.msgpack.corrupt").read_bytes() == b"\xc1 corrupt 1"
    assert (tmp_path / "router.msgpack.corrupt.2").read_bytes() == b"\xc1 corrupt 2"
    assert f"moved it to {tmp_path / 'router.msgpack.corrupt.2'}" in caplog.text


@pytest.mark.parametrize(
    "key, payload, reason",
    [
        (keys.WIND, codec.encode_wind((float("inf"), 0, 0)), "non-finite:velocity"),
        (keys.WIND, codec.encode_wind((1e6, 0, 0)), "range:velocity"),
        ("kites/scene/a/b", codec.encode_map({}), "key"),
        ("kites/scene/*", codec.encode_map({}), "wildcard"),
        (keys.scene("a"), msgpack.packb({"v": 9}), "version"),
    ],
)
def test_validation_rejects_what_the_codec_rejects(key, payload, reason):
    with pytest.raises(codec.Rejected) as error:
        validate(key, payload)
    assert error.value.reason == reason


def test_the_storage_refuses_new_keys_when_full_and_writes_its_state_on_close(tmp_path, monkeypatch):
    monkeypatch.setattr(storage, "MAX_VALUES", 2)
    path = tmp_path / "router.msgpack"
    endpoint = rig.endpoint_at(rig.free_port())
    with session_config.open_session("router", listen=[endpoint]) as session:
        # a long debounce: the first change is written at once, the next ones only on close
        with storage.Storage(session, path, debounce=60.0) as store, rig.client(endpoint) as client:
            client.put(keys.scene("a"), codec.encode_map({"name": "a"}))
            rig.wait_until(lambda: path.exists() and load_state(path))
            for name in ("b", "c"):
                client.put(keys.scene(name), codec.encode_map({"name": name}))
            rig.wait_until(lambda: store.rejections.total == 1)
            assert set(store.values()) == {keys.scene("a"), keys.scene("b")}
            assert store.rejections.counts == {(keys.scene("c"), "full"): 1}
            assert set(load_state(path)) == {keys.scene("a")}
    assert set(load_state(path)) == {keys.scene("a"), keys.scene("b")}


def test_a_state_file_that_cannot_be_written_is_logged_once_and_reported_on_close(tmp_path, caplog):
    folder = tmp_path / "state"
    path = folder / "router.msgpack"
    endpoint = rig.endpoint_at(rig.free_port())
    with session_config.open_session("router", listen=[endpoint]) as session:
        with storage.Storage(session, path, debounce=0.05) as store, rig.client(endpoint) as client:
            client.put(keys.scene("a"), codec.encode_map({}))
            rig.wait_until(lambda: path.exists())
            folder.rename(tmp_path / "gone")
            folder.write_text("a file where the state's folder was")
            with caplog.at_level(logging.ERROR):
                for n in range(3):
                    client.put(keys.scene("a"), codec.encode_map({"n": n}))
                    rig.wait_until(lambda n=n: store.values()[keys.scene("a")].payload == codec.encode_map({"n": n}))
                    time.sleep(0.1)
    assert not store.saved
    assert caplog.text.count(f"cannot write the state file {path}") == 1
