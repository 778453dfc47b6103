"""The wand's two rings aim its arrow, the wind's direction, both ways round; only those two rings are drawn."""

import numpy as np
import pytest
import viser
import viser.transforms as tf

from fabric import free_port
from viewer.scene import cube_edges, inside
from viewer.wand import SCALE, Wand, aim, aimed, heading_of


@pytest.mark.parametrize("d", [(1, 0, 0), (0, 1, 0), (0, 0, -1), (-1, 0, 0), (1, 2, 3), (-3, 0.1, 0.5), (0, -2, 1)])
def test_direction_round_trips_through_the_two_rings(d):
    d = np.array(d, float)
    heading, tilt = aim(d)
    assert np.linalg.norm(heading) == pytest.approx(1.0) and np.linalg.norm(tilt) == pytest.approx(1.0)
    assert np.allclose(aimed(heading, tilt), d / np.linalg.norm(d))
    # The heading ring stays level (a turn about z only), the tilt ring upright (about y only).
    assert np.allclose(tf.SO3(np.asarray(heading)).as_matrix()[:, 2], [0, 0, 1])
    assert np.allclose(tf.SO3(np.asarray(tilt)).as_matrix()[:, 1], [0, 1, 0])


def test_a_vertical_wind_keeps_the_heading_shown():
    heading, tilt = aim((0, 0, 2), heading=0.7)
    assert heading_of(heading) == pytest.approx(0.7)
    assert np.allclose(aimed(heading, tilt), [0, 0, 1])


def test_the_wand_draws_only_the_rings_that_turn_the_wind_and_follows_a_stored_one():
    server = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    try:
        sent = []
        wand = Wand(server, lambda v, origin: sent.append(v), lambda client: "c")
        for gizmo in (wand.gizmo, wand.tilt):
            assert gizmo.disable_axes and gizmo.disable_sliders and not gizmo.depth_test
            assert gizmo.scale == SCALE
        # drei draws the ring of each pair of active axes: (x, y) and (x, z), never (y, z), the turn about the arrow.
        assert tuple(wand.gizmo.active_axes) == (True, True, False)
        assert tuple(wand.tilt.active_axes) == (True, False, True)
        wand.follow((0.0, -3.0, 4.0))
        assert np.allclose(wand.direction(), [0.0, -0.6, 0.8])
        assert wand.slider.value == pytest.approx(5.0) and sent == []
    finally:
        server.stop()


def test_the_cave_is_a_10_ft_cube_on_the_floor():
    edges = cube_edges()
    assert edges.shape == (12, 2, 3)
    lengths = np.linalg.norm(edges[:, 1] - edges[:, 0], axis=1)
    assert np.allclose(lengths, 3.048)
    assert inside(np.array([[0, 0, 1.5], [0, 0, -0.1], [1.6, 0, 1]])).tolist() == [True, False, False]
