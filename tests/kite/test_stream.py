"""The display stream (``codec.StreamEncoder`` / ``StreamDecoder``): batches decode within half a
quantum, a loss costs at most the frames until the kite's key frame, segments leave kinks, every
bad batch is rejected without touching what the receiver held, it fits a quarter megabit a kite,
and docs/wire.md's reference stream decoder agrees with the code."""

from __future__ import annotations

import re
import zlib

import msgpack
import numpy as np
import pytest

from kite import codec
from kite.codec import Rejected
from kite.flock import Flock
from kite.spec import KiteSpec
from tests.kite.test_codec import WIRE_MD, float32_slack, repack

ROWS, COLS = 5, 50
Q = codec.DEFAULT_QUANTUM


@pytest.fixture(scope="module")
def flight() -> np.ndarray:
    """Four default kites flying in a changing wind, 120 frames at 60 fps: (120, 4, 250, 3) float32, m."""
    heads = [(0, 0, 2.5), (1.5, 0, 2.5), (0, 1.5, 2.5), (1.5, 1.5, 2.5)]
    flock = Flock(KiteSpec(), heads=heads, wind=(0, 5, 2))
    rng = np.random.default_rng(3)
    steps = max(1, round(1 / 60 / flock.dt))
    frames = []
    for i in range(150):
        if i % 10 == 0:
            flock.set_wind(rng.normal([0, 4, 1], 2))
        flock.step(steps)
        frames.append(flock.x.copy())
    return np.array(frames[30:])


NAMES = ["k0", "k1", "k2", "k3"]


def encode(encoder: codec.StreamEncoder, x: np.ndarray, seq: int, names=NAMES, due=None) -> list[bytes]:
    due = np.arange(len(names)) if due is None else np.asarray(due)
    return encoder.encode(x, due, [names[i] for i in due], [seq] * len(due), seq / 60, 1.7e9 + seq / 60, None)


def assert_close(decoded: np.ndarray, exact: np.ndarray) -> None:
    """Within q/2 per coordinate, plus the float32 rounding of the exact and the decoded point."""
    err = np.abs(decoded.astype(np.float64) - exact.astype(np.float64)).max()
    assert err <= Q / 2 + 2 * float32_slack(exact, Q), err


def test_every_kite_of_every_frame_decodes_within_half_a_quantum(flight):
    encoder, decoder = codec.StreamEncoder("w1", ROWS, COLS), codec.StreamDecoder()
    for seq, x in enumerate(flight):
        (payload,) = encode(encoder, x, seq)
        batch = decoder.decode(payload)
        assert batch.kites == tuple(NAMES) and batch.seqs == (seq,) * 4 and batch.waiting == ()
        assert batch.positions.shape == (4, ROWS * COLS, 3) and batch.positions.dtype == np.float32
        assert_close(batch.positions, x)


def test_key_frames_come_at_the_documented_phase_and_the_first_frame_is_one(flight):
    encoder = codec.StreamEncoder("w1", ROWS, COLS, key_every=7)
    keyed = {name: [] for name in NAMES}
    for seq in range(5, 40):  # a worker whose kites were sent before another encoder's life: seq starts at 5
        head = codec.decode_batch_header(encode(encoder, flight[seq], seq)[0])
        for name, flag in zip(head.kites, head.key, strict=True):
            if flag:
                keyed[name].append(seq)
    for name in NAMES:
        phase = zlib.crc32(name.encode()) % 7
        assert keyed[name] == [5] + [s for s in range(6, 40) if (s - phase) % 7 == 0], name


def test_a_lost_frame_costs_the_frames_until_the_kite_s_next_key_frame(flight):
    encoder, decoder = codec.StreamEncoder("w1", ROWS, COLS, key_every=10), codec.StreamDecoder()
    payloads = [encode(encoder, x, seq)[0] for seq, x in enumerate(flight[:40])]
    for p in payloads[:12]:
        decoder.decode(p)
    held = decoder.decode(payloads[12]).positions  # frame 13 is lost on the way
    waited = {name: [] for name in NAMES}
    for seq in range(14, 40):
        batch = decoder.decode(payloads[seq])
        for name in batch.waiting:
            waited[name].append(seq)
        for name, positions in zip(batch.kites, batch.positions, strict=True):
            assert_close(positions, flight[seq][NAMES.index(name)])
    for name in NAMES:
        first_key = next(s for s in range(14, 40) if (s - zlib.crc32(name.encode()) % 10) % 10 == 0)
        assert waited[name] == list(range(14, first_key)), name  # waits, then every frame decodes
        assert len(waited[name]) < 10
    assert held.shape == (4, ROWS * COLS, 3)


def test_a_receiver_that_joins_late_shows_each_kite_from_its_first_key_frame(flight):
    encoder = codec.StreamEncoder("w1", ROWS, COLS)
    payloads = [encode(encoder, x, seq)[0] for seq, x in enumerate(flight[:30])]
    decoder, first = codec.StreamDecoder(), {}
    for seq in range(3, 30):
        for name in decoder.decode(payloads[seq]).kites:
            first.setdefault(name, seq)
    assert set(first) == set(NAMES)
    assert all(first[n] - 3 < codec.KEY_EVERY for n in NAMES)


def test_a_forgotten_kite_is_sent_as_a_key_frame_next_time(flight):
    encoder = codec.StreamEncoder("w1", ROWS, COLS)
    for seq in range(3):
        encode(encoder, flight[seq], seq)
    encoder.forget("k2")
    head = codec.decode_batch_header(encode(encoder, flight[3], 3)[0])
    assert head.key[head.kites.index("k2")]


def test_only_the_due_kites_go_and_a_skipped_kite_is_coded_against_its_own_last_frame(flight):
    encoder, decoder = codec.StreamEncoder("w1", ROWS, COLS, key_every=600), codec.StreamDecoder()
    decoder.decode(encode(encoder, flight[0], 0)[0])
    seqs = {"k0": 1, "k1": 1}
    for t in range(1, 20):  # k1 goes out every third frame, as a kite at rest does
        due = [0, 1] if t % 3 == 0 else [0]
        names = [NAMES[i] for i in due]
        (payload,) = encoder.encode(flight[t], np.array(due), names, [seqs[n] for n in names], 0, 0, None)
        batch = decoder.decode(payload)
        assert batch.kites == tuple(names) and batch.waiting == ()
        for n in names:
            seqs[n] += 1
        assert_close(batch.positions, flight[t][due])


def test_a_frame_of_many_kites_goes_as_batches_of_at_most_batch_kites(flight):
    names = [f"k{i}" for i in range(10)]
    x = np.concatenate([flight[0]] * 3)[:10] + np.arange(10)[:, None, None]
    payloads = encode(codec.StreamEncoder("w1", ROWS, COLS, batch_kites=4), x, 0, names)
    assert [len(codec.decode_batch_header(p).kites) for p in payloads] == [4, 4, 2]
    decoder = codec.StreamDecoder()
    got = {}
    for payload in payloads:
        batch = decoder.decode(payload)
        got.update(zip(batch.kites, batch.positions, strict=True))
    for i, n in enumerate(names):
        assert_close(got[n], x[i])


def test_segments_decode_alone_and_a_lost_one_leaves_a_kink(flight):
    encoder, decoder = codec.StreamEncoder("w1", ROWS, COLS, segments=5, key_every=600), codec.StreamDecoder()
    first = encode(encoder, flight[0], 0)
    assert len(first) == 5
    heads = [codec.decode_batch_header(p) for p in first]
    assert [(h.seg, h.col0, h.cols) for h in heads] == [(i, 10 * i, 10) for i in range(5)]
    for p in first[:4]:
        assert decoder.decode(p).kites == ()  # not shown until every segment has arrived once
    assert_close(decoder.decode(first[4]).positions, flight[0])
    second = encode(encoder, flight[20], 1)
    for p in second[:2] + second[3:]:  # segment 2 lost
        batch = decoder.decode(p)
    shown = batch.positions.reshape(4, ROWS, COLS, 3)
    now, before = flight[20].reshape(4, ROWS, COLS, 3), flight[0].reshape(4, ROWS, COLS, 3)
    assert_close(shown[:, :, 20:30], before[:, :, 20:30])  # the kink: as it was
    assert_close(shown[:, :, :20], now[:, :, :20])
    assert_close(shown[:, :, 30:], now[:, :, 30:])
    third = encode(encoder, flight[21], 2)
    assert decoder.decode(third[2]).waiting == tuple(NAMES)  # coded against the lost segment: waits


def test_a_gusty_flock_fits_a_quarter_megabit_a_kite_at_60_fps(flight):
    encoder = codec.StreamEncoder("w1", ROWS, COLS)
    sizes = [len(encode(encoder, x, seq)[0]) / 4 for seq, x in enumerate(flight)]
    assert np.mean(sizes) * 8 * 60 / 1e6 <= 0.25, np.mean(sizes)


def test_the_encoder_refuses_positions_it_cannot_send_and_changes_nothing(flight):
    encoder, decoder = codec.StreamEncoder("w1", ROWS, COLS), codec.StreamDecoder()
    decoder.decode(encode(encoder, flight[0], 0)[0])
    bad = flight[1].copy()
    bad[2, 17, 1] = np.nan
    with pytest.raises(ValueError, match="'k2'"):
        encode(encoder, bad, 1)
    batch = decoder.decode(encode(encoder, flight[1], 1)[0])  # coded against frame 0: the state held
    assert batch.waiting == () and len(batch.kites) == 4
    assert_close(batch.positions, flight[1])
    with pytest.raises(ValueError, match="key_every"):
        codec.StreamEncoder("w1", ROWS, COLS, key_every=0)


@pytest.mark.parametrize(
    ("changes", "expected"),
    [
        ({"v": 2}, "version"),
        ({"enc": "dpcm8"}, "field:enc"),
        ({"worker": "a b"}, "field:worker"),
        ({"seq": [1, 2]}, "field:seq"),
        ({"seq": [1, 2, 3, -1]}, "field:seq"),
        ({"kites": ["k0", "k0", "k1", "k2"]}, "field:kites"),
        ({"key": b"\0\0\2\0"}, "field:key"),
        ({"key": b"\0"}, "field:key"),
        ({"rows": 1}, "shape"),
        ({"cols": 60}, "range:seg"),
        ({"seg": 1}, "range:seg"),
        ({"q": 0.0}, "range:q"),
        ({"key_every": 0}, "range:key_every"),
        ({"wind_time": ...}, "field:wind_time"),
        ({"t_send": float("nan")}, "non-finite:t_send"),
        ({"zres": b"garbage!"}, "shape"),
        ({"zres": b""}, "shape"),
        ({"ext": b"\0\0\0"}, "shape"),
        ({"ext": b"\0\0\0\0"}, "shape"),
        ({"kites": [f"k{i}" for i in range(5000)]}, "shape"),
    ],
)
def test_bad_batches_are_rejected_and_what_was_held_stays(flight, changes, expected):
    encoder, decoder = codec.StreamEncoder("w1", ROWS, COLS), codec.StreamDecoder()
    decoder.decode(encode(encoder, flight[0], 0)[0])
    good = encode(encoder, flight[1], 1)[0]
    with pytest.raises(Rejected) as caught:
        decoder.decode(repack(good, **changes))
    assert caught.value.reason == expected
    batch = decoder.decode(good)
    assert batch.waiting == () and len(batch.kites) == 4
    assert_close(batch.positions, flight[1])


def test_a_batch_that_would_put_a_kite_beyond_the_position_limit_is_rejected(flight):
    encoder = codec.StreamEncoder("w1", ROWS, COLS, quantum=1.0, key_every=600)
    decoder = codec.StreamDecoder()
    decoder.decode(encode(encoder, flight[0] + 9900.0, 0)[0])
    far = encoder.encode(flight[1] + 9900.0 + 200.0, np.arange(4), NAMES, [1] * 4, 0, 0, None)[0]
    with pytest.raises(Rejected) as caught:
        decoder.decode(far)
    assert caught.value.reason == "range:pos"


def test_random_mutations_of_a_batch_are_only_ever_rejected(flight):
    rng = np.random.default_rng(11)
    encoder = codec.StreamEncoder("w1", ROWS, COLS)
    payloads = [encode(encoder, x, seq)[0] for seq, x in enumerate(flight[:20])]
    decoder = codec.StreamDecoder()
    for i in range(400):
        raw = bytearray(payloads[i % 20])
        for _ in range(rng.integers(1, 8)):
            raw[rng.integers(len(raw))] = rng.integers(256)
        try:
            batch = decoder.decode(bytes(raw))
        except Rejected:
            continue
        assert np.isfinite(batch.positions).all()
        assert np.all(np.abs(batch.positions) <= codec.POSITION_LIMIT)


def test_the_reference_stream_decoder_decodes_like_the_codec(flight):
    found = re.findall(r"^```python reference-stream-decoder\n(.*?)^```$", WIRE_MD.read_text(), re.DOTALL | re.M)
    assert len(found) == 1
    reference = re.findall(r"^```python reference-decoder\n(.*?)^```$", WIRE_MD.read_text(), re.DOTALL | re.M)[0]
    namespace: dict = {}
    exec(compile(reference + "\n" + found[0], str(WIRE_MD), "exec"), namespace)
    decode_batch = namespace["decode_batch"]
    for segments in (1, 5):
        encoder, decoder, held = codec.StreamEncoder("w1", ROWS, COLS, segments), codec.StreamDecoder(), {}
        for seq, x in enumerate(flight[:25]):
            if seq == 8:
                continue  # a loss: both must wait for the key frames
            for payload in encode(encoder, x, seq):
                ours = decoder.decode(payload)
                head = ours.header
                theirs = decode_batch(msgpack.unpackb(payload, raw=False), held)
                if head.nseg == 1:
                    assert tuple(theirs) == ours.kites
                c0, c1 = head.col0, head.col0 + head.cols
                for name, positions in zip(ours.kites, ours.positions, strict=True):
                    mine = positions.reshape(ROWS, COLS, 3)[:, c0:c1]
                    assert np.array_equal(theirs[name].astype(np.float32), mine)


def test_a_batch_of_another_worker_on_this_worker_s_stream_is_refused_before_it_changes_anything(flight):
    ours, theirs = codec.StreamEncoder("w1", ROWS, COLS), codec.StreamEncoder("w2", ROWS, COLS)
    decoder = codec.StreamDecoder()
    decoder.decode(encode(ours, flight[0], 0)[0], "w1")
    with pytest.raises(Rejected) as caught:
        decoder.decode(encode(theirs, flight[5], 1)[0], "w1")  # same kite names, seq 1: would be taken
    assert caught.value.reason == "field:worker"
    batch = decoder.decode(encode(ours, flight[1], 1)[0], "w1")
    assert batch.waiting == () and len(batch.kites) == 4
    assert_close(batch.positions, flight[1])
