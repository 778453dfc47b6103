"""The planes: points rest on them and slide along them with Coulomb friction, do not bounce, do not
sink, and the stable step does not change. Both tiers (their agreement is in test_integrators.py).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from kite.flock import Flock
from kite.planes import Plane, floor
from kite.spec import KiteSpec

F64 = np.float64
NO_AIR = dict(air="paper", drag=0.0, wind_coefficient=0.0)
G = 9.81


pytestmark = pytest.mark.usefixtures("one_numba_thread")  # tests/kite/conftest.py


def free_kite(plane: Plane, v0=(0.0, 0.0, 0.0), tilt: float = 0.0, **spec) -> Flock:
    """A kite with no pinned point lying at rest shape on ``plane`` (tilted by ``tilt`` about y, its
    tail down the slope), moving at ``v0``."""
    spec = KiteSpec(rows=3, cols=8, pinned="none", **{**NO_AIR, **spec})
    flock = Flock(spec, heads=[(0, 0, 0)], dtype=F64, planes=(plane,))
    rest = flock.topology.rest_positions
    flock.x[0] = np.column_stack([rest[:, 0] * math.cos(tilt), rest[:, 1], -rest[:, 0] * math.sin(tilt)])
    flock.v[0] = v0
    return flock


@pytest.mark.parametrize("mu", [0.25, 0.5])
def test_a_kite_sliding_on_a_floor_stops_after_v_squared_over_two_mu_g(mu):
    v0 = 2.0
    flock = free_kite(floor(0.0, mu), v0=(v0, 0.0, 0.0))
    start = flock.x[0, :, 0].mean()
    stop_time = v0 / (mu * G)
    flock.step(int(round(1.2 * stop_time / flock.dt)))
    distance = flock.x[0, :, 0].mean() - start
    assert distance == pytest.approx(v0 * v0 / (2 * mu * G), rel=0.01)
    stopped = flock.x[0].copy()
    flock.step(int(round(0.5 / flock.dt)))
    assert np.abs(flock.x[0] - stopped).max() < 1e-12  # stuck: no creeping after the stop
    assert np.abs(flock.x[0, :, 2]).max() < 1e-12  # on the floor, not in it


def test_a_kite_on_a_frictionless_floor_keeps_its_speed():
    flock = free_kite(floor(0.0, 0.0), v0=(1.5, -0.5, 0.0))
    flock.step(int(round(1.0 / flock.dt)))
    np.testing.assert_allclose(flock.v[0, :, :2].mean(axis=0), [1.5, -0.5], rtol=1e-9)


@pytest.mark.parametrize("degrees, slides", [(10.0, False), (40.0, True)], ids=["holds", "slides"])
def test_a_kite_on_a_slope_holds_below_the_friction_angle_and_slides_above_it(degrees, slides):
    """mu = 0.5: the friction angle is atan(0.5) = 26.6 degrees. Above it the kite slides down
    at g (sin a - mu cos a)."""
    a, mu = math.radians(degrees), 0.5
    plane = Plane.through((0, 0, 0), (math.sin(a), 0.0, math.cos(a)), mu)
    flock = free_kite(plane, tilt=a)
    start = flock.x[0].mean(axis=0)
    t = 0.5
    flock.step(int(round(t / flock.dt)))
    moved = flock.x[0].mean(axis=0) - start
    along = moved[0] * math.cos(a) - moved[2] * math.sin(a)  # down the slope
    if slides:
        assert along == pytest.approx(0.5 * G * (math.sin(a) - mu * math.cos(a)) * t * t, rel=0.01)
    else:
        assert abs(along) < 1e-9
    assert plane.depth(flock.x[0]).max() < 1e-12


def test_a_kite_dropped_onto_a_floor_does_not_bounce():
    flock = free_kite(floor(-1.0, 0.5))  # released 1 m above the floor, flat
    hit = math.sqrt(2 * 1.0 / G)
    flock.step(int(round(0.9 * hit / flock.dt)))
    assert flock.x[0, :, 2].min() > -1.0  # still falling
    heights = []
    for _ in range(60):
        flock.step(int(round(0.01 / flock.dt)))
        heights.append(flock.x[0, :, 2].max() + 1.0)
    assert max(heights[20:]) < 1e-12  # m above the floor, once down: no bounce
    assert np.abs(flock.v[0, :, 2]).max() < G * flock.dt  # what one step's gravity gives, and no more


@pytest.mark.parametrize("tier", ["reference", "fast"])
def test_tails_blown_onto_the_floor_never_sink_into_it(tier):
    """Heads 2.6 m up (the iGrid scene's), 9.14 m tails released flat, then blown down and about
    by a gusty downdraught: no point is below the floor at any frame."""
    n = 40 if tier == "fast" else 1  # 40 kites on one thread step in blocks
    heads = [(0.0, 2.0 * k, 2.6) for k in range(n)]
    dtype = np.float32 if tier == "fast" else F64
    flock = Flock(KiteSpec(), heads=heads, dtype=dtype, wind=(2.0, 0.0, -3.0), planes=(floor(0.0, 0.5),))
    assert flock.uses_blocks(n) == (tier == "fast")
    frame = max(1, round(1 / 60 / flock.dt))
    deepest, touching = 0.0, 0
    for f in range(60 * 4):
        if f % 30 == 0:
            turn = math.radians(40.0 * f / 30)
            flock.set_wind((3.0 * math.cos(turn), 3.0 * math.sin(turn), -3.0))
        flock.step(frame)
        deepest = max(deepest, float(-flock.x[..., 2].min()))
        touching = max(touching, int((flock.x[..., 2] < 1e-3).sum()))
    assert touching > 0.5 * flock.x[..., 2].size  # most of the tails were on the floor
    assert deepest <= 1e-6  # m: the rounding of a float32 coordinate at most; the floor is 1 mm
    assert flock.counts.events.sum() == 0


@pytest.mark.parametrize("tier", ["reference", "fast"])
def test_a_tail_lying_on_the_floor_in_still_air_stays_still(tier):
    """No jitter: the points on the floor move under 1 mm/s, measured from frame to frame (the
    velocity state itself carries the pending half kick, h a / 2, of a point the floor holds)."""
    n = 40 if tier == "fast" else 1
    heads = [(0.0, 2.0 * k, 2.6) for k in range(n)]
    dtype = np.float32 if tier == "fast" else F64
    flock = Flock(KiteSpec(), heads=heads, dtype=dtype, planes=(floor(0.0, 0.5),))
    for k, head in enumerate(heads):
        flock.hang(k, head, floor=0.0)
    frame = max(1, round(1 / 60 / flock.dt))
    flock.step(60 * frame)  # a second to settle the corner
    speeds = []
    for _ in range(60):
        before = flock.x.astype(F64)
        flock.step(frame)
        speeds.append(np.linalg.norm(flock.x.astype(F64) - before, axis=2) / (frame * flock.dt))
    on_floor = flock.x[..., 2] < 1e-3
    assert on_floor.sum() > 0.6 * on_floor.size
    assert np.mean([s[on_floor].mean() for s in speeds]) < 1e-3  # m/s
    assert flock.x[..., 2].min() >= -1e-6


def test_the_planes_do_not_change_the_auto_step():
    spec = KiteSpec()
    walls = (floor(0.0), Plane.through((5, 0, 0), (-1, 0, 0)), Plane.through((0, -5, 0), (0, 1, 0)))
    assert Flock(spec, heads=[(0, 0, 3)], planes=walls).dt == Flock(spec, heads=[(0, 0, 3)]).dt


def test_a_flock_takes_at_most_six_planes():
    with pytest.raises(ValueError, match="at most 6"):
        Flock(KiteSpec(), heads=[(0, 0, 3)], planes=(floor(0.0),) * 7)
