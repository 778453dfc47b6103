"""sim.view: which kites the displays' cameras see, in viser's camera conventions."""

from __future__ import annotations

import numpy as np
import pytest
import viser.transforms as tf

from kite import codec
from sim.view import (
    DEFAULT_ASPECT,
    FOV_SLACK,
    MARGIN,
    MAX_CAMERAS,
    Views,
    bounding_spheres,
    frustum_planes,
    look_at_wxyz,
    sweep,
)
from tests.browser import screen


def look_at(position, target, fov: float = 1.0, aspect: float | None = 16 / 9) -> codec.Camera:
    wxyz = look_at_wxyz(position, target)
    return codec.decode_camera(codec.encode_camera(position, wxyz, fov, target, aspect=aspect))


@pytest.mark.parametrize("seed", range(20))
def test_look_at_poses_a_camera_as_viser_does(seed):
    """viser's CameraHandle: z towards the target, y = -(up's part across z), x = y cross z, then SO3.from_matrix."""
    position, target = np.random.default_rng(seed).normal(size=(2, 3)) * 10
    up = np.array([0.0, 0.0, 1.0])
    z = (target - position) / np.linalg.norm(target - position)
    y = -(up - (up @ z) * z)
    y /= np.linalg.norm(y)
    expected = tf.SO3.from_matrix(np.stack([np.cross(y, z), y, z], axis=1)).wxyz
    got = np.array(look_at_wxyz(position, target))
    assert np.allclose(got, expected, atol=1e-9) or np.allclose(got, -expected, atol=1e-9)
    assert np.allclose(tf.SO3(got).as_matrix()[:, 2], z)  # it looks at the target


def seen(views: Views, points, radius: float = 0.0) -> list[bool]:
    points = np.atleast_2d(np.asarray(points, float))
    return views.visible(points, np.full(len(points), radius)).tolist()


def live(*cameras: codec.Camera) -> Views:
    views = Views()
    for i, camera in enumerate(cameras):
        views.camera(f"c{i}", camera)
        views.display(f"c{i}", alive=True)
    return views


def test_without_a_live_camera_every_kite_is_seen():
    views = Views()
    assert not views.any
    assert seen(views, [[0, 0, 0], [1e3, 0, 0]]) == [True, True]
    views.camera("c0", look_at((0, 0, 0), (1, 0, 0)))  # a pose whose token never showed: it does not count
    assert seen(views, [[-50, 0, 0]]) == [True]


def test_a_camera_sees_what_is_in_front_of_it_not_behind_or_beside():
    views = live(look_at((0, 0, 2), (10, 0, 2), fov=1.0))
    assert seen(views, [[10, 0, 2], [100, 3, 10], [-10, 0, 2], [5, 50, 2], [5, 0, -40]]) == [
        True,
        True,
        False,
        False,
        False,
    ]


def test_a_kite_whose_sphere_reaches_into_the_view_is_seen():
    views = live(look_at((0, 0, 0), (10, 0, 0), fov=0.5, aspect=1.0))
    # At x = 10 the view's half-width is 10 * tan(0.275) = 2.8 m: a centre 6 m off needs a 3.3 m sphere.
    assert seen(views, [[10, 6, 0]], radius=2.0) == [False]
    assert seen(views, [[10, 6, 0]], radius=3.5 - MARGIN) == [True]
    assert seen(views, [[-1, 0, 0]], radius=1.0 - MARGIN + 0.05) == [True]  # just behind the eye, reaching past it


@pytest.mark.parametrize("seed", range(5))
def test_the_view_agrees_with_where_the_browser_draws_points(seed):
    """Against tests/browser/screen.project, the projection that aims the real mouse in the browser tests:
    far points (where the margin is a sliver) drawn inside the canvas are seen, points drawn well
    outside it (past the slack in the fields of view) are not."""
    rng = np.random.default_rng(seed)
    size = (1280, 720)
    position = rng.uniform(-20, 20, 3)
    camera = look_at(position, position + rng.normal(size=3), fov=rng.uniform(0.4, 1.4), aspect=size[0] / size[1])
    points = position + rng.normal(size=(4000, 3)) * 300
    pixels, depth = screen.project(points, camera, size)
    centred = (pixels - np.array(size) / 2) / (np.array(size) / 2)  # -1 .. 1 across the canvas
    reach = np.abs(centred).max(axis=1)
    inside = (depth > 0) & (reach < 1.0)
    outside = (depth < 0) | (reach > 1.6)  # tan(1.1 * a) / tan(a) < 1.6 for these fields of view
    got = live(camera).visible(points, np.zeros(len(points)))
    assert inside.sum() > 50 and outside.sum() > 50
    assert got[inside].all()
    assert not got[outside].any()


def test_a_camera_without_an_aspect_is_taken_to_be_wide():
    narrow = frustum_planes(look_at((0, 0, 0), (1, 0, 0), aspect=1.0))
    default = frustum_planes(look_at((0, 0, 0), (1, 0, 0), aspect=None))
    half = np.arctan(np.tan(FOV_SLACK * 0.5) * DEFAULT_ASPECT)
    assert np.degrees(half) > 55  # 16:9 would be 47 degrees
    assert np.allclose(default[1, :3] @ [np.cos(half), np.sin(half), 0], 0, atol=1e-9)  # the left plane holds that ray
    assert not np.allclose(narrow[1], default[1])


def test_a_display_that_goes_stops_counting_and_counts_again_when_it_returns():
    views = live(look_at((0, 0, 0), (10, 0, 0)))
    behind = [[-10, 0, 0]]
    assert seen(views, behind) == [False]
    views.display("c0", alive=False)
    assert views.counted == [] and seen(views, behind) == [True]
    views.display("c0", alive=True)  # a router restart: the token comes back, the viewer resends no still pose
    assert views.counted == ["c0"] and seen(views, behind) == [False]


def test_any_camera_seeing_a_kite_is_enough():
    views = live(look_at((0, 0, 0), (10, 0, 0)), look_at((0, 0, 0), (-10, 0, 0)))
    assert seen(views, [[10, 0, 0], [-10, 0, 0], [0, 0, 50]]) == [True, True, False]


def test_cameras_are_bounded_and_a_gone_clients_pose_makes_room():
    views = Views()
    camera = look_at((0, 0, 0), (1, 0, 0))
    for i in range(MAX_CAMERAS):
        views.camera(f"c{i}", camera)
        views.display(f"c{i}", alive=True)
    with pytest.raises(codec.Rejected) as error:
        views.camera("one-more", camera)
    assert error.value.reason == "too-many-cameras"
    views.display("c7", alive=False)
    views.camera("one-more", camera)
    assert "c7" not in views.cameras and len(views.cameras) == MAX_CAMERAS


def test_bounding_spheres_hold_every_point():
    x = np.random.default_rng(1).normal(size=(4, 250, 3)) * [1, 5, 0.3]
    centres, radii = bounding_spheres(x)
    distance = np.linalg.norm(x - centres[:, None], axis=2)
    assert (distance <= radii[:, None] + 1e-12).all()
    assert np.allclose(distance.max(axis=1), radii)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_the_compiled_sweep_measures_motion_and_spheres_as_numpy_does(dtype):
    rng = np.random.default_rng(2)
    planes = rng.normal(size=(5, 3, 40)).astype(dtype)  # (K, 3, N), as a flock holds them
    before = planes + rng.normal(size=planes.shape).astype(dtype) * 0.01
    previous = before.copy()
    moved2, centres, radii = np.empty(5), np.empty((5, 3)), np.empty(5)
    sweep(planes, previous, moved2, centres, radii, True)
    x = planes.transpose(0, 2, 1).astype(float)
    assert np.allclose(moved2, ((planes - before).astype(float) ** 2).sum(axis=1).max(axis=1), rtol=1e-5)
    expected_centres, expected_radii = bounding_spheres(x)
    assert np.allclose(centres, expected_centres, atol=1e-6) and np.allclose(radii, expected_radii, rtol=1e-5)
    assert np.array_equal(previous, planes)  # ready for the next frame
