"""The kernels against motions with a closed-form answer: an undamped and a damped oscillator,
free fall, terminal velocity, a hanging kite's anchor load, the wind's load on a flat kite and
its push on a hanging one. All in float64.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from kite.flock import Flock
from kite.integrators import INTEGRATORS
from kite.spec import KiteSpec
from kite.topology import build_topology

F64 = np.float64


pytestmark = pytest.mark.usefixtures("one_numba_thread")  # tests/kite/conftest.py


# -- an oscillator -------------------------------------------------------------------------

# A 2 x 3 grid, 1.2 m between columns and 0.9 m between rows, every point pinned but (0, 1):
#
#     (1,0) --- (1,1) --- (1,2)        y
#       |     \   |   /     |          ^
#     (0,0) --- (0,1) --- (0,2)        +--> x
#
# The free point (0, 1) is held by two structural springs along x (to (0, 0) and (0, 2)), one
# structural spring along y (to (1, 1)) and two shear springs along the diagonals (to (1, 0) and
# (1, 2), unit vectors (-/+0.8, 0.6)). No bend spring touches it: its bend partners (0, 3) and
# (0, -1), (2, 1) lie off the grid, and the grid's two bend springs join pinned points. For a
# small displacement q the restoring force is -sum_s k_s u_s (u_s . q); the two diagonals' xy
# terms cancel, so x and y are normal directions with
#     k_x = 2 k_structural + 2 k_shear 0.8^2,   k_y = k_structural + 2 k_shear 0.6^2,
# and the point oscillates with period 2 pi sqrt(m / k). With gravity, drag, wind and skin
# friction off nothing else acts on it.
OSCILLATOR = KiteSpec(
    rows=2,
    cols=3,
    length_m=2.4,
    width_m=0.9,
    point_mass=0.01,
    k_structural=1000.0,
    k_shear=400.0,
    k_bend=123.0,  # must not matter
    drag=0.0,
    wind_coefficient=0.0,
    skin_friction=0.0,
    gravity=0.0,
    pinned=[(0, 0), (0, 2), (1, 0), (1, 1), (1, 2)],
)
FREE_POINT = 1  # (0, 1)


@pytest.mark.parametrize(
    "axis, k_eff",
    [(0, 2 * 1000.0 + 2 * 400.0 * 0.8**2), (1, 1000.0 + 2 * 400.0 * 0.6**2)],
    ids=["along_x", "along_y"],
)
def test_a_point_held_by_springs_oscillates_with_period_two_pi_root_m_over_k(axis, k_eff):
    period = 2 * math.pi * math.sqrt(0.01 / k_eff)
    flock = Flock(OSCILLATOR, heads=[(0, 0, 0)], integrator="rk4", dt=period / 400, dtype=F64)
    amplitude = 1e-4  # m, against 1.2 m springs: the frequency shift of the stretch is ~1e-8
    rest = flock.x[0, FREE_POINT, axis]
    flock.x[0, FREE_POINT, axis] += amplitude
    times, offsets = [0.0], [amplitude]
    for _ in range(400 * 5):
        flock.step(1)
        times.append(flock.time)
        offsets.append(flock.x[0, FREE_POINT, axis] - rest)
    t, q = np.array(times), np.array(offsets)
    # Zero crossings, linearly interpolated; consecutive ones are half a period apart.
    s = np.nonzero(np.sign(q[:-1]) != np.sign(q[1:]))[0]
    crossings = t[s] - q[s] * (t[s + 1] - t[s]) / (q[s + 1] - q[s])
    assert len(crossings) == 10
    measured = 2 * (crossings[-1] - crossings[0]) / (len(crossings) - 1)
    # RK4's phase error at omega dt = 2 pi / 400 is ~1e-10 and the amplitude's nonlinearity ~1e-6;
    # counting the bend spring or using the paper's unnormalised force would be off by > 2%.
    assert measured == pytest.approx(period, rel=1e-4)
    assert np.max(np.abs(q)) == pytest.approx(amplitude, rel=1e-6)  # no energy lost or gained
    other = [d for d in range(3) if d != axis]
    assert np.max(np.abs(flock.x[0, FREE_POINT, other] - flock.topology.rest_positions[FREE_POINT, other])) < 1e-8


@pytest.mark.parametrize("spring_damping, drag", [(0.05, 0.0), (0.0, 0.1)], ids=["spring_damping", "drag"])
def test_a_damped_point_follows_the_damped_oscillator(spring_damping, drag):
    # Spring damping acts along each spring like its stiffness, so for the same free point it
    # contributes c_x = c (2 + 2 0.8^2); drag acts on every axis: m q'' = -k q - (c_x + d) q'.
    # From q(0) = A at rest: q(t) = A exp(-gamma t / 2) (cos w t + gamma / (2 w) sin w t),
    # gamma = (c_x + d) / m, w = sqrt(k / m - gamma^2 / 4).
    spec = OSCILLATOR.replace(spring_damping=spring_damping, drag=drag)
    m, k = 0.01, 2 * 1000.0 + 2 * 400.0 * 0.8**2
    gamma = (spring_damping * (2 + 2 * 0.8**2) + drag) / m  # 16.4 and 10 1/s
    w = math.sqrt(k / m - gamma**2 / 4)
    flock = Flock(spec, heads=[(0, 0, 0)], integrator="rk4", dt=2 * math.pi / w / 400, dtype=F64)
    amplitude = 1e-4
    rest = flock.x[0, FREE_POINT, 0]
    flock.x[0, FREE_POINT, 0] += amplitude
    worst = 0.0
    for _ in range(400 * 5):  # 5 periods: the amplitude falls to exp(-gamma 27 ms) = 0.64 or 0.76
        flock.step(1)
        t = flock.time
        expected = amplitude * math.exp(-gamma * t / 2) * (math.cos(w * t) + gamma / (2 * w) * math.sin(w * t))
        worst = max(worst, abs(flock.x[0, FREE_POINT, 0] - rest - expected))
    # Measured 4e-9 of A; getting the damping twice too strong or weak is ~0.2 A off.
    assert worst < 1e-4 * amplitude


# -- free fall -----------------------------------------------------------------------------

# Soft springs (1 N/m) keep every integrator's step far inside its stable range: a rigid fall
# feels no spring force but round-off does, and the compensated position sums (kite/kernels.py)
# pass that on, so at a step where the springs are unstable (k = 1000 N/m, dt = 1 ms) it grows.
SOFT = {"k_structural": 1.0, "k_shear": 1.0, "k_bend": 1.0}
FALLING = KiteSpec(rows=3, cols=8, pinned="none", drag=0.0, wind_coefficient=0.0, skin_friction=0.0, **SOFT)

# Under constant gravity alone, after n steps of h (t = n h) from rest:
#   verlet, midpoint, rk4 integrate a constant acceleration exactly:   z = z0 - g t^2 / 2;
#   symplectic Euler (and backward Euler, its implicit twin here: the springs stay at rest
#   length, so the Newton step is exact) uses the new velocity:       z = z0 - g t^2 / 2 - g h t / 2;
#   explicit Euler uses the old one:                                   z = z0 - g t^2 / 2 + g h t / 2.
# The tolerance, 1e-9 m, is round-off on z ~ 10 m over 500 steps.
STEP_BIAS = {
    "euler": +0.5,
    "symplectic_euler": -0.5,
    "implicit_euler": -0.5,
    "midpoint": 0.0,
    "verlet": 0.0,
    "rk4": 0.0,
}


@pytest.mark.parametrize("integrator", INTEGRATORS)
def test_a_free_kite_falls_rigidly_by_g_t_squared_over_two(integrator):
    h, g = 1e-3, FALLING.gravity
    flock = Flock(FALLING, heads=[(0, 0, 10.0)], integrator=integrator, dt=h, dtype=F64)
    x0 = flock.x[0].copy()
    flock.step(500)
    t = flock.time
    expected_z = x0[:, 2] - g * t * t / 2 + STEP_BIAS[integrator] * g * h * t
    np.testing.assert_allclose(flock.x[0, :, 2], expected_z, rtol=0, atol=1e-9)
    np.testing.assert_allclose(flock.x[0, :, :2], x0[:, :2], rtol=0, atol=1e-12)
    np.testing.assert_allclose(flock.v[0, :, 2], -g * t, rtol=1e-12)
    assert flock.stretch()[0] == pytest.approx(1.0, abs=1e-12)


# -- terminal velocity ---------------------------------------------------------------------


@pytest.mark.parametrize("integrator, position_tol", [("rk4", 1e-9), ("verlet", 1e-5), ("implicit_euler", 1e-7)])
def test_a_free_kite_under_drag_approaches_terminal_velocity_m_g_over_d(integrator, position_tol):
    # m dv/dt = -m g - d v from rest: v(t) = -v_t (1 - exp(-t / tau)), v_t = m g / d, tau = m / d,
    # z(t) = z0 - v_t (t - tau (1 - exp(-t / tau))). Every point feels the same force, so the
    # kite falls rigidly and its springs never stretch.
    m, d = 0.002, 0.01  # kg, N s/m: v_t = 1.962 m/s, tau = 0.2 s
    spec = KiteSpec(
        rows=3, cols=8, pinned="none", point_mass=m, drag=d, wind_coefficient=0.0, skin_friction=0.0, **SOFT
    )
    v_t, tau = m * spec.gravity / d, m / d
    flock = Flock(spec, heads=[(0, 0, 10.0)], integrator=integrator, dt=1e-3, dtype=F64)
    z0 = flock.x[0, :, 2].copy()
    flock.step(3000)
    t = flock.time
    decay = math.exp(-t / tau)  # 3e-7: the kite is at terminal velocity to that fraction
    np.testing.assert_allclose(flock.v[0, :, 2], -v_t * (1 - decay), rtol=1e-6)
    np.testing.assert_allclose(flock.v[0, :, 2], -v_t, rtol=1e-5)
    # Positions to each method's order at h = 1 ms (measured errors: rk4 1e-14, backward Euler
    # 5e-9, Verlet 2.5e-6 m).
    np.testing.assert_allclose(flock.x[0, :, 2], z0 - v_t * (t - tau * (1 - decay)), rtol=0, atol=position_tol)
    assert flock.stretch()[0] == pytest.approx(1.0, abs=1e-12)


# -- a hanging kite ------------------------------------------------------------------------


@pytest.mark.parametrize("integrator, dt", [("verlet", "auto"), ("implicit_euler", 0.005)])
def test_the_anchors_of_a_hanging_kite_carry_its_whole_weight(integrator, dt):
    spec = KiteSpec()  # 5 x 50, 0.25 kg, pinned at the head corners
    head = (0.0, 0.0, 10.0)
    flock = Flock(spec, heads=[head], integrator=integrator, dt=dt, dtype=F64)
    flock.hang(0, head)
    flock.step(int(round(2.0 / flock.dt)))  # the sag's vibrations decay like exp(-10 t)
    assert flock.counts.events[0] == 0
    assert np.max(np.abs(flock.v)) < 1e-6  # settled
    reaction = flock.anchor_reactions()[0]
    weight = spec.total_mass * spec.gravity
    # Measured: within 1e-9 of the weight after 2 s; 1e-4 leaves room for slower settling.
    assert reaction[2] == pytest.approx(weight, rel=1e-4)
    assert np.all(np.abs(reaction[:2]) < 1e-6 * weight)


def test_anchor_reactions_of_a_kite_at_rest_equal_the_weight_of_its_pinned_points():
    # Released flat and at rest, only gravity acts: springs are at rest length, nothing moves.
    spec = KiteSpec(rows=3, cols=8, pinned="head_edge")
    flock = Flock(spec, heads=[(0, 0, 5.0)], integrator="verlet", dtype=F64)
    # 1e-9 N of a 0.03 N load: the kernel's spring lengths (fused multiply-adds) and numpy's rest
    # lengths round differently in the last bit, which k = 1000 N/m turns into ~1e-12 N.
    weight = 3 * spec.mass_per_point * spec.gravity
    np.testing.assert_allclose(flock.anchor_reactions()[0], [0, 0, weight], atol=1e-9)


# -- wind ----------------------------------------------------------------------------------


# A flat kite, still, in a wind w: each triangle of area A and normal n takes mu_w A (n . w) n,
# a third at each corner, so the kite as a whole takes mu_w (W L) (n . w) n whatever its mesh.
WIND_LOAD = dict(gravity=0.0, wind_coefficient=2.0, width_m=0.61, length_m=9.14, drag=0.0, skin_friction=0.0)


def wind_forces(spec: KiteSpec, wind, velocity=(0.0, 0.0, 0.0)) -> np.ndarray:
    flock = Flock(spec, heads=[(0, 0, 0)], integrator="verlet", dtype=F64, wind=wind)
    flock.v[0] = velocity
    return flock.forces()[0]


@pytest.mark.parametrize("rows, cols", [(5, 50), (3, 8), (2, 3)])
def test_the_wind_load_on_a_flat_kite_is_mu_w_area_times_the_normal_wind_whatever_the_mesh(rows, cols):
    spec = KiteSpec(rows=rows, cols=cols, **WIND_LOAD)
    area = 0.61 * 9.14
    wind = np.array([3.0, -2.0, 1.5])  # m/s; only its normal part, 1.5 m/s along +z, pushes
    np.testing.assert_allclose(wind_forces(spec, wind).sum(axis=0), [0.0, 0.0, 2.0 * area * 1.5], atol=1e-12)


def test_each_point_takes_a_third_of_the_wind_on_the_triangles_around_it():
    spec = KiteSpec(rows=3, cols=4, **WIND_LOAD)
    topo = build_topology(spec)
    cell = (9.14 / 3) * (0.61 / 2) / 2  # every triangle has half a grid cell's area
    share = np.bincount(topo.triangles.ravel(), minlength=topo.n_points) * cell / 3
    forces = wind_forces(spec, (0.0, 0.0, 4.0))
    np.testing.assert_allclose(forces[:, 2], 2.0 * 4.0 * share, rtol=1e-12)
    np.testing.assert_allclose(forces[:, :2], 0.0, atol=1e-12)


def test_wind_in_the_kites_plane_does_not_push_it():
    forces = wind_forces(KiteSpec(rows=3, cols=8, **WIND_LOAD), (7.0, -5.0, 0.0))
    np.testing.assert_allclose(forces, 0.0, atol=1e-12)


def test_the_wind_acts_on_the_air_speed_so_a_kite_moving_through_still_air_feels_a_headwind():
    spec = KiteSpec(rows=3, cols=8, **WIND_LOAD)
    falling = wind_forces(spec, (0.0, 0.0, 0.0), velocity=(0.0, 0.0, -1.5))
    still = wind_forces(spec, (0.0, 0.0, 1.5))
    # drag (20 1/s times the mass) also acts on the moving kite; take it out.
    drag = spec.mu_drag * np.array([0.0, 0.0, 1.5])
    np.testing.assert_allclose(falling - drag, still, atol=1e-12)


def test_wind_blows_a_hanging_kite_downwind():
    # Heading pi/2 puts the head edge along x, so the hanging kite faces the +y wind squarely.
    wind, head = (0.0, 3.0, 0.0), (0.0, 0.0, 10.0)
    flock = Flock(KiteSpec(), heads=[head], headings=[math.pi / 2], integrator="verlet", dtype=F64, wind=wind)
    flock.hang(0, head)
    mean_y = []
    for _ in range(4):
        flock.step(int(round(0.5 / flock.dt)))
        mean_y.append(flock.x[0, :, 1].mean())
    assert flock.counts.events[0] == 0
    assert np.all(np.diff(mean_y) > 0), mean_y  # it keeps streaming out downwind
    assert mean_y[-1] > 1.0  # m; measured 2.9 m after 2 s, of a 9.14 m tail
    assert flock.x[0, :, 1].min() > -1e-9  # no part of it goes upwind


def test_a_kite_with_no_wind_coefficient_does_not_feel_the_wind_in_the_papers_air():
    # In the paper's air the wind acts only through mu_w (in the relative air the drag and the
    # skin friction carry it too: test_air.py).
    spec = KiteSpec(wind_coefficient=0.0, air="paper")
    head = (0.0, 0.0, 10.0)
    windy = Flock(spec, heads=[head], headings=[math.pi / 2], integrator="verlet", dtype=F64, wind=(0.0, 3.0, 0.0))
    calm = Flock(spec, heads=[head], headings=[math.pi / 2], integrator="verlet", dtype=F64)
    for flock in (windy, calm):
        flock.hang(0, head)
        flock.step(int(round(1.0 / flock.dt)))
    np.testing.assert_array_equal(windy.x, calm.x)
    assert np.max(np.abs(windy.x[0, :, 1])) < 1e-9
