"""Scene files: the shipped scenes load, kites group into flocks, and every error names file, key and range."""

from __future__ import annotations

import math
import pickle
from pathlib import Path

import pytest

from kite.integrators import INTEGRATORS
from kite.scene import SceneError, load_scene, parse_scene, scene_flocks
from kite.spec import PRESETS, SPEC_FIELDS

SCENES = Path(__file__).resolve().parents[2] / "scenes"

ONE_KITE = """
[[kites]]
name = "a"
head = [0.0, 0.0, 2.5]
"""


def write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "scene.toml"
    path.write_text(text)
    return path


def load_error(tmp_path: Path, text: str) -> SceneError:
    """The SceneError loading ``text`` from a file raises; checks it is one line naming the file."""
    path = write(tmp_path, text)
    with pytest.raises(SceneError) as info:
        load_scene(path)
    error = info.value
    assert error.path == str(path)
    assert str(error).startswith(f"{path}: " if error.key == "-" else f"{path}: {error.key}: ")
    assert "\n" not in str(error)
    return error


# -- the shipped scenes -----------------------------------------------------------------------


@pytest.mark.parametrize("name", ["default", "paper", "igrid2002"])
def test_shipped_scene_loads(name):
    scene = load_scene(SCENES / f"{name}.toml")
    assert scene.name == name
    assert scene.source == str(SCENES / f"{name}.toml")
    assert scene.kites


def test_default_scene_has_three_kites_side_by_side():
    scene = load_scene(SCENES / "default.toml")
    heads = [k.head for k in scene.kites]
    assert heads == [(0.0, -1.0, 2.5), (0.0, 0.0, 2.5), (0.0, 1.0, 2.5)]
    assert all(k.heading == 0.0 for k in scene.kites)
    assert scene.wind == (0.0, 1.5, 0.0)


def test_paper_scene_uses_the_papers_constants():
    scene = load_scene(SCENES / "paper.toml")
    assert scene.integrator == "implicit_euler"
    assert scene.dt == 0.005
    (kite,) = scene.kites
    assert kite.spec == PRESETS["paper"]


def test_igrid2002_has_twelve_kites_from_four_sites_pointing_outwards():
    scene = load_scene(SCENES / "igrid2002.toml")
    assert len(scene.kites) == 12
    sites = [k.site for k in scene.kites]
    assert sorted(set(sites)) == ["Chicago", "Tokyo", "Vancouver", "Virginia"]
    assert all(sites.count(site) == 3 for site in set(sites))
    for kite in scene.kites:
        x, y, z = kite.head
        assert z == 2.6
        assert math.hypot(x, y) == pytest.approx(1.2, abs=1e-3)
        assert max(abs(x), abs(y)) < 3.05 / 2
        assert math.atan2(y, x) % math.tau == pytest.approx(kite.heading % math.tau, abs=1e-3)
    ((flock, names),) = scene_flocks(scene)  # imagery differs by site, nothing else
    assert names == [k.name for k in scene.kites]


# -- parsing ----------------------------------------------------------------------------------


def test_defaults_fill_everything_but_the_kites():
    scene = parse_scene(ONE_KITE)
    assert (scene.name, scene.integrator, scene.dt, scene.dtype, scene.fps) == (
        "scene",
        "verlet",
        "auto",
        "float32",
        60,
    )
    assert scene.wind == (0.0, 0.0, 0.0)
    assert scene.kites[0].spec == PRESETS["default"]
    assert scene.kites[0].site == ""


def test_scene_name_defaults_to_the_file_name(tmp_path):
    assert load_scene(write(tmp_path, ONE_KITE)).name == "scene"
    path = tmp_path / "harbour.toml"
    path.write_text(ONE_KITE)
    assert load_scene(path).name == "harbour"


def test_overrides_layer_preset_then_kite_table_then_kite():
    scene = parse_scene(
        """
        [kite]
        preset = "paper"
        k_bend = 500.0
        rows = 3
        [[kites]]
        name = "a"
        head = [0, 0, 2]
        [[kites]]
        name = "b"
        head = [1, 0, 2]
        preset = "default"
        k_bend = 250
        pinned = [[0, 0], [2, 0]]
        heading_deg = 90
        """
    )
    a, b = scene.kites
    # The preset's pin layout follows the new grid: head_corners of 3 rows, not of the preset's 5.
    assert a.spec == PRESETS["paper"].replace(k_bend=500.0, rows=3, pinned="head_corners")
    assert a.spec.pinned_points == ((0, 0), (2, 0))
    assert b.spec == PRESETS["default"].replace(k_bend=250.0, rows=3, pinned=((0, 0), (2, 0)))
    assert b.heading == pytest.approx(math.pi / 2)
    assert hash(b.spec) == hash(b.spec.replace())


def test_wind_direction_is_normalised_and_scaled_by_speed():
    scene = parse_scene("[wind]\ndirection = [0, 3, 4]\nspeed = 10.0\n" + ONE_KITE)
    assert scene.wind == pytest.approx((0.0, 6.0, 8.0))


def test_scene_error_survives_pickling():
    error = SceneError("f.toml", "wind", "bad")
    again = pickle.loads(pickle.dumps(error))
    assert (again.path, again.key, again.reason, str(again)) == ("f.toml", "wind", "bad", "f.toml: wind: bad")


# -- flocks -----------------------------------------------------------------------------------

TWO_KITES = """
[scene]
dt = 0.001
[wind]
velocity = [1.0, 0.0, 0.0]
[kite]
rows = 2
cols = 4
[[kites]]
name = "a"
head = [0, 0, 2]
imagery = "matisse-bands"
[[kites]]
name = "b"
head = [1, 0, 2]
heading_deg = 180
"""


def test_kites_differing_only_in_imagery_share_a_flock():
    scene = parse_scene(TWO_KITES + 'imagery = "matisse-waves"\n')
    ((flock, names),) = scene_flocks(scene)
    assert names == ["a", "b"]
    assert flock.n_kites == 2
    assert flock.spec == scene.kites[0].spec
    assert flock.dt == 0.001
    assert flock.integrator == "verlet"
    assert list(flock.wind) == [1.0, 0.0, 0.0]
    assert flock.x.dtype.name == "float32"
    assert flock.headings[1] == pytest.approx(math.pi)
    assert flock.x[1, 0] == pytest.approx([1.0, 0.305, 2.0])  # point (0, 0), turned half a circle


def test_kites_with_different_stiffness_get_separate_flocks():
    scene = parse_scene(TWO_KITES + "k_bend = 500.0\n")
    flocks = scene_flocks(scene, dtype="float64")
    assert [names for _, names in flocks] == [["a"], ["b"]]
    assert [f.spec.k_bend for f, _ in flocks] == [1000.0, 500.0]
    assert all(f.x.dtype.name == "float64" for f, _ in flocks)


# -- errors: each names the file and the exact key --------------------------------------------


def test_toml_syntax_error_names_the_file_and_line(tmp_path):
    error = load_error(tmp_path, '[scene]\nname = "x"\nfps = = 3\n' + ONE_KITE)
    assert error.key == "-"
    assert "TOML syntax error" in error.reason
    assert "line 3" in error.reason


def test_missing_file_is_a_scene_error(tmp_path):
    path = tmp_path / "nowhere.toml"
    with pytest.raises(SceneError) as info:
        load_scene(path)
    assert (info.value.path, info.value.key, info.value.reason) == (str(path), "-", "no such file")
    assert str(info.value) == f"{path}: no such file"


@pytest.mark.parametrize(
    "text, key, allowed",
    [
        ("colour = 1\n" + ONE_KITE, "colour", "scene, wind, kite, planes, water, collisions, kites"),
        ("[scene]\nintegrater = 'rk4'\n" + ONE_KITE, "scene.integrater", "name, integrator, dt, dtype, fps"),
        ("[wind]\nvelocty = [1, 0, 0]\n" + ONE_KITE, "wind.velocty", "velocity, direction, speed"),
        ("[kite]\nstiffness = 1\n" + ONE_KITE, "kite.stiffness", ", ".join(("preset", *SPEC_FIELDS))),
        (ONE_KITE + "colour = 'red'\n", "kites[0].colour", "name, site, head, heading_deg, preset, rows"),
    ],
)
def test_unknown_key_names_it_and_lists_the_allowed_keys(tmp_path, text, key, allowed):
    error = load_error(tmp_path, text)
    assert error.key == key
    assert "unknown key" in error.reason
    assert allowed in error.reason


def test_unknown_key_suggests_the_close_one(tmp_path):
    error = load_error(tmp_path, "[scene]\nintegrater = 'rk4'\n" + ONE_KITE)
    assert "did you mean integrator?" in error.reason


@pytest.mark.parametrize(
    "text, key",
    [
        ("[scene]\nfps = true\n" + ONE_KITE, "scene.fps"),
        ("[scene]\ndt = '5 ms'\n" + ONE_KITE, "scene.dt"),
        ("scene = 3\n" + ONE_KITE, "scene"),
        ("[kite]\nk_bend = '500'\n" + ONE_KITE, "kite.k_bend"),
        ("[kite]\nrows = 5.0\n" + ONE_KITE, "kite.rows"),
        ("[kite]\npinned = [[0, 0, 1]]\n" + ONE_KITE, "kite.pinned"),
        ("[kite]\nimagery = 7\n" + ONE_KITE, "kite.imagery"),
        ('[[kites]]\nname = "a"\nhead = [0, 0]\n', "kites[0].head"),
        ('[[kites]]\nname = "a"\nhead = [0, 0, true]\n', "kites[0].head"),
        ('[[kites]]\nname = "a"\nhead = "origin"\n', "kites[0].head"),
        (ONE_KITE + "heading_deg = '90'\n", "kites[0].heading_deg"),
        (ONE_KITE + "site = 3\n", "kites[0].site"),
        ("kites = 3\n", "kites"),
    ],
)
def test_wrong_type_is_an_error(tmp_path, text, key):
    error = load_error(tmp_path, text)
    assert error.key == key
    assert "must be" in error.reason
    assert "got" in error.reason


@pytest.mark.parametrize("dt", ["0.1", "0", "-0.001", "1e-07", "inf", "nan"])
def test_out_of_range_dt_is_an_error(tmp_path, dt):
    error = load_error(tmp_path, f"[scene]\ndt = {dt}\n" + ONE_KITE)
    assert error.key == "scene.dt"
    assert '"auto"' in error.reason and "1e-06 <= dt <= 0.05" in error.reason
    assert f"got {dt}" in error.reason


def test_out_of_range_fps_is_an_error(tmp_path):
    error = load_error(tmp_path, "[scene]\nfps = 500\n" + ONE_KITE)
    assert error.key == "scene.fps"
    assert "1 <= fps <= 240, got 500" in error.reason


def test_unknown_integrator_lists_the_allowed_ones(tmp_path):
    error = load_error(tmp_path, "[scene]\nintegrator = 'leapfrog'\n" + ONE_KITE)
    assert error.key == "scene.integrator"
    assert f"must be one of {', '.join(INTEGRATORS)}" in error.reason
    assert 'got "leapfrog"' in error.reason


def test_unknown_dtype_is_an_error(tmp_path):
    error = load_error(tmp_path, "[scene]\ndtype = 'float16'\n" + ONE_KITE)
    assert error.key == "scene.dtype"
    assert "float32, float64" in error.reason


def test_duplicate_kite_name_is_an_error(tmp_path):
    error = load_error(tmp_path, ONE_KITE + ONE_KITE.replace("0.0, 0.0", "1.0, 0.0"))
    assert error.key == "kites[1].name"
    assert "unique" in error.reason and "kites[0].name" in error.reason


@pytest.mark.parametrize("name", ['"chicago 1"', '"a/b"', '""', '"' + "x" * 65 + '"', "7"])
def test_bad_kite_name_is_an_error(tmp_path, name):
    error = load_error(tmp_path, f"[[kites]]\nname = {name}\nhead = [0, 0, 2]\n")
    assert error.key == "kites[0].name"
    assert "A-Z a-z 0-9 _ -" in error.reason


def test_missing_kite_name_and_head_are_errors(tmp_path):
    assert load_error(tmp_path, "[[kites]]\nhead = [0, 0, 2]\n").key == "kites[0].name"
    assert load_error(tmp_path, '[[kites]]\nname = "a"\n').key == "kites[0].head"


@pytest.mark.parametrize("value", ["nan", "inf", "-inf"])
def test_wind_must_be_finite(tmp_path, value):
    error = load_error(tmp_path, f"[wind]\nvelocity = [{value}, 0.0, 0.0]\n" + ONE_KITE)
    assert error.key == "wind.velocity"
    assert "finite" in error.reason and f"got [{value}, 0.0, 0.0]" in error.reason


def test_wind_faster_than_100_is_an_error(tmp_path):
    assert load_error(tmp_path, "[wind]\nvelocity = [0, 101, 0]\n" + ONE_KITE).key == "wind.velocity"
    assert load_error(tmp_path, "[wind]\ndirection = [1, 0, 0]\nspeed = 101\n" + ONE_KITE).key == "wind.speed"


def test_wind_direction_must_not_be_zero_or_alone(tmp_path):
    error = load_error(tmp_path, "[wind]\ndirection = [0, 0, 0]\nspeed = 1\n" + ONE_KITE)
    assert error.key == "wind.direction" and "not all zero" in error.reason
    error = load_error(tmp_path, "[wind]\ndirection = [1, 0, 0]\n" + ONE_KITE)
    assert error.key == "wind.speed" and "required" in error.reason


def test_wind_in_both_forms_is_an_error(tmp_path):
    error = load_error(tmp_path, "[wind]\nvelocity = [1, 0, 0]\ndirection = [1, 0, 0]\nspeed = 1\n" + ONE_KITE)
    assert error.key == "wind"
    assert "not both" in error.reason


@pytest.mark.parametrize("text", ["[scene]\nname = 'empty'\n", "kites = []\n"])
def test_missing_kites_is_an_error(tmp_path, text):
    error = load_error(tmp_path, text)
    assert error.key == "kites"
    assert "at least one [[kites]]" in error.reason


def test_bad_spec_field_in_kite_table_names_kite_field(tmp_path):
    error = load_error(tmp_path, "[kite]\nk_bend = -3\n" + ONE_KITE)
    assert error.key == "kite.k_bend"
    assert error.reason == "must be a finite number > 0, got -3.0"


def test_unknown_preset_names_its_table(tmp_path):
    error = load_error(tmp_path, "[kite]\npreset = 'silk'\n" + ONE_KITE)
    assert error.key == "kite.preset"
    assert "default, paper" in error.reason


def test_bad_spec_field_in_a_kite_names_that_kite(tmp_path):
    error = load_error(tmp_path, ONE_KITE + '[[kites]]\nname = "b"\nhead = [1, 0, 2]\nrows = 1\n')
    assert error.key == "kites[1].rows"
    assert error.reason.startswith("must be >= 2")
    assert str(error).startswith(f"{tmp_path / 'scene.toml'}: kites[1].rows: must be >= 2")


def test_bad_pin_layout_names_the_kite(tmp_path):
    error = load_error(tmp_path, ONE_KITE + "pinned = [[9, 0]]\n")
    assert error.key == "kites[0].pinned"
    assert "outside" in error.reason


def test_parse_scene_names_its_source():
    with pytest.raises(SceneError, match=r"^<string>: kites: "):
        parse_scene("")
    with pytest.raises(SceneError, match=r"^inline: scene.fps: "):
        parse_scene("[scene]\nfps = 0\n" + ONE_KITE, source="inline")


# -- the air and the planes ---------------------------------------------------------------------


@pytest.mark.parametrize("name", ["default", "igrid2002", "paper"])
def test_shipped_scenes_have_the_caves_floor(name):
    scene = load_scene(SCENES / f"{name}.toml")
    assert [(p.normal, p.offset) for p in scene.planes] == [((0.0, 0.0, 1.0), 0.0)]
    assert all(flock.planes == scene.planes for flock, _ in scene_flocks(scene))


def test_the_default_air_is_relative_and_the_papers_scene_flies_the_papers_air():
    assert {k.spec.air for k in load_scene(SCENES / "default.toml").kites} == {"relative"}
    assert {k.spec.air for k in load_scene(SCENES / "paper.toml").kites} == {"paper"}


def test_a_plane_is_normalised_and_keeps_its_friction(tmp_path):
    plane_table = "[[planes]]\npoint = [0, 0, -1]\nnormal = [0, 0, 5]\nfriction = 0.2\n"
    scene = load_scene(write(tmp_path, plane_table + ONE_KITE))
    (plane,) = scene.planes
    assert plane.normal == (0.0, 0.0, 1.0) and plane.offset == -1.0 and plane.friction == 0.2


@pytest.mark.parametrize(
    "table, key, allowed",
    [
        ("point = [0, 0, 0]\nnormal = [0, 0, 0]", "planes[0].normal", "not all zero"),
        ("point = [0, 0, 0]\nnormal = [0, 0, 1]\nfriction = -0.1", "planes[0].friction", "0 <= friction <= 10"),
        ("point = [0, 0, 0]\nnormal = [0, 0, 1]\nfriction = nan", "planes[0].friction", "0 <= friction <= 10"),
        ("normal = [0, 0, 1]", "planes[0].point", "is required"),
        ("point = [0, 0, 0]\nnormal = [0, 0]", "planes[0].normal", "3 finite numbers"),
        ("point = [0, 0, 0]\nnormal = [0, 0, 1]\nbounce = 1", "planes[0].bounce", "allowed: point, normal, friction"),
    ],
)
def test_a_bad_plane_names_its_key_and_what_is_allowed(tmp_path, table, key, allowed):
    error = load_error(tmp_path, f"[[planes]]\n{table}\n{ONE_KITE}")
    assert error.key == key and allowed in error.reason


def test_more_planes_than_the_kernels_hold_is_an_error(tmp_path):
    plane = "[[planes]]\npoint = [0, 0, 0]\nnormal = [0, 0, 1]\n"
    error = load_error(tmp_path, plane * 7 + ONE_KITE)
    assert error.key == "planes" and "at most 6" in error.reason


def test_a_kite_released_through_a_plane_is_an_error(tmp_path):
    # the tail is released flat along +x from x = 0 to 9.14 m: a wall at x = 5 cuts it
    wall = "[[planes]]\npoint = [5, 0, 0]\nnormal = [-1, 0, 0]\n"
    error = load_error(tmp_path, wall + ONE_KITE)
    assert error.key == "kites[0].head" and "4.14 m through planes[0]" in error.reason
    turned = ONE_KITE + "heading_deg = 180.0\n"  # the tail along -x instead: clear of the wall
    assert load_scene(write(tmp_path, wall + turned)).planes[0].normal == (-1.0, 0.0, 0.0)


@pytest.mark.parametrize("where", ["kite", "kites"])
def test_an_unknown_air_model_names_its_key_and_the_allowed_ones(tmp_path, where):
    if where == "kite":
        error = load_error(tmp_path, '[kite]\nair = "water"\n' + ONE_KITE)
        assert error.key == "kite.air"
    else:
        error = load_error(tmp_path, ONE_KITE + 'air = "water"\n')
        assert error.key == "kites[0].air"
    assert error.reason == "must be one of relative, paper, got 'water'"


def test_a_negative_skin_friction_is_an_error(tmp_path):
    error = load_error(tmp_path, "[kite]\nskin_friction = -1.0\n" + ONE_KITE)
    assert error.key == "kite.skin_friction" and ">= 0" in error.reason
