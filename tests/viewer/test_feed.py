"""What the viewer takes from the key space is read by the codec's rules, the same rules as everyone else's."""

from __future__ import annotations

import dataclasses
import math

import pytest

from kite import codec, keys
from kite.spec import KiteSpec
from router.storage import validate
from viewer.feed import parse_entry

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
