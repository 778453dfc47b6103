"""Kites that touch (kite/collide.py): a sheet dropped on another rests on it, a kite's own far part
meets it, a crossing is measured, a contact wakes a sleeping kite; flown as a worker flies them
(sim.fleet.Fleet), with and without a scene's [collisions]."""

from __future__ import annotations

import math

import numpy as np
import pytest

from kite.collide import HOLD, Bodies, Contacts, count_penetrating
from kite.flock import Flock
from kite.scene import SceneError, parse_scene
from kite.spec import KiteSpec, SpecError
from sim.fleet import Fleet

FPS = 60
# Two small free sheets (1 m x 0.6 m, 4 x 6 points), one on the floor and one released 15 cm over
# it, shifted by less than a cell: the upper one falls onto the lower one.
STACK = """[scene]
name = "stack"

[kite]
rows = 4
cols = 6
width_m = 0.6
length_m = 1.0
pinned = "none"

[[planes]]
point = [0.0, 0.0, 0.0]
normal = [0.0, 0.0, 1.0]
{collisions}
[[kites]]
name = "lower"
head = [0.0, 0.0, 0.005]

[[kites]]
name = "upper"
head = [0.04, 0.03, 0.15]
"""


def fly(text: str, seconds: float):
    """Fly a scene as a worker does; the fleet, its one flock, and the most penetrating points of any frame."""
    fleet = Fleet(parse_scene(text, "test.toml"))
    flock = fleet.batches[0].flock
    before = flock._x.copy()
    worst = 0
    for _ in range(round(seconds * FPS)):
        fleet.sim_time += 1.0 / FPS
        fleet.step()
        worst = max(worst, count_penetrating([Bodies.of_flock(flock)], [before], cross_only=False))
        np.copyto(before, flock._x)
    return fleet, flock, worst


def test_a_sheet_dropped_on_another_rests_on_it_at_the_thickness():
    fleet, flock, worst = fly(STACK.format(collisions="[collisions]\n"), 2.0)
    assert worst == 0, "a frame had a point of one sheet within half the thickness of the other"
    upper, lower = flock.x[1], flock.x[0]
    thickness = flock.spec.thickness
    over = upper[:, 2] - lower[:, 2].max()
    # Where it lies over the lower sheet it is held at about the thickness; nowhere does it go through.
    inside = (upper[:, 0] < 0.99) & (np.abs(upper[:, 1]) < 0.29)
    assert inside.sum() >= 12
    assert over[inside].min() >= 0.5 * thickness
    assert over[inside].max() <= 2.0 * thickness, "it should rest on it, not float"
    assert fleet.contacts > 0 and fleet.guard_events == 0


def test_without_collisions_the_sheet_falls_through_to_the_floor():
    fleet, flock, worst = fly(STACK.format(collisions=""), 2.0)
    assert worst > 0
    assert flock.x[1][:, 2].max() < 0.005  # on the floor, through the lower sheet
    assert fleet.contacts == 0 and fleet.last_contacts is None


def _sheet(rows: int, cols: int, spacing: float) -> np.ndarray:
    """(3, N) a flat grid at z = 0, point (r, c) at (c spacing, r spacing)."""
    r, c = np.meshgrid(np.arange(rows), np.arange(cols), indexing="ij")
    return np.stack([c.ravel() * spacing, r.ravel() * spacing, np.zeros(rows * cols)])


def test_a_kite_meets_its_own_far_part_but_not_its_neighbours():
    spec = KiteSpec(rows=3, cols=12, width_m=0.4, length_m=2.2, pinned="none")
    flock = Flock(spec, heads=[(0.0, 0.0, 1.0)], dtype=np.float64, sleep=False)
    x = _sheet(3, 12, 0.2)
    far, near = 1 * 12 + 10, 1 * 12 + 3  # (1, 10) and (1, 3)
    x[:, far] = (0.3, 0.25, 0.004)  # folded over the cell of columns 1 and 2, 4 mm above it
    x[:, near] = (0.3, 0.35, 0.004)  # a neighbour of that cell, as close to it (10 cm from the far one)
    flock._x[0] = x + np.array([[0.0], [0.0], [1.0]])
    flock._v[0] = 0.0
    flock._v[0, 2, far] = flock._v[0, 2, near] = -1.0  # falling onto it
    contacts = Contacts([Bodies.of_flock(flock)], 1.0 / FPS)
    assert contacts.select(1e-3) > 0
    contacts.resolve(1e-3)
    assert flock._v[0, 2, far] > -1.0 + 0.5, "the far part is stopped by the cell it falls onto"
    assert flock._v[0, 2, near] == -1.0, "a point two columns from the cell is its neighbourhood: no contact"


def _brute_candidates(b: Bodies, grow_p: np.ndarray, grow_t: np.ndarray, folded: np.ndarray):
    """What the broad phase must find in one set against itself, by testing every pair: each point
    inside another kite's triangle's box grown by both their strips' growths (grow_p, grow_t:
    (K, S)) (or its own kite's, if it folds, beyond its neighbourhood and its strips'), and each rim
    edge whose box so grown meets such a triangle and one of its edges; as sets of (kite, point or
    rim edge, kite, triangle or edge)."""
    from kite.collide import NEIGHBOURHOOD, edge_tables

    x, tris, grid = b.x, b.triangles, b.grid
    edges = edge_tables(tris, grid)
    n_strips = int(grid[:, 1].max())
    strip_p = np.minimum(grid[:, 1], n_strips - 1)
    strip_t = strip_p[tris].min(axis=1)
    strip_e = strip_p[edges.ends].min(axis=1)
    lo, hi = x[:, :, tris].min(axis=3), x[:, :, tris].max(axis=3)  # (K, 3, M)
    near = (np.abs(grid[:, None, 0] - grid[None, :, 0]) <= NEIGHBOURHOOD) & (
        np.abs(grid[:, None, 1] - grid[None, :, 1]) <= NEIGHBOURHOOD)  # fmt: skip
    points, rims = set(), set()
    for kp in range(len(x)):
        for a in range(len(x)):
            if a == kp and not folded[kp]:
                continue
            for i in range(x.shape[2]):
                p = x[kp, :, i, None]
                g = grow_p[kp, strip_p[i]] + grow_t[a, strip_t]  # (M,)
                inside = np.all((p >= lo[a] - g) & (p <= hi[a] + g), axis=0)
                for t in np.flatnonzero(inside):
                    if a == kp and (near[i, tris[t]].any() or abs(strip_p[i] - strip_t[t]) <= NEIGHBOURHOOD + 1):
                        continue
                    points.add((kp, i, a, t))
            for e in edges.boundary:
                j = edges.ends[e]
                for t in range(len(tris)):
                    g = grow_p[kp, strip_e[e]] + grow_t[a, strip_t[t]]
                    elo, ehi = x[kp][:, j].min(axis=1) - g, x[kp][:, j].max(axis=1) + g
                    if np.any(elo > hi[a, :, t]) or np.any(ehi < lo[a, :, t]):
                        continue
                    if a == kp and abs(strip_p[j].min() - strip_t[t]) <= NEIGHBOURHOOD + 1:
                        continue
                    for f in edges.of_triangle[t]:
                        q = edges.ends[f]
                        if a == kp and near[np.ix_(j, q)].any():
                            continue
                        if np.any(elo > x[a][:, q].max(axis=1)) or np.any(ehi < x[a][:, q].min(axis=1)):
                            continue
                        rims.add((kp, e, a, f))
    return points, rims


def test_the_broad_phase_finds_every_pair_that_a_test_of_every_pair_finds():
    from kite.collide import candidates, folds, speeds

    rng = np.random.default_rng(7)
    spec = KiteSpec(rows=4, cols=14, width_m=0.45, length_m=2.6, pinned="none")
    flock = Flock(spec, heads=[(0.0, 0.0, 1.0)] * 5, dtype=np.float64, sleep=False)
    base = _sheet(4, 14, 0.2)
    for k in range(5):  # five sheets crossing one another at angles and heights, crumpled by a few cm
        turn = 0.7 * k
        c, s = math.cos(turn), math.sin(turn)
        x = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.3 * (k % 2), 1.0]]) @ base
        flock._x[k] = x + rng.normal(0.0, 0.03, x.shape) + np.array([[0.2 * k], [0.1 * k], [1.0 + 0.02 * k]])
    cols = np.tile(np.arange(14), 4)  # the last one folded back over itself, 2 cm above: it may touch itself
    flock._x[4] = np.stack([0.2 * np.where(cols <= 6, cols, 13 - cols), np.repeat(np.arange(4) * 0.15, 14),
                            np.where(cols <= 6, 1.5, 1.52)])  # fmt: skip
    b = Bodies.of_flock(flock)
    folded = folds(b)
    assert folded[4] and not folded[:4].any()
    grow_p, grow_t = rng.uniform(0.0, 0.05, (5, 13)), rng.uniform(0.01, 0.06, (5, 13))  # each strip's
    cand, cand_e = candidates(b, b, True, grow_p, grow_t, edges=True)
    points, rims = _brute_candidates(b, grow_p, grow_t, folded)
    found = {tuple(r) for r in cand[:, :4].tolist()}
    found_e = {tuple(r) for r in cand_e[:, :4].tolist()}
    assert len(points) > 200 and len(rims) > 50 and any(r[0] == r[2] == 4 for r in points)
    assert found == points and len(found) == len(cand), "each pair once, and every one"
    assert found_e == rims and len(found_e) == len(cand_e)
    flock._v[:] = rng.normal(0.0, 1.0, flock._v.shape)  # and a strip's speed is its two columns' fastest point's
    speed = np.linalg.norm(flock._v - np.array([0.1, 0.0, 0.0])[:, None], axis=1).reshape(5, 4, 14).max(axis=1)
    assert speeds(b, (0.1, 0.0, 0.0)) == pytest.approx(np.maximum(speed[:, :-1], speed[:, 1:]))
    for kp, i, a, t, side in cand.tolist():  # and each keeps the side of the plane its point is on
        p0, p1, p2 = b.x[a][:, b.triangles[t]].T
        assert side == (1 if np.dot(b.x[kp][:, i] - p0, np.cross(p1 - p0, p2 - p0)) >= 0 else -1)


def _crossed_edges():
    """Two sheets of 2 x 3 points whose rims cross with no point over the other's face: the lower
    (kite 0) lies flat over x in [0, 0.1], y in [-0.07, 0.13]; the upper (kite 1) stands in the plane
    y = 0, its first column's rim 4 mm over the lower one's rims from x = -0.15 to 0.15 (its corners
    beside the lower sheet), falling at 1 m/s."""
    spec = KiteSpec(rows=2, cols=3, width_m=0.2, length_m=0.2, pinned="none")
    flock = Flock(spec, heads=[(0.0, 0.0, 1.0), (0.0, 0.0, 2.0)], dtype=np.float64, sleep=False)
    r, c = np.repeat([0, 1], 3), np.tile([0, 1, 2], 2)
    flock._x[0] = np.stack([0.1 * r, -0.07 + 0.1 * c, np.full(6, 1.0)])
    flock._x[1] = np.stack([-0.15 + 0.3 * r, np.zeros(6), 1.004 + 0.1 * c])
    flock._v[:] = 0.0
    flock._v[1, 2] = -1.0
    return flock


RIM = [0, 3]  # the upper sheet's first column: points (0, 0) and (1, 0)


def test_a_rim_falling_across_another_kites_rim_is_stopped_by_the_edges():
    flock = _crossed_edges()
    contacts = Contacts([Bodies.of_flock(flock)], 1.0 / FPS)
    assert contacts.select(1e-3) > 0
    assert contacts.resolve(1e-3) > 0
    # The rim's middle (over x = 0 and 0.1) no longer closes on the lower sheet's rims: it parts.
    upper = flock._v[1, 2, RIM].mean()
    lower = flock._v[0, 2].mean()
    assert upper - lower >= 0.0, f"still closing at {upper - lower:.3f} m/s"
    assert lower < 0.0, "the lower sheet is pushed down: both kites' masses take the contact"


def test_a_rim_that_went_through_another_kites_rim_is_sent_back():
    flock = _crossed_edges()
    flock._v[1, 2] = 0.0
    contacts = Contacts([Bodies.of_flock(flock)], 1.0 / FPS)
    contacts.select(1e-3)  # the side the rims are on: the upper one over
    flock._x[1, 2] -= 0.007  # now 3 mm under the lower sheet's rims: gone through them
    assert contacts.resolve(1e-3) > 0
    assert flock._v[1, 2, RIM].min() > 1.0, "sent back up, to the side it came from"


def test_a_point_pressed_deep_into_a_face_is_put_back_to_the_hold():
    spec = KiteSpec(rows=2, cols=3, width_m=0.2, length_m=0.2, pinned="none")
    flock = Flock(spec, heads=[(0.0, 0.0, 1.0), (0.0, 0.0, 2.0)], dtype=np.float64, sleep=False)
    base = _sheet(2, 3, 0.1) + np.array([[0.0], [-0.05], [1.0]])
    flock._x[0] = base
    flock._x[1] = base + np.array([[0.5], [0.0], [0.0]])  # beside it
    flock._x[1, :, 0] = (0.05, 0.0, 1.002)  # but one point 2 mm over its face: pressed in by the springs
    flock._v[:] = 0.0
    contacts = Contacts([Bodies.of_flock(flock)], 1.0 / FPS)
    assert contacts.select(1e-3) > 0
    contacts.resolve(1e-3)
    lower = flock._x[0, 2].max()
    assert flock._x[1, 2, 0] - flock._x[0, 2].min() >= HOLD * spec.thickness - 1e-9
    assert flock._x[0, 2].min() < 1.0 and lower <= 1.0, "the face gives way too, by its share of the masses"
    assert flock._v[1, 2, 0] > 0.0, "and the pair parts from there"


def test_the_measure_counts_a_close_point_and_a_crossing_and_not_a_far_one():
    spec = KiteSpec(rows=2, cols=3, width_m=0.2, length_m=0.2, pinned="none")
    flock = Flock(spec, heads=[(0.0, 0.0, 1.0), (0.0, 0.0, 2.0)], dtype=np.float64)
    base = _sheet(2, 3, 0.1) + np.array([[0.0], [-0.05], [1.0]])
    flock._x[0] = base
    flock._x[1] = base + np.array([[0.0], [0.0], [0.5]])  # far above
    before = flock._x.copy()
    assert count_penetrating([Bodies.of_flock(flock)], [before], cross_only=False) == 0
    flock._x[1, 2, 0] = 1.0 + 0.003  # 3 mm over the lower sheet: within half of 1 cm
    flock._x[1, 0, 0], flock._x[1, 1, 0] = 0.05, -0.02
    assert count_penetrating([Bodies.of_flock(flock)], [before], cross_only=False) == 1
    flock._x[1, 2, 0] = 1.0 + 0.02  # 2 cm over: not a penetration
    assert count_penetrating([Bodies.of_flock(flock)], [before], cross_only=False) == 0
    before = flock._x.copy()
    flock._x[1, 2, 0] = 1.0 - 0.02  # through the face since the frame before
    assert count_penetrating([Bodies.of_flock(flock)], [before], cross_only=False) == 1


def test_a_contact_wakes_a_sleeping_kite():
    spec = KiteSpec(rows=2, cols=3, width_m=0.2, length_m=0.2, pinned="none")
    flock = Flock(spec, heads=[(0.0, 0.0, 1.0), (0.0, 0.0, 2.0)], dtype=np.float64)
    base = _sheet(2, 3, 0.1) + np.array([[0.0], [-0.05], [1.0]])
    flock._x[0] = base
    flock._x[1] = base + np.array([[0.02], [0.02], [0.006]])
    flock._v[:] = 0.0
    flock._v[1, 2] = -0.5
    flock._asleep[0] = True
    contacts = Contacts([Bodies.of_flock(flock)], 1.0 / FPS)
    assert contacts.select(1e-3) > 0 and contacts.resolve(1e-3) > 0
    assert not flock.asleep[0]
    assert flock._v[0, 2].min() < 0.0  # pushed down by the one falling on it


def test_a_grab_in_a_frame_stepped_in_parts_ends_on_its_anchor():
    text = STACK.format(collisions="[collisions]\n").replace('pinned = "none"', 'pinned = "head_corners"')
    fleet = Fleet(parse_scene(text, "grab.toml"))
    flock = fleet.batches[0].flock
    for _ in range(3):
        fleet.sim_time += 1.0 / FPS
        fleet.step()
    flock.move_head(1, (0.04, 0.03, 0.4))
    fleet.sim_time += 1.0 / FPS
    fleet.step()
    pinned = flock.x[1][flock.topology.pinned]
    np.testing.assert_allclose(pinned, flock.anchors[1], atol=1e-6)


def test_a_turning_wind_turns_with_the_clock():
    text = STACK.format(collisions="").replace(
        "[[planes]]", "[wind]\nvelocity = [2.0, 0.0, 0.5]\nturn_period = 8.0\n\n[[planes]]"
    )
    fleet = Fleet(parse_scene(text, "turn.toml"))
    fleet.wave_epoch = 0.0
    fleet.sim_time = 2.0  # a quarter turn
    fleet.step()
    np.testing.assert_allclose(fleet.batches[0].flock.wind, (0.0, 2.0, 0.5), atol=1e-12)
    assert fleet.wind == (2.0, 0.0, 0.5)  # the wind as set (the wand's) is kept


@pytest.mark.parametrize(
    ("table", "key"),
    [
        ('[collisions]\nmode = "lockstep"', "collisions.mode"),
        ("[collisions]\nwithin = 1", "collisions.within"),
        ("[collisions]\nradius = 1.0", "collisions.radius"),
        ("[wind]\nvelocity = [1.0, 0.0, 0.0]\nturn_period = 0.5", "wind.turn_period"),
        ('[wind]\nvelocity = [1.0, 0.0, 0.0]\nturn_period = "fast"', "wind.turn_period"),
        ("[kite]\nthickness = 0.0", "kite.thickness"),
        ("[kite]\nthickness = 2.0", "kite.thickness"),
    ],
)
def test_a_bad_collisions_table_turn_or_thickness_is_one_error_naming_it(table, key):
    text = f'{table}\n\n[[kites]]\nname = "a"\nhead = [0.0, 0.0, 2.0]\n'
    with pytest.raises(SceneError) as e:
        parse_scene(text, "bad.toml")
    assert e.value.key == key, str(e.value)
    assert str(e.value).startswith(f"bad.toml: {key}")


def test_the_collisions_table_and_the_thickness_are_read():
    text = (
        '[collisions]\nmode = "off"\nwithin = false\n\n[kite]\nthickness = 0.02\n\n'
        '[[kites]]\nname = "a"\nhead = [0, 0, 2]\n'
    )
    scene = parse_scene(text)
    assert scene.collisions.mode == "off" and scene.collisions.within is False
    assert scene.kites[0].spec.thickness == 0.02
    assert parse_scene('[[kites]]\nname = "a"\nhead = [0, 0, 2]\n').collisions is None
    with pytest.raises(SpecError):
        KiteSpec(thickness=math.nan)
