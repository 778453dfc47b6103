"""Every decoder, fed malformed payloads by hypothesis: it refuses them with Rejected(reason), never anything else.

The payloads are tests/fuzz/payloads.py's (NaN and infinities, truncated msgpack, wrong types,
wrong shapes, huge arrays, unknown versions, names that are not one key chunk). Runs are
derandomized, so CI sees the same examples every time.
"""

from __future__ import annotations

import logging

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from kite import codec, keys
from kite.codec import Rejected
from kite.scene import parse_scene
from router.storage import validate
from sim.control import decode_control
from tests.fuzz import payloads
from viewer.feed import parse_entry

FUZZ = settings(max_examples=200, derandomize=True, database=None, deadline=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])  # fmt: skip
SCENE = parse_scene('[[kites]]\nname = "kite-1"\nhead = [0.0, 0.0, 2.5]\n', "fuzz")

# kind -> the decoder every receiver of that kind runs
DECODERS = {
    "wind": codec.decode_wind,
    "frame": codec.decode_frame,
    "frame-f32": codec.decode_frame,
    "batch": lambda payload: codec.StreamDecoder().decode(payload),
    "anchor": codec.decode_anchor,
    "imagery": codec.decode_imagery,
    "status": codec.decode_status,
    "display-status": codec.decode_display_status,
    "camera": codec.decode_camera,
    "head": codec.decode_head,
    "control": lambda payload: decode_control(payload, SCENE, {}),
    "scene": lambda payload: parse_entry(keys.scene("kite-1"), payload),
}


def test_every_kind_has_a_decoder_and_its_good_payload_passes():
    assert set(DECODERS) == set(payloads.KINDS)
    for kind, decode in DECODERS.items():
        decode(payloads.GOOD[kind])


def _refused(decode, payload) -> None:
    with pytest.raises(Rejected) as caught:
        decode(payload)
    assert caught.value.reason and " " not in caught.value.reason


def _survived(decode, payload) -> None:
    try:
        decode(payload)
    except Rejected:
        pass


@pytest.mark.parametrize(
    "kind, strategy, check",
    [(kind, payloads.must_reject, _refused) for kind in payloads.KINDS]
    + [(kind, payloads.anything, _survived) for kind in payloads.KINDS],
    ids=[f"{kind}-refuses-malformed" for kind in payloads.KINDS]
    + [f"{kind}-raises-only-rejected" for kind in payloads.KINDS],
)
def test_a_decoder_refuses_malformed_payloads_and_raises_nothing_but_rejected(kind, strategy, check):
    FUZZ(given(strategy(kind))(lambda payload: check(DECODERS[kind], payload)))()


@pytest.mark.parametrize("kind", ["wind", "anchor", "camera", "frame", "display-status"])
def test_non_finite_numbers_are_refused_as_non_finite(kind):
    good = codec.decode_map(payloads.GOOD[kind])
    numeric = [f for f, spec in payloads.FIELDS[kind].items() if spec.split(":")[0].rstrip("?") == "number"]
    vectors = [f for f, spec in payloads.FIELDS[kind].items() if spec.startswith("vector")]
    assert numeric or vectors
    for value in (payloads.NAN, payloads.INF, -payloads.INF):
        for field in numeric:
            with pytest.raises(Rejected, match=f"non-finite:{field}"):
                DECODERS[kind](payloads._packb({**good, field: value}))
        for field in vectors:
            with pytest.raises(Rejected, match=f"non-finite:{field}"):
                DECODERS[kind](payloads._packb({**good, field: [0.0, value, 0.0]}))


@pytest.mark.parametrize("kind", payloads.KINDS)
def test_an_unknown_version_is_refused_as_version(kind):
    good = codec.decode_map(payloads.GOOD[kind])
    for version in (0, 1, 2, 3, -1, 1.0, 2.0, True, "1", None, 2**40):
        if version in payloads.versions(kind) and type(version) is int:
            continue
        with pytest.raises(Rejected) as caught:
            DECODERS[kind](payloads._packb({**good, "v": version}))
        assert caught.value.reason == "version"


@FUZZ
@given(st.binary(max_size=2000))
def test_the_router_storage_refuses_what_no_kite_could_use(payload):
    """router.storage.validate: a wind must decode; a scene entry must be a versioned map."""
    for key in (keys.WIND, keys.scene("kite-1")):
        try:
            validate(key, payload)
        except Rejected:
            continue
        codec.decode_map(payload)  # what it accepted is at least a versioned map


@FUZZ
@given(st.one_of(st.text(max_size=120), st.lists(st.sampled_from(["kites", "sim", "w", "", "*", "**", "frame",
                                                                   "anchor", "imagery", "status", "scene", "a b",
                                                                   "x" * 65]), max_size=6).map("/".join)))  # fmt: skip
def test_key_parsers_raise_only_bad_key(key):
    for parse in (keys.parse_frame, keys.parse_kite_command, keys.parse_status, keys.parse_scene, keys.parse_camera,
                  keys.parse_display_status, keys.parse_alive_sim, keys.parse_alive_display):  # fmt: skip
        try:
            names = parse(key)
        except keys.BadKey:
            continue
        for name in [names] if isinstance(names, str) else names:
            assert keys.NAME_PATTERN.fullmatch(name)


def test_rejections_keep_a_bounded_number_of_keys_however_many_are_named(caplog):
    """A flood of anchors to invented kites must not grow a worker's counters (and its status) without bound,
    nor hide what comes after it under another key."""
    rejections = codec.Rejections(logging.getLogger("fuzz"))
    with caplog.at_level(logging.WARNING, "fuzz"):
        for i in range(5000):
            rejections.add(keys.anchor("w", f"no-such-{i}"), Rejected("unknown-kite"))
        for key in (keys.WIND, keys.control("w"), f"kites/scene/{'x/' * 200}y"):
            rejections.add(key, Rejected("version"))
        for i in range(500):
            rejections.add(f"kites/scene/{'x/' * i}y", Rejected("version"))
    counts = rejections.as_dict()
    assert rejections.total == 5000 + 3 + 500
    assert len(counts) <= 2 * codec.MAX_COUNTED_KEYS + 1
    assert len(caplog.records) <= 2 * codec.MAX_COUNTED_KEYS + 1
    assert counts["kites/sim/*/*/anchor"]["unknown-kite"] == 5000 - codec.MAX_COUNTED_KEYS
    assert counts[keys.WIND] == {"version": 1}
    assert counts["kites/sim/*/control"] == {"version": 1}
    assert sum(counts[codec.OTHER_KEYS].values()) > 0
    assert keys.shape(keys.ALIVE_DISPLAYS) == keys.ALIVE_DISPLAYS and keys.shape("kites/alive/sim/x") == keys.ALIVE_SIMS
    assert all(keys.shape(expr) == expr for expr in (keys.WIND, keys.FRAMES_ALL, keys.CAMERAS_ALL, keys.SCENE_ALL))


def test_the_shape_of_every_key_keeps_its_words_and_hides_its_names():
    builders = (keys.scene, keys.frame, keys.status, keys.anchor, keys.imagery, keys.control, keys.camera,
                keys.display_status, keys.alive_sim, keys.alive_display)  # fmt: skip
    for build in builders:
        n = build.__code__.co_argcount
        shaped = keys.shape(build(*["name-x"] * n))
        assert "name-x" not in shaped and shaped.count("*") == n, shaped
