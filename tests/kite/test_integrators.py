"""The six integrators: energy behaviour, orders of convergence, stability limits (predicted and
real), the blow-up guard, precision, grabbing a kite's head, and the automatic step.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numba
import numpy as np
import pytest

from kite import model, native
from kite.flock import MAX_SUBDIVISIONS, Flock
from kite.integrators import INTEGRATORS
from kite.planes import Plane, floor
from kite.spec import KiteSpec
from kite.stability import (
    AUTO_IMPLICIT_DT,
    AUTO_SAFETY,
    auto_dt,
    predicted_stable_dt,
    spectral_radius,
    stiffest_mode,
)
from kite.topology import build_topology

F64 = np.float64


@pytest.fixture(autouse=True, scope="module")
def one_numba_thread():
    """Step on one thread: the kernels run in parallel over kites, and most tests here step one
    kite in many short calls. On a shared 2-core machine a parallel call cost up to 14 ms (the
    second thread has to be scheduled) against 13 us on one thread; a kite's arithmetic is the
    same. ``all_numba_threads`` turns parallelism back on where the test is about it."""
    before = numba.get_num_threads()
    numba.set_num_threads(1)
    yield
    numba.set_num_threads(before)


@pytest.fixture
def all_numba_threads():
    numba.set_num_threads(numba.config.NUMBA_NUM_THREADS)
    yield
    numba.set_num_threads(1)


def rms(a: np.ndarray, b: np.ndarray) -> float:
    """Root mean square distance between two (N, 3) point sets, m."""
    return float(np.sqrt(np.mean(np.sum((a - b) ** 2, axis=1))))


def limit(spec: KiteSpec, integrator: str) -> float:
    mode = stiffest_mode(spec)
    return predicted_stable_dt(integrator, mode.omega, mode.damping_rate)


# -- energy --------------------------------------------------------------------------------

# A 3 x 8 kite with nothing to take energy away: no drag, no wind, no skin friction, no spring
# damping. The anchors are still, so they do no work: kinetic + gravitational + spring energy is
# conserved.
CONSERVATIVE = KiteSpec(rows=3, cols=8, drag=0.0, wind_coefficient=0.0, skin_friction=0.0, spring_damping=0.0)


def energy_track(integrator: str, dt: float, duration: float, stop_when_caught: bool = False):
    """(flock, energy - E0, kinetic energy), J, every 10 ms for ``duration`` s of a kite released flat at z = 0."""
    flock = Flock(CONSERVATIVE, heads=[(0, 0, 0)], integrator=integrator, dt=dt, dtype=F64)
    e0 = flock.energy()[0]
    steps = max(1, int(round(0.01 / dt)))
    change, kinetic = [], []
    while flock.time < duration:
        flock.step(steps)
        change.append(flock.energy()[0] - e0)
        kinetic.append(0.5 * np.sum(flock.topology.mass[:, None] * flock.v[0] ** 2))
        if stop_when_caught and flock.counts.events[0]:
            break
    return flock, np.array(change), np.array(kinetic)


@pytest.mark.parametrize("integrator", ["symplectic_euler", "verlet"])
def test_symplectic_integrators_keep_energy_bounded_without_drag(integrator):
    mode = stiffest_mode(CONSERVATIVE)
    assert mode.damping_rate == 0.0
    dt = 0.5 * predicted_stable_dt(integrator, mode.omega, 0.0)
    flock, de, kinetic = energy_track(integrator, dt, duration=3.0)
    # The scale of the energy that changes form: the 9 m tail swings down through its length.
    scale = CONSERVATIVE.total_mass * CONSERVATIVE.gravity * CONSERVATIVE.length_m
    assert flock.counts.events[0] == 0
    assert np.max(np.abs(de)) < 0.005 * scale  # measured 4e-4 (symplectic Euler), 1.5e-5 (Verlet)
    # It oscillates around E0 instead of drifting: the last second's mean is near zero too.
    assert abs(np.mean(de[-100:])) < 0.002 * scale
    assert np.max(kinetic) > 0.3 * scale  # the kite really swings (measured 0.49)


def test_explicit_euler_gains_energy_until_the_guard_catches_it():
    mode = stiffest_mode(CONSERVATIVE)
    dt = 0.5 * predicted_stable_dt("verlet", mode.omega, 0.0)  # where Verlet is comfortably stable
    flock, de, _ = energy_track("euler", dt, duration=1.0, stop_when_caught=True)
    scale = CONSERVATIVE.total_mass * CONSERVATIVE.gravity * CONSERVATIVE.length_m
    assert flock.counts.events[0] >= 1  # measured: caught after 0.08 s
    assert np.all(de[:-1] > 0)  # it only ever gains
    assert np.max(de) > 0.05 * scale  # ten times the symplectic methods' bound
    assert np.all(np.isfinite(flock.x))


# -- orders of convergence -----------------------------------------------------------------

# A soft 3 x 8 kite (k = 100 N/m, omega_max = 311 rad/s) so that explicit Euler, limited to
# gamma / omega^2 = 0.2 ms by the drag, is affordable; a wind across and up the kite so that it
# swings and twists in 3D (the tail moves about 0.3 m in T = 0.5 s).
SOFT = KiteSpec(rows=3, cols=8, k_structural=100.0, k_shear=100.0, k_bend=100.0)
SOFT_WIND = (3.0, 2.0, 1.0)
T_ORDER = 0.5


def positions_at(integrator: str, dt: float, t: float = T_ORDER) -> np.ndarray:
    flock = Flock(SOFT, heads=[(0, 0, 0)], integrator=integrator, dt=dt, dtype=F64, wind=SOFT_WIND)
    n = int(round(t / dt))
    assert n * dt == pytest.approx(t, rel=1e-12)
    flock.step(n)
    assert flock.counts.events[0] == 0
    return flock.x[0].copy()


@pytest.fixture(scope="module")
def reference_positions() -> np.ndarray:
    """RK4 at 25 us: its own error (about 1e-14 m, against a 50 us run) is far below every error measured."""
    return positions_at("rk4", T_ORDER / 20000)


# Coarsest step for each method, inside its stable range (limits on SOFT: euler 0.21 ms,
# symplectic Euler 6.2 ms, midpoint 2.2 ms, Verlet 6.0 ms, RK4 9.3 ms) and small enough to be in
# the asymptotic regime; each is halved twice.
ORDERS = {
    "euler": (1, T_ORDER / 4000),
    "symplectic_euler": (1, T_ORDER / 500),
    "midpoint": (2, T_ORDER / 1000),
    "verlet": (2, T_ORDER / 500),
    "rk4": (4, T_ORDER / 250),
    "implicit_euler": (1, T_ORDER / 500),
}


@pytest.mark.parametrize("integrator", list(ORDERS))
def test_each_integrator_converges_at_its_theoretical_order(integrator, reference_positions):
    order, dt = ORDERS[integrator]
    if integrator != "implicit_euler":
        assert dt < limit(SOFT, integrator)
    errors = [rms(positions_at(integrator, dt / 2**i), reference_positions) for i in range(3)]
    assert errors[-1] > 100 * 1e-14, "finest error is down at the reference's own error"
    observed = [math.log2(errors[i] / errors[i + 1]) for i in range(2)]
    assert observed == pytest.approx([order, order], abs=0.3), errors


# -- stability -----------------------------------------------------------------------------


def test_backward_euler_is_stable_at_10_ms_on_a_stiff_kite_in_strong_wind():
    spec = KiteSpec(k_structural=10_000.0, k_shear=10_000.0, k_bend=10_000.0)
    assert stiffest_mode(spec).omega * 0.01 > 90  # 45 times every explicit method's limit
    # 10 m/s, rising at 37 degrees: it lifts the flat kite against gravity.
    flock = Flock(spec, heads=[(0, 0, 10.0)], integrator="implicit_euler", dt=0.01, wind=(8.0, 0.0, 6.0))
    start = flock.x[0].mean(axis=0)
    worst = 1.0
    for _ in range(4):
        flock.step(50)
        worst = max(worst, flock.stretch()[0])
    assert flock.counts.events[0] == 0
    assert np.all(np.isfinite(flock.x)) and np.all(np.isfinite(flock.v))
    assert worst < 1.5  # measured 1.001
    assert flock.x[0, :, 2].mean() - start[2] > 1.0  # m; measured 2.7


@pytest.mark.parametrize("integrator", ["symplectic_euler", "verlet"])
def test_the_predicted_stable_step_separates_stable_from_unstable_runs(integrator):
    # A 3 x 8 kite in a 3D wind: at 0.9 of the predicted limit it flies for 1000 steps; at 1.1
    # round-off in its stiffest mode grows about 1.5 times a step and the guard catches it.
    spec = KiteSpec(rows=3, cols=8)
    limit_dt = limit(spec, integrator)
    for factor, should_fail in ((0.9, False), (1.1, True)):
        flock = Flock(
            spec, heads=[(0, 0, 5.0)], integrator=integrator, dt=factor * limit_dt, dtype=F64, wind=(2.0, 1.0, 0.5)
        )
        for _ in range(10):
            flock.step(100)
        assert (flock.counts.events[0] > 0) == should_fail, factor


# -- the guard -----------------------------------------------------------------------------

GUARDED = KiteSpec(rows=3, cols=8)
GUARDED_HEADS = [(0.0, 0.0, 5.0), (3.0, 0.0, 5.0), (6.0, 0.0, 5.0)]


def guarded_pair() -> tuple[Flock, Flock]:
    """Two identical three-kite flocks, stepped a little, in float32 as in production."""
    flocks = tuple(Flock(GUARDED, heads=GUARDED_HEADS, integrator="verlet", wind=(2.0, 1.0, 0.0)) for _ in range(2))
    for flock in flocks:
        flock.step(50)
    return flocks


@pytest.mark.parametrize("injury", ["nan_velocity", "huge_velocity"])
def test_the_guard_freezes_a_blown_kite_at_its_last_good_state_and_spares_the_others(injury):
    hurt, clean = guarded_pair()
    free_point = 10  # (1, 2): not pinned, so the kernel keeps what we write
    assert free_point not in hurt.topology.pinned
    # 1e5 m/s carries the point 2.7 km in the call: no subdivision can bring it back (a 1e4 m/s kick
    # is survivable, and the guard rightly lets the kite through at half the step).
    hurt.v[1, free_point] = np.nan if injury == "nan_velocity" else (1e5, 0.0, 0.0)
    before = hurt.x[1].copy()
    caught = hurt.step(50)
    clean.step(50)
    assert caught == 1
    assert np.all(np.isfinite(hurt.x)) and np.all(np.isfinite(hurt.v))
    np.testing.assert_array_equal(hurt.counts.events, [0, 1, 0])
    np.testing.assert_array_equal(hurt.counts.subdivisions, [0, MAX_SUBDIVISIONS, 0])
    np.testing.assert_array_equal(hurt.counts.unrecovered, [0, 1, 0])
    np.testing.assert_array_equal(hurt.x[1], before)  # frozen where it was ...
    np.testing.assert_array_equal(hurt.v[1], 0.0)  # ... and at rest
    np.testing.assert_array_equal(hurt.x[[0, 2]], clean.x[[0, 2]])
    np.testing.assert_array_equal(hurt.v[[0, 2]], clean.v[[0, 2]])
    # Afterwards it flies on.
    hurt.step(50)
    assert hurt.counts.events[1] == 1 and np.all(np.isfinite(hurt.x))
    assert not np.array_equal(hurt.x[1], before)


def test_the_guard_subdivides_a_step_far_above_the_limit_and_matches_a_run_at_the_smaller_step():
    dt = 3 * limit(GUARDED, "verlet")
    big = Flock(GUARDED, heads=[(0, 0, 5.0)], integrator="verlet", dt=dt, dtype=F64, wind=(2.0, 1.0, 0.5))
    big.step(100)
    depth = int(big.counts.subdivisions[0])
    assert big.counts.events[0] == 1 and big.counts.unrecovered[0] == 0
    assert 1 <= depth <= MAX_SUBDIVISIONS  # measured: 2, i.e. 0.75 of the limit
    assert np.all(np.isfinite(big.x)) and big.stretch()[0] < 1.1
    # The retry is exactly a run at dt / 2**depth from the same state.
    small = Flock(GUARDED, heads=[(0, 0, 5.0)], integrator="verlet", dt=dt / 2**depth, dtype=F64, wind=(2.0, 1.0, 0.5))
    small.step(100 * 2**depth)
    np.testing.assert_array_equal(big.x, small.x)
    for _ in range(5):
        big.step(100)
    assert big.counts.events[0] == 6 and big.counts.unrecovered[0] == 0
    assert np.all(np.isfinite(big.x)) and big.stretch()[0] < 1.1


def test_kites_stepped_together_in_parallel_move_as_if_each_flew_alone(all_numba_threads):
    together = Flock(
        GUARDED, heads=GUARDED_HEADS, headings=[0.0, 1.0, 2.0], integrator="verlet", dtype=F64, wind=(2.0, 1.0, 0.5)
    )
    alone = [
        Flock(GUARDED, heads=[h], headings=[a], integrator="verlet", dtype=F64, wind=(2.0, 1.0, 0.5))
        for h, a in zip(GUARDED_HEADS, [0.0, 1.0, 2.0], strict=True)
    ]
    for _ in range(5):
        together.step(100)
        for flock in alone:
            flock.step(100)
    for k, flock in enumerate(alone):
        np.testing.assert_allclose(together.x[k], flock.x[0], rtol=0, atol=1e-12)


# -- the fast tier: verlet in blocks (kite/native) ------------------------------------------

# More kites than one block holds, so that one block is full and the next is not: on one
# thread a flock of 32 or more steps in blocks of model.LANES.
BLOCK_KITES = model.LANES + 6


def block_heads(n: int = BLOCK_KITES) -> tuple[list, np.ndarray]:
    return [(2.0 * (k % 10), 2.0 * (k // 10), 10.0) for k in range(n)], np.linspace(0, 2 * np.pi, n, endpoint=False)


# The tiers are compared in flights that do not flutter: near a flutter a rounding difference
# grows a billionfold in a second, and the test would measure that instead of the kernels. In
# the paper's air a lifting wind such as (3, 1, 0.5) brings the tail near it; in the relative
# air any crosswind of 0.5 m/s or more does (its drag blows the released tails out sideways,
# measured: a 1e-13 m nudge grew to 1e-4 m in 1 s at (2, 0, 0) and 1e-5 m at (0.5, 0, 0)), and
# a downdraught with a light crosswind does not (1e-13 m stayed 3e-14 m).
CROSSWIND = {"paper": (3.0, 1.0, 0.5), "relative": (0.5, 0.0, -2.0)}
STEADY_WIND = {"paper": (2.0, 0.0, 0.0), "relative": (0.5, 0.0, -2.0)}
AIRS = pytest.mark.parametrize("air", ["paper", "relative"])


def block_flock(dtype, n: int = BLOCK_KITES, wind=None, heads=None, planes=(), **spec) -> Flock:
    if heads is None:
        heads = block_heads(n)
    wind = CROSSWIND[spec.get("air", "relative")] if wind is None else wind
    flock = Flock(KiteSpec(**spec), heads=heads[0], headings=heads[1], dtype=dtype, wind=wind, planes=planes)
    if not flock.uses_blocks(flock.n_kites):
        pytest.fail(f"the fast tier should step this flock in blocks here: {native.status().reason}")
    return flock


@AIRS
@pytest.mark.parametrize("spring_damping", [0.0, 0.05], ids=["undamped", "damped"])
def test_kites_in_the_fast_tier_fly_as_the_reference_tier_flies_them_to_1e_12_m_after_1_s(spring_damping, air):
    """float64, 70 kites (a full block and a partial one) for 1 s in a steady wind, three
    heads dragged by hand (0.3 to 0.6 m/s, 10 moves at 30 Hz), one of them in the partial block.
    Both tiers sum a point's forces in a different order, so they differ by rounding (and a
    flutter would multiply that: see CROSSWIND)."""
    heads = ([(1.0 * (k % 10), 1.0 * (k // 10), 3.0) for k in range(BLOCK_KITES)], block_heads()[1])
    wind = STEADY_WIND[air]
    fast = block_flock(F64, heads=heads, wind=wind, spring_damping=spring_damping, air=air)
    ref = Flock(fast.spec, heads=heads[0], headings=heads[1], dtype=F64, wind=wind, use_native=False)
    assert not ref.uses_blocks(ref.n_kites)
    steps = int(round(1.0 / fast.dt / 30))
    moves = {0: (0.0, 0.0, 0.02), 33: (0.01, -0.01, 0.0), BLOCK_KITES - 1: (0.0, 0.01, -0.01)}
    for call in range(30):
        if 5 <= call < 15:
            for flock in (fast, ref):
                for k, move in moves.items():
                    flock.move_head(k, heads[0][k] + np.multiply(call - 4, move))
        fast.step(steps)
        ref.step(steps)
    assert fast.counts.events.sum() == 0 == ref.counts.events.sum()
    np.testing.assert_allclose(fast.x, ref.x, rtol=0, atol=1e-12)
    np.testing.assert_allclose(fast.v, ref.v, rtol=0, atol=1e-9)
    for k in moves:
        np.testing.assert_array_equal(fast.x[k, fast.topology.pinned], fast.anchors[k])
    assert np.max(np.abs(fast.x[33] - block_flock(F64, heads=heads, wind=wind, air=air).x[33])) > 0.1  # m: they flew


@AIRS
@pytest.mark.parametrize("spring_damping", [0.0, 0.05], ids=["undamped", "damped"])
def test_kites_stepped_in_blocks_fly_as_each_flies_alone_in_the_per_kite_kernel(spring_damping, air):
    together = block_flock(F64, spring_damping=spring_damping, air=air)
    heads, headings = block_heads()
    alone = [
        Flock(together.spec, heads=[h], headings=[a], dtype=F64, wind=CROSSWIND[air])
        for h, a in zip(heads, headings, strict=True)
    ]
    assert not alone[0].uses_blocks(1)
    for call in range(12):
        if call == 4:  # grab three heads half a metre, one in the second (partial) block
            for k, shift in ((0, (0.0, 0.0, 0.5)), (33, (0.3, -0.4, 0.0)), (BLOCK_KITES - 1, (0.0, 0.3, -0.4))):
                head = np.asarray(heads[k]) + shift
                together.move_head(k, head)
                alone[k].move_head(0, head)
        together.step(30)
        for flock in alone:
            flock.step(30)
    assert together.counts.events.sum() == 0
    # A head moved 0.5 m in one call (16 ms: 30 m/s) jolts its kite, in a lifting wind near the
    # tail's flutter, and that multiplies any rounding difference between the tiers: the three
    # jolted kites measured 7.4e-10 m from their lone twins in the kernels before the model
    # table and 1.1e-9 m after. The others agree as the tiers' rounding does.
    jolted = (0, 33, BLOCK_KITES - 1)
    for k, flock in enumerate(alone):
        np.testing.assert_allclose(together.x[k], flock.x[0], rtol=0, atol=1e-8 if k in jolted else 1e-12)
        np.testing.assert_allclose(together.v[k], flock.v[0], rtol=0, atol=1e-6 if k in jolted else 1e-9)
    np.testing.assert_array_equal(together.x[33, together.topology.pinned], together.anchors[33])
    assert np.max(np.abs(together.x - block_flock(F64, air=air).x)) > 0.1  # m: the wind did move them


@AIRS
@pytest.mark.parametrize("spring_damping", [0.0, 0.05], ids=["undamped", "damped"])
def test_the_fast_tier_in_float32_stays_within_a_tenth_of_a_millimetre_of_the_reference_in_float64(spring_damping, air):
    fast = block_flock(np.float32, spring_damping=spring_damping, air=air)
    heads, headings = block_heads()
    ref = Flock(fast.spec, heads=heads, headings=headings, dtype=F64, wind=CROSSWIND[air], use_native=False)
    assert not ref.uses_blocks(ref.n_kites)
    n = int(round(0.2 / fast.dt))
    fast.step(n)
    ref.step(n)
    assert np.max(np.abs(fast.x.astype(float) - ref.x)) < 1e-4  # m; measured 2.7e-5 (70 kites, 1 thread)


# A floor and a ramp up from it (kite/planes.py), which the tails of block_heads' kites, released
# 3 m up in the relative air's downdraught, land on and slide along.
FLOOR_AND_RAMP = (floor(0.0, 0.5), Plane.through((0.0, 0.0, 1.0), (0.3, 0.0, 1.0), 0.2))


def flocks_over_planes(dtype) -> tuple[Flock, Flock]:
    """The fast tier's flock in ``dtype`` over FLOOR_AND_RAMP, and its twin in the reference tier in float64."""
    heads = ([(1.0 * (k % 10), 1.0 * (k // 10), 3.0) for k in range(BLOCK_KITES)], block_heads()[1])
    fast = block_flock(dtype, heads=heads, planes=FLOOR_AND_RAMP)
    ref = Flock(fast.spec, heads=heads[0], headings=heads[1], dtype=F64, wind=CROSSWIND["relative"],
                planes=FLOOR_AND_RAMP, use_native=False)  # fmt: skip
    return fast, ref


def test_kites_on_planes_in_the_fast_tier_fly_as_the_reference_tier_flies_them():
    """float64, 1 s, tails landing on a floor and a ramp. A point touches a plane when the sign of
    its depth says so, and a rounding difference can make one tier touch a step before the other:
    measured, the tiers differ by up to 1.9e-11 m during the flight and by 4e-14 m at its end."""
    fast, ref = flocks_over_planes(F64)
    steps = int(round(1.0 / fast.dt / 30))
    touching = 0
    for _ in range(30):
        fast.step(steps)
        ref.step(steps)
        touching = max(touching, int(sum((p.depth(fast.x) > -1e-9).sum() for p in FLOOR_AND_RAMP)))
    assert touching > 1000  # points on a plane, of 17,500
    assert fast.counts.events.sum() == 0 == ref.counts.events.sum()
    np.testing.assert_allclose(fast.x, ref.x, rtol=0, atol=1e-10)
    np.testing.assert_allclose(fast.v, ref.v, rtol=0, atol=1e-7)
    assert max(p.depth(fast.x).max() for p in FLOOR_AND_RAMP) < 1e-12


def test_kites_on_planes_in_float32_stay_within_a_tenth_of_a_millimetre_of_the_reference_in_float64():
    fast, ref = flocks_over_planes(np.float32)
    n = int(round(1.0 / fast.dt))
    fast.step(n)
    ref.step(n)
    assert np.max(np.abs(fast.x.astype(float) - ref.x)) < 1e-4


@pytest.mark.parametrize(
    "air, coefficient, value, apart_min, agree",
    [
        # a 0.05 N s/m damping barely slows the slow modes: measured 5e-5 m apart
        ("paper", "spring_damping", 0.05, 1e-5, 1e-3),
        ("relative", "skin_friction", 0.5, 1e-3, 1e-9),
    ],
)
def test_a_coefficient_changes_the_flight_in_the_fast_tier(air, coefficient, value, apart_min, agree):
    """The fast tier runs the spring damping and the skin friction (not a flock that ignores the
    coefficient): with it the kites fly apart from kites without it by far more than rounding
    (float64, which the tiers share to 1e-12 m), and as far as in the reference tier."""
    plain, other = block_flock(F64, air=air, **{coefficient: 0.0}), block_flock(F64, air=air, **{coefficient: value})
    heads, headings = block_heads()
    ref = Flock(other.spec, heads=heads, headings=headings, dtype=F64, wind=CROSSWIND[air], use_native=False)
    n = int(round(0.2 / plain.dt))
    for flock in (plain, other, ref):
        flock.step(n)
    apart = np.max(np.abs(plain.x - other.x))
    assert apart > apart_min  # m
    assert np.max(np.abs(ref.x - other.x)) < agree * apart


@pytest.mark.parametrize("injury", ["nan_velocity", "huge_velocity"])
def test_a_blown_kite_in_a_block_is_frozen_and_its_block_mates_fly_on_untouched(injury):
    hurt, clean = block_flock(np.float32), block_flock(np.float32)
    for flock in (hurt, clean):
        flock.step(30)
    hurt.v[5, 10] = np.nan if injury == "nan_velocity" else (1e5, 0.0, 0.0)
    before = hurt.x[5].copy()
    assert hurt.step(30) == 1
    clean.step(30)
    others = np.arange(hurt.n_kites) != 5
    assert np.all(np.isfinite(hurt.x)) and np.all(np.isfinite(hurt.v))
    assert hurt.counts.events[5] == 1 and hurt.counts.unrecovered[5] == 1 and hurt.counts.events[others].sum() == 0
    np.testing.assert_array_equal(hurt.x[5], before)
    np.testing.assert_array_equal(hurt.v[5], 0.0)
    np.testing.assert_array_equal(hurt.x[others], clean.x[others])
    np.testing.assert_array_equal(hurt.v[others], clean.v[others])


# -- precision ----------------------------------------------------------------------------


def test_float32_and_float64_agree_to_a_tenth_of_a_millimetre_after_0_2_s():
    spec = KiteSpec()
    runs = {}
    for dtype in (np.float32, np.float64):
        flock = Flock(spec, heads=[(0, 0, 10.0)], integrator="verlet", dtype=dtype, wind=(3.0, 1.0, 0.5))
        flock.step(int(round(0.2 / flock.dt)))
        assert flock.x.dtype == dtype and flock.counts.events[0] == 0
        runs[dtype] = flock.x[0].astype(float)
    moved = np.max(np.abs(runs[np.float64] - runs[np.float32]))
    assert moved < 1e-4  # m; measured 5e-5 (about 80 float32 ulps at 10 m)
    assert np.max(np.abs(runs[np.float64] - (build_topology(spec).rest_positions + (0, 0, 10.0)))) > 0.01


# -- grabbing a kite -----------------------------------------------------------------------


def test_a_grabbed_head_carries_its_pinned_points_exactly_and_the_kite_follows():
    spec = KiteSpec(rows=3, cols=8)
    old_head, still_head = np.array([0.0, 0.0, 5.0]), np.array([0.0, 3.0, 5.0])
    flock = Flock(spec, heads=[old_head, still_head], integrator="verlet")
    flock.step(200)
    start = flock.x.mean(axis=1).astype(float)
    new_head = np.array([0.3, -0.2, 5.5])
    flock.move_head(0, new_head)
    flock.step(100)  # 55 ms: the head travels at about 10 m/s
    pinned = flock.topology.pinned
    rest = flock.topology.rest_positions[pinned]
    np.testing.assert_array_equal(flock.x[0, pinned], (rest + new_head).astype(np.float32))
    np.testing.assert_array_equal(flock.x[1, pinned], (rest + still_head).astype(np.float32))
    np.testing.assert_array_equal(flock.v[:, pinned], 0.0)
    assert flock.counts.events.sum() == 0
    # Both kites fell for the same time; the grabbed one moved with its head besides.
    moved = flock.x.mean(axis=1).astype(float) - start
    pull = new_head - old_head
    assert np.dot(moved[0] - moved[1], pull) > 0.1 * np.dot(pull, pull)  # measured 0.28
    flock.step(100)  # the head stays where it was put
    np.testing.assert_array_equal(flock.x[0, pinned], (rest + new_head).astype(np.float32))


def test_a_grabbed_head_can_also_turn_the_kite():
    spec = KiteSpec(rows=3, cols=8)
    flock = Flock(spec, heads=[(0, 0, 5.0)], integrator="verlet", dtype=F64)
    flock.move_head(0, (0.0, 0.0, 5.0), heading=math.pi / 2)
    flock.step(200)
    pinned = flock.topology.pinned
    corners = flock.topology.rest_positions[pinned][:, 1]  # across the width, along y at heading 0
    np.testing.assert_allclose(flock.x[0, pinned], np.stack([-corners, 0 * corners, 5.0 + 0 * corners], 1), atol=1e-12)


# -- predicted stable step and the stiffest mode -------------------------------------------


OMEGA = 3000.0  # rad/s


@pytest.mark.parametrize(
    "integrator, expected",
    [("symplectic_euler", 2.0 / OMEGA), ("verlet", 2.0 / OMEGA), ("rk4", 2 * math.sqrt(2) / OMEGA)],
)
def test_undamped_stable_steps_are_the_textbook_limits(integrator, expected):
    assert predicted_stable_dt(integrator, OMEGA, 0.0) == pytest.approx(expected, rel=1e-6)


def test_damped_stable_steps_of_euler_and_symplectic_euler_match_their_closed_forms():
    gamma = 20.0
    # Euler: |1 + h lambda|^2 = 1 - h gamma + h^2 omega^2 <= 1.
    assert predicted_stable_dt("euler", OMEGA, gamma) == pytest.approx(gamma / OMEGA**2, rel=1e-6)
    # Symplectic Euler: trace 2 - h gamma - h^2 omega^2 >= -(1 + det), det = 1 - h gamma.
    expected = (math.sqrt(gamma**2 + 4 * OMEGA**2) - gamma) / OMEGA**2
    assert predicted_stable_dt("symplectic_euler", OMEGA, gamma) == pytest.approx(expected, rel=1e-6)
    assert predicted_stable_dt("implicit_euler", OMEGA, gamma) is None


@pytest.mark.parametrize("integrator", [m for m in INTEGRATORS if m != "implicit_euler"])
def test_the_predicted_step_is_where_the_amplification_reaches_one(integrator):
    gamma = 20.0
    h = predicted_stable_dt(integrator, OMEGA, gamma)
    assert spectral_radius(integrator, 0.99 * h, OMEGA, gamma) <= 1 + 1e-12
    assert spectral_radius(integrator, 1.01 * h, OMEGA, gamma) > 1 + 1e-12


def dense_omega_max(spec: KiteSpec) -> float:
    """sqrt of the largest eigenvalue of M^-1/2 K M^-1/2 over the free coordinates, by a dense solve."""
    topo = build_topology(spec)
    n = topo.n_points
    stiffness = np.zeros((3 * n, 3 * n))
    for (i, j), k in zip(topo.springs.tolist(), topo.stiffness.tolist(), strict=True):
        d = topo.rest_positions[j] - topo.rest_positions[i]
        u = d / np.linalg.norm(d)
        block = k * np.outer(u, u)
        for a, b, sign in ((i, i, 1), (j, j, 1), (i, j, -1), (j, i, -1)):
            stiffness[3 * a : 3 * a + 3, 3 * b : 3 * b + 3] += sign * block
    free = np.ones(n, bool)
    free[topo.pinned] = False
    dof = np.repeat(free, 3)
    s = np.repeat(1.0 / np.sqrt(topo.mass), 3)
    weighted = (s[:, None] * stiffness * s[None, :])[np.ix_(dof, dof)]
    return math.sqrt(np.linalg.eigvalsh(weighted)[-1])


@pytest.mark.parametrize(
    "spec",
    [
        KiteSpec(rows=3, cols=8),
        KiteSpec(rows=3, cols=8, k_structural=100.0, k_shear=100.0, k_bend=100.0),
        KiteSpec(rows=4, cols=6, k_shear=300.0, k_bend=50.0, pinned="head_edge"),
    ],
    ids=["3x8", "3x8_soft", "4x6_mixed_head_edge"],
)
def test_power_iteration_finds_the_stiffest_mode_of_a_small_kite(spec):
    assert stiffest_mode(spec).omega == pytest.approx(dense_omega_max(spec), rel=1e-6)


def test_the_default_kite_stiffest_mode_is_about_3076_rad_per_s():
    mode = stiffest_mode(KiteSpec())  # k = 1000 N/m, 1.0 g points
    assert mode.omega == pytest.approx(3076.0, abs=1.0)
    # The power iteration stops on a small change per iteration; on this kite's nearly degenerate
    # top modes that leaves it 4e-6 below the dense answer (harmless against AUTO_SAFETY).
    assert mode.omega == pytest.approx(dense_omega_max(KiteSpec()), rel=1e-5)
    assert mode.damping_rate == pytest.approx(20.0, rel=1e-9)  # the default drag is 20 1/s times the mass


def test_spring_damping_adds_c_over_k_omega_squared_to_the_stiffest_mode_damping_rate():
    c = 0.05  # N s/m; all springs share k, so the damping is proportional to the stiffness
    mode = stiffest_mode(KiteSpec(rows=3, cols=8, spring_damping=c))
    assert mode.damping_rate == pytest.approx(20.0 + c / 1000.0 * mode.omega**2, rel=1e-6)


# -- the automatic step --------------------------------------------------------------------


@pytest.mark.parametrize("integrator", [m for m in INTEGRATORS if m != "implicit_euler"])
def test_auto_dt_is_the_safety_fraction_of_the_predicted_limit(integrator):
    spec = KiteSpec()
    flock = Flock(spec, heads=[(0, 0, 0)], integrator=integrator, dt="auto")
    assert AUTO_SAFETY == 0.85
    assert flock.dt == pytest.approx(0.85 * limit(spec, integrator), rel=1e-12)
    assert flock.dt == auto_dt(spec, integrator)


def test_auto_dt_for_backward_euler_is_the_papers_5_ms():
    assert Flock(KiteSpec(), heads=[(0, 0, 0)], integrator="implicit_euler", dt="auto").dt == AUTO_IMPLICIT_DT == 0.005


def test_verlet_at_auto_dt_flies_the_default_kite_in_wind_without_guard_events():
    flock = Flock(KiteSpec(), heads=[(0, 0, 10.0)], integrator="verlet", dt="auto", wind=(5.0, 1.0, 2.0))
    # the stable step `kites bench accuracy` bisected on the flying kite: 0.646 ms
    accuracy = json.loads((Path(__file__).resolve().parents[2] / "docs" / "bench" / "accuracy.json").read_text())
    measured = accuracy["summary"]["verlet"]["max_stable_dt"]
    assert flock.dt == pytest.approx(0.85 * measured, rel=0.01)
    for _ in range(4):
        flock.step(int(round(0.25 / flock.dt)))
    assert flock.counts.events[0] == 0 and np.all(np.isfinite(flock.x))


def test_auto_dt_of_a_kite_pinned_everywhere_is_a_plain_step():
    """Nothing vibrates when every point is pinned: no limit, and `dt = "auto"` still gives a step."""
    from kite.stability import AUTO_IMPLICIT_DT, auto_dt, stiffest_mode

    spec = KiteSpec(rows=2, cols=3, pinned=tuple((r, c) for r in range(2) for c in range(3)))
    assert stiffest_mode(spec).omega == 0.0
    assert auto_dt(spec, "verlet") == AUTO_IMPLICIT_DT
