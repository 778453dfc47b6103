"""HUD statistics from synthetic arrival sequences: fps, latency, loss, jitter, restarts."""

import numpy as np
import pytest

from kite import sequence
from viewer.link import LinkStats, LinkSummary


def feed(stats, seqs, sent, arrivals):
    for q, s, a in zip(seqs, sent, arrivals, strict=True):
        stats.record(int(q), float(s), float(a))


def test_a_steady_60_fps_link_with_10_ms_latency():
    stats = LinkStats(window=3.0)
    t = 1000.0 + np.arange(600) / 60
    feed(stats, range(600), t, t + 0.010)
    s = stats.summary(t[-1] + 0.010)
    assert s.fps == pytest.approx(60, abs=1)
    assert s.latency_ms == pytest.approx(10.0, abs=1e-6)
    assert s.loss == 0
    assert s.jitter_ms == pytest.approx(0.0, abs=1e-6)


def test_every_fourth_frame_lost_is_25_percent_loss_at_45_fps():
    stats = LinkStats(window=3.0)
    seqs = np.array([q for q in range(600) if q % 4 != 3])
    t = 1000.0 + seqs / 60
    feed(stats, seqs, t, t + 0.005)
    s = stats.summary(t[-1] + 0.005)
    assert s.loss == pytest.approx(0.25, abs=0.01)
    assert s.fps == pytest.approx(45, abs=1)


def test_jitter_is_the_spread_of_the_intervals():
    stats = LinkStats(window=3.0)
    rng = np.random.default_rng(1)
    sent = 1000.0 + np.arange(300) / 60
    arrivals = sent + 0.02 + rng.uniform(0, 0.01, 300)
    arrivals = np.maximum.accumulate(arrivals)
    feed(stats, range(300), sent, arrivals)
    s = stats.summary(arrivals[-1])
    recent = arrivals[arrivals >= arrivals[-1] - 3.0]
    assert s.jitter_ms == pytest.approx(np.std(np.diff(recent)) * 1e3)
    assert 1.0 < s.jitter_ms < 10.0


def test_a_stalled_link_drops_to_zero_fps():
    stats = LinkStats(window=3.0)
    t = 1000.0 + np.arange(120) / 60
    feed(stats, range(120), t, t)
    assert stats.summary(t[-1] + 5.0).fps == 0.0


def test_a_restarted_worker_starts_the_statistics_afresh():
    stats = LinkStats(window=3.0)
    t = 1000.0 + np.arange(300) / 60
    feed(stats, range(1000, 1300), t, t)
    t2 = t[-1] + 0.5 + np.arange(60) / 60
    feed(stats, range(60), t2, t2)
    s = stats.summary(t2[-1])
    assert s.loss == 0 and s.expected == 60


def test_a_worker_summary_pools_its_kites():
    a = LinkSummary(frames=100, fps=50, latency_ms=10, loss=0.0, jitter_ms=1, lost=0, expected=100)
    b = LinkSummary(frames=100, fps=40, latency_ms=30, loss=0.2, jitter_ms=3, lost=25, expected=125)
    m = LinkSummary.merge([a, b])
    assert m.fps == 90 and m.latency_ms == 20 and m.jitter_ms == 2
    assert m.loss == pytest.approx(25 / 225)


def test_the_compiled_summary_is_the_plain_one_over_wraps_restarts_and_late_frames():
    """Against the numpy definition (the module docstring), on arrivals that overflow the ring."""
    rng = np.random.default_rng(4)
    for case in range(20):
        stats = LinkStats(window=3.0, capacity=64)
        t, seq, arrivals = 1000.0, 0, []
        for _ in range(int(rng.integers(1, 200))):
            t += rng.exponential(1 / 60)
            seq += int(rng.choice([1, 1, 1, 2, 5]))
            if rng.random() < 0.02:
                seq = int(rng.integers(0, 3))  # the worker restarted
            late = seq - 1 if rng.random() < 0.05 else seq
            stats.record(late, t - rng.uniform(0, 0.01), t)
            if arrivals and sequence.restarted(late, max(s for s, _ in arrivals)):
                arrivals = []  # the statistics start afresh with the new run
            arrivals.append((late, t))
        now = t + rng.uniform(0, 4)
        got = stats.summary(now)
        kept = [(s, a) for s, a in arrivals[-64:] if a >= now - 3.0]
        if not kept:
            assert got.frames == 0, case
            continue
        seqs = [s for s, _ in kept]
        times = np.array([a for _, a in kept])
        expected, received = sequence.count(seqs)
        assert (got.frames, got.expected, got.lost) == (len(kept), expected, expected - received), case
        if len(times) >= 3:
            assert got.jitter_ms == pytest.approx(np.std(np.diff(times)) * 1e3, rel=1e-9, abs=1e-9), case
