"""The real-time clock: it keeps pace, catches a hiccup up, and slows the kites under overload, never spirals."""

import pytest

from sim.clock import FrameClock

PERIOD = 1 / 60


def fly(clock: FrameClock, now: float, cost: float, frames: int) -> float:
    """Run ``frames`` frames that each take ``cost`` s of work, sleeping as the clock says; returns the time after."""
    for _ in range(frames):
        now += clock.wait(now)
        clock.begin(now)
        now += cost
    return now


def test_frames_that_fit_their_slot_keep_sim_time_on_wall_time():
    clock = FrameClock(PERIOD, now=100.0)
    end = fly(clock, 100.0, cost=0.004, frames=600)
    assert clock.dropped == 0 and clock.lag == 0
    assert clock.frames * PERIOD == pytest.approx(end - 100.0, abs=PERIOD)


def test_a_hiccup_shorter_than_max_lag_is_caught_up_back_to_back():
    clock = FrameClock(PERIOD, now=0.0, max_lag=0.1)
    now = fly(clock, 0.0, cost=0.002, frames=10)
    now += 0.06  # the OS kept the worker off the CPU for 60 ms
    assert clock.wait(now) == 0
    lag = clock.begin(now)
    assert lag == pytest.approx(0.06 - PERIOD + 0.002, abs=1e-9)
    now = fly(clock, now + 0.002, cost=0.002, frames=20)
    assert clock.dropped == 0 and clock.lag == 0  # caught up: no sim time was given up
    assert clock.frames * PERIOD == pytest.approx(now, abs=PERIOD)


def test_overload_gives_up_time_at_a_bounded_lag_instead_of_spiralling():
    clock = FrameClock(PERIOD, now=0.0, max_lag=0.1)
    cost = 3 * PERIOD  # every frame costs three frame periods of work
    now = fly(clock, 0.0, cost=cost, frames=300)
    assert clock.lag == pytest.approx(0.1)  # the lag stays at its bound, it does not grow
    assert clock.wait(now) == 0
    sim = clock.frames * PERIOD  # each frame still simulates exactly one period
    assert sim / now == pytest.approx(1 / 3, rel=0.01)  # slow motion at period / cost
    # all the wall time not flown, less the lag still to catch up and the last frame's own work
    assert clock.dropped == pytest.approx(now - sim - 0.1 - (cost - PERIOD))


def test_the_clock_recovers_once_the_load_goes():
    clock = FrameClock(PERIOD, now=0.0, max_lag=0.1)
    now = fly(clock, 0.0, cost=2 * PERIOD, frames=60)
    now = fly(clock, now, cost=0.001, frames=1)  # starts late still: the last heavy frame overran
    dropped = clock.dropped
    now = fly(clock, now, cost=0.001, frames=120)
    assert clock.dropped == dropped and clock.lag == 0  # the bounded lag was caught up, nothing more given up
