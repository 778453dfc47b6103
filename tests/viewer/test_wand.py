"""The wand's orientation is the wind's direction: +x of the gizmo, both ways round."""

import numpy as np
import pytest

from viewer.scene import cube_edges, inside
from viewer.wand import direction_wxyz, wxyz_direction


@pytest.mark.parametrize("d", [(1, 0, 0), (0, 1, 0), (0, 0, -1), (-1, 0, 0), (1, 2, 3), (-3, 0.1, 0.5)])
def test_direction_round_trips_through_the_gizmo_orientation(d):
    d = np.array(d, float)
    q = direction_wxyz(d)
    assert np.linalg.norm(q) == pytest.approx(1.0)
    assert np.allclose(wxyz_direction(q), d / np.linalg.norm(d))


def test_the_cave_is_a_10_ft_cube_on_the_floor():
    edges = cube_edges()
    assert edges.shape == (12, 2, 3)
    lengths = np.linalg.norm(edges[:, 1] - edges[:, 0], axis=1)
    assert np.allclose(lengths, 3.048)
    assert inside(np.array([[0, 0, 1.5], [0, 0, -0.1], [1.6, 0, 1]])).tolist() == [True, False, False]
