"""sync's contacts between two workers (kite.collide.resolve_halves), without the network: two
fleets in one process in perfect lockstep, each stepping its own kites against a copy of the
other's states at the frame's start, as two `kites sim` workers in a sync group do. The real
workers and the router are in test_contacts_between.py; here the question is the physics: the two
computations of one contact part within a frame (neither knows how the other's kites move in it),
and still no kite may go into another."""

from __future__ import annotations

import numpy as np
import pytest

from bench.collisions import FPS, crowd_scene
from kite.collide import Bodies, Contacts, count_penetrating
from kite.flock import Flock
from kite.scene import parse_scene
from kite.spec import KiteSpec
from sim.fleet import Fleet
from sim.main import kites_of


def _copy(fleet: Fleet, shared: bool) -> list[Bodies]:
    """The other worker's view of ``fleet``'s kites at the frame's start (as sim.contacts builds it)."""
    out = []
    for batch in fleet.batches:
        own = Bodies.of_flock(batch.flock)
        out.append(Bodies(own.x.copy(), own.v.copy(), own.inv_mass, own.triangles, own.grid, own.thickness,
                          not shared, 1, None, shared=shared))  # fmt: skip
    return out


def _fly_in_lockstep(kites: int, seconds: float, shared: bool = True) -> tuple[int, int, float]:
    """The crowd of `kites bench collisions` split over two fleets (every other kite), flown in
    lockstep; returns (frames, frames with a penetration between the two fleets' kites, the top
    speed of any point, m/s)."""
    scene = parse_scene(crowd_scene(2 * kites, "sync", sites=2), "crowd")
    a, b = Fleet(kites_of(scene, "A"), "A"), Fleet(kites_of(scene, "B"), "B")
    for fleet in (a, b):
        fleet.wave_epoch = 0.0  # the turning wind starts along +x, as in the benchmark
    frames = round(seconds * FPS)
    penetrating, top = 0, 0.0
    then = None
    for _ in range(frames):
        seen_by_a, seen_by_b = _copy(b, shared), _copy(a, shared)
        for fleet, remote in ((a, seen_by_a), (b, seen_by_b)):
            fleet.sim_time += 1.0 / FPS
            fleet.step(tuple(remote))
        now = [Bodies.of_flock(a.batches[0].flock, 0), Bodies.of_flock(b.batches[0].flock, 1)]
        if then is not None:
            penetrating += count_penetrating(now, then, cross_only=True) > 0
        then = [s.x.copy() for s in now]
        top = max(top, max(float(np.sqrt((s.v.astype(np.float64) ** 2).sum(axis=1)).max()) for s in now))
    return frames, penetrating, top


def test_two_workers_in_lockstep_keep_their_kites_apart_in_a_crowd():
    # 8 + 8 tails into the wind's turn: the tangle starts about 7.6 s in. Touching each other's
    # copies both ways with both masses (the contacts before the planes, shared=False) penetrated
    # in 12 of these 540 frames (and 16 % of the frames over 20 s); each side behind its pair's
    # plane, in none.
    frames, penetrating, top = _fly_in_lockstep(8, 9.0)
    assert penetrating == 0, f"{penetrating} of {frames} frames had a kite of one worker inside the other's"
    assert top < 20.0, f"a point reached {top:.1f} m/s: the contacts pump energy in"


def _sheet(z: float, vz: float) -> Flock:
    flock = Flock(KiteSpec(rows=3, cols=3, width_m=0.2, length_m=0.2, pinned="none"), heads=[(0.0, 0.0, z)],
                  dtype=np.float32, sleep=False)  # fmt: skip
    flock._x[0, 2] = z  # flat, level
    flock._v[0, 2] = vz
    return flock


def _views(low: Flock, high: Flock) -> tuple[Contacts, Contacts]:
    """Each worker's Contacts at a frame's start: its own sheet and the other's shared copy."""
    frame_s = 1.0 / FPS
    out = []
    for own, other in ((low, high), (high, low)):
        mine = Bodies.of_flock(own)
        theirs = Bodies(other._x.copy(), other._v.copy(), Bodies.of_flock(other).inv_mass, mine.triangles, mine.grid,
                        mine.thickness, False, 1, None, shared=True)  # fmt: skip
        out.append(Contacts([mine, theirs], frame_s, within=False))
    return out[0], out[1]


def _run_frame(low: Flock, high: Flock, views, steps: int = 32) -> float:
    """Both sheets moved by their velocities (no springs: the planes alone), each view resolving
    its own sheet; returns the smallest gap between the true sheets over the frame, m."""
    h = 1.0 / FPS / steps
    least = np.inf
    for _ in range(steps):
        for f in (low, high):
            f._x += (h * f._v).astype(np.float32)
        for view in views:
            view.carry(h)
            if view.select(h):
                view.resolve(h)
        least = min(least, float((high._x[0, 2] - low._x[0, 2]).min()))
    return least


def test_a_sheet_at_rest_is_not_pushed_by_one_falling_onto_it_and_the_falling_one_stops_above():
    # low at rest, high falling at 2 m/s from 2 cm above: the plane between them does not move along
    # its normal (a side at rest is never driven, as a kite held by its head would be into its
    # anchor), and high stops a thickness above low.
    low, high = _sheet(1.0, 0.0), _sheet(1.02, -2.0)
    thickness = Bodies.of_flock(low).thickness
    gap = _run_frame(low, high, _views(low, high))
    assert np.abs(low._v).max() == 0.0
    assert gap >= 0.99 * thickness, f"the sheets came within {gap * 1000:.1f} mm"
    assert float(high._v[0, 2].min()) > -0.05  # stopped (the next frame's plane lets it rest there)


@pytest.mark.parametrize("speed", [1.0, 4.0])
def test_two_sheets_closing_head_on_both_stop_a_thickness_apart(speed):
    low, high = _sheet(1.0, speed), _sheet(1.03, -speed)
    thickness = Bodies.of_flock(low).thickness
    gap = _run_frame(low, high, _views(low, high))
    assert gap >= 0.99 * thickness, f"the sheets came within {gap * 1000:.1f} mm"
    # Equal masses: each took half the gap, and neither was sent back faster than it came.
    assert abs(float(low._x[0, 2].mean()) - 1.0 - (0.015 - thickness / 2)) < 2e-3
    assert np.abs(low._v).max() <= speed + 1e-6 and np.abs(high._v).max() <= speed + 1e-6
