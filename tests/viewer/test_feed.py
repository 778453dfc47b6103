"""What the viewer takes from the key space is read by the codec's rules, the same rules as everyone else's."""

from __future__ import annotations

import dataclasses
import math

import msgpack
import numpy as np
import pytest
import zenoh

from kite import codec, keys
from kite.spec import KiteSpec
from router.storage import validate
from tests.rig import Sample
from viewer.feed import Feed, parse_entry

ENTRY = codec.SceneEntry("chicago-0", "chicago", "Chicago", "matisse-bands", (0.0, 1.0, 2.5), 0.5,
                         dataclasses.asdict(KiteSpec()))  # fmt: skip


def test_a_workers_scene_entry_reaches_the_viewer_typed():
    entry = parse_entry(keys.scene("chicago-0"), codec.encode_scene_entry(ENTRY))
    assert entry == ENTRY
    assert (entry.rows, entry.cols) == (KiteSpec().rows, KiteSpec().cols)


def test_an_entry_without_its_own_imagery_takes_its_specs():
    payload = codec.encode_map({"kite": "a", "spec": {"rows": 2, "cols": 3, "imagery": "matisse-stripes"}})
    assert parse_entry(keys.scene("a"), payload).imagery == "matisse-stripes"


@pytest.mark.parametrize(
    "change",
    [
        {"kite": "tokyo-0"},  # under another kite's key
        {"heading": math.inf},
        {"heading": "north"},
        {"site": "a b"},
        {"head": [0.0, 1.0]},
        {"spec": {"rows": 0, "cols": 50}},
        {"spec": {"rows": 5}},
        {"imagery": "x" * 201},
    ],
)
def test_the_viewer_and_the_storage_refuse_the_same_entries_for_the_same_reason(change):
    payload = codec.encode_map({**codec.decode_map(codec.encode_scene_entry(ENTRY)), **change})
    key = keys.scene("chicago-0")
    reasons = []
    for read in (parse_entry, validate):
        try:
            read(key, payload)
            reasons.append(None)
        except codec.Rejected as e:
            reasons.append(e.reason)
    assert reasons[0] == reasons[1], (change, reasons)


GRID = np.array([[[0.01 * c, 0.05 * r, 2.5] for r in range(2) for c in range(3)]], np.float32)  # (1, 6, 3)


def _batch(number: int = 3, encoder: codec.StreamEncoder | None = None, **changes) -> bytes:
    encoder = encoder or codec.StreamEncoder("w1", 2, 3)
    (payload,) = encoder.encode(GRID + 0.01 * number, np.arange(1), ["k1"], [number], 1.5, 1.7e9, None)
    fields = msgpack.unpackb(payload, raw=False)
    return msgpack.packb({**fields, **changes}, use_bin_type=True)


@pytest.mark.parametrize(
    ("changes", "reason"),
    [({"rows": 1}, "shape"), ({"t_sim": math.nan}, "non-finite:t_sim"), ({"enc": "png"}, "field:enc"),
     ({"worker": "a b"}, "field:worker"), ({"worker": "w2"}, "field:worker"), ({"seq": [-1]}, "field:seq")],
)  # fmt: skip
def test_a_batch_the_codec_refuses_is_counted_and_never_kept(changes, reason):
    feed = Feed(session=None)
    feed.workers.add("w1")
    on_batch = feed._guard(keys.STREAMS_ALL, feed._on_batch)
    on_batch(Sample(keys.stream("w1"), _batch(**changes)))
    assert feed.rejections.as_dict() == {keys.STREAMS_ALL: {reason: 1}}
    assert feed.frames_received == 0 and feed.latest == {} and feed.links == {}
    on_batch(Sample(keys.stream("w1"), _batch()))
    assert feed.frames_received == 1 and feed.latest["k1"].seq == 3
    assert np.abs(feed.latest["k1"].positions - (GRID[0] + 0.03)).max() <= 0.0005 + 1e-6


def test_a_kite_coded_against_a_lost_frame_is_counted_but_waits_for_its_key_frame():
    feed = Feed(session=None)
    feed.workers.add("w1")
    on_batch = feed._guard(keys.STREAMS_ALL, feed._on_batch)
    encoder = codec.StreamEncoder("w1", 2, 3, key_every=4)
    payloads = [_batch(seq, encoder) for seq in range(12)]
    keyed = [seq for seq in range(12) if codec.decode_batch_header(payloads[seq]).key[0]]
    for seq in range(12):
        if seq != 5:  # lost on the way
            on_batch(Sample(keys.stream("w1"), payloads[seq]))
        if 5 <= seq < next(k for k in keyed if k > 5):
            assert feed.take_frames() == {}  # lost, then waits: drawn as it was
        else:
            assert feed.take_frames()["k1"].seq == seq
    assert feed.frames_received == 11  # every arrival counted, the waiting ones too


def test_the_viewer_counts_a_delete_of_the_wind_and_keeps_the_last_wind():
    feed = Feed(session=None)
    on_wind = feed._guard(keys.WIND, feed._on_wind)
    on_wind(Sample(keys.WIND, codec.encode_wind((1.0, 2.0, 0.0), "test", 1.7e9)))
    on_wind(Sample(keys.WIND, b"", zenoh.SampleKind.DELETE))
    on_wind(Sample(keys.WIND, codec.encode_map({"velocity": [0.0, 0.0, 0.0], "gust": 2.0})))
    assert feed.rejections.as_dict() == {keys.WIND: {"delete": 1, "unknown-field": 1}}
    assert feed.take_wind() == codec.Wind((1.0, 2.0, 0.0), "test", 1.7e9)


def test_a_replayed_frame_counts_its_latency_from_its_send_time_shifted_by_the_replay():
    """`kites replay` sends a recorded batch byte for byte (its t_send hours old) with the shift in the
    sample's attachment: the HUD's latency is the recording's, not the age of the recording."""
    import time

    feed = Feed(session=None)
    feed.workers.add("w1")
    shift = time.time() - 1.7e9 - 0.004  # the batch's t_send is 1.7e9: sent 4 ms before now, shifted
    feed._on_batch(Sample(keys.stream("w1"), _batch(), attachment=codec.encode_replay(shift)))
    replayed = feed.links["k1"].summary(time.time()).latency_ms
    assert 0 <= replayed < 1000
    live = Feed(session=None)
    live.workers.add("w1")
    live._on_batch(Sample(keys.stream("w1"), _batch()))  # no attachment: a live sample, its t_send as it is
    assert live.links["k1"].summary(time.time()).latency_ms > 1e9
