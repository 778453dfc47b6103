"""Sleeping kites (kite/flock.py, kite/sleep.py): a kite settled in still air is not stepped until
a wind change, a grab or a direct write wakes it, and the next step call moves it."""

from __future__ import annotations

import time

import numba
import numpy as np
import pytest

from kite.flock import Flock
from kite.model import LANES
from kite.planes import floor
from kite.sleep import SETTLE_S
from kite.spec import KiteSpec
from kite.water import water, wave

F64 = np.float64
SPEC = KiteSpec(rows=3, cols=12)  # the benchmarks' quick kite: same size and drag, fewer points
HUNG, RELEASED = (0.0, 0.0, 5.0), (0.0, 2.0, 5.0)


@pytest.fixture(autouse=True, scope="module")
def one_thread(one_numba_thread):
    """Most tests here step a few kites in many short calls (tests/kite/conftest.py)."""


@pytest.fixture
def all_threads():
    numba.set_num_threads(numba.config.NUMBA_NUM_THREADS)
    yield
    numba.set_num_threads(1)


def frame(flock: Flock) -> int:
    return max(1, round(1 / 60 / flock.dt))


def settle(flock: Flock, kites, limit_s: float = 5.0) -> None:
    """Step ``flock`` a frame at a time until ``kites`` sleep; fail after ``limit_s`` of sim time."""
    while not flock.asleep[kites].all():
        assert flock.time < limit_s, f"not asleep after {flock.time:.2f} s: {flock.asleep}"
        flock.step(frame(flock))


def hung_and_released(dtype=np.float32, **options) -> Flock:
    """Kite 0 hangs at rest, kite 1 is released flat and swings down: still air."""
    flock = Flock(SPEC, heads=[HUNG, RELEASED], dtype=dtype, **options)
    flock.hang(0, HUNG)
    return flock


def test_a_settled_kite_falls_asleep_in_still_air_and_keeps_its_state_exactly():
    flock = hung_and_released()
    settle(flock, 0)
    # Hung at rest it is still from the start; the first check starts its second, the others end it.
    assert SETTLE_S <= flock.time <= SETTLE_S + 0.5
    assert not flock.asleep[1] and flock.n_asleep == 1  # the swinging one flies on
    x, v, xl = flock.x.copy(), flock.v.copy(), flock._xl.copy()
    np.testing.assert_array_equal(v[0], 0.0)
    t0 = flock.time
    for _ in range(30):
        flock.step(frame(flock))
    np.testing.assert_array_equal(flock.x[0], x[0])
    np.testing.assert_array_equal(flock.v[0], 0.0)
    np.testing.assert_array_equal(flock._xl[0], xl[0])
    assert np.abs(flock.x[1] - x[1]).max() > 0.01  # m: the other kite moved
    assert flock.time == pytest.approx(t0 + 30 * frame(flock) * flock.dt)  # the flock's clock goes on


def test_a_wind_change_wakes_a_sleeping_kite_and_the_next_step_call_moves_it():
    flock = hung_and_released()
    settle(flock, 0)
    flock.set_wind((0.0, 0.0, 0.0))  # the same still air wakes nothing
    assert flock.asleep[0]
    before = flock.x.copy()
    flock.set_wind((0.0, 3.0, 0.0))
    assert not flock.asleep.any()
    flock.step(frame(flock))
    # From rest, the relative air's drag alone (20 1/s x 3 m/s) carries a point 8 mm in a frame.
    moved = np.linalg.norm(flock.x[0] - before[0], axis=1)
    assert moved.max() > 2e-3 and np.mean(flock.x[0, :, 1] - before[0, :, 1]) > 1e-3


def test_a_grab_wakes_a_sleeping_kite_and_the_next_step_call_carries_its_head():
    flock = hung_and_released()
    settle(flock, 0)
    before = flock.x[0].copy()
    new_head = np.add(HUNG, (0.3, 0.0, 0.2))
    flock.move_head(0, new_head)
    assert not flock.asleep[0]
    flock.step(frame(flock))
    pinned = flock.topology.pinned
    np.testing.assert_array_equal(flock.x[0, pinned], flock.anchors[0])
    free = np.setdiff1d(np.arange(flock.topology.n_points), pinned)
    assert np.abs(flock.x[0, free] - before[free]).max() > 1e-3  # the tail follows


def test_anchors_written_directly_wake_their_kite_at_the_next_call():
    flock = hung_and_released()
    settle(flock, 0)
    flock.anchors[0] += np.float32(0.1)
    flock.step(frame(flock))
    assert not flock.asleep[0]
    np.testing.assert_array_equal(flock.x[0, flock.topology.pinned], flock.anchors[0])


def test_wake_steps_a_kite_whose_state_was_written():
    flock = hung_and_released()
    settle(flock, 0)
    flock.v[0, -1] = (0.0, 1.0, 0.0)  # a push on the tail's last point, m/s
    flock.step(frame(flock))
    assert flock.v[0, -1, 1] == 1.0  # not stepped: written state waits for wake
    flock.wake(0)
    flock.step(frame(flock))
    assert 0 < flock.v[0, -1, 1] < 1.0  # stepped: the drag and the springs took some of it


def test_a_kite_in_a_steady_wind_never_sleeps_even_when_it_stops_moving():
    # A 3 x 12 kite hanging edge-on in a 0.5 m/s draught comes to rest in its wind within a second.
    flock = Flock(SPEC, heads=[HUNG], dtype=F64, wind=(0.0, 0.5, 0.0))
    flock.hang(0, HUNG)
    for _ in range(round(6 * 60)):
        flock.step(frame(flock))
        assert not flock.asleep.any(), flock.time
    x = flock.x.copy()
    flock.step(60 * frame(flock))
    assert np.abs(flock.x - x).max() < 1e-3  # at rest: only the wind keeps it awake


def test_a_moving_kite_never_sleeps_in_still_air():
    flock = Flock(SPEC, heads=[RELEASED])
    flock.hang(0, RELEASED)
    heads = [np.add(RELEASED, (0.0, 0.2 * np.sin(t / 20), 0.0)) for t in range(6 * 60)]
    for head in heads:  # a visitor waves its head to and fro, 0.4 m every 2 s
        flock.move_head(0, head)
        flock.step(frame(flock))
        assert not flock.asleep[0], flock.time
    released = Flock(SPEC, heads=[RELEASED])  # released flat: it swings down for seconds
    for _ in range(5 * 60):
        released.step(frame(released))
        assert not released.asleep[0], released.time


def test_a_kite_resting_on_the_floor_falls_asleep_and_the_floor_does_not_wake_it():
    head = (0.0, 0.0, 0.4)  # a 9.14 m tail: most of it lies on the floor
    flock = Flock(SPEC, heads=[head], planes=(floor(0.0, 0.5),))
    flock.hang(0, head, floor=0.0)
    settle(flock, 0, limit_s=30.0)
    x = flock.x.copy()
    for _ in range(60):
        flock.step(frame(flock))
    assert flock.asleep[0]
    np.testing.assert_array_equal(flock.x, x)
    assert (x[0, :, 2] < 1e-3).mean() > 0.5


@pytest.mark.parametrize(
    "sea, sleeps",
    [
        (water(), True),  # still water holds a settled tail as still air does
        (water(current=(0.3, 0.0)), False),  # a current is a wind: held still by it, the tail stays awake
        (water(waves=(wave(0.025, 5.0, [1.0, 0.3]),)), False),
    ],
    ids=["still", "current", "waves"],
)
def test_a_tail_lying_in_water_sleeps_only_where_the_water_is_still(sea, sleeps):
    low, high = (0.0, 0.0, 0.5), (0.0, 3.0, 12.0)  # the high one's tail ends 2.9 m above every crest
    flock = Flock(SPEC, heads=[low, high], water=sea)
    flock.hang(0, low, floor=sea.level)
    flock.hang(1, high)
    awake_until = None
    for _ in range(20 * 60):
        flock.step(frame(flock))
        if flock.asleep[0] and awake_until is None:
            awake_until = flock.time
    assert flock.asleep[1]  # out of the water's reach, it sleeps whatever the water does
    assert flock.asleep[0] == sleeps, awake_until
    if any(sea.current):  # measured: 2 um in the last second, at rest in the current
        x = flock.x[0].copy()
        flock.step(60 * frame(flock))
        assert np.abs(flock.x[0] - x).max() < 1e-4


def test_without_sleep_no_kite_sleeps_and_switching_it_off_wakes_them():
    never = hung_and_released(sleep=False)
    for _ in range(3 * 60):
        never.step(frame(never))
    assert not never.asleep.any()
    flock = hung_and_released()
    settle(flock, 0)
    flock.sleep = False
    assert not flock.asleep.any()
    x = flock.x[0].copy()
    for _ in range(3 * 60):
        flock.step(frame(flock))
    assert not flock.asleep.any()
    assert not np.array_equal(flock.x[0], x)  # stepped again (its round-off moves it by micrometres)


def test_the_guard_restores_an_awake_kite_while_a_neighbour_sleeps():
    hurt, clean = hung_and_released(), hung_and_released()
    hurt.add_kite((0.0, 4.0, 5.0))
    clean.add_kite((0.0, 4.0, 5.0))
    for flock in (hurt, clean):
        settle(flock, 0)
    asleep = hurt.x[0].copy()
    hurt.v[2, 20] = (1e5, 0.0, 0.0)  # m/s: no subdivision saves it (tests/kite/test_integrators.py)
    before = hurt.x[2].copy()
    assert hurt.step(frame(hurt)) == 1
    clean.step(frame(clean))
    np.testing.assert_array_equal(hurt.counts.unrecovered, [0, 0, 1])
    np.testing.assert_array_equal(hurt.x[2], before)
    np.testing.assert_array_equal(hurt.x[0], asleep)
    np.testing.assert_array_equal(hurt.x[1], clean.x[1])


@pytest.mark.parametrize("use_native", [False, True], ids=["reference", "fast"])
def test_sleeping_kites_do_not_change_how_the_awake_ones_fly(use_native, all_threads):
    """A block's worth of kites asleep beside a block's worth flying: the flying ones move as they
    do in a flock of their own (in float64 the tiers agree to 1e-12 m, so the tier the awake
    count picks does not matter)."""
    n = LANES
    hung = [(0.0, float(k), 5.0) for k in range(n)]
    flying = [(3.0, float(k), 5.0) for k in range(n)]
    both = Flock(SPEC, heads=hung + flying, dtype=F64, use_native=use_native)
    alone = Flock(SPEC, heads=flying, dtype=F64, use_native=use_native)
    for k, head in enumerate(hung):
        both.hang(k, head)
    while not both.asleep[:n].all():
        assert both.time < 3.0
        both.step(frame(both))
        alone.step(frame(alone))
    assert not both.asleep[n:].any()
    x = both.x[:n].copy()
    for _ in range(20):
        both.step(frame(both))
        alone.step(frame(alone))
    np.testing.assert_array_equal(both.x[:n], x)
    np.testing.assert_allclose(both.x[n:], alone.x, rtol=0, atol=1e-9)


def best_call_s(flock: Flock, calls: int = 20, rounds: int = 5) -> float:
    """The least disturbed of ``rounds`` timings of ``calls`` frame calls, s a call."""
    best = np.inf
    for _ in range(rounds):
        start = time.perf_counter()
        for _ in range(calls):
            flock.step(frame(flock))
        best = min(best, (time.perf_counter() - start) / calls)
    return best


def test_a_sleeping_kite_costs_under_a_tenth_of_a_flying_one():
    n = 16
    heads = [(0.0, float(k), 5.0) for k in range(n)]
    sleeping, flying = Flock(SPEC, heads=heads), Flock(SPEC, heads=heads, wind=(0.0, 2.0, 0.0))
    for k, head in enumerate(heads):
        sleeping.hang(k, head)
    settle(sleeping, slice(None))
    # Measured: 20 us a call for the 16 sleeping kites, 1.6 ms for the 16 flying ones.
    assert best_call_s(sleeping) < 0.1 * best_call_s(flying)
