"""The wire format: every payload round-trips, dpcm8 keeps its error bound and its size, every bad
payload is rejected with its reason code, no garbage raises anything else, and docs/wire.md's
reference decoder and example client agree with the code."""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import re
import subprocess
import sys
import time
import warnings
from pathlib import Path

import msgpack
import numpy as np
import pytest

import fabric
from kite import codec, keys
from kite.codec import Rejected, Rejections
from kite.flock import Flock
from kite.planes import Plane, floor
from kite.spec import SPEC_FIELDS, WIND_MAX, KiteSpec
from kite.water import water, wave
from tests.fuzz import payloads

WIRE_MD = Path(__file__).resolve().parents[2] / "docs" / "wire.md"
Q = codec.DEFAULT_QUANTUM
FRAME_BUDGET = 0.5e6 / 8 / 60  # bytes: 0.5 Mbit/s at 60 frames/s, 1041.7


@pytest.fixture(scope="module")
def flown() -> np.ndarray:
    """A default kite after 3 s of flight in a 5 m/s wind: (250, 3) float32, m."""
    flock = Flock(KiteSpec(), heads=[(0, 0, 2.5)], wind=(0, 5, 2))
    for _ in range(60):
        flock.step(30)
    return flock.x[0].copy()


def smooth_kite(rng: np.random.Generator, rows: int = 5, cols: int = 50) -> np.ndarray:
    """A random smooth tail: a centre line bent by a few low sines, a random width: (rows * cols, 3)."""
    u = np.linspace(0.0, 1.0, cols)[:, None]
    length, width = rng.uniform(1, 15), rng.uniform(0.1, 1.5)
    head = rng.uniform([-100, -100, 0], [100, 100, 30])
    k = np.arange(1, 4)[:, None, None]
    bend = (rng.normal(0, 0.2, (3, 1, 3)) * length / k * np.sin(k * np.pi * u + rng.uniform(0, 6, (3, 1, 3)))).sum(0)
    centre = head + u * length * rng.normal(size=3) / math.sqrt(3) + bend
    side = rng.normal(size=3)
    across = np.linspace(-0.5, 0.5, rows)[:, None, None] * width * side / np.linalg.norm(side)
    return (centre[None] + across).reshape(rows * cols, 3)


def wild_kite(rng: np.random.Generator, rows: int = 5, cols: int = 50) -> np.ndarray:
    """Independent normal noise of std 3 m around a random head: residuals far beyond int8, escapes."""
    return rng.uniform(-100, 100, 3) + rng.normal(0, 3, (rows * cols, 3))


def frame_payload(positions, rows: int = 5, cols: int = 50, **kwargs) -> bytes:
    return codec.encode_frame("w1", "k1", 7, 1.5, 1.7e9, rows, cols, positions, **kwargs)


def fields(payload: bytes) -> dict:
    return msgpack.unpackb(payload, raw=False)


def repack(payload: bytes, **changes) -> bytes:
    """``payload`` with fields changed; a value of ``...`` deletes the field."""
    d = fields(payload)
    for name, value in changes.items():
        if value is ...:
            del d[name]
        else:
            d[name] = value
    return msgpack.packb(d, use_bin_type=True)


def packed(**fields_) -> bytes:
    return msgpack.packb({"v": 1, **fields_}, use_bin_type=True)


def reason(decode, payload) -> str:
    with pytest.raises(Rejected) as info:
        decode(payload)
    return info.value.reason


def escapes(payload: bytes) -> int:
    return int((np.frombuffer(fields(payload)["res"], np.int8) == codec.ESCAPE).sum())


def float32_slack(p: np.ndarray, q: float) -> float:
    """Half a float32 ulp at the largest coordinate: what returning float32 adds to the q/2 bound."""
    return float(np.spacing(np.float32(np.abs(p).max() + q))) / 2


def assert_within_half_quantum(decoded: np.ndarray, p: np.ndarray, q: float, slack: float = 0.0) -> None:
    err = np.asarray(decoded, np.float64) - np.asarray(p, np.float64)
    assert np.abs(err).max() <= q / 2 + slack + 1e-9
    assert np.linalg.norm(err, axis=1).max() <= math.sqrt(3) * (q / 2 + slack) + 1e-9


# -- round trips --------------------------------------------------------------------------------


def test_wind_round_trips():
    wind = codec.decode_wind(codec.encode_wind((1, -2.5, 0.25), "cave", 1.7e9))
    assert wind == codec.Wind((1.0, -2.5, 0.25), "cave", 1.7e9)
    assert codec.decode_wind(codec.encode_wind([0, 0, WIND_MAX])) == codec.Wind((0.0, 0.0, WIND_MAX), "", 0.0)


def test_wind_time_and_origin_are_optional():
    assert codec.decode_wind(packed(velocity=[1, 2, 3])) == codec.Wind((1.0, 2.0, 3.0), "", 0.0)
    assert codec.decode_wind(packed(velocity=[1, 2, 3], time=None)).time == 0.0


@pytest.mark.parametrize("encoding", codec.ENCODINGS)
def test_frame_header_round_trips(flown, encoding):
    payload = frame_payload(flown, encoding=encoding)
    frame = codec.decode_frame(payload)
    assert (frame.worker, frame.kite, frame.seq, frame.t_sim, frame.t_send) == ("w1", "k1", 7, 1.5, 1.7e9)
    assert (frame.rows, frame.cols, frame.encoding, frame.nbytes) == (5, 50, encoding, len(payload))
    assert frame.positions.shape == (250, 3) and frame.positions.dtype == np.float32
    assert codec.decode_frame(memoryview(payload)).seq == 7


@pytest.mark.parametrize("encoding", codec.ENCODINGS)
def test_the_header_alone_is_the_frame_without_its_positions(flown, encoding):
    payload = frame_payload(flown, encoding=encoding)
    header, frame = codec.decode_frame_header(payload), codec.decode_frame(payload)
    assert header == codec.FrameHeader(**{f: getattr(frame, f) for f in vars(header)})
    assert not header.segmented
    segment = codec.decode_frame_header(codec.encode_frame_segments("w1", "k1", 7, 1.5, 1.7e9, 5, 50, flown, 2)[1])
    assert (segment.segmented, segment.seg, segment.nseg, segment.col0, segment.kite_cols) == (True, 1, 2, 25, 50)


@pytest.mark.parametrize(
    ("changes", "expected"),
    [
        ({"worker": "a b"}, "field:worker"),
        ({"kite": ...}, "field:kite"),
        ({"seq": -1}, "range:seq"),
        ({"seq": 1.0}, "field:seq"),
        ({"t_sim": math.nan}, "non-finite:t_sim"),
        ({"t_send": -1.0}, "range:t_send"),
        ({"t_send": True}, "field:t_send"),
        ({"rows": 1}, "shape"),
        ({"enc": "png"}, "field:enc"),
        ({"nseg": 2, "seg": 2, "col0": 0, "kite_cols": 50}, "range:seg"),
        ({"nseg": 2, "seg": 0}, "field:col0"),
    ],
)
def test_the_header_is_checked_as_the_whole_frame_is(flown, changes, expected):
    payload = repack(frame_payload(flown), **changes)
    assert reason(codec.decode_frame_header, payload) == expected
    assert reason(codec.decode_frame, payload) == expected


@pytest.mark.parametrize("encoding", codec.ENCODINGS)
def test_a_frame_says_which_wind_it_was_computed_in(flown, encoding):
    payload = frame_payload(flown, encoding=encoding, wind_time=1.7e9 - 0.25)
    assert fields(payload)["v"] == codec.FRAME_VERSION == 2
    assert codec.decode_frame(payload).wind_time == codec.decode_frame_header(payload).wind_time == 1.7e9 - 0.25
    assert codec.decode_frame(frame_payload(flown, encoding=encoding)).wind_time is None  # the scene's own wind
    for payload in codec.encode_frame_segments("w1", "k1", 7, 1.5, 1.7e9, 5, 50, flown, 3, encoding, wind_time=5.0):
        assert codec.decode_frame(payload).wind_time == 5.0
    assert reason(codec.decode_frame, repack(payload, wind_time=-1.0)) == "range:wind_time"
    assert reason(codec.decode_frame, repack(payload, wind_time=math.nan)) == "non-finite:wind_time"


def test_a_frame_without_wind_time_is_read_only_if_its_version_is_1(flown):
    payload = frame_payload(flown, wind_time=3.0)
    assert reason(codec.decode_frame, repack(payload, wind_time=...)) == "field:wind_time"
    assert reason(codec.decode_frame_header, repack(payload, wind_time=...)) == "field:wind_time"
    old = repack(payload, v=1, wind_time=...)  # what a worker sent before frames carried it
    assert codec.decode_frame(old).wind_time is None and codec.decode_frame_header(old).seq == 7
    assert np.array_equal(codec.decode_frame(old).positions, codec.decode_frame(payload).positions)
    assert codec.decode_frame(repack(payload, v=1)).wind_time is None  # v 1 has no wind_time to read
    assert reason(codec.decode_frame, repack(payload, v=3)) == "version"


def test_f32_frames_are_exact(flown):
    assert np.array_equal(codec.decode_frame(frame_payload(flown, encoding="f32")).positions, flown)
    rng = np.random.default_rng(1)
    for rows, cols in ((2, 3), (5, 50), (9, 17)):
        p = rng.normal(0, 50, (rows * cols, 3)).astype(np.float32)
        assert np.array_equal(codec.decode_frame(frame_payload(p, rows, cols, encoding="f32")).positions, p)


def test_dpcm8_is_the_default(flown):
    assert codec.decode_frame(frame_payload(flown)).encoding == "dpcm8"


def test_a_flying_kite_frame_fits_half_a_megabit_at_60_fps(flown):
    payload = frame_payload(flown)
    assert len(payload) < FRAME_BUDGET
    assert_within_half_quantum(codec.decode_frame(payload).positions, flown, Q, float32_slack(flown, Q))


@pytest.mark.parametrize("q", [1e-3, 1e-2, 1e-4])
@pytest.mark.parametrize("shape", [(5, 50), (2, 3), (7, 11)])
@pytest.mark.parametrize("kind", ["smooth", "wild"])
def test_dpcm8_error_is_at_most_half_a_quantum(kind, shape, q):
    rng = np.random.default_rng([kind == "wild", *shape, round(1 / q)])
    make = smooth_kite if kind == "smooth" else wild_kite
    escaped = 0
    for _ in range(20):
        p = make(rng, *shape)
        payload = frame_payload(p, *shape, quantum=q)
        escaped += escapes(payload)
        assert_within_half_quantum(codec.decode_frame(payload).positions, p, q, float32_slack(p, q))
    if kind == "wild":
        assert escaped > 0, "std 3 m noise must force escapes"


def test_dpcm8_residuals_do_not_accumulate_along_a_long_tail():
    """A 2 x 50000 tail wound 20 times round a 5 m helix: the last point is as close as the first."""
    rng = np.random.default_rng(2)
    t = np.linspace(0, 40 * np.pi, 50_000)
    p = np.stack([np.stack([5 * np.cos(t), 5 * np.sin(t), t / 16 + 0.3 * r], -1) for r in (0, 1)])
    p = (p + rng.normal(0, 0.002, p.shape)).reshape(-1, 3)
    assert_within_half_quantum(codec.decode_frame(frame_payload(p, 2, 50_000)).positions, p, Q, float32_slack(p, Q))


def test_encode_refuses_positions_it_cannot_send():
    p = np.zeros((10, 3))
    with pytest.raises(ValueError, match="encoding: must be one of"):
        frame_payload(p, 2, 5, encoding="png")
    p[5, 0] = 3000.0  # 3e9 quanta of 1 um: beyond ext's int32
    with pytest.raises(ValueError, match="positions"):
        frame_payload(p, 2, 5, quantum=1e-6)
    p[5, 0] = np.nan
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(ValueError, match="finite"):
            frame_payload(p, 2, 5)


def test_anchor_round_trips():
    assert codec.decode_anchor(codec.encode_anchor((1, 2, 3), 0.5, "cave", 2.0)) == codec.Anchor(
        (1.0, 2.0, 3.0), 0.5, "cave", 2.0
    )
    assert codec.decode_anchor(codec.encode_anchor([0, -1, 2.5])) == codec.Anchor((0.0, -1.0, 2.5), None, "", 0.0)


def test_imagery_round_trips():
    assert codec.decode_imagery(codec.encode_imagery("matisse-bands")) == codec.Imagery("matisse-bands")


def test_status_round_trips_typed_with_every_field_it_sends():
    status = codec.decode_status(codec.encode_status(payloads.STATUS))
    assert status == payloads.STATUS
    assert status.guard["kite-1"].events == 1 and status.frame_rates.rest == 10.0 and status.wind_latency_ms.n == 2
    sent = fields(codec.encode_status(payloads.STATUS))
    assert set(sent) == {"v", *codec._STATUS_FIELDS} and len(codec._STATUS_FIELDS) == len(sent) - 1
    assert sent["lag_s"] == status.lag_s
    assert sent["frame_rates"] == {"full": 60.0, "unseen": 4.0, "rest": 10.0}
    assert codec.decode_status(repack(codec.encode_status(payloads.STATUS), extra={"anything": [1]})) == status


def test_a_status_without_the_sleeping_count_reads_as_none_asleep():
    """A worker from before sleeping sends no ``kites_asleep``; its status is not dropped."""
    sleeping = dataclasses.replace(payloads.STATUS, kites_asleep=4)
    assert codec.decode_status(codec.encode_status(sleeping)).kites_asleep == 4
    assert codec.decode_status(repack(codec.encode_status(sleeping), kites_asleep=...)).kites_asleep == 0


def test_every_status_field_has_its_reader():
    assert set(codec._STATUS_READ) == set(codec._STATUS_FIELDS)


def test_display_status_round_trips_typed_with_every_field_it_sends():
    status = codec.decode_display_status(codec.encode_display_status(payloads.DISPLAY_STATUS))
    assert status == payloads.DISPLAY_STATUS
    assert status.workers["w"] == codec.WorkerDrawn(1, "Here") and status.reception.fps == 60.0
    assert status.frame_versions == (1, 2) and status.client_names == ("v-0",) and status.final is False
    sent = fields(codec.encode_display_status(payloads.DISPLAY_STATUS))
    assert set(sent) == {"v", *codec._DISPLAY_STATUS_FIELDS} and sent["v"] == codec.VERSION
    assert sent["reception"] == {"frames": 180, "fps": 60.0, "latency_ms": 0.4, "loss": 0.0, "jitter_ms": 1.2,
                                 "lost": 0, "expected": 180}  # fmt: skip
    # A field it does not know is ignored (a newer viewer may add more), as in a worker's status.
    assert codec.decode_display_status(repack(codec.encode_display_status(payloads.DISPLAY_STATUS),
                                              extra={"anything": [1]})) == status  # fmt: skip


def test_a_display_status_without_arrivals_says_nil_for_what_needs_them():
    quiet = codec.Reception(0, 0.0, None, None, None, 0, 0)
    status = dataclasses.replace(payloads.DISPLAY_STATUS, kites=0, workers={}, reception=quiet, final=True)
    assert codec.decode_display_status(codec.encode_display_status(status)) == status


def test_every_display_status_field_has_its_reader():
    assert set(codec._DISPLAY_STATUS_READ) == set(codec._DISPLAY_STATUS_FIELDS)


def test_a_head_pose_round_trips_and_a_bad_one_is_refused_by_name():
    h = math.sqrt(0.5)
    pose = codec.decode_head(codec.encode_head((0.3, -0.2, 1.7), (h, 0, 0, h), "tracker", 5.0))
    assert pose == codec.HeadPose((0.3, -0.2, 1.7), pytest.approx((h, 0, 0, h)), "tracker", 5.0)
    bad = [((0, 0, 1e4), (1, 0, 0, 0), "range:position"), ((0, 0, 1), (1, 1, 0, 0), "range:wxyz"),
           ((0, math.nan, 1), (1, 0, 0, 0), "non-finite:position")]  # fmt: skip
    for position, wxyz, reason in bad:
        with pytest.raises(codec.Rejected) as e:
            codec.decode_head(codec.encode_head(position, wxyz))
        assert e.value.reason == reason


def test_camera_round_trips():
    h = math.sqrt(0.5)
    camera = codec.decode_camera(codec.encode_camera((1, 2, 3), (h, 0, 0, h), 0.9, (0, 0, 2), 5.0))
    assert camera == codec.Camera((1.0, 2.0, 3.0), (h, 0.0, 0.0, h), 0.9, (0.0, 0.0, 2.0), 5.0)
    assert camera.aspect is None  # an older viewer's pose: no aspect
    wide = codec.decode_camera(codec.encode_camera((1, 2, 3), (h, 0, 0, h), 0.9, (0, 0, 2), 5.0, aspect=16 / 9))
    assert wide.aspect == 16 / 9


def test_map_round_trips():
    sent = {"kite": "a", "head": [0.0, 1.0, 2.0], "blob": b"\x00\xff", "nested": {"n": 3}}
    assert codec.decode_map(codec.encode_map(sent)) == {"v": 1, **sent}


# -- a scene entry's world: the planes and the water -------------------------------------------------

SEA = water(level=0.4, density=1025.0, current=(0.2, -0.1, 0.0), drag=150.0, layer=0.02,
            waves=(wave(0.05, 3.0, (1.0, 0.0)), wave(0.02, 1.2, (0.6, 0.8), phase=1.5)))  # fmt: skip
WALL = Plane.through((1.524, 0.0, 0.0), (-1.0, 0.0, 0.0), friction=0.3)
ROOM = (floor(), WALL)


def world_entry(planes=ROOM, sea=SEA) -> codec.SceneEntry:
    return codec.SceneEntry("sea-1", "w1", "Chicago", "matisse-waves", (0.0, 1.0, 2.5), 0.5, {"rows": 5, "cols": 50},
                            planes, sea)  # fmt: skip


def decoded_entry(payload) -> codec.SceneEntry:
    return codec.decode_scene_entry(payload, "sea-1")


def test_a_scene_entry_carries_the_world_it_flies_in():
    entry = world_entry()
    assert decoded_entry(codec.encode_scene_entry(entry)) == entry
    assert decoded_entry(codec.encode_scene_entry(world_entry(planes=(), sea=None))).planes == ()
    still = world_entry(sea=water(level=-1.0))  # no waves, no current, the default layer
    assert decoded_entry(codec.encode_scene_entry(still)).water == still.water
    no_layer = repack(codec.encode_scene_entry(entry), water=water_with(layer=...))
    assert decoded_entry(no_layer).water == dataclasses.replace(SEA, layer=water().layer)


def test_an_entry_without_the_world_stays_valid():
    older = codec.encode_scene_entry(world_entry(planes=None, sea=None))
    assert "planes" not in fields(older) and "water" not in fields(older)
    decoded = decoded_entry(older)
    assert (decoded.planes, decoded.water, decoded.rows) == (None, None, 5)


def test_a_plane_normal_a_little_off_unit_is_normalised():
    payload = repack(codec.encode_scene_entry(world_entry()), planes=[[0.0, 0.0, 1.0005, 0.0, 0.5]])
    (plane,) = decoded_entry(payload).planes
    assert plane.normal == pytest.approx((0.0, 0.0, 1.0), abs=1e-12) and plane.friction == 0.5


def water_with(**changes) -> dict:
    sea = fields(codec.encode_scene_entry(world_entry()))["water"]
    for name, value in changes.items():
        if value is ...:
            del sea[name]
        else:
            sea[name] = value
    return sea


def wave_with(**changes) -> dict:
    one = water_with()["waves"][0]
    one.update(changes)
    return water_with(waves=[one])


@pytest.mark.parametrize(
    ("changes", "expected"),
    [
        ({"planes": {"n": 1}}, "field:planes"),
        ({"planes": [[0, 0, 1, 0, 0.5]] * 7}, "shape"),
        ({"planes": [[0, 0, 1, 0]]}, "shape"),
        ({"planes": [7]}, "field:planes"),
        ({"planes": [[0, 0, "up", 0, 0.5]]}, "field:planes"),
        ({"planes": [[0, 0, True, 0, 0.5]]}, "field:planes"),
        ({"planes": [[0, 0, 1, math.nan, 0.5]]}, "non-finite:planes"),
        ({"planes": [[0, 0, 1, 2e4, 0.5]]}, "range:planes"),
        ({"planes": [[0, 0, 2, 0, 0.5]]}, "range:planes"),
        ({"planes": [[0, 0, 0, 0, 0.5]]}, "range:planes"),
        ({"planes": [[0, 0, 1, 0, -0.1]]}, "range:planes"),
        ({"planes": [[0, 0, 1, 0, 11.0]]}, "range:planes"),
        ({"water": [0.0]}, "field:water"),
        ({"water": water_with(level=...)}, "field:water.level"),
        ({"water": water_with(level="sea")}, "field:water.level"),
        ({"water": water_with(level=math.inf)}, "non-finite:water.level"),
        ({"water": water_with(level=2000.0)}, "range:water.level"),
        ({"water": water_with(density=0.5)}, "range:water.density"),
        ({"water": water_with(drag=-1.0)}, "range:water.drag"),
        ({"water": water_with(layer=5.0)}, "range:water.layer"),
        ({"water": water_with(current=[0.1, 0.0])}, "shape"),
        ({"water": water_with(current=[0.1, math.nan, 0.0])}, "non-finite:water.current"),
        ({"water": water_with(current=[20.0, 0.0, 0.0])}, "range:water.current"),
        ({"water": water_with(waves={"amplitude": 1})}, "field:water.waves"),
        ({"water": water_with(waves=[water_with()["waves"][0]] * 5)}, "shape"),
        ({"water": water_with(waves=[3])}, "field:water.waves"),
        ({"water": wave_with(amplitude=-0.1)}, "range:water.waves.amplitude"),
        ({"water": wave_with(amplitude=1.0)}, "range:water.waves.amplitude"),  # too steep on a 3 m wave
        ({"water": wave_with(wavelength=0.01)}, "range:water.waves.wavelength"),
        ({"water": wave_with(wavelength=math.nan)}, "non-finite:water.waves.wavelength"),
        ({"water": wave_with(direction=[0.0, 0.0])}, "range:water.waves.direction"),
        ({"water": wave_with(direction=[1.0, 0.0, 0.0])}, "shape"),
        ({"water": wave_with(phase=math.inf)}, "non-finite:water.waves.phase"),
        ({"water": wave_with(phase=None)}, "field:water.waves.phase"),
    ],
    ids=repr,
)
def test_a_bad_world_in_a_scene_entry_is_rejected_naming_its_field(changes, expected):
    with pytest.raises(Rejected) as refused:
        decoded_entry(repack(codec.encode_scene_entry(world_entry()), **changes))
    assert refused.value.reason == expected
    name = next(iter(changes))
    assert name in f"{refused.value.reason} {refused.value.detail}"


def test_a_water_field_a_later_worker_adds_is_ignored():
    payload = repack(codec.encode_scene_entry(world_entry()), water={**water_with(), "salinity": 35})
    assert decoded_entry(payload).water == SEA


# -- rejections: each with its reason --------------------------------------------------------------


@pytest.mark.parametrize(
    "decode",
    [
        codec.decode_wind,
        codec.decode_frame,
        codec.decode_anchor,
        codec.decode_imagery,
        codec.decode_status,
        codec.decode_camera,
        codec.decode_map,
    ],
)
def test_every_decoder_rejects_what_is_not_a_versioned_map(decode):
    good = codec.encode_wind((1, 2, 3))
    assert reason(decode, b"") == "not-msgpack"
    assert reason(decode, b"\xc1") == "not-msgpack"  # a byte msgpack never uses
    assert reason(decode, b"hello, kites") == "not-msgpack"
    assert reason(decode, good[:-3]) == "not-msgpack"  # truncated
    assert reason(decode, good + b"\x00") == "not-msgpack"  # trailing bytes
    assert reason(decode, msgpack.packb({1: 2})) == "not-msgpack"  # a key that is not a string
    assert reason(decode, msgpack.packb([1, 2, 3])) == "not-a-map"
    assert reason(decode, msgpack.packb("v")) == "not-a-map"
    known = codec.FRAME_VERSIONS if decode in (codec.decode_frame, codec.decode_map) else (1,)
    for version in (1, 2, 3, 0, -1, "1", True, 1.0, 2.0, None):
        if version not in known or type(version) is not int:
            assert reason(decode, msgpack.packb({"v": version, "velocity": [1, 2, 3]})) == "version", version
    assert reason(decode, msgpack.packb({"velocity": [1, 2, 3]})) == "version"
    assert reason(decode, b"\x00" * (codec.MAX_PAYLOAD + 1)) == "too-large"


@pytest.mark.parametrize(
    ("velocity", "expected"),
    [
        ([math.nan, 0, 0], "non-finite:velocity"),
        ([0, math.inf, 0], "non-finite:velocity"),
        ([0, 0, -math.inf], "non-finite:velocity"),
        ([1e6, 0, 0], "range:velocity"),
        ([0, -(WIND_MAX + 0.1), 0], "range:velocity"),
        ([1e300, 0, 0], "range:velocity"),
        ([1, 2], "shape"),
        ([1, 2, 3, 4], "shape"),
        ([], "shape"),
        (["1", 2, 3], "field:velocity"),
        ([True, 0, 0], "field:velocity"),
        ([None, 0, 0], "field:velocity"),
        ([[1], 0, 0], "field:velocity"),
        ("1, 2, 3", "field:velocity"),
        (True, "field:velocity"),
        (5.0, "field:velocity"),
        ({"x": 1}, "field:velocity"),
        (None, "field:velocity"),
    ],
    ids=repr,
)
def test_bad_wind_is_rejected(velocity, expected):
    assert reason(codec.decode_wind, packed(velocity=velocity)) == expected


def test_wind_other_fields_are_checked():
    assert reason(codec.decode_wind, packed()) == "field:velocity"
    assert reason(codec.decode_wind, packed(velocity=[1, 2, 3], origin=5)) == "field:origin"
    assert reason(codec.decode_wind, packed(velocity=[1, 2, 3], origin="x" * 201)) == "range:origin"
    assert reason(codec.decode_wind, packed(velocity=[1, 2, 3], time=-1.0)) == "range:time"
    assert reason(codec.decode_wind, packed(velocity=[1, 2, 3], time=math.nan)) == "non-finite:time"
    assert reason(codec.decode_wind, packed(velocity=[1, 2, 3], time="now")) == "field:time"
    assert reason(codec.decode_wind, packed(velocity=[1, 2, 3], time=True)) == "field:time"


def test_a_wind_with_a_field_it_does_not_have_is_refused():
    with pytest.raises(Rejected, match="unknown-field: gust, turbulence"):
        codec.decode_wind(packed(velocity=[1, 2, 3], turbulence=0.2, gust=4.0))
    assert reason(codec.decode_wind, packed(velocity=[1, 2, 3], turbulence=0.2)) == "unknown-field"
    assert reason(codec.decode_wind, packed(speed=3, turbulence=0.2)) == "field:velocity"  # what is wrong comes first
    assert codec.wind_deleted().reason == "delete"


FRAME_FIELDS = ("worker", "kite", "seq", "t_sim", "t_send", "wind_time", "rows", "cols", "enc")


@pytest.mark.parametrize("encoding", codec.ENCODINGS)
def test_frames_missing_a_field_are_rejected(flown, encoding):
    payload = frame_payload(flown, encoding=encoding)
    own = ("pos",) if encoding == "f32" else ("q", "origin", "res", "ext")
    for name in FRAME_FIELDS + own:
        assert reason(codec.decode_frame, repack(payload, **{name: ...})) == f"field:{name}", name


@pytest.mark.parametrize(
    ("changes", "expected"),
    [
        ({"worker": "a/b"}, "field:worker"),
        ({"worker": ""}, "field:worker"),
        ({"kite": "k*"}, "field:kite"),
        ({"kite": "x" * 65}, "field:kite"),
        ({"kite": 3}, "field:kite"),
        ({"seq": -1}, "range:seq"),
        ({"seq": 1.0}, "field:seq"),
        ({"seq": True}, "field:seq"),
        ({"t_sim": -1.0}, "range:t_sim"),
        ({"t_sim": math.nan}, "non-finite:t_sim"),
        ({"t_send": math.inf}, "non-finite:t_send"),
        ({"t_send": 1e12}, "range:t_send"),
        ({"rows": 1}, "shape"),
        ({"rows": 0}, "shape"),
        ({"rows": -5, "cols": -50}, "shape"),
        ({"cols": 2}, "shape"),
        ({"rows": 2, "cols": 50_001}, "shape"),
        ({"rows": 2**40}, "shape"),
        ({"rows": 5.0}, "field:rows"),
        ({"cols": "50"}, "field:cols"),
        ({"rows": 4}, "shape"),  # res no longer matches rows x cols
        ({"enc": "png"}, "field:enc"),
        ({"enc": 8}, "field:enc"),
        ({"enc": b"dpcm8"}, "field:enc"),
        ({"q": 0.0}, "range:q"),
        ({"q": 2.0}, "range:q"),
        ({"q": math.nan}, "non-finite:q"),
        ({"origin": [0, 0]}, "shape"),
        ({"origin": [0, 0, 2e4]}, "range:origin"),
        ({"origin": [0, math.nan, 0]}, "non-finite:origin"),
        ({"res": "text"}, "field:res"),
        ({"res": b"\x00" * 749}, "shape"),
        ({"res": b"\x00" * 751}, "shape"),
        ({"ext": b""}, "shape"),
        ({"ext": "text"}, "field:ext"),
    ],
    ids=repr,
)
def test_bad_dpcm8_frames_are_rejected(changes, expected):
    p = wild_kite(np.random.default_rng(3))
    payload = frame_payload(p)
    assert escapes(payload) > 0
    assert reason(codec.decode_frame, repack(payload, **changes)) == expected


def test_dpcm8_ext_must_match_the_escapes(flown):
    payload = frame_payload(wild_kite(np.random.default_rng(4)))
    ext = fields(payload)["ext"]
    assert reason(codec.decode_frame, repack(payload, ext=ext[:-4])) == "shape"
    assert reason(codec.decode_frame, repack(payload, ext=ext + b"\0\0\0\0")) == "shape"
    assert reason(codec.decode_frame, repack(payload, ext=ext[:-1])) == "shape"
    smooth = frame_payload(flown)
    res = bytearray(fields(smooth)["res"])
    res[100] = 0x80  # one more escape byte, no int32 for it
    assert reason(codec.decode_frame, repack(smooth, res=bytes(res))) == "shape"
    assert codec.decode_frame(repack(smooth, res=bytes(res), ext=fields(smooth)["ext"] + b"\0\0\0\0"))


def test_dpcm8_decoded_beyond_the_position_limit_is_rejected(flown):
    payload = frame_payload(flown)
    d = fields(payload)
    res = bytearray(d["res"])
    res[3 * 60] = 0x80  # point (1, 10), x
    big = np.array([2**31 - 1], "<i4").tobytes()
    assert reason(codec.decode_frame, repack(payload, res=bytes(res), ext=d["ext"] + big)) == "range:pos"
    # every field in range, the points not: origin 9.9 km, q = 1 m, row 0 climbing 127 m a point
    res = np.zeros((2, 3, 3), np.int8)
    res[0, 1, 0] = 127
    far = packed(
        worker="w",
        kite="k",
        seq=0,
        t_sim=0,
        t_send=0,
        rows=2,
        cols=3,
        enc="dpcm8",
        q=1.0,
        origin=[9.9e3, 0, 0],
        res=res.tobytes(),
        ext=b"",
    )
    assert reason(codec.decode_frame, far) == "range:pos"
    assert codec.decode_frame(repack(far, origin=[9.0e3, 0, 0])).positions[2, 0] == 9254.0


@pytest.mark.parametrize(
    ("value", "expected"),
    [
        (math.nan, "non-finite:pos"),
        (math.inf, "non-finite:pos"),
        (-math.inf, "non-finite:pos"),
        (2e4, "range:pos"),
        (3e38, "range:pos"),
    ],
)
def test_f32_frames_with_bad_points_are_rejected(flown, value, expected):
    p = flown.copy()
    p[123, 1] = value
    assert reason(codec.decode_frame, frame_payload(p, encoding="f32")) == expected


def test_f32_frames_of_the_wrong_length_are_rejected(flown):
    payload = frame_payload(flown, encoding="f32")
    pos = fields(payload)["pos"]
    assert reason(codec.decode_frame, repack(payload, pos=pos[:-1])) == "shape"
    assert reason(codec.decode_frame, repack(payload, pos=pos + b"\0" * 12)) == "shape"
    assert reason(codec.decode_frame, repack(payload, pos=list(flown.ravel().tolist()))) == "field:pos"


def test_bad_anchor_and_imagery_are_rejected():
    assert reason(codec.decode_anchor, packed(head=[0, 0])) == "shape"
    assert reason(codec.decode_anchor, packed(head=[0, 0, 1001])) == "range:head"
    assert reason(codec.decode_anchor, packed(head=[0, 0, 1], heading=math.inf)) == "non-finite:heading"
    assert reason(codec.decode_anchor, packed(head=[0, 0, 1], heading="north")) == "field:heading"
    assert reason(codec.decode_imagery, packed(imagery="../../etc/passwd")) == "field:imagery"
    assert reason(codec.decode_imagery, packed(imagery="")) == "field:imagery"
    assert reason(codec.decode_imagery, packed()) == "field:imagery"


@pytest.mark.parametrize(
    ("changes", "expected"),
    [
        ({"worker": ...}, "field:worker"),
        ({"worker": "a b"}, "field:worker"),
        ({"kites": ...}, "field:kites"),
        ({"kites": ["a b"]}, "field:kites"),
        ({"lag_s": -1}, "range:lag_s"),
        ({"steps_per_s": math.nan}, "non-finite:steps_per_s"),
        ({"frames_skipped": ...}, "field:frames_skipped"),  # every field is required
        ({"frames_sent": -1}, "range:frames_sent"),
        ({"kites_asleep": -1}, "range:kites_asleep"),
        ({"kites_asleep": 1.0}, "field:kites_asleep"),
        ({"behind": 1}, "field:behind"),
        ({"encoding": "png"}, "field:encoding"),
        ({"segments": 0}, "range:segments"),
        ({"wind": [0, 0, 101]}, "range:wind"),
        ({"frame_rates": {"full": 60.0, "unseen": 0.0, "rest": 10.0}}, "range:frame_rates.unseen"),
        ({"frame_rates": {"full": 60.0, "rest": 10.0}}, "field:frame_rates.unseen"),
        ({"wind_latency_ms": {"p50": math.inf, "p99": None, "max": None, "n": 0}}, "non-finite:wind_latency_ms.p50"),
        ({"guard": {"kite-1": {"events": -2, "unrecovered": 0}}}, "range:guard.events"),
        ({"guard": {"a b": {"events": 1, "unrecovered": 0}}}, "field:guard"),
        ({"rejected": {"kites/wind": {"version": 1.5}}}, "field:rejected"),
        ({"cameras": "v1-0"}, "field:cameras"),
    ],
)
def test_bad_status_is_rejected_with_its_reason(changes, expected):
    assert reason(codec.decode_status, repack(codec.encode_status(payloads.STATUS), **changes)) == expected


@pytest.mark.parametrize(
    ("changes", "expected"),
    [
        ({"viewer": ...}, "field:viewer"),  # every field is required
        ({"kites": ...}, "field:kites"),
        ({"reception": ...}, "field:reception"),
        ({"viewer": "a/b"}, "field:viewer"),
        ({"kites": -1}, "range:kites"),
        ({"kites": 1.0}, "field:kites"),
        ({"kites": "12"}, "field:kites"),
        ({"clients": True}, "field:clients"),
        ({"final": 0}, "field:final"),
        ({"draw_hz": math.nan}, "non-finite:draw_hz"),
        ({"draw_hz": -1.0}, "range:draw_hz"),
        ({"uptime_s": math.inf}, "non-finite:uptime_s"),
        ({"t_send": 1e12}, "range:t_send"),
        ({"viser": 1}, "field:viser"),
        ({"frame_versions": []}, "field:frame_versions"),
        ({"frame_versions": [2.0]}, "field:frame_versions"),
        ({"workers": {"w": {"kites": -1, "site": ""}}}, "range:workers.kites"),
        ({"workers": {"w": {"kites": 1}}}, "field:workers.site"),
        ({"workers": {"a b": {"kites": 1, "site": ""}}}, "field:workers"),
        ({"reception": {"frames": 1, "fps": math.nan, "latency_ms": None, "loss": None, "jitter_ms": None, "lost": 0,
                        "expected": 0}}, "non-finite:reception.fps"),
        ({"reception": {"frames": 1, "fps": 1.0, "latency_ms": None, "loss": 2.0, "jitter_ms": None, "lost": 0,
                        "expected": 0}}, "range:reception.loss"),
        ({"client_names": ["v 0"]}, "field:client_names"),
        ({"rejected": {"kites/wind": {"version": -1}}}, "field:rejected"),
        ({"wind": [0, 0, math.nan]}, "non-finite:wind"),
        ({"wind": [0, 0]}, "shape"),
    ],
)  # fmt: skip
def test_bad_display_status_is_rejected_naming_its_field(changes, expected):
    payload = repack(codec.encode_display_status(payloads.DISPLAY_STATUS), **changes)
    assert reason(codec.decode_display_status, payload) == expected


@pytest.mark.parametrize(
    ("changes", "expected"),
    [
        ({"wxyz": [1, 0, 0, 0.1]}, "range:wxyz"),  # norm 1.005
        ({"wxyz": [0.5, 0.5, 0.5, 0.4]}, "range:wxyz"),
        ({"wxyz": [0, 0, 0, 0]}, "range:wxyz"),
        ({"wxyz": [2, 0, 0, 0]}, "range:wxyz"),
        ({"wxyz": [1, 0, 0]}, "shape"),
        ({"wxyz": [math.nan, 0, 0, 1]}, "non-finite:wxyz"),
        ({"position": [0, 0, 2e4]}, "range:position"),
        ({"fov": 0.0}, "range:fov"),
        ({"fov": 4.0}, "range:fov"),
        ({"look_at": [0, 0]}, "shape"),
        ({"time": -5.0}, "range:time"),
        ({"aspect": 0.0}, "range:aspect"),
        ({"aspect": 25.0}, "range:aspect"),
        ({"aspect": math.inf}, "non-finite:aspect"),
        ({"aspect": "wide"}, "field:aspect"),
    ],
    ids=repr,
)
def test_bad_cameras_are_rejected(changes, expected):
    good = codec.encode_camera((1, 2, 3), (1, 0, 0, 0), 0.9, (0, 0, 2))
    assert reason(codec.decode_camera, repack(good, **changes)) == expected


def test_rejected_carries_reason_and_detail():
    error = Rejected("range:q", "2.0 not in [1e-06, 1.0]")
    assert (error.reason, error.detail, str(error)) == (
        "range:q",
        "2.0 not in [1e-06, 1.0]",
        "range:q: 2.0 not in [1e-06, 1.0]",
    )
    assert str(Rejected("shape")) == "shape" and isinstance(error, ValueError)


def test_rejections_count_per_key_and_reason_and_log_each_once(caplog):
    drops = Rejections()
    wind_key, frame_key = keys.WIND, keys.frame("w1", "k1")
    arrivals = [(wind_key, b"\xc1")] * 3 + [(wind_key, packed(velocity=[1, 2]))] * 2 + [(frame_key, b"\xc1")] * 4
    with caplog.at_level(logging.WARNING, logger="kites.codec"):
        for key, payload in arrivals:
            try:
                codec.decode_wind(payload)
            except Rejected as error:
                drops.add(key, error)
    assert drops.counts == {(wind_key, "not-msgpack"): 3, (wind_key, "shape"): 2, (frame_key, "not-msgpack"): 4}
    assert drops.total == 9
    assert drops.as_dict() == {wind_key: {"not-msgpack": 3, "shape": 2}, frame_key: {"not-msgpack": 4}}
    logged = [r for r in caplog.records if r.name == "kites.codec"]
    assert [r.levelno for r in logged] == [logging.WARNING] * 3
    messages = [r.getMessage() for r in logged]
    assert messages[0].startswith(f"dropped a message on {wind_key}: not-msgpack")
    assert messages[1].startswith(f"dropped a message on {wind_key}: shape")
    assert messages[2].startswith(f"dropped a message on {frame_key}: not-msgpack")


def test_rejections_log_to_the_logger_given(caplog):
    drops = Rejections(logging.getLogger("kites.test.drops"))
    with caplog.at_level(logging.WARNING, logger="kites.test.drops"):
        drops.add("k", Rejected("x"))
        drops.add("k", Rejected("x"))
    assert [r.name for r in caplog.records] == ["kites.test.drops"]
    assert Rejections().total == 0 and Rejections().as_dict() == {}


# -- fuzz --------------------------------------------------------------------------------------------


def decode_or_reject(decode, payload: bytes, seen: set[str]) -> None:
    """Decode; anything but Rejected (numpy warnings included) fails the test."""
    try:
        decode(payload)
    except Rejected as error:
        seen.add(error.reason)
    else:
        seen.add("accepted")


JUNK = [
    None,
    True,
    False,
    -1,
    0,
    2**63,
    -(2**63),
    1.5,
    math.nan,
    math.inf,
    "",
    "x" * 300,
    "dpcm8",
    "f32",
    b"",
    b"\x80" * 750,
    b"\x7f" * 750,
    [],
    [1, 2, 3],
    [math.nan] * 3,
    [1e30] * 3,
    {},
    {"v": 1},
]


def mutate(rng: np.random.Generator, payload: bytes) -> bytes:
    b = bytearray(payload)
    for _ in range(rng.integers(1, 5)):
        op, i = rng.integers(6), int(rng.integers(len(b)))
        if op == 0:
            b[i] ^= 1 << int(rng.integers(8))
        elif op == 1:
            b[i] = int(rng.integers(256))
        elif op == 2:
            b[i:i] = rng.bytes(int(rng.integers(1, 9)))
        elif op == 3:
            del b[i : i + int(rng.integers(1, 9))]
        elif op == 4:
            b = b[:i]
        else:
            b[i] = int(rng.choice([0x80, 0x7F, 0xFF, 0x00, 0xC0, 0xCA, 0xCB, 0xDC, 0xDE]))
        if not b:
            b = bytearray(b"\x80")
    return bytes(b)


def test_random_bytes_and_mutated_frames_are_only_ever_rejected(flown):
    rng = np.random.default_rng(2026)
    valid = [
        frame_payload(flown),
        frame_payload(wild_kite(rng)),
        frame_payload(flown, encoding="f32"),
        codec.encode_wind((1, 2, 3), "fuzz", 5.0),
    ]
    seen: set[str] = set()
    start = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for i in range(2000):
            junk = rng.bytes(int(rng.integers(0, 300)))
            if i % 4 == 0:  # start like a map so some get past msgpack
                junk = b"\x8a\xa1v\x01" + junk
            for decode in (codec.decode_frame, codec.decode_wind):
                decode_or_reject(decode, junk, seen)
        for i in range(2000):
            mutant = mutate(rng, valid[i % len(valid)])
            for decode in (codec.decode_frame, codec.decode_wind):
                decode_or_reject(decode, mutant, seen)
        for i in range(2000):  # well-formed msgpack, one field swapped for junk
            d = fields(valid[i % 3])
            name = list(d)[int(rng.integers(len(d)))]
            d[name] = JUNK[int(rng.integers(len(JUNK)))]
            decode_or_reject(codec.decode_frame, msgpack.packb(d, use_bin_type=True), seen)
    assert time.perf_counter() - start < 5.0
    # the fuzz reached past msgpack into the fields, the shapes and the positions
    assert {"not-msgpack", "version", "shape", "accepted", "field:velocity"} <= seen
    assert any(r.startswith("range:") for r in seen) and any(r.startswith("field:") for r in seen - {"field:velocity"})


# -- docs/wire.md stays honest --------------------------------------------------------------------


def doc_block(tag: str) -> str:
    found = re.findall(rf"^```python {tag}\n(.*?)^```$", WIRE_MD.read_text(), re.DOTALL | re.MULTILINE)
    assert len(found) == 1, f"docs/wire.md must hold exactly one ```python {tag} block"
    return found[0]


@pytest.fixture(scope="module")
def reference_decoder():
    code = doc_block("reference-decoder")
    assert not re.search(r"^\s*(from|import)\s+kite", code, re.MULTILINE), "the reference stands alone"
    assert len(code.strip().splitlines()) <= 25
    namespace: dict = {}
    exec(compile(code, str(WIRE_MD), "exec"), namespace)
    return namespace["decode_positions"]


@pytest.mark.parametrize("encoding", codec.ENCODINGS)
def test_the_reference_decoder_decodes_like_the_codec(reference_decoder, flown, encoding):
    rng = np.random.default_rng(5)
    cases = [
        (flown, 5, 50, Q),
        (wild_kite(rng), 5, 50, Q),
        (smooth_kite(rng, 3, 7), 3, 7, 1e-2),
        (wild_kite(rng, 2, 3), 2, 3, 1e-4),
    ]
    for p, rows, cols, q in cases:
        payload = frame_payload(p, rows, cols, encoding=encoding, quantum=q)
        ours = codec.decode_frame(payload).positions
        theirs = reference_decoder(msgpack.unpackb(payload, raw=False))
        assert theirs.shape == (rows * cols, 3) and theirs.dtype == np.float64
        assert np.array_equal(theirs.astype(np.float32), ours)
        if encoding == "dpcm8":  # in float64 the bound is q/2 with no float32 rounding on top
            assert_within_half_quantum(theirs, p, q)
        else:
            assert np.array_equal(theirs, np.asarray(p, np.float32))


def test_the_example_client_carries_the_reference_decoder():
    assert doc_block("reference-decoder").split("\n\n\n", 1)[1] in doc_block("example-client")


def test_the_documented_key_space_is_the_code_s():
    text = WIRE_MD.read_text()
    documented = [
        keys.WIND,
        "kites/scene/<kite>",
        "kites/sim/<worker>/<kite>/frame",
        "kites/sim/<worker>/stream",
        "kites/sim/<worker>/status",
        "kites/sim/<worker>/<kite>/anchor",
        "kites/sim/<worker>/<kite>/imagery",
        "kites/sim/<worker>/control",
        "kites/display/<client>/camera",
        "kites/display/<viewer>/status",
        "kites/display/<cave>/head",
        "kites/contact/<worker>",
        "kites/contact/<worker>/<peer>",
        "kites/alive/sim/<worker>",
        "kites/alive/display/<client>",
    ]
    for key in documented:
        assert f"| `{key}` |" in text, key
    assert keys.__doc__.count("``kites/") == len(documented), "a key in kite/keys.py is missing here and in wire.md"
    for expr in (
        keys.FRAMES_ALL,
        keys.STREAMS_ALL,
        keys.STATUS_ALL,
        keys.CAMERAS_ALL,
        keys.DISPLAY_STATUS_ALL,
        keys.HEADS_ALL,
        keys.ALIVE_SIMS,
        keys.ALIVE_DISPLAYS,
        keys.CONTACTS_ALL,
        *keys.STORED,
    ):
        assert f"`{expr}`" in text, expr
    assert f"`{keys.NAME_PATTERN.pattern}`" in text


def test_the_example_client_reads_frames_and_sets_the_wind(tmp_path, flown):
    """The doc's client against a real Zenoh router in this process, playing storage and worker."""
    import zenoh

    script = tmp_path / "kite_client.py"
    script.write_text(doc_block("example-client"))
    endpoint = f"tcp/127.0.0.1:{fabric.free_port()}"
    conf = zenoh.Config()
    conf.insert_json5("mode", '"router"')
    conf.insert_json5("listen/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    winds = []
    with (
        zenoh.open(conf) as router,
        router.declare_queryable(keys.WIND, lambda query: query.reply(keys.WIND, codec.encode_wind((1, 2, 3)))),
        router.declare_subscriber(keys.WIND, lambda s: winds.append(codec.decode_wind(s.payload.to_bytes()))),
    ):
        client = subprocess.Popen(
            [sys.executable, str(script), "--connect", endpoint, "--wind", "0", "5", "2", "--frames", "3"],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        try:
            seq, deadline = 0, time.monotonic() + 30
            while client.poll() is None and time.monotonic() < deadline:
                router.put(keys.frame("w1", "k1"), codec.encode_frame("w1", "k1", seq, 0, 0, 5, 50, flown))
                seq += 1
                time.sleep(0.02)
            out, err = client.communicate(timeout=10)
        finally:
            if client.poll() is None:
                client.kill()
                client.communicate()
    assert client.returncode == 0, err
    lines = out.splitlines()
    assert lines[:2] == ["wind now [1.0, 2.0, 3.0]", "wind set [0.0, 5.0, 2.0]"], out
    tip = flown.reshape(5, 50, 3)[:, -1].astype(np.float64).mean(axis=0)
    frames = lines[2:]
    assert len(frames) == 3, out
    for line in frames:
        match = re.fullmatch(r"w1/k1 seq (\d+) tip \[(.*)\]", line)
        assert match, line
        assert np.allclose([float(c) for c in match[2].split(",")], tip, atol=2e-3)
    assert [w.velocity for w in winds] == [(0.0, 5.0, 2.0)] and winds[0].origin == "kite-client"


def unit_rows(section: str, until: str) -> dict[str, str]:
    """Field cell -> unit cell of each row of the table in docs/wire.md's ``### section`` (up to ``### until``)."""
    text = WIRE_MD.read_text()
    part = text[text.index(f"### {section}\n") : text.index(f"### {until}\n")]
    return {m.group(1): m.group(2) for m in re.finditer(r"^\| (`[^|]+`) \| [^|]+ \| ([^|]+) \|$", part, re.M)}


@pytest.mark.parametrize(
    ("section", "until", "names"),
    [("Status", "Anchor", codec._STATUS_FIELDS), ("Display status", "Scene entry", codec._DISPLAY_STATUS_FIELDS)],
)
def test_every_field_of_a_report_is_documented_with_its_unit(section, until, names):
    rows = unit_rows(section, until)
    assert {name.strip("` ") for cell in rows for name in cell.split(",")} == {"v", *names}


def test_every_field_of_what_a_display_received_is_documented():
    reception = unit_rows("Display status", "Scene entry")["`reception`"]
    for field in dataclasses.fields(codec.Reception):
        assert f"`{field.name}`" in reception, field.name


def test_every_spec_field_of_a_scene_entry_is_documented():
    text = WIRE_MD.read_text()
    section = text[text.index("### Scene entry\n") : text.index("### Control, replies\n")]
    cells = re.findall(r"^\| ((?:`[a-z_0-9]+`(?:, )?)+) \|", section, re.M)
    documented = {name.strip("`") for cell in cells for name in cell.split(", ")}
    assert set(SPEC_FIELDS) <= documented
    world = {"planes", "water", *codec.WATER_FIELDS, *codec.WAVE_FIELDS}
    assert documented - set(SPEC_FIELDS) == {"v", "kite", "worker", "site", "head", "heading", "spec", *world} - {
        "drag"
    }
    sent = fields(codec.encode_scene_entry(world_entry()))
    assert set(sent["water"]) == set(codec.WATER_FIELDS) and set(sent["water"]["waves"][0]) == set(codec.WAVE_FIELDS)


def test_every_field_a_frame_carries_is_documented(flown):
    text = WIRE_MD.read_text()
    section = text[text.index("### Frame\n") : text.index("**Which wind.**")]
    cells = re.findall(r"^\| ((?:`[a-z_0-9]+`(?:, )?)+) \|", section, re.M)
    documented = {name.strip("`") for cell in cells for name in cell.split(", ")}
    for encoding in codec.ENCODINGS:
        sent = [
            frame_payload(flown, encoding=encoding),
            *codec.encode_frame_segments("w1", "k1", 7, 1.5, 1.7e9, 5, 50, flown, 2, encoding),
        ]
        for payload in sent:
            assert set(fields(payload)) <= documented, set(fields(payload)) - documented


def test_contact_messages_round_trip_and_a_broken_one_is_rejected_by_name():
    boxes = np.array([[0, 0, 0, 1, 1, 1], [2, 2, 2, 3, 3, 3]], np.float32)
    header = codec.decode_contact_header(codec.encode_contact_header("w1", "sync", 7, 1.7e9, ["a", "b"], boxes, ["w2"]))
    assert (header.worker, header.mode, header.n, header.kites, header.near) == ("w1", "sync", 7, ("a", "b"), ("w2",))
    np.testing.assert_array_equal(header.boxes, boxes)
    x = np.arange(2 * 3 * 6, dtype=np.float32).reshape(2, 3, 6) * 0.01
    group = codec.ContactGroup(2, 3, 0.01, 1000.0, (0, 3), ("a", "b"), x, -x)
    states = codec.decode_contact_states(codec.encode_contact_states("w1", 7, 1.7e9, [group]))
    g = states.groups[0]
    assert (g.rows, g.cols, g.pinned, g.kites) == (2, 3, (0, 3), ("a", "b"))
    np.testing.assert_array_equal(g.x, x)
    np.testing.assert_array_equal(g.v, -x)
    bad_x = x.copy()
    bad_x[0, 0, 0] = np.nan
    for payload, reason in [
        (codec.encode_contact_states("w1", 7, 1.7e9, [dataclasses.replace(group, x=bad_x)]), "non-finite:x"),
        (codec.encode_contact_states("w1", 7, 1.7e9, [dataclasses.replace(group, pinned=(0, 9))]), "range:pinned"),
        (codec.encode_contact_states("w1", 7, 1.7e9, [dataclasses.replace(group, x=x[:1])]), "shape"),
        (codec.encode_contact_header("w1", "lockstep", 7, 1.7e9, ["a", "b"], boxes, []), "field:mode"),
        (codec.encode_contact_header("w1", "sync", 7, 1.7e9, ["a"], boxes, []), "shape"),
        (codec.encode_contact_header("w1", "sync", 7, 1.7e9, ["a", "b"], boxes[:, ::-1], []), "range:boxes"),
    ]:
        with pytest.raises(codec.Rejected) as e:
            (codec.decode_contact_states if b"groups" in payload else codec.decode_contact_header)(payload)
        assert e.value.reason == reason, (reason, e.value)
