"""Frames as segments (a worker's --segments N): each decodes alone, and the viewer keeps the latest of each."""

from __future__ import annotations

import numpy as np
import pytest

from kite import codec, keys
from tests.rig import Sample
from viewer.feed import Feed

ROWS, COLS = 5, 50


def _kite(t: float) -> np.ndarray:
    """(ROWS * COLS, 3) float positions of a tail waving with t, m."""
    r, c = np.meshgrid(np.arange(ROWS), np.arange(COLS), indexing="ij")
    p = np.stack([0.02 * c, 0.05 * r + 0.01 * np.sin(c / 5 + t), 2.0 - 0.01 * c * np.cos(t)], axis=-1)
    return p.reshape(-1, 3)


@pytest.mark.parametrize("encoding", codec.ENCODINGS)
def test_each_segment_is_a_frame_of_its_columns_that_decodes_alone(encoding):
    p = _kite(0.3)
    payloads = codec.encode_frame_segments("w1", "k1", 7, 1.5, 1e9, ROWS, COLS, p, 4, encoding)
    assert len(payloads) == 4
    grid = p.reshape(ROWS, COLS, 3)
    covered = []
    for i, payload in enumerate(payloads):
        frame = codec.decode_frame(payload)
        assert (frame.seg, frame.nseg, frame.kite_cols, frame.seq, frame.rows) == (i, 4, COLS, 7, ROWS)
        part = grid[:, frame.col0 : frame.col0 + frame.cols].reshape(-1, 3)
        assert np.abs(frame.positions - part).max() <= (6e-7 if encoding == "f32" else 0.0005 + 1e-6)
        covered += range(frame.col0, frame.col0 + frame.cols)
    assert covered == list(range(COLS))


def test_a_whole_frame_decodes_as_one_segment_of_itself():
    frame = codec.decode_frame(codec.encode_frame("w1", "k1", 0, 0.0, 0.0, ROWS, COLS, _kite(0)))
    assert (frame.seg, frame.nseg, frame.col0, frame.kite_cols) == (0, 1, 0, 0)


def test_too_many_segments_for_the_columns_is_refused_and_a_bad_segment_rejected():
    with pytest.raises(ValueError, match="segments"):
        codec.encode_frame_segments("w1", "k1", 0, 0.0, 0.0, ROWS, COLS, _kite(0), 17)
    import msgpack

    fields = msgpack.unpackb(codec.encode_frame_segments("w1", "k1", 0, 0.0, 0.0, ROWS, COLS, _kite(0), 2)[1])
    fields["col0"] = 40  # 40 + 25 columns of a 50-column kite
    with pytest.raises(codec.Rejected, match="range:seg"):
        codec.decode_frame(msgpack.packb(fields, use_bin_type=True))


def _stream(encoder: codec.StreamEncoder, seq: int, p: np.ndarray) -> list[bytes]:
    return encoder.encode(p[None].astype(np.float32), np.arange(1), ["k1"], [seq], seq / 60, 1e9, None)


def test_the_feed_merges_the_latest_segments_so_a_lost_one_leaves_its_columns_behind():
    feed = Feed(session=None)
    feed.workers.add("w1")
    key = keys.stream("w1")
    encoder = codec.StreamEncoder("w1", ROWS, COLS, segments=5, key_every=600)
    first, second = _kite(0.0), _kite(1.0)
    for payload in _stream(encoder, 0, first):
        feed._on_batch(Sample(key, payload))
    shown = feed.take_frames()["k1"].positions.reshape(ROWS, COLS, 3)
    assert np.abs(shown - first.reshape(ROWS, COLS, 3)).max() < 0.001
    for i, payload in enumerate(_stream(encoder, 1, second)):
        if i != 2:  # segment 2 (columns 20..29) is lost
            feed._on_batch(Sample(key, payload))
    shown = feed.take_frames()["k1"].positions.reshape(ROWS, COLS, 3)
    old, new = first.reshape(ROWS, COLS, 3), second.reshape(ROWS, COLS, 3)
    assert np.abs(shown[:, 20:30] - old[:, 20:30]).max() < 0.001  # the kink: last frame's columns
    assert np.abs(shown[:, :20] - new[:, :20]).max() < 0.001 and np.abs(shown[:, 30:] - new[:, 30:]).max() < 0.001
    assert feed.frames_received == 2 and feed.links["k1"].total == 2  # one per frame (segment 0), not per segment
    assert feed.take_frames() == {}


def test_the_feed_waits_for_every_segment_once_before_it_shows_a_kite():
    feed = Feed(session=None)
    feed.workers.add("w1")
    payloads = _stream(codec.StreamEncoder("w1", ROWS, COLS, segments=3), 0, _kite(0))
    feed._on_batch(Sample(keys.stream("w1"), payloads[0]))
    assert feed.take_frames() == {}
