"""The off-axis projection of a CAVE's screens (cave/projection.py) and the installation file that gives
them (cave/installation.py): Kooima's matrix against the ray through the screen, the wall page's camera
and frustum (viewer/walls.py, viewer/wall.js) against Kooima's, and the seams between walls."""

from __future__ import annotations

import numpy as np
import pytest

from cave import installation
from cave.installation import DEFAULT, BadInstallation, parse
from cave.projection import extents, off_axis_matrix, screen_fov, screen_pixel

PIXELS = (1280, 800)
HEADS = {"centred": (0.0, 0.0, 1.7), "to one side": (1.1, -0.4, 1.7), "crouching": (-0.3, 0.5, 0.9)}


def ray_pixel(screen, eye, point, pixels):
    """Where the line from ``eye`` through ``point`` meets ``screen``, in px from its top left: the definition."""
    vr, vu, vn = screen.axes()
    pe, p = np.asarray(eye, float), np.asarray(point, float)
    d = -(vn @ (np.asarray(screen.lower_left) - pe))
    hit = pe + (p - pe) * d / (-(vn @ (p - pe)))
    width, height = screen.size
    x, y = vr @ (hit - np.asarray(screen.lower_left)), vu @ (hit - np.asarray(screen.lower_left))
    return x / width * pixels[0], (1 - y / height) * pixels[1]


def points_behind(screen, eye, n=50, seed=0):
    """Scene points seen through ``screen`` from ``eye``: on rays through the screen, beyond it."""
    rng = np.random.default_rng(seed)
    pa, pb, pc = (np.asarray(p, float) for p in (screen.lower_left, screen.lower_right, screen.upper_left))
    on = pa + rng.uniform(0, 1, (n, 1)) * (pb - pa) + rng.uniform(0, 1, (n, 1)) * (pc - pa)
    return np.asarray(eye) + (on - np.asarray(eye)) * rng.uniform(1.0, 6.0, (n, 1))


@pytest.mark.parametrize("head", HEADS, ids=list(HEADS))
@pytest.mark.parametrize("screen", DEFAULT.screens, ids=[s.name for s in DEFAULT.screens])
def test_kooimas_matrix_draws_each_point_where_its_ray_meets_the_screen(screen, head):
    eye = HEADS[head]
    for p in points_behind(screen, eye):
        assert screen_pixel(screen, eye, p, PIXELS) == pytest.approx(ray_pixel(screen, eye, p, PIXELS), abs=1e-6)


def look_at(eye, target, up) -> np.ndarray:
    """(4, 4) the view matrix of a camera at ``eye`` looking at ``target`` with ``up`` up, as three.js's
    ``lookAt`` makes it (the camera looks along its -z, +y up): what a wall page's camera is given."""
    z = np.asarray(eye, float) - np.asarray(target, float)
    z /= np.linalg.norm(z)
    x = np.cross(up, z)
    x /= np.linalg.norm(x)
    view = np.eye(4)
    view[0, :3], view[1, :3], view[2, :3] = x, np.cross(z, x), z
    view[:3, 3] = -view[:3, :3] @ np.asarray(eye, float)
    return view


def frustum(e, near: float = 0.05, far: float = 200.0) -> np.ndarray:
    """(4, 4) three.js's ``makePerspective`` of the screen's edges scaled to the near plane: viewer/wall.js's."""
    k = near / e.distance
    left, right, top, bottom = e.left * k, e.right * k, e.top * k, e.bottom * k
    return np.array([[2 * near / (right - left), 0, (right + left) / (right - left), 0],
                     [0, 2 * near / (top - bottom), (top + bottom) / (top - bottom), 0],
                     [0, 0, -(far + near) / (far - near), -2 * far * near / (far - near)], [0, 0, -1, 0]])  # fmt: skip


@pytest.mark.parametrize("head", HEADS, ids=list(HEADS))
@pytest.mark.parametrize("screen", DEFAULT.screens, ids=[s.name for s in DEFAULT.screens])
def test_the_wall_pages_camera_through_the_screens_edges_is_kooimas_projection(screen, head):
    eye = np.asarray(HEADS[head])
    _, vu, vn = screen.axes()
    e = extents(screen, eye)
    page = frustum(e) @ look_at(eye, eye - vn, vu)  # the camera viewer/walls.py puts at the eye, wall.js's frustum
    assert page == pytest.approx(off_axis_matrix(screen, eye), abs=1e-9)


@pytest.mark.parametrize("head", HEADS, ids=list(HEADS))
@pytest.mark.parametrize("screen", DEFAULT.screens, ids=[s.name for s in DEFAULT.screens])
def test_the_pages_field_of_view_gives_kooimas_focal_length(screen, head):
    """viser sizes points by its camera's field of view and the canvas's height: with ``screen_fov`` that is
    the off-axis frustum's px a metre, so a marker is drawn as large as the rest of the picture is."""
    e = extents(screen, HEADS[head])
    height = PIXELS[1]
    symmetric = height / 2 / np.tan(screen_fov(e) / 2)  # px at 1 m, a symmetric camera on the canvas
    assert symmetric == pytest.approx(height / (e.top - e.bottom) * e.distance, rel=1e-12)


@pytest.mark.parametrize("head", HEADS, ids=list(HEADS))
def test_a_line_from_the_front_wall_to_the_left_wall_meets_itself_at_the_seam(head):
    """The corner the two walls share is drawn on both at the same height: a line crossing it does not break."""
    eye = np.asarray(HEADS[head])
    front, left = DEFAULT.screen("front"), DEFAULT.screen("left")
    a, b = np.array([1.0, 4.0, 2.0]), np.array([-4.0, -0.5, 1.0])  # out through the front wall, then the left

    def cross(u, v):  # of the horizontal parts: zero when u and v are in one vertical plane
        return u[0] * v[1] - u[1] * v[0]

    seam = np.asarray(front.lower_left)  # x = -1.524, y = 1.524: the vertical edge both walls share
    t = -cross(a - eye, seam - eye) / cross(b - a, seam - eye)  # where the line crosses the eye's plane of the seam
    assert 0 < t < 1
    p = a + t * (b - a)
    u_front, v_front = screen_pixel(front, eye, p, PIXELS)
    u_left, v_left = screen_pixel(left, eye, p, PIXELS)
    assert u_front == pytest.approx(0, abs=1e-6) and u_left == pytest.approx(PIXELS[0], abs=1e-6)
    assert 0 < v_front < PIXELS[1] and v_front == pytest.approx(v_left, abs=1e-6)
    # and just either side of it, each wall draws the line running on towards the other
    before, after = a + (t - 0.01) * (b - a), a + (t + 0.01) * (b - a)
    assert 0 < screen_pixel(front, eye, before, PIXELS)[0] < 60
    assert PIXELS[0] - 60 < screen_pixel(left, eye, after, PIXELS)[0] < PIXELS[0]


def test_an_eye_behind_a_screen_is_refused_by_name():
    with pytest.raises(ValueError, match="behind screen 'front'"):
        off_axis_matrix(DEFAULT.screen("front"), (0.0, 3.0, 1.7))
    assert extents(DEFAULT.screen("floor"), (0, 0, 1.7)).distance == pytest.approx(1.7)


def test_the_default_is_the_10_ft_cave_and_its_normals_face_the_visitor():
    assert [s.name for s in DEFAULT.screens] == ["front", "left", "right", "floor"]
    for s in DEFAULT.screens:
        assert s.size == pytest.approx((3.048, 3.048))
        assert extents(s, (0.0, 0.0, 1.5)).distance > 0  # the centre of the room is in front of every screen


GOOD = """
[installation]
name = "gallery"

[[screens]]
name = "wall"
lower_left = [-2.0, 3.0, 0.0]
lower_right = [2.0, 3.0, 0.0]
upper_left = [-2.0, 3.0, 2.25]
"""


def test_an_installation_file_is_read():
    got = parse(GOOD, "room.toml")
    assert got.name == "gallery" and got.screen("wall").size == pytest.approx((4.0, 2.25))
    assert got.eye == installation.EYE  # the walls are drawn from there until a head pose arrives
    moved = parse(GOOD.replace('name = "gallery"', 'name = "gallery"\neye = [0.5, 1.0, 1.2]', 1), "room.toml")
    assert moved.eye == (0.5, 1.0, 1.2)


@pytest.mark.parametrize(("change", "says"), [
    (("[installation]", "[instalation]"), "unknown section 'instalation'"),
    (('name = "wall"', 'name = "a wall"'), "screens[0].name: must match"),
    (("upper_left = [-2.0, 3.0, 2.25]", "upper_left = [-1.0, 3.0, 2.25]"), "meet at 66.04 degrees, not 90"),
    (("lower_right = [2.0, 3.0, 0.0]", "lower_right = [2.0, nan, 0.0]"), "each coordinate finite"),
    (("lower_right = [2.0, 3.0, 0.0]", "lower_right = [2.0, 3.0]"), "screens[0].lower_right: must be [x, y, z]"),
    (("upper_left = [-2.0, 3.0, 2.25]", ""), "screens[0]: missing upper_left"),
    (('name = "gallery"', "name = 7"), "installation.name: must match"),
    (("[[screens]]", "[[screens]]\ncolour = 1"), "unknown key 'colour'"),
    (("lower_left", "lower_left = ["), "not TOML"),
    (('name = "gallery"', 'name = "gallery"\neye = [0.0, 5.0, 1.6]'),
     "installation.eye [0.0, 5.0, 1.6] is behind screen 'wall'"),
    (('name = "gallery"', 'name = "gallery"\neye = [0.0, 1.6]'), "installation.eye: must be [x, y, z]"),
    (('name = "gallery"', 'name = "gallery"\nscale = 2'), "[installation] takes only name and eye"),
])  # fmt: skip
def test_a_bad_installation_file_is_one_line_naming_the_key(change, says):
    with pytest.raises(BadInstallation, match="^room.toml: ") as e:
        parse(GOOD.replace(*change, 1), "room.toml")
    assert says in str(e.value)


def test_a_screen_named_twice_and_a_missing_file_are_refused(tmp_path):
    with pytest.raises(BadInstallation, match="the name of an earlier screen"):
        parse(GOOD + GOOD.split("[installation]")[1].split('name = "gallery"')[1], "room.toml")
    with pytest.raises(BadInstallation, match="No such file"):
        installation.load(tmp_path / "none.toml")
