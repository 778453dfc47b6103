"""The kite's fixed topology (springs, triangles, UVs, pins, masses) and the spec's validation."""

from __future__ import annotations

import math

import numpy as np
import pytest

from kite.spec import KiteSpec, SpecError
from kite.topology import BEND, SHEAR, STRUCTURAL, build_topology


def expected_counts(rows: int, cols: int) -> dict[str, int]:
    """Spring and triangle counts of a rows x cols grid, by counting the neighbour pairs of each offset."""
    return {
        "structural": rows * (cols - 1) + (rows - 1) * cols,  # (0, 1) and (1, 0)
        "shear": 2 * (rows - 1) * (cols - 1),  # (1, 1) and (1, -1)
        "bend": rows * (cols - 2) + (rows - 2) * cols,  # (0, 2) and (2, 0)
        "triangles": 2 * (rows - 1) * (cols - 1),  # two per grid cell
    }


def offsets(topo) -> np.ndarray:
    """(S, 2) grid offsets (dr, dc) from each spring's first point to its second."""
    i, j = topo.springs[:, 0], topo.springs[:, 1]
    return np.stack([j // topo.cols - i // topo.cols, j % topo.cols - i % topo.cols], axis=1)


# -- the default 5 x 50 kite -------------------------------------------------------------


def test_default_kite_has_445_structural_392_shear_390_bend_springs_and_392_triangles():
    topo = build_topology(KiteSpec())
    assert topo.n_points == 250
    assert topo.rest_positions.shape == (250, 3)
    assert topo.count(STRUCTURAL) == 445
    assert topo.count(SHEAR) == 392
    assert topo.count(BEND) == 390
    assert len(topo.springs) == 445 + 392 + 390
    assert topo.triangles.shape == (392, 3)


def test_default_kite_is_pinned_at_its_two_head_corners():
    topo = build_topology(KiteSpec())
    assert sorted(topo.pinned.tolist()) == [0, 200]  # (0, 0) and (4, 0)
    assert np.all(topo.rest_positions[topo.pinned, 0] == 0.0)  # on the head edge
    assert np.all(topo.inv_mass[topo.pinned] == 0.0)
    free = np.setdiff1d(np.arange(250), topo.pinned)
    np.testing.assert_allclose(topo.inv_mass[free], 1.0 / topo.mass[free])


def test_default_kite_weighs_its_area_times_areal_density_spread_evenly():
    spec = KiteSpec()
    topo = build_topology(spec)
    total = 0.045 * 0.61 * 9.14  # kg
    np.testing.assert_allclose(topo.mass, total / 250, rtol=1e-12)
    assert spec.total_mass == pytest.approx(total, rel=1e-12)


def test_point_index_is_row_times_cols_plus_col_with_the_head_centre_at_the_origin():
    spec = KiteSpec()
    topo = build_topology(spec)
    dx, dy = 9.14 / 49, 0.61 / 4
    for r, c in [(0, 0), (4, 0), (2, 17), (4, 49), (0, 49)]:
        np.testing.assert_allclose(topo.rest_positions[r * 50 + c], [c * dx, r * dy - 0.305, 0.0], atol=1e-12)
    head = topo.rest_positions[np.arange(5) * 50]
    np.testing.assert_allclose(head.mean(axis=0), 0.0, atol=1e-12)


def test_each_spring_family_has_its_grid_spacing_as_rest_length():
    topo = build_topology(KiteSpec())
    along, across = 9.14 / 49, 0.61 / 4
    expected = {
        (STRUCTURAL, (0, 1)): along,
        (STRUCTURAL, (1, 0)): across,
        (SHEAR, (1, 1)): math.hypot(along, across),
        (SHEAR, (1, -1)): math.hypot(along, across),
        (BEND, (0, 2)): 2 * along,
        (BEND, (2, 0)): 2 * across,
    }
    off = offsets(topo)
    seen = np.zeros(len(off), bool)
    for (kind, (dr, dc)), length in expected.items():
        mask = (topo.spring_kind == kind) & (off[:, 0] == dr) & (off[:, 1] == dc)
        assert mask.any(), (kind, dr, dc)
        np.testing.assert_allclose(topo.rest_length[mask], length, rtol=1e-12)
        seen |= mask
    assert seen.all(), "a spring joins points that are not structural, shear or bend neighbours"


def test_each_spring_family_gets_its_own_stiffness():
    topo = build_topology(KiteSpec(k_structural=1000.0, k_shear=300.0, k_bend=50.0))
    for kind, k in ((STRUCTURAL, 1000.0), (SHEAR, 300.0), (BEND, 50.0)):
        assert np.all(topo.stiffness[topo.spring_kind == kind] == k)


def test_no_spring_is_listed_twice_or_joins_a_point_to_itself():
    topo = build_topology(KiteSpec())
    i, j = topo.springs[:, 0], topo.springs[:, 1]
    assert np.all(i != j)
    pairs = {(min(a, b), max(a, b)) for a, b in zip(i.tolist(), j.tolist(), strict=True)}
    assert len(pairs) == len(topo.springs)
    assert topo.springs.min() >= 0 and topo.springs.max() < topo.n_points


def test_uvs_lie_in_the_unit_square_with_u_running_from_head_to_tail():
    topo = build_topology(KiteSpec())
    uv = topo.uv.reshape(5, 50, 2)
    assert np.all((topo.uv >= 0) & (topo.uv <= 1))
    np.testing.assert_array_equal(uv[:, 0, 0], 0.0)  # head
    np.testing.assert_array_equal(uv[:, -1, 0], 1.0)  # tail
    np.testing.assert_array_equal(uv[0, :, 1], 0.0)
    np.testing.assert_array_equal(uv[-1, :, 1], 1.0)
    assert np.all(np.diff(uv[:, :, 0], axis=1) > 0) and np.all(np.diff(uv[:, :, 1], axis=0) > 0)


def test_triangles_wind_counter_clockwise_seen_from_plus_z_and_tile_the_kite():
    topo = build_topology(KiteSpec())
    p = topo.rest_positions[topo.triangles]  # (T, 3 corners, 3)
    normal = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    assert np.all(normal[:, 2] > 0)
    np.testing.assert_array_equal(normal[:, :2], 0.0)
    # Equal halves of each cell, together the whole sheet: no gap, no overlap.
    np.testing.assert_allclose(normal[:, 2] / 2, 9.14 / 49 * 0.61 / 4 / 2, rtol=1e-12)
    assert normal[:, 2].sum() / 2 == pytest.approx(9.14 * 0.61, rel=1e-12)
    assert len({tuple(sorted(t)) for t in topo.triangles.tolist()}) == len(topo.triangles)


def test_topology_arrays_are_read_only_and_built_once_per_spec():
    spec = KiteSpec()
    topo = build_topology(spec)
    assert build_topology(KiteSpec()) is topo
    with pytest.raises(ValueError):
        topo.rest_length[0] = 1.0


# -- other grids ---------------------------------------------------------------------


@pytest.mark.parametrize("rows, cols", [(2, 3), (3, 4), (7, 5), (10, 3), (2, 100)])
def test_spring_and_triangle_counts_follow_the_grid_formulas(rows, cols):
    topo = build_topology(KiteSpec(rows=rows, cols=cols))
    want = expected_counts(rows, cols)
    assert topo.count(STRUCTURAL) == want["structural"]
    assert topo.count(SHEAR) == want["shear"]
    assert topo.count(BEND) == want["bend"]
    assert len(topo.triangles) == want["triangles"]
    assert topo.uv.shape == (rows * cols, 2)
    assert sorted(topo.pinned.tolist()) == [0, (rows - 1) * cols]


def test_head_edge_layout_pins_every_point_of_column_zero_and_none_pins_nothing():
    assert sorted(build_topology(KiteSpec(pinned="head_edge")).pinned.tolist()) == [0, 50, 100, 150, 200]
    topo = build_topology(KiteSpec(pinned="none"))
    assert len(topo.pinned) == 0 and np.all(topo.inv_mass > 0)


def test_a_listed_pin_layout_pins_exactly_those_points():
    topo = build_topology(KiteSpec(rows=3, cols=4, pinned=[(1, 2), (2, 0)]))
    assert topo.pinned.tolist() == [1 * 4 + 2, 2 * 4 + 0]


# -- spec validation -----------------------------------------------------------------


@pytest.mark.parametrize(
    "changes, field",
    [
        ({"rows": 1}, "rows"),
        ({"cols": 2}, "cols"),
        ({"rows": 2.5}, "rows"),
        ({"rows": True}, "rows"),
        ({"k_structural": -1000.0}, "k_structural"),
        ({"k_shear": -1.0}, "k_shear"),
        ({"k_bend": 0.0}, "k_bend"),
        ({"k_bend": float("nan")}, "k_bend"),
        ({"drag": -0.1}, "drag"),
        ({"gravity": -9.81}, "gravity"),
        ({"point_mass": 0.0}, "point_mass"),
        ({"blowup_stretch": 1.0}, "blowup_stretch"),
        ({"pinned": [(5, 0)]}, "pinned"),
        ({"pinned": [(0, 50)]}, "pinned"),
        ({"pinned": [(-1, 0)]}, "pinned"),
        ({"pinned": [(0, 0), (0, 0)]}, "pinned"),
        ({"pinned": "tail_corners"}, "pinned"),
    ],
)
def test_out_of_range_spec_fields_raise_spec_error_naming_the_field(changes, field):
    with pytest.raises(SpecError) as caught:
        KiteSpec(**changes)
    assert caught.value.field == field
    assert str(caught.value).startswith(f"{field}: ")


@pytest.mark.parametrize("heading", [0.0, 0.7, -2.5])
def test_the_rest_pose_and_the_pins_sit_where_docs_wire_md_puts_them(heading):
    """docs/wire.md, "Where the points sit": point (r, c) at head + R(heading) (c dx, r dy - width / 2, 0)."""
    from kite.flock import Flock

    spec = KiteSpec(rows=3, cols=7)
    head = np.array([1.0, -2.0, 2.5])
    flock = Flock(spec, heads=[head], headings=[heading], dt=1e-3, dtype=np.float64)
    r, c = np.divmod(np.arange(spec.n_points), spec.cols)
    x = c * spec.length_m / (spec.cols - 1)
    y = r * spec.width_m / (spec.rows - 1) - spec.width_m / 2
    h = heading
    documented = head + np.stack([x * math.cos(h) - y * math.sin(h), x * math.sin(h) + y * math.cos(h), 0 * x], 1)
    np.testing.assert_allclose(flock.x[0], documented, atol=1e-12)
    corners = documented[[0, (spec.rows - 1) * spec.cols]]
    half = spec.width_m / 2
    sideways = half * np.array([math.sin(h), -math.cos(h), 0.0])
    np.testing.assert_allclose(corners, [head + sideways, head - sideways], atol=1e-12)
    np.testing.assert_allclose(corners.mean(axis=0), head, atol=1e-12)  # the head: the middle of the pinned corners
    assert build_topology(spec).pinned.tolist() == [0, (spec.rows - 1) * spec.cols]  # "head_corners"
    np.testing.assert_allclose(flock.anchors[0], corners, atol=1e-12)
