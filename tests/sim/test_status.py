"""sim.status on its own: rates over the window since the last status, totals from the pieces, and a
payload that decodes to what was built (every field docs/wire.md requires, in range)."""

from __future__ import annotations

import pytest

from kite import codec, keys
from kite.codec import Rejected
from sim.clock import FrameClock
from sim.frames import REST_FPS, REST_SPEED, UNSEEN_FPS
from sim.status import Window
from tests.sim.workers import idle_worker


def fly_frames(window: Window, clock: FrameClock, period: float, n: int, start: float = 0.0) -> float:
    """``n`` frames on time, each 1 ms of commands, 4 ms of steps, 2 ms of publishing; returns the time after."""
    t = start
    for _ in range(n):
        lag = clock.begin(t)
        window.frame(period, 10, 20, lag, t, t + 0.001, t + 0.005, t + 0.007)
        t += period
    return t


def test_the_status_gives_rates_over_its_window_and_decodes_to_what_was_built():
    w = idle_worker(site="Tokyo", fps=60)
    clock = FrameClock(w.period, now=0.0)
    window = Window(0.0)
    now = fly_frames(window, clock, w.period, 30)  # 0.5 s
    w.rejections.add(keys.WIND, Rejected("delete"))
    status = w.report.status(window, clock, now)
    assert (status.worker, status.site, status.kites, status.fps) == ("w1", "Tokyo", ("a", "b"), 60.0)
    assert status.realtime_factor == pytest.approx(1.0)
    assert status.steps_per_s == pytest.approx(600) and status.kite_steps_per_s == pytest.approx(1200)
    assert status.step_cost_ms == pytest.approx(4.0) and status.publish_cost_ms == pytest.approx(2.0)
    assert status.load == pytest.approx(30 * 0.007 / 0.5)
    assert status.frame_budget_ms == pytest.approx(1e3 / 60)
    assert status.behind is False and status.dropped_s == 0.0
    assert status.dt == min(b.flock.dt for b in w.fleet.batches) > 0
    assert status.frame_rates == codec.FrameRates(60.0, UNSEEN_FPS, REST_FPS) and status.rest_speed == REST_SPEED
    assert (status.rejected, status.rejected_total) == ({keys.WIND: {"delete": 1}}, 1)
    assert status.wind_latency_ms == codec.WindLatency(None, None, None, 0)
    assert codec.decode_status(codec.encode_status(status)) == status


def test_a_window_in_which_time_was_given_up_says_behind_and_the_next_one_does_not():
    w = idle_worker(fps=60)
    clock = FrameClock(w.period, now=0.0)
    window = Window(0.0, dropped0=clock.dropped)
    t = fly_frames(window, clock, w.period, 10)
    t = fly_frames(window, clock, w.period, 10, start=t + 0.3)  # a 0.3 s hiccup: 0.2 s past the catch-up
    behind = w.report.status(window, clock, t)
    assert behind.behind is True and behind.dropped_s == pytest.approx(0.2)
    assert behind.realtime_factor == pytest.approx(20 * w.period / t)  # slow motion over the window
    window = Window(t, dropped0=clock.dropped)
    t = fly_frames(window, clock, w.period, 10, start=t)
    after = w.report.status(window, clock, t)
    assert after.behind is False and after.dropped_s == pytest.approx(0.2)  # a total, kept
