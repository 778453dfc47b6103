"""The storage keeps only well-formed scene entries (what a worker puts on kites/scene/<kite>)."""

import math

import pytest

from kite import codec, keys
from router.storage import validate

GOOD = {"kite": "chicago-0", "worker": "chicago", "site": "chicago", "head": [0.0, 1.0, 2.0], "heading": 0.5,
        "imagery": "matisse-bands", "spec": {"rows": 5, "cols": 50}}  # fmt: skip


def test_a_worker_entry_is_kept():
    validate(keys.scene("chicago-0"), codec.encode_map(GOOD))


@pytest.mark.parametrize(
    ("change", "reason"),
    [
        ({"kite": "tokyo-0"}, "field:kite"),
        ({"worker": "no/slash"}, "field:worker"),
        ({"site": 7}, "field:site"),
        ({"head": [0.0, math.nan, 1.0]}, "non-finite:head"),
        ({"head": [0.0, 1.0]}, "shape"),
        ({"heading": math.inf}, "non-finite:heading"),
        ({"imagery": "x" * 500}, "range:imagery"),
        ({"spec": [1, 2]}, "field:spec"),
        ({"spec": {"rows": -1, "cols": 50}}, "field:spec"),
        ({"spec": {"rows": 5, "cols": 10**9}}, "field:spec"),
    ],
)
def test_a_malformed_entry_is_refused_with_its_reason(change, reason):
    with pytest.raises(codec.Rejected) as refused:
        validate(keys.scene("chicago-0"), codec.encode_map({**GOOD, **change}))
    assert refused.value.reason == reason


def test_a_real_workers_entry_passes():
    """What `kites sim` puts (its scene_entry with the full spec) is accepted by the storage."""
    import dataclasses

    from kite.spec import KiteSpec

    entry = {**GOOD, "spec": dataclasses.asdict(KiteSpec())}
    assert codec.decode_scene_entry(codec.encode_map(entry), "chicago-0").rows == KiteSpec().rows
