"""Merged meshes: the gather indices give each colour mesh exactly its kites' triangles."""

import numpy as np

from viewer.grab import nearest_kite
from viewer.kites import KiteLook, build_layout, look


def random_kites(rng, n):
    kites = []
    for k in range(n):
        rows, cols = int(rng.integers(2, 5)), int(rng.integers(3, 8))
        look_k = look(f"k{k}", rows, cols, ["matisse-bands", "matisse-confetti", "matisse-leaves"][k % 3])
        kites.append(look_k)
    return kites


def test_each_colour_mesh_draws_exactly_the_triangles_of_that_colour():
    rng = np.random.default_rng(3)
    kites = random_kites(rng, 7)
    layout = build_layout(kites)
    positions = rng.normal(size=(layout.n_points, 3)).astype(np.float32)
    expected = {}
    for k, kite in enumerate(kites):
        corners = positions[layout.offsets[k] + kite.triangles]  # (T, 3, 3)
        for tri, colour in zip(corners, kite.colours, strict=True):
            expected.setdefault(tuple(int(c) for c in colour), []).append(tri)
    assert len(layout.colours) == len(expected)
    for c, colour in enumerate(layout.colours):
        vertices = np.take(positions, layout.gather[c], axis=0)
        drawn = vertices[layout.faces[c]]
        want = np.array(expected[tuple(int(x) for x in colour)])
        assert np.array_equal(drawn, want)
        assert len(np.unique(layout.gather[c])) == len(layout.gather[c])  # each point once per mesh


def test_a_mesh_holds_only_the_points_its_triangles_use():
    tris = np.array([[0, 1, 2], [1, 3, 2]])
    a = KiteLook("a", 5, tris, np.array([[255, 0, 0], [0, 0, 255]], np.uint8))
    layout = build_layout([a, a])
    assert layout.offsets.tolist() == [0, 5, 10]
    blue = [tuple(c) for c in layout.colours.tolist()].index((0, 0, 255))
    red = 1 - blue
    assert layout.gather[red].tolist() == [0, 1, 2, 5, 6, 7]
    assert layout.gather[blue].tolist() == [1, 2, 3, 6, 7, 8]
    assert layout.owner[red].tolist() == [0, 0, 0, 1, 1, 1]


def test_no_kites_no_meshes():
    layout = build_layout([])
    assert layout.n_points == 0 and len(layout.colours) == 0


def test_a_click_ray_picks_the_kite_it_passes_nearest():
    positions = np.array([[0, 0, 0], [0, 1, 0], [5, 0, 0], [5, 1, 0], [9, 9, 9]], np.float32)
    offsets = np.array([0, 2, 4, 5])
    assert nearest_kite(positions, offsets, origin=(5, 0.5, 10), direction=(0, 0, -1)) == 1
    assert nearest_kite(positions, offsets, origin=(0, 0.5, 10), direction=(0, 0, -2)) == 0
    assert nearest_kite(positions, offsets, origin=(9, 9, 20), direction=(0, 0, -1)) == 2
    assert nearest_kite(np.zeros((0, 3)), np.array([0]), origin=(0, 0, 0), direction=(1, 0, 0)) is None


def test_a_click_far_from_every_kite_picks_none():
    positions = np.array([[0, 0, 0], [0, 1, 0], [5, 0, 0]], np.float32)
    offsets = np.array([0, 2, 3])
    assert nearest_kite(positions, offsets, origin=(5, 0.2, 10), direction=(0, 0, -1), within=0.25) == 1
    assert nearest_kite(positions, offsets, origin=(2.5, 0.5, 10), direction=(0, 0, -1), within=0.25) is None
