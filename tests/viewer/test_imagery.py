"""Imagery: the patterns, sampling at triangle centroids, snapping to the shared palette."""

import numpy as np
import pytest

from kite.spec import KiteSpec
from kite.topology import build_topology
from viewer import imagery


def test_there_are_at_least_four_named_patterns_and_they_are_deterministic():
    names = imagery.names()
    for name in ("matisse-bands", "matisse-confetti", "matisse-waves", "matisse-leaves"):
        assert name in names
    assert np.array_equal(imagery.pattern("matisse-waves"), imagery.pattern("matisse-waves"))
    assert imagery.pattern("matisse-bands").shape == (*imagery.SIZE, 3)


def test_every_pattern_is_drawn_in_its_own_colours_from_the_palette():
    palette = {imagery.rgb(c) for c in imagery.PALETTE}
    for name, colours in imagery.PALETTES.items():
        used = {tuple(int(x) for x in c) for c in np.unique(imagery.pattern(name).reshape(-1, 3), axis=0)}
        assert used <= {imagery.rgb(c) for c in colours} <= palette, name
        assert len(used) >= 3, name


def test_the_shipped_pngs_are_the_generated_patterns():
    for name in imagery.PALETTES:
        shipped, generated = imagery.image(name), imagery.pattern(name)
        assert np.array_equal(shipped, generated), f"{name}: regenerate with python -m viewer.imagery"


def test_a_triangle_takes_the_colour_at_its_uv_centroid():
    img = np.zeros((10, 20, 3), np.uint8)
    img[:, 10:] = (255, 255, 255)  # the tail half (u > 0.5) is white
    uv = np.array([[0.0, 0.0], [0.1, 0.0], [0.0, 1.0], [0.9, 0.0], [1.0, 0.0], [1.0, 1.0]], np.float32)
    triangles = np.array([[0, 1, 2], [3, 4, 5]])
    assert imagery.sample(img, uv, triangles).tolist() == [[0, 0, 0], [255, 255, 255]]


def test_any_colour_snaps_to_the_nearest_palette_colour():
    near_red = np.array([[200, 70, 50], [5, 5, 5]], np.uint8)
    assert imagery.quantize(near_red).tolist() == [list(imagery.rgb("#d9412b")), list(imagery.rgb("#111111"))]


def test_a_kite_of_each_imagery_uses_several_colours_of_the_palette():
    topo = build_topology(KiteSpec())
    palette = {imagery.rgb(c) for c in imagery.PALETTE}
    for name in imagery.PALETTES:
        colours = imagery.triangle_colours(name, topo.uv, topo.triangles)
        assert colours.shape == (len(topo.triangles), 3)
        used = {tuple(int(x) for x in c) for c in colours}
        assert used <= palette and len(used) >= 3, name


def test_an_unknown_name_shows_the_default():
    assert np.array_equal(imagery.image("no-such-imagery"), imagery.image(imagery.DEFAULT))
    with pytest.raises(KeyError):
        imagery.pattern("no-such-imagery")
