"""The world the entries say the kites fly in, on a real viser server: the distinct planes as polygons
where they cross the area drawn, the water as a grid whose heights are ``Water.height`` at the time
of each update (drawn WATER_SINK under it), and nothing at all when no entry says."""

from __future__ import annotations

import math

import numpy as np
import pytest
import viser

from kite import codec
from kite.planes import Plane, floor
from kite.water import water, wave
from viewer import world
from viewer.world import Area, World

SEA = water(level=0.3, current=(0.2, 0.0, 0.0),
            waves=(wave(0.08, 4.0, (1.0, 0.0)), wave(0.03, 1.5, (0.6, 0.8), phase=0.7)))  # fmt: skip
STILL = water(level=-0.5)
WALL = Plane.through((1.524, 0.0, 0.0), (-1.0, 0.0, 0.0))
NOW = 1.75e9  # s: a Unix time, as the waves' clock reads
FLOOR = (floor(),)


def entry(name="k1", head=(0.0, 0.0, 2.5), planes=FLOOR, sea=SEA, length=9.14) -> codec.SceneEntry:
    return codec.SceneEntry(name, "w1", "", "", head, 0.0, {"rows": 5, "cols": 50, "length_m": length}, planes, sea)


@pytest.fixture
def server():
    s = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    yield s
    s.stop()


def test_the_distinct_planes_and_waters_of_the_kites_are_drawn_once():
    other_floor = Plane((0.0, 0.0, 1.0), 0.0, friction=0.9)  # the same floor, another friction
    seen = world.sight([entry("a"), entry("b", planes=(other_floor, WALL)), entry("c", sea=STILL)])
    assert seen.planes == (floor(), WALL)
    assert seen.waters == (SEA, STILL)


def test_entries_that_say_nothing_draw_nothing(server):
    older = entry(planes=None, sea=None)
    assert world.sight([older]).planes == () and world.sight([older]).waters == ()
    drawn = World(server)
    drawn.show([older], NOW)
    drawn.show([], NOW)
    assert drawn.planes == [] and drawn.waters == []
    assert not drawn.draw(NOW + 1.0)


def test_the_area_holds_every_kite_and_its_tail_in_steps():
    assert world.sight([entry()]).area == Area(15.0, -0.7, 3.5)  # 9.14 m + 1 m: up to 15; the water's 0.3 - 1
    assert world.sight([entry(head=(1.0, 1.0, 2.5), length=2.0, sea=None)]).area.half == world.AREA_MIN
    far = world.sight([entry(head=(-31.0, 4.0, 6.0), sea=None)]).area
    assert far.half == 45.0 and far.top == 7.0 and far.bottom == 0.0


def test_the_floor_is_the_square_and_a_wall_a_rectangle_from_the_floor_up():
    box = Area(10.0, 0.0, 4.0)
    square = world.plane_polygon(floor(), box)
    assert len(square) == 4 and np.allclose(square[:, 2], 0.0)
    assert np.allclose(np.sort(np.abs(square[:, :2]), axis=0), 10.0)
    wall = world.plane_polygon(WALL, box)
    assert len(wall) == 4 and np.allclose(wall[:, 0], 1.524)
    assert np.allclose(sorted({*wall[:, 1].round(9)}), [-10.0, 10.0])
    assert np.allclose(sorted({*wall[:, 2].round(9)}), [0.0, 4.0])
    slope = Plane.through((0.0, 0.0, 1.0), (0.0, 1.0, 1.0))  # a ramp: z = 1 - y
    ramp = world.plane_polygon(slope, box)
    assert len(ramp) >= 4 and np.allclose(ramp @ slope.normal, slope.offset)
    assert np.all(ramp[:, 2] >= -1e-9) and np.all(ramp[:, 2] <= 4 + 1e-9)
    assert len(world.plane_polygon(Plane.through((50.0, 0.0, 0.0), (1.0, 0.0, 0.0)), box)) == 0  # out of the box


def test_a_plane_is_drawn_a_little_into_its_solid_side(server):
    drawn = World(server)
    drawn.show([entry(planes=(floor(), WALL), sea=None)], NOW)
    assert len(drawn.planes) == 2
    floor_corners = drawn.planes[0].vertices + drawn.planes[0].position
    assert np.allclose(floor_corners[:, 2], -world.SINK) and len(drawn.planes[0].faces) == 2
    assert np.allclose(drawn.planes[0].position, (0.0, 0.0, -world.SINK))  # its origin where it lies
    assert drawn.planes[0].opacity == world.PLANE_OPACITY
    wall_corners = drawn.planes[1].vertices + drawn.planes[1].position
    assert np.allclose(wall_corners[:, 0], 1.524 + world.SINK)  # the wall faces -x: its solid side is +x


def test_the_grid_resolves_the_shortest_wave_within_its_vertex_budget():
    side = world.grid_side(SEA, 10.0)
    assert (20.0 / (side - 1)) <= 1.5 / world.PER_WAVELENGTH  # 1.5 m: the shortest wave
    assert world.grid_side(STILL, 10.0) == 2  # no waves: one quad
    ripples = water(waves=(wave(0.01, 0.2, (1.0, 0.0)),))
    assert world.grid_side(ripples, 10.0) == world.MAX_SIDE
    xy, faces = world.grid(3, 1.0)
    assert len(xy) == 9 and len(faces) == 8 and faces.max() == 8
    a, b, c = xy[faces[:, 0]], xy[faces[:, 1]], xy[faces[:, 2]]
    turn = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    assert np.all(turn > 0)  # counter-clockwise seen from above


@pytest.mark.parametrize("t", [0.0, NOW, NOW + 0.0337, 2.1e9 + 0.5])
def test_the_water_mesh_heights_are_water_height_at_the_time_of_the_update(server, t):
    drawn = World(server)
    drawn.show([entry()], NOW - 10.0)
    (mesh,) = drawn.waters
    assert drawn.draw(t)
    assert mesh.time == t
    vertices = mesh.handle.vertices
    assert vertices.shape == (mesh.side**2, 3) and vertices.dtype == np.float32
    assert mesh.handle.position == pytest.approx((0.0, 0.0, SEA.level - world.WATER_SINK))  # the still level, sunk
    drawn_at = vertices + np.asarray(mesh.handle.position, np.float32) + [0.0, 0.0, world.WATER_SINK]
    assert np.allclose(drawn_at[:, :2], mesh.xy, atol=1e-6)
    expected = SEA.height(mesh.xy[:, 0], mesh.xy[:, 1], t)
    # m: w t's rounding in float64 at Unix times (1e-6 rad: 1e-7 m here) and float32's of a swell within 0.11 m
    assert np.abs(mesh.heights(t) - expected).max() < 1e-6
    assert np.abs(drawn_at[:, 2] - expected).max() < 2e-6
    assert np.ptp(drawn_at[:, 2]) > 0.1  # the waves are there (amplitudes 0.08 and 0.03 m)


def test_the_waves_move_at_the_rate_asked_and_a_still_sea_costs_nothing_per_frame(server):
    drawn = World(server, hz=30.0)
    drawn.show([entry()], NOW)
    first = drawn.waters[0].handle.vertices.copy()
    ticks = [NOW + k / 60.0 for k in range(1, 61)]  # a second of the render loop
    assert sum(drawn.draw(t) for t in ticks) == 30
    assert not np.array_equal(drawn.waters[0].handle.vertices, first)
    calm = World(server)
    calm.show([entry(sea=STILL)], NOW)
    (mesh,) = calm.waters
    assert mesh.side == 2 and np.allclose(mesh.handle.vertices[:, 2] + mesh.handle.position[2], -0.5 - world.WATER_SINK)
    assert sum(calm.draw(t) for t in ticks) == 0


def test_a_changed_world_replaces_the_meshes_and_the_same_one_keeps_them(server):
    drawn = World(server)
    assert drawn.show([entry()], NOW)
    handles = (drawn.planes[0], drawn.waters[0].handle)
    assert not drawn.show([entry(), entry("k2", head=(0.5, 0.0, 2.5))], NOW)  # same world, same area
    assert (drawn.planes[0], drawn.waters[0].handle) == handles
    assert drawn.show([entry(sea=STILL)], NOW)
    assert drawn.waters[0].sea == STILL and drawn.waters[0].handle is not handles[1]
    assert math.isclose(drawn.sight.area.half, 15.0)


def test_the_water_ends_at_the_walls(server):
    drawn = World(server)
    drawn.show([entry(planes=(floor(), WALL))], NOW)
    (mesh,) = drawn.waters
    x = mesh.xy[:, 0]
    assert x.max() == pytest.approx(1.524) and x.min() == pytest.approx(-15.0)  # the floor holds nothing back
    assert np.isclose(x, 1.524).sum() > mesh.side  # the cells across the wall end on it
    assert drawn.draw(NOW + 1.0)
    drawn_at = mesh.handle.vertices[:, 2] + mesh.handle.position[2] + world.WATER_SINK
    assert np.abs(drawn_at - SEA.height(mesh.xy[:, 0], mesh.xy[:, 1], NOW + 1.0)).max() < 2e-6
